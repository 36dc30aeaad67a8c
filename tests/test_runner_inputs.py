"""The runner's "redo when only the inputs changed" policy (``execute(..., inputs=...)``): an unchanged input is
skipped, a changed one reruns the stage without --force (keeping its outputs) and says which input changed, a
changed config is still refused, and so is an entry written by an older pdm (the fingerprint as a
parameter)."""

from __future__ import annotations

import json
import shutil

import pytest

from pdmcli.console import UI
from pdmcli.errors import RunDirError, cli_wording
from pdmcli.rundir import RunDir
from pdmcli.runner import execute, file_fingerprint


class RecordingUI(UI):
    """The lines a user would read (the CLI's wording of the options)."""

    def __init__(self):
        super().__init__()
        self.lines: list[str] = []

    def info(self, msg: str) -> None:
        self.lines.append(cli_wording(msg))

    def warn(self, msg: str) -> None:
        self.lines.append(cli_wording(msg))


class Counter:
    """Counts its runs into ``RUN/out/count`` (never removed unless --force) and reads ``RUN/in.txt``."""

    name = "counter"
    help = "count"
    example = "-"
    config_sections = ("seed",)
    reads = ("in.txt",)
    writes = ("out/",)
    redo_message = "counting again"

    def __init__(self):
        self.contexts = []

    def run(self, ctx):
        self.contexts.append(ctx)
        out = ctx.run.path / "out"
        out.mkdir(exist_ok=True)
        count = out / "count"
        n = int(count.read_text()) + 1 if count.exists() else 1
        count.write_text(str(n))
        return {"n": n, "read": (ctx.run.path / "in.txt").read_text()}


def _go(stage, run, ui, *, force=False, overrides=(), inputs=None):
    inputs = [run / "in.txt"] if inputs is None else inputs
    return execute(stage, run=run, overrides=list(overrides), force=force, ui=ui, clean=["out"], inputs=inputs)


def _ran_once(tmp_path):
    """A run whose ``counter`` stage finished once on ``in.txt`` = "one": (run, stage, ui)."""
    run, stage, ui = tmp_path / "run", Counter(), RecordingUI()
    run.mkdir()
    (run / "in.txt").write_text("one")
    _go(stage, run, ui)
    return run, stage, ui


def test_unchanged_inputs_skip_and_changed_inputs_rerun_with_an_honest_message(tmp_path):
    run, stage = tmp_path / "run", Counter()
    run.mkdir()
    (run / "in.txt").write_text("one")
    ui = RecordingUI()
    assert _go(stage, run, ui).outputs == {"n": 1, "read": "one"}
    entry = RunDir(run).stage_entry("counter")
    assert entry["inputs"] == {"in.txt": file_fingerprint(run / "in.txt")} and "inputs" not in entry["params"]

    ui.lines.clear()
    res = _go(stage, run, ui)                                    # nothing changed: skipped, the body not run
    assert res.skipped and len(stage.contexts) == 1 and ui.lines[0].startswith("[green]skip")

    (run / "in.txt").write_text("two")                            # only the input changed: rerun, no --force
    ui.lines.clear()
    res = _go(stage, run, ui)
    assert not res.skipped and res.outputs == {"n": 2, "read": "two"}  # outputs kept (n counts on), not cleaned
    assert ui.lines == ["[cyan]redo[/cyan] counter: inputs changed (in.txt), counting again"]
    assert not any("--force" in line or "afresh" in line for line in ui.lines)
    assert stage.contexts[-1].force is False and stage.contexts[-1].resumed is False
    assert RunDir(run).stage_entry("counter")["status"] == "done"

    ui.lines.clear()
    assert _go(stage, run, ui).skipped                            # and the new inputs are the recorded ones


def test_a_config_change_is_refused_even_when_inputs_changed_and_force_still_cleans(tmp_path):
    run, stage, ui = _ran_once(tmp_path)
    (run / "in.txt").write_text("two")
    with pytest.raises(RunDirError, match="changed: seed"):
        _go(stage, run, ui, overrides=["seed=5"])
    ui.lines.clear()
    res = _go(stage, run, ui, overrides=["seed=5"], force=True)
    assert res.outputs["n"] == 1 and "--force, starting afresh" in ui.lines[-1]  # the user did pass --force


