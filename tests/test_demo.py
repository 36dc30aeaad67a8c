"""`pdm demo` end to end on the tiny preset: every stage runs, the outputs exist and hold real numbers, and a
rerun skips everything that finished."""

from __future__ import annotations

import json
import math
import re

import pytest

from pdmcli.cli import run_cli

#: The whole demo (synth, preprocess, three trainings, sampling, eval, viz): ~30-60 s, out of the quick lane.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert run_cli(["demo", "--preset", "tiny", "--out", str(out)]) == 0
    return out


def test_demo_runs_every_stage(demo_out):
    run = demo_out / "run"
    stages = json.loads((run / "manifest.json").read_text())["stages"]
    from pdmcli.rundir import RunDir

    rd = RunDir(run)
    # Per split the model's sample set, named by the sampler settings (the tiny preset: DDIM, DWS with the
    # prior), and the two reference sets: each object from another object's photo, and the prior alone.
    sets = {split: rd.sample_sets(split) for split in ("10pct", "100pct")}
    assert all(sorted(n) == ["ddim10-dws", "ddim10-dws-swapped", "prior-ddim10"] for n in sets.values()), sets
    names = {split: ["ddim10-dws"] for split in sets}
    expected = {"preprocess", "train:10pct:recon", "train:100pct:recon", "train:prior:10pct", "train:prior:100pct"}
    expected |= {f"{kind}:{split}:{n[0]}" for kind in ("sample", "eval") for split, n in names.items()}
    assert expected <= set(stages) and all(stages[k]["status"] == "done" for k in expected)
    for split in ("10pct", "100pct"):
        metrics = json.loads((run / split / "eval" / "metrics.json").read_text())
        idx = json.loads(rd.sample_index_path(split, names[split][0]).read_text())
        assert idx["dws"] is True  # the split's prior was trained, so sampling fused it in
        assert idx["prior_checkpoint"].startswith(f"{split}/prior/")
        n_test = sum(1 for o in json.loads((run / "data" / "index.json").read_text())["objects"]
                     if o["split"] == "test")
        assert len(idx["objects"]) == n_test
        assert metrics["n_scored"] == n_test and metrics["n_failed"] == 0
        m = metrics["mean"]
        assert math.isfinite(m["cd"]) and m["cd"] > 0 and 0.0 <= m["f1"] <= 1.0
        assert set(metrics["baseline"])  # the mean-shape row the demo table compares against
        eff = metrics["efficiency"]
        assert eff["nfe_per_sample"] > idx["steps"] and eff["batch_size"] >= 1  # DWS adds prior evaluations
        assert eff["peak_memory_gb"] and eff["device"]
    html = (run / "viz" / "index.html").read_text()
    assert "grid.png" in html
    plan = json.loads((demo_out / "demo.json").read_text())
    assert plan["plan"]["categories"] == "chair,airplane,car" and plan["total_s"] > 0
    # The tiny preset's per-split budgets (demo.recon_steps: [20, 30], prior 30 per split) are what was trained.
    assert plan["plan"]["steps"] == {"10pct": 20, "100pct": 30, "prior-10pct": 30, "prior-100pct": 30}
    assert [stages[k]["outputs"]["step"] for k in ("train:10pct:recon", "train:100pct:recon", "train:prior:10pct",
                                                   "train:prior:100pct")] == [20, 30, 30, 30]
    # The chance row: a random training shape of any category is far worse than one's own category's medoid.
    for split in ("10pct", "100pct"):
        metrics = json.loads((run / split / "eval" / "metrics.json").read_text())
        assert metrics["chance"]["class_mean"]["cd"] > 1.5 * metrics["baseline"]["class_mean"]["cd"]
    summary = (run / "eval" / "summary.md").read_text()
    assert "chance (random train shape)" in summary
    # the reference rows and the instance table: identification beside its chance level
    for row in ("| image swapped |", "| prior only |", "| another test object (its true shape) |",
                "| nearest other test object (its true shape) |", "| chance level |",
                "Does each reconstruction follow its photo?"):
        assert row in summary, row
    for split in ("10pct", "100pct"):
        swapped = json.loads(rd.eval_files(split, "ddim10-dws-swapped").metrics.read_text())
        assert swapped["condition"] == "swapped" and swapped["instance"]["per_category"]
        # the nearest other object is no farther than the mean other object
        inst = json.loads((run / split / "eval" / "metrics.json").read_text())["instance"]
        for g in [*inst["per_category"].values(), inst["class_mean"]]:
            assert 0 < g["nearest_cd"] <= g["between_cd"], g
    # No weights ship for the tiny preset: it trained, and the table's model row says so.
    assert plan["plan"]["weights"] == "trained" and "| PDM (trained here, 1 min) |" in summary


def test_demo_rerun_skips_finished_stages(demo_out, capsys):
    capsys.readouterr()
    assert run_cli(["demo", "--preset", "tiny", "--out", str(demo_out)]) == 0
    out = capsys.readouterr().out
    assert out.count("skip") >= 6 and "fresh" not in out


def test_demo_prints_its_two_tables_and_a_line_per_split(demo_out, capsys, monkeypatch):
    """By default the demo shows the run summary's two tables (CD / F1 of every split, identification), each
    once, and one line per split beside the mean shape; the eval's own tables (per set, side by side, the
    efficiency table) only with --verbose."""
    monkeypatch.setenv("COLUMNS", "250")
    capsys.readouterr()
    assert run_cli(["demo", "--preset", "tiny", "--out", str(demo_out)]) == 0
    out = capsys.readouterr().out
    assert out.count("CD↓ (x1000) / F1↑, all splits") == 1 and out.count("follow its photo?") == 1
    assert "efficiency (Table 3)" not in out and "sample sets side by side" not in out
    lines = [ln for ln in out.splitlines() if re.match(r"(10|100)pct: CD \d", ln)]
    assert len(lines) == 2 and all("(mean shape " in ln and "identified" in ln for ln in lines), lines
    assert run_cli(["demo", "--preset", "tiny", "--out", str(demo_out), "--verbose"]) == 0
    verbose = capsys.readouterr().out
    assert "sample sets side by side" in verbose          # (the eval is skipped: its per-set tables are not)


def test_demo_refuses_other_settings_in_the_same_folder(demo_out, capsys):
    assert run_cli(["demo", "--preset", "tiny", "--out", str(demo_out), "--per-category", "3"]) == 2
    assert "per_category: 6 -> 3" in capsys.readouterr().err
