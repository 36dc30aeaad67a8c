"""Fault injection on real ``python -m pdmcli`` processes: SIGKILL at chosen points of preprocess, train
(mid-step, mid-checkpoint-write, mid-export), sample and eval; corrupted / truncated checkpoints; a full disk.

How a kill lands where it should: the child runs in short slices (SIGCONT, ~2 ms, SIGSTOP) and the run
directory is inspected while the child is stopped. The first time the condition holds ("a checkpoint's
temporary file exists") the child is SIGKILLed in that frozen state, so the kill point is an observed fact,
not a timing guess, and the test does not depend on the machine's speed.

One synthetic R2N2 set (8 chairs: 4 train / 4 test) and one uninterrupted reference pipeline (preprocess ->
train 12 steps -> sample -> eval) are shared by the module; every interrupted run is compared with it
bit for bit (CPU, fixed seed, one thread in every subprocess).
"""

from __future__ import annotations

import errno
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from pdmcli.atomic import read_jsonl
from pdmcli.checkpoint import list_checkpoints, load_checkpoint

#: Minutes of real pipelines killed and resumed: out of the quick lane (pytest -m "not slow").
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "COLUMNS": "250",
       "PYTHONPATH": str(REPO)}
N_TEST = 4
STEPS = 12
PRE = ["--config", "tiny", "--set", "data.num_points=512", "--set", "data.train_fraction=0.5"]
TRAIN = ["--split", "100pct", "--set", f"train.steps={STEPS}", "--set", "train.checkpoint_every=2",
         "--set", "train.log_every=1", "--set", "train.val_every=100"]
SAMPLE = ["--split", "100pct", "--set", "sample.batch_size=1", "--name", "s"]   # the sample set "s"


# ------------------------------------------------------------------------------------------------ helpers
def pdm(*args) -> list[str]:
    return [sys.executable, "-m", "pdmcli", *map(str, args)]


def flat(text: str) -> str:
    """Output with rich's line wrapping undone."""
    return " ".join(text.split())


def run_ok(cmd: list[str], timeout: float = 300) -> str:
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(cmd[2:])}: exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return flat(r.stdout + r.stderr)


def _proc_state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "X"


