"""The run directory's layout: a run built through the CLI (preprocess, train, train --prior, sample, eval,
visualize) holds exactly the files ``RunDir``'s accessors name, each accessor named in the module docstring
(the one description of the layout), and the old layout (samples directly in ``<split>/samples/``) read as the
set ``default``."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from pdmcli.cli import run_cli
from pdmcli.rundir import DataDir, EvalFiles, ModelDir, RunDir

SAMPLER = ["--set", "sample.sampler=ddim", "--set", "sample.steps=10", "--set", "sample.batch_size=2",
           "--set", "device=cpu"]


def _pdm(*argv) -> None:
    assert run_cli([str(a) for a in argv] + ["--quiet"]) == 0, argv


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> RunDir:
    from builders.trained_run import build_trained_run

    src = build_trained_run()
    run = tmp_path_factory.mktemp("layout") / "run"
    shutil.copytree(src, run, ignore=shutil.ignore_patterns(".lock", "samples", "eval", "viz"))
    man = json.loads((run / "manifest.json").read_text())
    man["stages"] = {k: v for k, v in man["stages"].items() if k.startswith(("preprocess", "train"))}
    (run / "manifest.json").write_text(json.dumps(man))
    _pdm("sample", "--run", run, "--split", "100pct", "--name", "s", *SAMPLER)
    _pdm("eval", "--run", run, "--split", "100pct", "--set", "eval.baseline=false")
    _pdm("visualize", "--run", run, "--split", "100pct", "--n", "2", "--set", "viz.turntables=0")
    return RunDir(run)


def _files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()}


def test_the_built_run_holds_exactly_the_files_the_accessors_name(built):
    rd = built
    from pdmcli.samplesets.index import read_sample_index

    data = json.loads(rd.data.index_path.read_text())
    named: set[Path] = {rd.config_path, rd.manifest_path, rd.lock_path, rd.data.index_path,
                        rd.data.datacard_json, rd.data.datacard_md, rd.data.state_path}
    named |= {rd.data.entry_path(o) for o in data["objects"]}
    assert {rd.data.entry_path(o) for o in data["objects"]} == {rd.data.record_path(o["uid"]) for o in data["objects"]}
    for model in (rd.recon("100pct"), rd.prior("100pct")):
        named |= {model.metrics, model.weights} | _files_under(model.checkpoints)
        assert _files_under(model.checkpoints), model             # checkpoints are where the accessor says
    index = read_sample_index(rd.sample_index_path("100pct", "s"), fix="")
    assert rd.sample_sets("100pct") == ["s"] and index.dir == rd.samples_dir("100pct", "s")
    named |= {index.path} | {index.cloud_path(r) for r in index.rows}
    own, summary = rd.eval_files("100pct", "s"), rd.eval_files("100pct")
    named |= {own.metrics, own.per_object, own.table, own.scores, summary.metrics, summary.per_object, summary.table,
              summary.reference_scores}
    # RUN/viz is pdm visualize's (its pictures are named in pdmcli/viz/visualize.py): the report and the split's
    # folder are where the accessors say.
    named |= {rd.viz_report, rd.viz_split_dir("100pct") / "grid.png"} | _files_under(rd.viz_dir)
    # The run has nothing the accessors do not name, and every named file exists.
    found = _files_under(rd.path)
    assert sorted(map(str, found - named)) == [] and sorted(map(str, named - found)) == []


def test_the_manifest_entries_name_paths_through_the_accessors(built):
    rd = built
    stages = rd.manifest()["stages"]
    assert stages["sample:100pct:s"]["outputs"]["dir"] == rd.rel(rd.samples_dir("100pct", "s"))
    assert Path(stages["eval:100pct:s"]["outputs"]["metrics"]) == rd.eval_files("100pct", "s").metrics
    # eval and visualize record their inputs' fingerprints, labelled by run-relative paths.
    assert set(stages["eval:100pct:s"]["inputs"]) == {"100pct/samples/s", "data/index.json"}
    assert "sets" in stages["visualize:100pct"]["inputs"]
    assert "inputs" not in stages["eval:100pct:s"]["params"]


def test_every_accessor_is_in_the_layout_docstring():
    import pdmcli.rundir as mod

    doc = mod.__doc__
    for cls in (RunDir, DataDir, ModelDir, EvalFiles):
        for name, member in vars(cls).items():
            if name.startswith("_") or name in ("ensure", "saved_config", "write_config", "manifest",
                                                "stage_entry", "update_stage", "lock", "get", "path"):
                continue
            if isinstance(member, (property, staticmethod)) or callable(member):
                assert re.search(rf"\b{name}\b", doc), f"{cls.__name__}.{name} is not in rundir's docstring"


def test_the_old_layout_is_refused_in_one_line_that_says_how_to_keep_it(tmp_path):
    """A run written before named sets: clouds and index.json directly in <split>/samples/. Listing the sets
    refuses it (UserError) naming the folder to move the files into; nothing is moved. Moved there, it is
    the set ``default``."""
    import shutil

    from pdmcli.errors import UserError

    run = tmp_path / "run"
    old = run / "10pct" / "samples"
    old.mkdir(parents=True)
    (old / "index.json").write_text(json.dumps({"objects": [{"uid": "a", "file": "a.ply"}]}))
    (old / "a.ply").write_text("ply\n")
    rd = RunDir(run)
    with pytest.raises(UserError, match=r"layout before named sample sets .* move its files into \S+default/"):
        rd.sample_sets("10pct")
    assert sorted(p.name for p in old.iterdir()) == ["a.ply", "index.json"]
    assert rd.splits_with_samples() == []
    (old / "default").mkdir()
    for f in ("index.json", "a.ply"):
        shutil.move(old / f, old / "default" / f)
    assert rd.sample_sets("10pct") == ["default"] and rd.splits_with_samples() == ["10pct"]
    assert rd.samples_dir("10pct", "default") == old / "default"