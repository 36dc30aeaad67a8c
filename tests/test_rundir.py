"""Run directory: manifest, the fcntl lock (second writer refused, stale lock taken over), atomic writes."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from pdmcli import atomic
from pdmcli.errors import RunDirError, UserError
from pdmcli.rundir import RunDir


def test_manifest_update_merges_and_is_valid_json(tmp_path):
    rd = RunDir(tmp_path / "run")
    rd.ensure()
    rd.update_stage("a", status="running", hash="h1")
    rd.update_stage("a", status="done")
    rd.update_stage("b", status="failed")
    data = json.loads(rd.manifest_path.read_text())
    assert data["stages"]["a"] == {"status": "done", "hash": "h1"}
    assert data["stages"]["b"]["status"] == "failed"


def test_corrupt_manifest_is_a_user_error(tmp_path):
    rd = RunDir(tmp_path)
    rd.manifest_path.write_text("{not json")
    with pytest.raises(RunDirError, match="manifest.json is not valid JSON"):
        rd.manifest()


def _hold_lock_script(run: Path, ready: Path) -> str:
    return textwrap.dedent(f"""
        import time
        from pathlib import Path
        from pdmcli.rundir import RunDir
        with RunDir({str(run)!r}).lock("holder test"):
            Path({str(ready)!r}).write_text("ok")
            time.sleep(60)
    """)


def test_second_writer_is_refused_naming_the_holder(tmp_path):
    run, ready = tmp_path / "run", tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-c", _hold_lock_script(run, ready)])
    try:
        for _ in range(200):
            if ready.exists():
                break
            time.sleep(0.05)
        assert ready.exists(), "holder process did not take the lock"
        with pytest.raises(RunDirError) as err:
            with RunDir(run).lock("second"):
                pass
        assert f"pid {proc.pid}" in str(err.value) and "holder test" in str(err.value)
    finally:
        proc.kill()
        proc.wait()
    # The holder died: the kernel released the flock, and the stale lock file is taken over with a note.
    with RunDir(run).lock("third") as note:
        assert note is not None and f"pid {proc.pid}" in note


def test_stale_lock_file_from_dead_pid_is_taken_over(tmp_path):
    rd = RunDir(tmp_path / "run")
    rd.ensure()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    rd.lock_path.write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename, "what": "old"}))
    with rd.lock("new") as note:
        assert "stale lock" in note and str(dead.pid) in note
        holder = json.loads(rd.lock_path.read_text())
        assert holder["pid"] == os.getpid()
    with rd.lock("again") as note:  # a clean release leaves no stale note
        assert note is None


def test_read_only_run_dir_is_a_clear_error(tmp_path, monkeypatch):
    # Root ignores permission bits, so simulate the kernel's answer for a read-only mount.
    rd = RunDir(tmp_path / "ro")
    rd.ensure()
    real_open = os.open

    def ro_open(path, flags, *a, **k):
        if str(path).endswith(".lock"):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr(os, "open", ro_open)
    with pytest.raises(RunDirError, match="not writable"):
        with rd.lock():
            pass


def test_atomic_write_survives_crash_mid_write(tmp_path):
    """SIGKILL a writer in the middle of a large atomic write: the old content is intact, no partial file."""
    target = tmp_path / "table.md"
    target.write_text("old content\n")
    script = textwrap.dedent(f"""
        import os, sys, time
        from pdmcli.atomic import atomic_open
        with atomic_open({str(target)!r}, "wb") as fh:
            fh.write(b"x" * 1_000_000)
            fh.flush()
            sys.stdout.write("mid\\n"); sys.stdout.flush()
            time.sleep(60)
            fh.write(b"y")
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"mid"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert target.read_text() == "old content\n"


def test_atomic_write_exception_leaves_old_file(tmp_path):
    target = tmp_path / "a.json"
    atomic.write_json(target, {"v": 1})
    with pytest.raises(RuntimeError):
        with atomic.atomic_open(target, "w") as fh:
            fh.write("partial")
            raise RuntimeError("boom")
    assert json.loads(target.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]  # the temp file was removed


def test_full_disk_is_a_user_error_and_keeps_old_file(tmp_path, monkeypatch):
    target = tmp_path / "m.json"
    atomic.write_json(target, {"v": 1})
    real_fsync = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(UserError, match="no space left on device"):
        atomic.write_json(target, {"v": 2})
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert json.loads(target.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_jsonl_skips_torn_last_line(tmp_path):
    p = tmp_path / "metrics.jsonl"
    atomic.append_jsonl(p, {"step": 1})
    atomic.append_jsonl(p, {"step": 2})
    with open(p, "a") as fh:
        fh.write('{"step": 3, "lo')
    assert [r["step"] for r in atomic.read_jsonl(p)] == [1, 2]
