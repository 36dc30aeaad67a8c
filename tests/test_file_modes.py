"""Files the tool writes honour the umask (0644 under 022, 0600 under 077), like any other tool's: the atomic
writer's temporary file is created with mode 0666 and the kernel applies the umask (``mkstemp`` left 0600)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from pdmcli import atomic
from pdmcli.atomic import atomic_open, remove_orphans, write_json, write_text


@pytest.fixture
def set_umask():
    """Set the process umask for one test and restore it afterwards."""
    old = os.umask(0o022)
    os.umask(old)
    yield os.umask
    os.umask(old)


def mode(path: Path) -> int:
    """The permission bits of ``path``."""
    return stat.S_IMODE(path.stat().st_mode)


def write_everything(out: Path) -> list[Path]:
    """One file through each kind of writer: text, JSON, atomic_open (text and binary), a point cloud (what
    ``pdm reconstruct --out x.ply`` writes) and a training checkpoint."""
    from pdmcli.checkpoint import save_checkpoint
    from pdmcli.geometry.pointcloud import write_ply

    write_text(out / "a.txt", "text\n")
    write_json(out / "b.json", {"k": 1})
    with atomic_open(out / "c.txt", "w") as fh:
        fh.write("opened\n")
    with atomic_open(out / "d.bin", "wb") as fh:
        fh.write(b"\x00\x01")
    write_ply(out / "one.ply", np.zeros((8, 3), dtype=np.float32))
    ckpt = save_checkpoint(out / "checkpoints", 1, {"weights": {"w": [1.0, 2.0]}})
    return [out / "a.txt", out / "b.json", out / "c.txt", out / "d.bin", out / "one.ply", ckpt]


@pytest.mark.parametrize("umask, expected", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_finished_files_get_0666_less_the_umask(tmp_path, set_umask, umask, expected):
    set_umask(umask)
    files = write_everything(tmp_path)
    assert {f.name: oct(mode(f)) for f in files} == {f.name: oct(expected) for f in files}


def test_overwriting_keeps_honouring_the_umask_and_leaves_no_temp_file(tmp_path, set_umask):
    target = tmp_path / "x.json"
    set_umask(0o077)
    write_json(target, {"v": 1})
    set_umask(0o022)
    write_json(target, {"v": 2})
    assert mode(target) == 0o644 and target.read_text() == '{\n  "v": 2\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_the_temp_file_is_named_for_the_orphan_sweep(tmp_path, set_umask):
    set_umask(0o022)
    with atomic_open(tmp_path / "y.txt", "w") as fh:
        fh.write("partial")
        temps = [p for p in tmp_path.iterdir() if p.name != "y.txt"]
        # What a writer killed here would leave behind: remove_orphans must recognise the name.
        assert len(temps) == 1 and atomic._TEMP_NAME.match(temps[0].name), temps
        assert mode(temps[0]) == 0o644
    assert (tmp_path / "y.txt").read_text() == "partial"
    killed = tmp_path / temps[0].name
    killed.write_text("left by a killed writer")
    assert remove_orphans(tmp_path) == [killed] and not killed.exists()


def test_a_temp_name_already_taken_is_drawn_again(tmp_path, monkeypatch):
    taken = tmp_path / ".z.txt.aaaaaaaa.tmp"
    taken.write_text("another writer's")
    draws = iter(["aaaaaaaa", "bbbbbbbb"])
    monkeypatch.setattr(atomic.secrets, "token_hex", lambda n: next(draws))
    write_text(tmp_path / "z.txt", "mine")
    assert (tmp_path / "z.txt").read_text() == "mine" and taken.read_text() == "another writer's"