def test_named_values_and_missing_files_are_inputs_too(tmp_path):
    run, stage = tmp_path / "run", Counter()
    run.mkdir()
    (run / "in.txt").write_text("x")
    ui = RecordingUI()
    _go(stage, run, ui, inputs={"sets": {"10pct": "a"}, "extra": run / "absent.txt"})
    assert stage.contexts[-1].inputs == {"sets": {"10pct": "a"}, "extra": run / "absent.txt"}
    assert RunDir(run).stage_entry("counter")["inputs"]["extra"] == "missing"
    ui.lines.clear()
    _go(stage, run, ui, inputs={"sets": {"10pct": "b"}, "extra": run / "absent.txt"})
    assert ui.lines == ["[cyan]redo[/cyan] counter: inputs changed (sets), counting again"]
    assert stage.contexts[-1].inputs["sets"] == {"10pct": "b"}
    (run / "absent.txt").write_text("now here")
    ui.lines.clear()
    _go(stage, run, ui, inputs={"sets": {"10pct": "b"}, "extra": run / "absent.txt"})
    assert ui.lines == ["[cyan]redo[/cyan] counter: inputs changed (extra), counting again"]


def test_an_entry_of_an_older_pdm_is_refused_naming_force(tmp_path):
    """Versions before 0.1.0 put the fingerprint into the parameters (so into the hash): such an entry is
    another stage, refused in one line that names --force (no compatibility path); --force redoes it in the
    new form."""
    from pdmcli.configtools import stable_hash

    run, stage = tmp_path / "run", Counter()
    run.mkdir()
    (run / "in.txt").write_text("one")
    ui = RecordingUI()
    _go(stage, run, ui)
    man = json.loads((run / "manifest.json").read_text())
    entry = man["stages"]["counter"]
    entry.pop("inputs")
    entry["params"] = {"inputs": "0123456789abcdef"}
    entry["hash"] = stable_hash({**entry["config"], "_params": entry["params"]})
    (run / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(RunDirError, match=r"changed: param inputs\); rerun with force"):
        _go(stage, run, ui)
    res = _go(stage, run, ui, force=True)
    assert not res.skipped and res.outputs["n"] == 1                # afresh: --force cleans its outputs
    assert "inputs" not in RunDir(run).stage_entry("counter")["params"]  # rewritten in the new form
    ui.lines.clear()
    assert _go(stage, run, ui).skipped


def test_file_fingerprint_follows_content_not_mtime(tmp_path):
    import os

    f = tmp_path / "a"
    f.write_bytes(b"abc")
    before = file_fingerprint(f)
    os.utime(f, ns=(1, 1))
    assert file_fingerprint(f) == before                          # touching is not changing
    f.write_bytes(b"abd")
    assert file_fingerprint(f) != before and file_fingerprint(tmp_path / "none") == "missing"


class SampleCounter(Counter):
    """A stage that sees the ``sample:`` section (as ``pdm sample`` does)."""

    config_sections = ("sample",)


def test_an_entry_of_an_older_pdm_is_refused_naming_the_keys_it_lacks(tmp_path):
    """A manifest entry of an older pdm recorded ``sample.dws: true`` and no ``fusion`` or ``center_noise``:
    refused with one line naming those keys and --force (no silent upgrade of what the finished stage used);
    --force reruns it and records today's config, after which it is skipped again."""
    from pdmcli.configtools import stable_hash, to_dict
    from pdmcli.diffusion.config import SampleConfig

    run, stage = tmp_path / "run", SampleCounter()
    run.mkdir()
    (run / "in.txt").write_text("a")
    ui = RecordingUI()
    _go(stage, run, ui)
    rd = RunDir(run)
    old = {k: v for k, v in to_dict(SampleConfig()).items() if k not in ("fusion", "center_noise")}
    old["dws"] = True
    rd.update_stage("counter", config={"sample": old}, hash=stable_hash({"sample": old}))
    with pytest.raises(RunDirError, match=r"changed: sample\.center_noise, sample\.dws, sample\.fusion\)"):
        _go(stage, run, ui)
    assert not _go(stage, run, ui, force=True).skipped and len(stage.contexts) == 2
    assert _go(stage, run, ui).skipped and rd.stage_entry("counter")["config"]["sample"] == to_dict(SampleConfig())


def test_a_done_stage_whose_outputs_were_deleted_runs_again_instead_of_skipping(tmp_path):
    run, stage, ui = _ran_once(tmp_path)
    shutil.rmtree(run / "out")                                   # the user removed the set to redraw it
    ui.lines.clear()
    res = _go(stage, run, ui)
    assert not res.skipped and res.outputs["n"] == 1 and (run / "out" / "count").read_text() == "1"
    assert ui.lines == ["[cyan]redo[/cyan] counter: its outputs were deleted (out), running it again"]
    assert RunDir(run).stage_entry("counter")["status"] == "done"
    ui.lines.clear()
    assert _go(stage, run, ui).skipped                           # and with them back it skips again
    # one of several outputs left is not "gone": the stage skips (it may write only some of them)
    res = execute(stage, run=run, ui=ui, clean=["out", "other"], inputs=[run / "in.txt"])
    assert res.skipped