def kill_when(cmd: list[str], condition, log: Path, *, what: str, slice_s: float = 0.002,
              timeout: float = 240) -> str:
    """Run ``cmd`` in slices of ``slice_s``; SIGKILL it the first time ``condition()`` holds while it is
    stopped. Returns its output so far. Fails if it ends first."""
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, env=ENV, stdout=fh, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout
    try:
        while True:
            time.sleep(slice_s)
            os.kill(proc.pid, signal.SIGSTOP)
            while _proc_state(proc.pid) not in ("T", "t", "Z", "X"):
                time.sleep(0)
            if proc.poll() is not None:
                pytest.fail(f"{what}: the process ended (exit {proc.returncode}) before the kill point:\n"
                            f"{log.read_text()[-2000:]}")
            if condition():
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=30)
                return flat(log.read_text())
            if time.monotonic() > deadline:
                pytest.fail(f"{what}: kill point not reached in {timeout} s")
            os.kill(proc.pid, signal.SIGCONT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def manifest_entry(run: Path, key: str) -> dict:
    return json.loads((run / "manifest.json").read_text())["stages"][key]


def copy_run(src: Path, parent: Path) -> Path:
    """A copy named ``run`` like every run here (eval's table names the run by its folder name)."""
    dst = parent / "run"
    shutil.copytree(src, dst)
    (dst / ".lock").unlink(missing_ok=True)
    return dst


def assert_same_state(a, b, path: str = "checkpoint") -> None:
    """Nested dicts / lists of tensors and plain values: equal bit for bit."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert set(a) == set(b), f"{path}: keys {sorted(set(a) ^ set(b))}"
        for k in a:
            assert_same_state(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_state(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def step_of(name: str) -> int:
    return int(re.search(r"step-(\d+)\.pt", name).group(1))


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(autouse=True)
def _one_thread():
    """In-process runs use one thread, like the subprocesses (two threads on a shared 2-core box are slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SimpleNamespace:
    """The dataset and the uninterrupted reference pipeline, with snapshots after each stage."""
    from pdmcli.data.synth import synthesize

    base = tmp_path_factory.mktemp("fault")
    data_root = base / "r2n2"
    synthesize(data_root, "r2n2", categories=("chair",), per_category=2 * N_TEST, seed=0, views=1)
    shutil.rmtree(data_root / "splits")  # use data.train_fraction (0.5) instead of the 80/20 split file
    ref = base / "ref" / "run"
    snaps = {}
    run_ok(pdm("preprocess", "--run", ref, "--root", data_root, *PRE))
    snaps["preprocessed"] = copy_run(ref, base / "snap-pre")
    run_ok(pdm("train", "--run", ref, *TRAIN))
    snaps["trained"] = copy_run(ref, base / "snap-train")
    run_ok(pdm("sample", "--run", ref, *SAMPLE))
    snaps["sampled"] = copy_run(ref, base / "snap-sample")
    run_ok(pdm("eval", "--run", ref, "--split", "100pct"))
    return SimpleNamespace(data_root=data_root, ref=ref, **snaps)


# ------------------------------------------------------------------------------------------------ preprocess
def test_preprocess_killed_mid_write_resumes_and_matches(world, tmp_path):
    run = tmp_path / "run"
    objects = run / "data" / "objects"
    cmd = pdm("preprocess", "--run", run, "--root", world.data_root, *PRE)

    def mid_npz_write() -> bool:
        names = os.listdir(objects) if objects.is_dir() else []
        n = sum(n.endswith(".npz") for n in names)
        # An npz is written in well under a millisecond on a RAM disk: if no write was caught in the act by
        # the last object but one, kill between two writes instead (still mid-way).
        return (n >= 2 and any(n.endswith(".tmp") for n in names)) or n >= 2 * N_TEST - 1

    kill_when(cmd, mid_npz_write, tmp_path / "log", what="preprocess")
    done = sorted(p.name for p in objects.glob("*.npz"))
    assert 2 <= len(done) < 2 * N_TEST  # really mid-way (and usually mid-write: an orphaned .tmp)
    assert not (run / "data" / "index.json").exists()
    assert manifest_entry(run, "preprocess")["status"] == "running"

    out = run_ok(cmd)
    m = re.search(r"(\d+) written, (\d+) kept from an earlier run", out)
    assert m and (int(m[1]), int(m[2])) == (2 * N_TEST - len(done), len(done)), out  # finished work skipped
    assert tree_bytes(run / "data") == tree_bytes(world.ref / "data")  # same bytes; the orphan .tmp is gone


# ------------------------------------------------------------------------------------------------ train
def test_train_killed_at_several_points_resumes_bit_identically(world, tmp_path):
    """One run killed four times: after a random step, in the middle of a checkpoint write, in the middle
    of the final checkpoint's write (after the newest complete checkpoint was damaged), and between the final
    checkpoint and the end of the stage. Every rerun resumes from the newest loadable checkpoint; the end
    result equals the uninterrupted reference bit for bit."""
    run = copy_run(world.preprocessed, tmp_path)
    out_dir = run / "100pct" / "recon"
    ck = out_dir / "checkpoints"
    cmd = pdm("train", "--run", run, *TRAIN)
    logged = lambda: [int(r["step"]) for r in read_jsonl(out_dir / "metrics.jsonl")]  # noqa: E731
    temps = lambda: [n for n in (os.listdir(ck) if ck.is_dir() else []) if n.endswith(".tmp")]  # noqa: E731

    def all_complete_checkpoints_load() -> list[int]:
        steps = []
        for p in list_checkpoints(ck):
            assert load_checkpoint(p)["step"] == step_of(p.name)
            steps.append(step_of(p.name))
        return steps

    # 1: after a random step (not a checkpoint step), so the last steps are redone.
    k1 = random.Random(7).choice([5, 7])
    kill_when(cmd, lambda: max(logged(), default=0) >= k1, tmp_path / "log1", what="train kill 1")
    have = all_complete_checkpoints_load()
    assert have and max(have) == k1 - 1 and max(logged()) == k1, (have, logged())

    # 2: while the next checkpoint's temporary file is being written.
    kill_when(cmd, lambda: bool(temps()), tmp_path / "log2", what="train kill 2")
    writing = step_of(temps()[0])
    have = all_complete_checkpoints_load()
    assert writing > k1 - 1 and writing not in have and max(have) == writing - 2, (writing, have)

    # 3: damage the newest complete checkpoint inside its tensor data (only a CRC check can tell), then kill
    # the rerun while the final checkpoint is being written.
    newest = list_checkpoints(ck)[-1]
    blob = bytearray(newest.read_bytes())
    mid = len(blob) // 3
    blob[mid:mid + 64] = b"\xff" * 64
    newest.write_bytes(bytes(blob))
    final_tmp = f".step-{STEPS:08d}.pt."
    out3 = kill_when(cmd, lambda: any(n.startswith(final_tmp) for n in temps()), tmp_path / "log3",
                     what="train kill 3")
    previous = f"step-{writing - 4:08d}.pt"
    assert f"{newest.name} is corrupt" in out3 and f"falling back to {previous}" in out3, out3
    assert f"resume from {previous}" in out3, out3
    assert all_complete_checkpoints_load()[-1] == STEPS - 2

    # 4: the final checkpoint is complete but the stage has not finished (weights export, manifest).
    kill_when(cmd, lambda: (ck / f"step-{STEPS:08d}.pt").exists(), tmp_path / "log4", what="train kill 4")
    assert manifest_entry(run, "train:100pct:recon")["status"] == "running"
    assert all_complete_checkpoints_load()[-1] == STEPS

    out = run_ok(cmd)
    assert f"resume from step-{STEPS:08d}.pt" in out, out
    assert manifest_entry(run, "train:100pct:recon")["status"] == "done"

    ref_dir = world.ref / "100pct" / "recon"
    a = load_checkpoint(ref_dir / "checkpoints" / f"step-{STEPS:08d}.pt")
    b = load_checkpoint(ck / f"step-{STEPS:08d}.pt")
    # model, EMA, optimizer, LR schedule, every RNG (the trainer seeds python/numpy/torch), sampler position
    assert_same_state(a, b)
    from safetensors.torch import load_file

    assert_same_state(load_file(ref_dir / "model.safetensors"), load_file(out_dir / "model.safetensors"))
    keys = ("step", "loss", "lr", "grad_norm")
    assert ([[r.get(k) for k in keys] for r in read_jsonl(out_dir / "metrics.jsonl")]
            == [[r.get(k) for k in keys] for r in read_jsonl(ref_dir / "metrics.jsonl")])
    assert logged() == list(range(1, STEPS + 1))
    assert not temps()  # the orphaned temporary files of kills 2 and 3 were swept on resume


# ------------------------------------------------------------------------------------------------ sample
def test_sample_killed_midway_resumes_skips_done_and_matches(world, tmp_path):
    run = copy_run(world.trained, tmp_path)
    samples = run / "100pct" / "samples" / "s"
    cmd = pdm("sample", "--run", run, *SAMPLE)

    def some_done() -> bool:
        try:
            n = len(json.loads((samples / "index.json").read_text())["objects"])
        except (OSError, ValueError, KeyError):
            return False
        return 1 <= n < N_TEST

    kill_when(cmd, some_done, tmp_path / "log", what="sample")
    n_done = len(json.loads((samples / "index.json").read_text())["objects"])
    out = run_ok(cmd)
    assert manifest_entry(run, "sample:100pct:s")["outputs"]["new"] == N_TEST - n_done, out  # done ones skipped
    ref = world.sampled / "100pct" / "samples" / "s"
    measured = ("objects", "peak_memory_bytes")  # measurements differ between processes; objects: below
    idx = {k: v for k, v in json.loads((samples / "index.json").read_text()).items() if k not in measured}
    ref_idx = json.loads((ref / "index.json").read_text())
    assert idx == {k: v for k, v in ref_idx.items() if k not in measured}
    strip = lambda objs: [{k: v for k, v in o.items() if k != "seconds"} for o in objs]  # noqa: E731
    assert strip(json.loads((samples / "index.json").read_text())["objects"]) == strip(ref_idx["objects"])
    got = {k: v for k, v in tree_bytes(samples).items() if k != "index.json"}
    assert got == {k: v for k, v in tree_bytes(ref).items() if k != "index.json"} and len(got) == N_TEST


def test_sample_falls_back_from_a_truncated_checkpoint_and_says_so(world, tmp_path, capsys):
    from pdmcli.cli import run_cli

    runs = {}
    for name in ("truncated", "without"):
        runs[name] = copy_run(world.trained, tmp_path / name)
    newest = runs["truncated"] / "100pct" / "recon" / "checkpoints" / f"step-{STEPS:08d}.pt"
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    (runs["without"] / "100pct" / "recon" / "checkpoints" / f"step-{STEPS:08d}.pt").unlink()
    errs = {}
    for name, run in runs.items():
        assert run_cli(["sample", "--run", str(run), *SAMPLE, "--set", "sample.steps=3"]) == 0
        errs[name] = flat(capsys.readouterr().err)
    previous = f"step-{STEPS - 2:08d}.pt"
    assert f"{newest.name} is corrupt or truncated" in errs["truncated"]
    assert f"falling back to {previous}" in errs["truncated"]
    clouds = {}
    for name, run in runs.items():
        d = run / "100pct" / "samples" / "s"
        assert json.loads((d / "index.json").read_text())["checkpoint"].endswith(previous)
        clouds[name] = {k: v for k, v in tree_bytes(d).items() if k.endswith(".ply")}
    assert clouds["truncated"] == clouds["without"] and len(clouds["without"]) == N_TEST


# ------------------------------------------------------------------------------------------------ eval
def test_eval_killed_midway_resumes_from_its_score_cache_and_matches(world, tmp_path):
    run = copy_run(world.sampled, tmp_path)
    ev = run / "100pct" / "eval" / "s"
    cmd = pdm("eval", "--run", run, "--split", "100pct")

    def model_scores() -> int:
        return sum(r.get("kind") == "model" for r in read_jsonl(ev / "scores.jsonl"))

    kill_when(cmd, lambda: model_scores() >= 1 and not (ev / "metrics.json").exists(), tmp_path / "log",
              what="eval", slice_s=0.0005)
    n_done = model_scores()
    assert 1 <= n_done <= N_TEST and not (ev / "metrics.json").exists()
    out = run_ok(cmd)
    assert f"{n_done} of {N_TEST} objects taken from the score cache" in out, out
    ref = world.ref / "100pct" / "eval" / "s"
    for name in ("metrics.json", "per_object.csv", "table.md"):
        assert (ev / name).read_bytes() == (ref / name).read_bytes(), name


# ------------------------------------------------------------------------------------------------ full disk
def _disk_fills_up(monkeypatch, first_failing) -> dict:
    """Patch os.fsync (the step every atomic write ends with): from the first file whose name
    ``first_failing(name)`` accepts on, every write fails with ENOSPC, as on a disk that just filled up."""
    real = os.fsync
    state = {"full": False, "failed": []}

    def fsync(fd):
        name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        if state["full"] or first_failing(name):
            state["full"] = True
            state["failed"].append(name)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return state


def _assert_one_line_error(err: str, pattern: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and re.fullmatch(pattern, lines[0]), err


def test_full_disk_during_sample_is_one_line_and_keeps_the_run_consistent(world, tmp_path, capsys, monkeypatch):
    from pdmcli.cli import run_cli
    from pdmcli.geometry.pointcloud import read_cloud

    run = copy_run(world.trained, tmp_path)
    samples = run / "100pct" / "samples" / "s"
    plys = []
    state = _disk_fills_up(monkeypatch, lambda name: name.endswith(".tmp") and ".ply." in name
                           and (plys.append(name) or len(plys) >= 2))
    def outside() -> dict[str, bytes]:
        return {k: v for k, v in tree_bytes(run).items() if not k.startswith(("100pct/samples", ".lock"))}

    before = outside()
    code = run_cli(["sample", "--run", str(run), *SAMPLE, "--set", "sample.steps=3"])
    assert code == 2 and state["failed"]
    _assert_one_line_error(capsys.readouterr().err,
                           r"error: no space left on device while writing \S+\.ply; free some disk space and rerun "
                           r"\(the previous version of the file is intact\)")
    monkeypatch.undo()
    entry = manifest_entry(run, "sample:100pct:s")  # valid JSON; the failure itself could not be recorded
    assert entry["status"] == "running"
    idx = json.loads((samples / "index.json").read_text())
    assert len(idx["objects"]) == 1  # written after the first object, intact
    assert read_cloud(samples / idx["objects"][0]["file"]).shape == (256, 3)
    assert sorted(p.name for p in samples.iterdir()) == sorted(["index.json", idx["objects"][0]["file"]])
    after = outside()
    assert set(after) == set(before)
    assert all(after[k] == before[k] for k in before if k not in ("manifest.json", "config.yaml"))

    assert run_cli(["sample", "--run", str(run), *SAMPLE, "--set", "sample.steps=3"]) == 0  # free space: resumes
    assert manifest_entry(run, "sample:100pct:s")["outputs"]["new"] == N_TEST - 1


def test_full_disk_at_a_checkpoint_keeps_the_previous_one(world, tmp_path, capsys, monkeypatch):
    from pdmcli.cli import run_cli

    run = copy_run(world.preprocessed, tmp_path)
    ck = run / "100pct" / "recon" / "checkpoints"
    argv = ["train", "--run", str(run), "--split", "100pct", "--set", "train.steps=4",
            "--set", "train.checkpoint_every=2", "--set", "train.val_every=100"]
    state = _disk_fills_up(monkeypatch, lambda name: name.startswith(".step-00000004.pt."))
    assert run_cli(argv) == 2 and state["failed"][0].startswith(".step-00000004.pt.")
    _assert_one_line_error(capsys.readouterr().err,
                           r"error: no space left on device while writing \S+/checkpoints/step-00000004\.pt; "
                           r"free some disk space and rerun \(the previous version of the file is intact\)")
    monkeypatch.undo()
    assert [p.name for p in ck.iterdir()] == ["step-00000002.pt"]  # no temporary file left
    assert load_checkpoint(ck / "step-00000002.pt")["step"] == 2
    assert manifest_entry(run, "train:100pct:recon")["status"] == "running"
    assert run_cli(argv) == 0
    assert "resume from step-00000002.pt" in flat(capsys.readouterr().out)
    assert load_checkpoint(ck / "step-00000004.pt")["step"] == 4
