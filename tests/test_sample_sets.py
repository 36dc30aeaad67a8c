"""Named sample sets through the real command line: the default names, DWS and direct sets side by side
(sampled without --force, scored together with the numbers each set gets alone), a named set that resumes on
its own, an old-layout run (samples directly in ``<split>/samples/``) that still evaluates, and
``pdm visualize --name``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pdmcli.cli import run_cli
from pdmcli.rundir import RunDir

#: Fast eval settings: the reference rows are not what these tests are about.
EVAL = ["--set", "eval.baseline=false"]
#: The sampler of every set here, given explicitly: the set names follow from it, and the trained run's stored
#: config is not ours to rely on.
SAMPLER = ["--set", "sample.sampler=ddim", "--set", "sample.steps=10"]


def _copy_trained(dst: Path) -> Path:
    """A private copy of the shared trained run at ``dst`` (``.../run``): it was only trained, never sampled."""
    from builders.trained_run import copy_trained_run

    assert dst.name == "run", dst
    return copy_trained_run(dst.parent)


def _pdm(*argv) -> None:
    assert run_cli([str(a) for a in argv] + ["--quiet"]) == 0, argv


def _clouds(d: Path) -> dict[str, np.ndarray]:
    from pdmcli.geometry.pointcloud import read_cloud

    idx = json.loads((d / "index.json").read_text())
    return {e["uid"]: read_cloud(d / e["file"]) for e in idx["objects"]}


@pytest.fixture(scope="module")
def two_sets_source(tmp_path_factory) -> Path:
    """A trained run sampled twice at 100pct, with DWS and then with --no-dws, and evaluated (every set). Built
    once per module and only copied: the resume and visualize tests write into their run."""
    run = _copy_trained(tmp_path_factory.mktemp("sets") / "run")
    _pdm("sample", "--run", run, "--split", "100pct", *SAMPLER)
    _pdm("sample", "--run", run, "--split", "100pct", "--no-dws", *SAMPLER)  # no --force: a second set
    _pdm("eval", "--run", run, "--split", "100pct", *EVAL)
    return run


@pytest.fixture
def two_sets(two_sets_source, tmp_path) -> SimpleNamespace:
    """This test's own copy of ``two_sets_source`` (file times kept: the sets' order is by age)."""
    run = tmp_path / "two-sets" / "run"
    shutil.copytree(two_sets_source, run, ignore=shutil.ignore_patterns(".lock"))
    return SimpleNamespace(run=run, rd=RunDir(run))


def test_default_names_follow_the_sampler_settings():
    from pdmcli.diffusion.config import SampleConfig
    from pdmcli.errors import UserError
    from pdmcli.samplesets.names import check_name, default_name

    assert default_name(SampleConfig(), 1000, has_prior=True) == "ddpm1000-dws"
    assert default_name(SampleConfig(sampler="ddim"), 1000, has_prior=False) == "ddim50"
    assert default_name(SampleConfig(sampler="ddim", steps=100, eta=1.0), 1000, has_prior=True) == "ddim100-eta1-dws"
    assert default_name(SampleConfig(sampler="ddim", steps=100, eta=0.5, dws_schedule="paper"), 1000,
                        has_prior=True) == "ddim100-eta0.5-dws-paper"
    assert default_name(SampleConfig(steps=5000), 1000, has_prior=False) == "ddpm1000"  # capped like the sampler
    # The fusion rule: BDM's blending has its own name; direct sampling ("none") is named as without a prior.
    assert default_name(SampleConfig(fusion="bdm"), 1000, has_prior=True) == "ddpm1000-bdm"
    assert default_name(SampleConfig(fusion="bdm", dws_schedule="paper"), 1000, has_prior=True) == "ddpm1000-bdm"
    assert default_name(SampleConfig(fusion="none"), 1000, has_prior=True) == "ddpm1000"
    assert default_name(SampleConfig(sampler="ddim", steps=25, eta=1.0, guidance=2.0, silhouette=0.5), 1000,
                        has_prior=True) == "ddim25-eta1-g2-sil0.5-dws"
    assert default_name(SampleConfig(silhouette=1.0, condition="none"), 1000, has_prior=True) == "prior-ddpm1000"
    assert default_name(SampleConfig(fusion="bdm"), 1000, has_prior=False) == "ddpm1000"
    assert default_name(SampleConfig(sampler="ddim", steps=25, candidates=4, draws=2), 1000,
                        has_prior=True) == "ddim25-best4-draws2-dws"
    assert default_name(SampleConfig(sampler="ddim", steps=25, draws=2, condition="none"), 1000,
                        has_prior=True) == "prior-ddim25-draws2"
    assert default_name(SampleConfig(draws=3, condition="swapped"), 1000, has_prior=False) == \
        "ddpm1000-draws3-swapped"
    assert check_name("ddim50-dws") == "ddim50-dws"
    for bad in ("../x", ".hidden", "a/b", "", "x" * 65, "-x"):
        with pytest.raises(UserError):
            check_name(bad)


def test_dws_and_direct_sets_coexist_and_are_scored_side_by_side(two_sets, tmp_path):
    rd = two_sets.rd
    assert rd.sample_sets("100pct") == ["ddim10-dws", "ddim10"]  # oldest first
    dws = json.loads(rd.sample_index_path("100pct", "ddim10-dws").read_text())
    direct = json.loads(rd.sample_index_path("100pct", "ddim10").read_text())
    assert dws["dws"] is True and direct["dws"] is False and dws["name"] == "ddim10-dws"
    a, b = _clouds(rd.samples_dir("100pct", "ddim10-dws")), _clouds(rd.samples_dir("100pct", "ddim10"))
    assert a.keys() == b.keys() and any(np.abs(a[k] - b[k]).max() > 1e-3 for k in a)  # the first set survived
    summary = json.loads((rd.eval_dir("100pct") / "metrics.json").read_text())
    assert set(summary["sets"]) == {"ddim10-dws", "ddim10"} and summary["set"] == "ddim10"  # newest is main
    assert summary["class_mean"] == summary["sets"]["ddim10"]["class_mean"]
    assert summary["sets"]["ddim10-dws"]["class_mean"]["cd"] != summary["sets"]["ddim10"]["class_mean"]["cd"]
    table = (rd.eval_dir("100pct") / "table.md").read_text()
    assert "| ddim10-dws |" in table and "| ddim10 |" in table
    # Each set scored alone, in a run holding only that set, gives the same numbers.
    for name in ("ddim10-dws", "ddim10"):
        alone = _copy_trained(tmp_path / name / "run")
        shutil.copytree(rd.samples_dir("100pct", name), RunDir(alone).samples_dir("100pct", name))
        _pdm("eval", "--run", alone, "--split", "100pct", "--name", name, *EVAL)
        one = json.loads((RunDir(alone).eval_dir("100pct", name) / "metrics.json").read_text())
        both = summary["sets"][name]
        assert one["n_scored"] == both["n_scored"] > 0
        for cat, g in one["per_category"].items():
            assert g["cd"] == pytest.approx(both["per_category"][cat]["cd"], rel=1e-9)
            assert g["f1"] == pytest.approx(both["per_category"][cat]["f1"], rel=1e-9)
    # Rerunning an eval that is done changes nothing (every set skipped, the summary left as it was).
    before = (rd.eval_dir("100pct") / "metrics.json").stat().st_mtime_ns
    _pdm("eval", "--run", two_sets.run, "--split", "100pct", *EVAL)
    assert (rd.eval_dir("100pct") / "metrics.json").stat().st_mtime_ns == before


def test_a_named_set_resumes_on_its_own_and_equals_an_uninterrupted_one(two_sets):
    run, rd = two_sets.run, two_sets.rd
    d = rd.samples_dir("100pct", "ddim10-dws")
    whole = _clouds(d)
    other = {p.name: p.stat().st_mtime_ns for p in rd.samples_dir("100pct", "ddim10").iterdir()}
    idx = json.loads((d / "index.json").read_text())
    lost = idx["objects"][0]["file"]
    (d / lost).unlink()
    rd.update_stage("sample:100pct:ddim10-dws", status="interrupted")
    _pdm("sample", "--run", run, "--split", "100pct", "--dws", *SAMPLER)
    resumed = _clouds(d)
    assert resumed.keys() == whole.keys()
    for k in whole:  # resumed alone vs in a batch of two: test_sample.py's batch-independence tolerance
        np.testing.assert_allclose(resumed[k], whole[k], rtol=0, atol=1e-4)
    assert {p.name: p.stat().st_mtime_ns for p in rd.samples_dir("100pct", "ddim10").iterdir()} == other


def test_sample_options_hold_for_one_call_and_set_edits_the_run(two_sets):
    import yaml

    run, rd = two_sets.run, two_sets.rd

    def saved_sample() -> dict:
        return yaml.safe_load(rd.config_path.read_text())["sample"]

    before = saved_sample()
    assert before["fusion"] == "dws" and before["guidance"] == 1.0   # the fixture's --no-dws was not kept
    _pdm("sample", "--run", run, "--split", "100pct", "--guidance", "1.5", "--limit", "1", *SAMPLER)
    assert saved_sample() == before
    made = json.loads(rd.sample_index_path("100pct", "ddim10-g1.5-dws").read_text())
    assert made["settings"]["guidance"] == 1.5 and len(made["objects"]) == 1
    # the next call without the option samples with the run's own settings: the set already made, skipped
    _pdm("sample", "--run", run, "--split", "100pct", *SAMPLER)
    assert rd.sample_sets("100pct") == ["ddim10-dws", "ddim10", "ddim10-g1.5-dws"]
    assert rd.stage_entry("sample:100pct:ddim10-dws")["config"]["sample"]["guidance"] == 1.0
    # --set changes the run's config, for this call and the next ones
    _pdm("sample", "--run", run, "--split", "100pct", "--set", "sample.guidance=1.25", "--limit", "1", *SAMPLER)
    assert saved_sample()["guidance"] == 1.25


def test_visualize_draws_the_newest_set_or_the_named_one(two_sets):
    run, rd = two_sets.run, two_sets.rd
    newest = rd.newest_sample_set("100pct")  # the resume test may have rewritten the DWS set's index
    older = next(n for n in rd.sample_sets("100pct") if n != newest)
    viz = ["--set", "viz.gif_frames=2", "--set", "viz.image_size=48", "--set", "viz.turntables=0"]
    _pdm("visualize", "--run", run, "--split", "100pct", "--n", "2", *viz)
    page = (run / "viz" / "index.html").read_text()
    assert f"split 100pct · samples {newest}</h2>" in page
    assert "<td>ddim10-dws</td>" in page and "<td>ddim10</td>" in page  # every set, side by side
    _pdm("visualize", "--run", run, "--split", "100pct", "--n", "2", "--name", older, *viz)  # no --force
    assert f"split 100pct · samples {older}</h2>" in (run / "viz" / "index.html").read_text()


def test_an_old_layout_run_is_refused_by_eval_and_sample_naming_the_move(two_sets, tmp_path, capsys):
    """A run written before named sets (clouds and index.json directly in <split>/samples/): pdm eval and pdm
    sample refuse it in one line (exit 2) that names the folder to move the files into; nothing is moved or
    written. Moved there, it scores as the set ``default`` with the numbers of the same clouds."""
    run = _copy_trained(tmp_path / "old" / "run")
    src = two_sets.rd.samples_dir("100pct", "ddim10")
    shutil.copytree(src, run / "100pct" / "samples")
    legacy = json.loads((run / "100pct" / "samples" / "index.json").read_text())
    legacy.pop("name")  # the old index had no name
    (run / "100pct" / "samples" / "index.json").write_text(json.dumps(legacy))
    files = sorted(p.name for p in (run / "100pct" / "samples").iterdir())
    for argv in (["eval", "--run", str(run), "--split", "100pct", *EVAL],
                 ["sample", "--run", str(run), "--split", "100pct", *SAMPLER]):
        capsys.readouterr()
        assert run_cli(argv + ["--quiet"]) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and "layout before named sample sets" in err[0] and "samples/default/" in err[0], err
    assert sorted(p.name for p in (run / "100pct" / "samples").iterdir()) == files   # nothing moved or added
    assert not (run / "100pct" / "eval").exists()
    dest = run / "100pct" / "samples" / "default"
    dest.mkdir()
    for name in files:
        shutil.move(run / "100pct" / "samples" / name, dest / name)
    _pdm("eval", "--run", run, "--split", "100pct", *EVAL)
    rd = RunDir(run)
    got = json.loads((rd.eval_dir("100pct", "default") / "metrics.json").read_text())
    want = json.loads((two_sets.rd.eval_dir("100pct", "ddim10") / "metrics.json").read_text())
    assert got["n_scored"] == want["n_scored"] > 0
    assert got["class_mean"]["cd"] == pytest.approx(want["class_mean"]["cd"], rel=1e-9)


def test_bdm_dws_and_direct_sets_side_by_side(tmp_path):
    """``--set sample.fusion=bdm`` writes its own set (default name ``...-bdm``) beside the DWS one and the direct
    one; pdm eval scores all three in the split's summary; the BDM set fused the split's prior (its index, the
    efficiency table's sampler and prior parameters, NFE = grid steps + the windows' prior steps) and its
    clouds are neither the DWS nor the direct ones."""
    from pdmcli.diffusion.config import SampleConfig
    from pdmcli.diffusion.fusion import fusion_plan
    from pdmcli.diffusion.schedulers import DDIMScheduler

    run = _copy_trained(tmp_path / "run")
    rd = RunDir(run)
    _pdm("sample", "--run", run, "--split", "100pct", *SAMPLER)
    _pdm("sample", "--run", run, "--split", "100pct", "--set", "sample.fusion=bdm", *SAMPLER)
    _pdm("sample", "--run", run, "--split", "100pct", "--fusion", "none", *SAMPLER)
    assert rd.sample_sets("100pct") == ["ddim10-dws", "ddim10-bdm", "ddim10"]
    bdm = json.loads(rd.sample_index_path("100pct", "ddim10-bdm").read_text())
    assert bdm["fusion"] == "bdm" and bdm["dws"] is False and bdm["prior_checkpoint"].startswith("100pct/prior/")
    grid = DDIMScheduler()
    grid.set_timesteps(10)
    bdm_plan = fusion_plan(SampleConfig(fusion="bdm"))
    assert {o["nfe"] for o in bdm["objects"]} == {10 + bdm_plan.prior_steps(grid.timesteps, 1000)}
    clouds = {n: _clouds(rd.samples_dir("100pct", n)) for n in rd.sample_sets("100pct")}
    for other in ("ddim10-dws", "ddim10"):
        assert any(np.abs(clouds["ddim10-bdm"][k] - clouds[other][k]).max() > 1e-3 for k in clouds[other]), other
    _pdm("eval", "--run", run, "--split", "100pct", *EVAL)
    summary = json.loads((rd.eval_dir("100pct") / "metrics.json").read_text())
    assert set(summary["sets"]) == {"ddim10-dws", "ddim10-bdm", "ddim10"}
    eff = json.loads(rd.eval_files("100pct", "ddim10-bdm").metrics.read_text())["efficiency"]
    assert eff["sampler"] == "ddim + BDM" and eff["prior_parameters_m"] > 0
    direct = json.loads(rd.eval_files("100pct", "ddim10").metrics.read_text())["efficiency"]
    assert direct["sampler"] == "ddim" and direct["prior_parameters_m"] is None
    table = (rd.eval_dir("100pct") / "table.md").read_text()
    assert all(f"| {n} |" in table for n in ("ddim10-dws", "ddim10-bdm", "ddim10"))


def test_fusion_and_dws_flags_together_are_refused(tmp_path, capsys):
    run = _copy_trained(tmp_path / "run")
    capsys.readouterr()
    assert run_cli(["sample", "--run", str(run), "--split", "100pct", "--fusion", "bdm", "--no-dws", *SAMPLER]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == ["error: --fusion and --dws/--no-dws say the same thing; give one of them"]
    assert not RunDir(run).samples_root("100pct").exists()


def test_sample_threads_is_checked_and_not_a_setting_of_the_set():
    import inspect

    from pdmcli.diffusion.config import SampleConfig
    from pdmcli.stages.sample import STAGE

    assert SampleConfig(threads=2).threads == 2
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="sample.threads"):
            SampleConfig(threads=bad)
    assert "sample.threads" in STAGE.hash_exclude
    assert '"threads")}' in inspect.getsource(type(STAGE).run)       # left out of the index's settings
