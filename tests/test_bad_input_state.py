"""The bad-input rules (tests/test_bad_input.py) where one table row cannot say it all: a ``--force`` restart
that refuses keeps every byte of the run and one that runs replaces the old outputs; the lock helpers; the run
state's schema check on its own; an OS error nothing else caught; a continued training that was interrupted.
"""

from __future__ import annotations

import errno
import hashlib
import json
from pathlib import Path

import pytest

from pdmcli.cli import run_cli

SMALL = ["--set", "train.checkpoint_every=3"]


def tree_hashes(root: Path) -> dict[str, str]:
    """{relative path: sha256 of the bytes, or 'dir'} of everything under ``root`` but the lock file."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*")) if p.name != ".lock"}


def test_a_refused_force_restart_leaves_the_run_byte_for_byte(trained_run, capsys):
    """``pdm train --force`` on a run whose data index is gone: it says it starts afresh, is refused in one line
    (exit 2), and every file of the run (checkpoints, exported weights, manifest, config) is as it was."""
    (trained_run / "data" / "index.json").unlink()
    before = tree_hashes(trained_run)
    capsys.readouterr()
    assert run_cli(["train", "--run", str(trained_run), "--split", "100pct", "--force"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: ") and "index.json: not found" in err[0]
    assert tree_hashes(trained_run) == before
    assert (trained_run / "100pct" / "recon" / "model.safetensors").is_file()


def test_a_force_restart_that_runs_replaces_the_old_outputs(trained_run, capsys):
    """The same --force with the data in place retrains: the new checkpoints replace the old ones, and the
    folder the old ones waited in is gone."""
    old = {p.name: p.read_bytes() for p in (trained_run / "100pct" / "recon" / "checkpoints").iterdir()}
    assert run_cli(["train", "--run", str(trained_run), "--split", "100pct", "--force", "--set",
                    "train.steps=3", "--quiet"]) == 0
    new = {p.name: p.read_bytes() for p in (trained_run / "100pct" / "recon" / "checkpoints").iterdir()}
    assert sorted(new) == ["step-00000003.pt"] and "step-00000006.pt" in old
    assert not (trained_run / ".replaced").exists()
    entry = json.loads((trained_run / "manifest.json").read_text())["stages"]["train:100pct:recon"]
    assert entry["status"] == "done" and entry["outputs"]["step"] == 3


def test_a_crash_of_a_force_restart_before_any_output_restores_the_old_ones(trained_run, monkeypatch, capsys):
    """Not only a UserError: any failure of the restarted stage before it wrote an output puts the old
    outputs back (a programming error is still raised, with its traceback, to be reported)."""
    from pdmcli.data import dataset

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(dataset.PointCloudDataset, "__init__", broken)
    before = tree_hashes(trained_run)
    with pytest.raises(RuntimeError, match="boom"):
        run_cli(["train", "--run", str(trained_run), "--split", "100pct", "--force"])
    assert tree_hashes(trained_run) == before


def test_the_lock_taken_and_released_leaves_a_regular_empty_file_or_nothing(tmp_path):
    """A lock this call created is removed when the command is refused (and its new run folder with it); a
    lock that was there stays, emptied; one held by another descriptor is refused in one line."""
    from pdmcli.errors import RunDirError, UserError
    from pdmcli.rundir import RunDir

    rd = RunDir(tmp_path / "new")
    with pytest.raises(UserError):
        with rd.lock("pdm test"):
            raise UserError("refused")
    assert not rd.path.exists()
    with rd.lock("pdm test") as note:
        assert note is None and json.loads(rd.lock_path.read_text())["what"] == "pdm test"
        with pytest.raises(RunDirError, match=r"is in use by pid \d+ \(pdm test\)"):
            with RunDir(rd.path).lock("second"):
                pass
    assert rd.lock_path.is_file() and rd.lock_path.stat().st_size == 0


def test_the_schema_check_names_the_first_field_that_does_not_match():
    """Each kind of mismatch, worded once: a wrong type, a missing field, a value outside its choices, a
    bool where a number is (JSON true is not 1), and a category the index does not list."""
    from pdmcli.errors import DataError
    from pdmcli.runstate import DATA_INDEX, MANIFEST, check_data_index, check_state

    ok = {"stages": {"train:10pct:recon": {"status": "done", "hash": "ab", "extended": [
        {"key": "train.steps", "from": 6, "to": 12, "after": "done"}], "outputs": None}}}
    assert check_state(ok, MANIFEST, "m.json", "fix") is ok
    for bad, said in (([], "the top level is [], expected an object"),
                      ({"stages": {"k": {"status": "finished"}}}, "stages.k.status is 'finished', expected one of"),
                      ({"stages": {"k": {"extended": [{"key": "a", "from": True, "to": 2}]}}},
                       "stages.k.extended[0].from is True, expected a number"),
                      ({"stages": {"k": {"extended": [{"key": "a", "to": 2}]}}},
                       "stages.k.extended[0] lacks the field 'from'")):
        with pytest.raises(DataError) as caught:
            check_state(bad, MANIFEST, "m.json", "restore it")
        assert str(caught.value).startswith(f"m.json: {said}") and str(caught.value).endswith("; restore it")
    row = {"uid": "a", "category": "chair", "split": "train", "order": 0}
    assert check_state({"objects": [row]}, DATA_INDEX, "i.json", "fix")
    with pytest.raises(DataError, match=r"i\.json: objects\[0\]\.category 'sofa' is not one of its categories; fix"):
        check_data_index({"categories": ["chair"], "objects": [{**row, "category": "sofa"}]}, "i.json", "fix")
    with pytest.raises(DataError, match=r"objects\[0\]\.split is 'val', expected one of 'train', 'test'"):
        check_data_index({"objects": [{**row, "split": "val"}]}, "i.json", "fix")


def test_the_output_guard_knows_which_files_a_run_owns(trained_run, tmp_path):
    """A run's config, manifest, data, models, evaluations, pictures and a set's index and listed clouds are
    its own; a new page beside a sample (pdm view's default) and any path outside the run are not."""
    from pdmcli.rundir import check_output
    from pdmcli.errors import UserError
    from pdmcli.rundir import RunDir

    rd = RunDir(trained_run)
    s = rd.samples_dir("100pct", "set")
    s.mkdir(parents=True)
    (s / "index.json").write_text(json.dumps({"objects": [{"uid": "u", "file": "u.ply"}]}))
    owned = [rd.manifest_path, rd.config_path, rd.data.index_path, rd.recon("100pct").weights,
             rd.eval_files("100pct").metrics, rd.viz_report, s / "index.json", s / "u.ply", rd.run_summary_md]
    for path in owned:
        assert rd.owns(path), path
        with pytest.raises(UserError, match="is a file of run directory"):
            check_output(path, "--out")
    for path in (s / "u.ply.html", s / "other.ply", trained_run / "notes.txt", tmp_path / "x.ply"):
        assert not rd.owns(path), path
        check_output(path, "--out")


def test_an_os_error_nothing_caught_is_one_line_naming_the_path(monkeypatch, tmp_path, capsys):
    """The CLI's last line of defence: an OSError from a write no library code turned into a UserError."""
    import pdmcli.data.synth as synth

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "out" / "x.json"))

    monkeypatch.setattr(synth, "synthesize", denied)
    capsys.readouterr()
    assert run_cli(["synth", str(tmp_path / "out"), "--per-category", "1"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == [f"error: {tmp_path / 'out' / 'x.json'}: Permission denied; check that its folder exists, is a "
                   "folder and is writable (or choose another path), then rerun"]


def test_append_jsonl_under_a_file_is_a_user_error(tmp_path):
    from pdmcli.atomic import append_jsonl
    from pdmcli.errors import UserError

    (tmp_path / "eval").write_text("a file where a folder should be\n")
    with pytest.raises(UserError, match=r"cannot write \S+eval/set/scores\.jsonl: Not a directory"):
        append_jsonl(tmp_path / "eval" / "set" / "scores.jsonl", {"a": 1})


def test_an_interrupted_continuation_keeps_its_split_finished(trained_run, monkeypatch, capsys):
    """A finished 6-step training continued to 12 steps and interrupted: its split still holds a finished model
    (pdm reconstruct --run R picks it, not an untrained 10pct), and the same command resumes the continuation."""
    from pdmcli.rundir import RunDir
    from pdmcli.train import trainer

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer.Trainer, "fit", interrupted)
    assert run_cli(["train", "--run", str(trained_run), "--split", "100pct", "--set", "train.steps=12",
                    "--quiet"]) == 130
    monkeypatch.undo()
    entry = RunDir(trained_run).stage_entry("train:100pct:recon")
    assert entry["status"] == "interrupted" and entry["extended"][0]["after"] == "done"
    assert RunDir(trained_run).trained_splits() == ["100pct"]
    render = sorted((trained_run.parent / "r2n2").rglob("rendering/00.png"))[0]
    capsys.readouterr()
    assert run_cli(["reconstruct", str(render), "--run", str(trained_run), "--steps", "2", "--out",
                    str(trained_run.parent / "out.ply")]) == 0, capsys.readouterr().err
    assert (trained_run.parent / "out.ply").is_file()


def test_the_reserved_set_names_are_the_split_folders_own_files():
    """A set may not be called like a file of its split's eval/ or samples/ folder: the list in names.py is
    exactly the file names of EvalFiles and the old layout's index."""
    from pdmcli.rundir import EvalFiles
    from pdmcli.samplesets.names import RESERVED

    files = EvalFiles(Path("."))
    assert RESERVED == {p.name for p in (files.metrics, files.per_object, files.table, files.scores,
                                         files.reference_scores)} | {"index.json"}


def test_a_numeric_overflow_no_check_caught_is_one_line_not_a_warning(monkeypatch, tmp_path, capsys):
    """The net under the entry checks: numpy's overflow warning inside a command stops it with one line (exit 2)
    instead of a warning on the console and an inf / NaN result written."""
    import numpy as np

    import pdmcli.data.synth as synth

    def overflowing(*args, **kwargs):
        np.array([1e300]).astype(np.float32)
        raise AssertionError("the overflow went on")

    monkeypatch.setattr(synth, "synthesize", overflowing)
    capsys.readouterr()
    assert run_cli(["synth", str(tmp_path / "out"), "--per-category", "1"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: a number too large for the computation reached it "
                                               "(overflow encountered in cast)"), err


@pytest.mark.parametrize("text,said", [('{"data": {"categ', "is unreadable (JSONDecodeError)"),
                                       ('{"data": [1]}', "data is [1], expected an object")])
def test_torn_package_data_is_one_line(monkeypatch, tmp_path, text, said):
    """The shipped demo card torn by a broken install: one DataError naming it and the fix, not a traceback."""
    from pdmcli.errors import DataError
    from pdmcli.inference import demo_weights

    (tmp_path / "card.json").write_text(text)
    monkeypatch.setattr(demo_weights, "_asset", lambda name: tmp_path / name)
    with pytest.raises(DataError) as caught:
        demo_weights.available({"categories": ["chair"]})
    assert said in str(caught.value) and "reinstall pdm" in str(caught.value)


def test_a_force_restart_killed_before_any_output_is_put_back_by_the_next_command(trained_run, capsys):
    """A restart killed (no Python left to restore anything) after moving the old outputs aside and marking its
    entry running: the next command of that stage puts outputs, config and manifest back, says so in one
    warning, and then finds the finished stage it had been (skip)."""
    from pdmcli.rundir import RunDir
    from pdmcli.runner import _Bookkeeping, _MovedAside

    rd = RunDir(trained_run)
    before = tree_hashes(trained_run)
    clean = [rd.rel(rd.recon("100pct").path)]
    _MovedAside.move(rd, "train:100pct:recon", clean, _Bookkeeping.capture(rd, clean))
    rd.update_stage("train:100pct:recon", status="running", hash="another")
    assert not rd.recon("100pct").path.exists()
    capsys.readouterr()
    assert run_cli(["train", "--run", str(trained_run), "--split", "100pct"]) == 0
    captured = capsys.readouterr()
    assert "put back the outputs of train:100pct:recon that an interrupted --force restart had moved aside" in \
        " ".join(captured.err.split()) and "skip train:100pct:recon" in " ".join(captured.out.split())
    assert tree_hashes(trained_run) == before
