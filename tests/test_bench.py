"""The miniature replication's table logic (bench/experiments/replicate.py) and the sampling bench's subset means:
hand-computed values, no training."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.experiments import replicate
from bench.sampling import _subset_means, parse_config, sample_sets


def test_aggregate_mean_and_half_range():
    s = replicate.aggregate([{"cd": 80.0, "f1": 0.40}, {"cd": 90.0, "f1": 0.46}])
    assert s.cd == pytest.approx(85.0) and s.f1 == pytest.approx(0.43)
    assert s.cd_spread == pytest.approx(5.0) and s.f1_spread == pytest.approx(0.03)
    assert s.n_seeds == 2
    one = replicate.aggregate([{"cd": 7.0, "f1": 0.5}])
    assert (one.cd_spread, one.f1_spread, one.n_seeds) == (0.0, 0.0, 1)
    with pytest.raises(ValueError):
        replicate.aggregate([])


def test_fmt_score_shows_spread_only_for_several_seeds():
    assert replicate.fmt_score(replicate.Score(82.414, 0.4191), "cd") == "82.41"
    assert replicate.fmt_score(replicate.Score(82.414, 0.4191), "f1") == "0.419"
    assert replicate.fmt_score(replicate.Score(85.0, 0.43, 5.0, 0.03, 2), "cd") == "85.00 ± 5.00"
    assert replicate.fmt_score(None, "cd") == "–"
    assert replicate.fmt_score(replicate.Score(float("nan"), 0.1), "cd") == "–"


def test_table1_layout_columns_in_category_split_metric_order():
    cells = {("chair", "10pct"): replicate.Score(1.0, 0.1), ("chair", "100pct"): replicate.Score(2.0, 0.2),
             ("car", "10pct"): replicate.Score(3.0, 0.3)}
    md = replicate.table1({"m": cells}, ["chair", "car"], ["10pct", "100pct"]).splitlines()
    assert md[0] == ("| method | chair 10% CD↓ | chair 10% F1↑ | chair 100% CD↓ | chair 100% F1↑ | car 10% CD↓ | "
                     "car 10% F1↑ | car 100% CD↓ | car 100% F1↑ |")
    assert md[2] == "| m | 1.00 | 0.100 | 2.00 | 0.200 | 3.00 | 0.300 | – | – |"
    assert md[1].count("|") == md[0].count("|")


def test_two_column_table_uses_paper_order_f1_then_cd():
    md = replicate.two_column_table({"FULL": replicate.Score(79.28, 0.499)}, "Method").splitlines()
    assert md[0] == "| Method | F1↑ | CD↓ |" and md[2] == "| FULL | 0.499 | 79.28 |"


def test_beyond_spread():
    full = replicate.Score(85.0, 0.43, 5.0, 0.03, 2)
    assert not replicate.beyond_spread(replicate.Score(88.0, 0.45), full, "cd")      # 3 < 5
    assert replicate.beyond_spread(replicate.Score(95.0, 0.45), full, "cd")          # 10 > 5
    assert replicate.beyond_spread(replicate.Score(85.0, 0.50), full, "f1")          # 0.07 > 0.03


def test_seed_wins_pairs_by_seed_and_counts_only_common_seeds():
    full = {0: {"cd": 68.0, "f1": 0.28}, 1: {"cd": 66.0, "f1": 0.27}, 2: {"cd": 70.0, "f1": 0.30}}
    variant = {0: {"cd": 67.0, "f1": 0.29}, 1: {"cd": 69.0, "f1": 0.26}, 3: {"cd": 1.0, "f1": 0.9}}
    # seed 0: lower CD and higher F1; seed 1: neither; seed 3 has no FULL twin, seed 2 no variant
    assert replicate.seed_wins(variant, full, "cd") == (1, 2)
    assert replicate.seed_wins(variant, full, "f1") == (1, 2)
    assert replicate.seed_wins({}, full, "cd") == (0, 0)
    assert replicate.seed_wins(full, full, "cd") == (0, 3)   # ties are not wins
    with pytest.raises(ValueError):
        replicate.seed_wins(variant, full, "iou")


def test_plan_jobs_full_at_every_split_seeds_at_first_and_ablations():
    exp = {"splits": ["10pct", "100pct"], "seeds": [0, 1], "ablation_split": "10pct",
           "ablations": {"w/o LGA": ["model.lga=false"]}}
    jobs = replicate.plan_jobs(exp)
    assert [(j.variant, j.split, j.seed) for j in jobs] == [
        ("FULL", "10pct", 0), ("FULL", "10pct", 1), ("FULL", "100pct", 0), ("w/o LGA", "10pct", 0)]
    assert jobs[-1].overrides == ("model.lga=false",) and jobs[-1].name == "w-o-lga-10pct-s0"
    assert len({j.name for j in jobs}) == len(jobs)
    with pytest.raises(ValueError):
        replicate.plan_jobs({"splits": [], "seeds": [0]})


def test_subset_means_skips_failed_and_missing(tmp_path):
    f = tmp_path / "per_object.csv"
    f.write_text("uid,category,cd,f1,status\na,chair,10,0.5,ok\nb,chair,30,0.1,ok\nc,car,99,0.9,failed\n")
    assert _subset_means(f, ["a", "b", "c", "zz"]) == pytest.approx((20.0, 0.3))
    cd, f1 = _subset_means(f, ["c"])
    assert cd != cd and f1 != f1          # NaN when nothing scored


# ----------------------------------------------------------------------------------------------- benches vs presets
SHIPPED_PRESETS = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


#: The full-size presets take ~20 s each on the CPU: the quick lane (pytest -m "not slow") runs the small ones.
_BIG_PRESETS = ("default", "paper")


@pytest.mark.parametrize("preset", [pytest.param(p, marks=pytest.mark.slow) if p in _BIG_PRESETS else p
                                    for p in SHIPPED_PRESETS])
def test_flops_bench_runs_every_shipped_preset(preset):
    """bench/flops.py drives each preset's network with its own conditioning (a preset that gains a switch,
    e.g. the demo's category embedding, must not break `make bench`); a backward costs more than a forward."""
    import dataclasses

    import torch

    from bench import flops
    from pdmcli.config import resolve_config
    from pdmcli.models.pdm import build_model

    cfg = resolve_config([preset]).model
    cfg = dataclasses.replace(cfg, num_points=min(cfg.num_points, 512))   # the default's PDM-B, cut for CPU time
    if cfg.encoder == "vit":                    # the reference ViT without its weights file (FLOPs do not care)
        cfg = dataclasses.replace(cfg, encoder_weights="random")
    torch.manual_seed(0)
    f_fwd, f_step, seconds = flops.step_flops(build_model(cfg).train(), 1, cfg.num_points, torch.device("cpu"))
    assert 0 < f_fwd and 2 * f_fwd <= f_step and seconds > 0


@pytest.mark.slow  # quick lane: pytest -m "not slow"
def test_learning_ladder_quick(tmp_path):
    """bench/experiments/learn.py --quick: the one-shape rung on the tiny preset writes its record; the floor is the
    score of the ground truth's own subset, and the reported ratio is the last CD over it."""
    import json

    from bench.experiments import learn

    out = tmp_path / "rung.json"
    assert learn.main(["--quick", "--rung", "one", "--cond", "none", "--data", str(tmp_path / "data"),
                       "--json", str(out), "--png", str(tmp_path / "grid.png")]) == 0
    rec = json.loads(out.read_text())
    assert rec["rung"] == "one" and rec["cond"] == "none" and len(rec["curve"]) == 4
    assert [r["step"] for r in rec["curve"]] == [5, 10, 15, 20]
    assert 0 < rec["floor_cd"] < rec["curve"][-1]["cd"]          # 20 steps cannot beat the ground truth
    assert rec["ratio_to_floor"] == pytest.approx(rec["curve"][-1]["cd"] / rec["floor_cd"], rel=1e-2)
    assert (tmp_path / "grid.png").read_bytes()[:4] == b"\x89PNG"


def test_cpu_seconds_by_step_sums_steps_over_rates():
    """The learning curve's time axis: (steps since the last record) / it_s, summed; records without it_s
    (a validation-only row) add nothing."""
    from bench.release import make_demo_weights

    recs = [{"step": 10, "it_s": 5.0}, {"step": 20, "it_s": 2.0}, {"step": 20, "val_cd": 80.0},
            {"step": 30, "it_s": 10.0}]
    assert make_demo_weights.cpu_seconds_by_step(recs) == pytest.approx({10: 2.0, 20: 7.0, 30: 8.0})


def test_model_card_names_a_continued_training_and_the_curve_s_identification():
    """The card of a model trained to 4000 steps and continued to 7000 says so beside its command, and the
    learning curve shows identification and own/other (blank for a row scored before they existed)."""
    from bench.release import make_demo_weights

    row = {"cpu_minutes": 20.0, "cd": 80.0, "f1": 0.3, "mean_shape": {"cd": 180.0, "f1": 0.2},
           "retrieval": {"cd": 97.0, "f1": 0.25}, "chance": {"cd": 700.0, "f1": 0.1}}
    card = {"code_version": "abc", "config": "configs/demo.yaml", "cpu_minutes": 10, "sampler": "DDIM-25 (eta 1)",
            "data": {"categories": ["chair"], "per_category": 10, "views": 1, "seed": 0},
            "models": {"100pct": {"step": 7000, "train_cpu_minutes": 10.0, "command": "pdm train --split 100pct",
                                  "note": "continued: train.steps 4000 -> 7000"}},
            "curve": [{**row, "step": 4000, "identification": 0.4, "own_other": 0.39}, {**row, "step": 1000}]}
    md = make_demo_weights.model_card_md(card, "(summary)")
    assert "`100pct`: 7000 steps, 10.0 CPU-min: `pdm train --split 100pct` (continued: train.steps 4000 -> " \
           "7000)" in md
    assert "| 4000 | 20.0 | 80.00 | 0.300 | 40 % | 0.39 | 180.00 / 0.200 |" in md
    assert "| 1000 | 20.0 | 80.00 | 0.300 |  |  | 180.00 / 0.200 |" in md
    assert "Sampled with" not in md
    card["scored_with"] = {"code_version": "def", "sample": {"sampler": "ddim", "steps": 25, "silhouette": 1.0}}
    md = make_demo_weights.model_card_md(card, "(summary)")
    assert "Sampled with configs/demo.yaml's recipe (sampler ddim, steps 25, silhouette 1.0), code `def`." in md
    assert md.index("Sampled with") < md.index("(summary)")


def test_weights_builder_train_views_precision_and_the_card_line_of_a_model_trained_on_more_views():
    from bench.release import make_demo_weights

    assert make_demo_weights.train_views(0, 1) is None and make_demo_weights.train_views(1, 1) is None
    assert make_demo_weights.train_views(8, 1) == {"views": 8, "data.views": "train-all"}
    for bad in (25, 0.5):
        with pytest.raises(SystemExit):
            make_demo_weights.train_views(bad, 1)
    card = {"code_version": "abc", "config": "configs/demo.yaml", "cpu_minutes": 10, "sampler": "DDIM-25 (eta 1)",
            "data": {"categories": ["chair"], "per_category": 10, "views": 1, "seed": 0}, "curve": [],
            "models": {"10pct": {"step": 3500, "train_cpu_minutes": 40.0, "command": "pdm train --split 10pct",
                                 "train_data": make_demo_weights.train_views(8, 1)}}}
    hashes = {"preprocess": "a", "train:10pct:recon": "b", "sample:10pct:s42": "c", "eval:10pct:s42": "d"}
    assert make_demo_weights.recipe_keys(hashes) == {"preprocess": "a", "train:10pct:recon": "b"}
    assert make_demo_weights.recipe_keys(hashes, make_demo_weights.train_views(8, 1)) == {
        "preprocess:8views": "a", "train:10pct:recon": "b"}
    from pathlib import Path

    (argv,) = make_demo_weights.train_commands(Path("r"), {"100pct": 7000}, 500, "bf16").values()
    assert argv[argv.index("train.precision=bf16") - 1] == "--set" and argv[-1] == "train.steps=7000"
    assert not any("precision" in a for a in make_demo_weights.train_commands(Path("r"), {"10pct": 5}, 5)["10pct"])
    md = make_demo_weights.model_card_md(card, "(summary)")
    assert ("`10pct`: 3500 steps, 40.0 CPU-min: `pdm train --split 10pct`; trained on 8 views of each training "
            "object (the same synth command with `--views 8`, preprocessed with `--set data.views=train-all`)") in md


def test_plan_jobs_all_seeds_orders_seed_by_seed_and_shards_split_them():
    exp = {"splits": ["100pct", "10pct"], "seeds": [0, 1], "ablation_split": "100pct", "all_seeds": True,
           "ablations": {"w/o LGA": ["model.lga=false"]}}
    jobs = replicate.plan_jobs(exp)
    assert [(j.variant, j.split, j.seed) for j in jobs] == [
        ("FULL", "100pct", 0), ("FULL", "10pct", 0), ("w/o LGA", "100pct", 0),
        ("FULL", "100pct", 1), ("FULL", "10pct", 1), ("w/o LGA", "100pct", 1)]
    a, b = replicate.shard(jobs, "0/2"), replicate.shard(jobs, "1/2")
    assert sorted(j.name for j in a + b) == sorted(j.name for j in jobs) and not set(a) & set(b)
    for bad in ("2/2", "x", "1/0"):
        with pytest.raises(ValueError):
            replicate.shard(jobs, bad)
    assert replicate.recon_steps_for({"recon": {"10pct": 30, "100pct": 60}}, "10pct") == 30
    assert replicate.recon_steps_for({"recon": 7}, "10pct") == 7
    with pytest.raises(ValueError):
        replicate.recon_steps_for({"recon": {"100pct": 60}}, "10pct")


@pytest.mark.slow  # three sittings of a tiny experiment
def test_ledger_completes_an_experiment_over_several_runs(tmp_path):
    """Three sittings of one tiny experiment with one ledger: shard 1/2 runs the second job only, the next
    run only the first, the third runs nothing and reports the same tables; a changed step count makes
    every entry stale (ignored, not mixed in)."""
    import copy

    exp = {"preset": "tiny", "overrides": [], "synth": {"categories": ["chair", "car"], "per_category": 5,
                                                        "views": 1, "seed": 0},
           "prior": "train", "steps": {"recon": 4, "prior": 4}, "splits": ["100pct"], "seeds": [0, 1],
           "all_seeds": True, "ablation_split": "100pct", "ablations": {}, "sample_overrides": [],
           "speed_quality": {"configs": ["ddim-3"], "limit": 2, "ddpm_limit": 1}}
    ledger = tmp_path / "ledger"

    def sitting(e, **kw):
        log: list = []
        res = replicate.run_experiment(copy.deepcopy(e), tmp_path / "out", device="cpu", dataset="r2n2",
                                       root=None, log=log, ledger=ledger, **kw)
        trained = [c for c, _ in log if c.startswith("pdm train") and "--prior" not in c]
        return res, trained

    res1, trained1 = sitting(exp, shard_spec="1/2")
    assert len(trained1) == 1 and "full-100pct-s1" in trained1[0]
    assert res1["pending"] == ["full-100pct-s0"] and (ledger / "full-100pct-s1.json").is_file()
    res2, trained2 = sitting(exp)
    assert len(trained2) == 1 and "full-100pct-s0" in trained2[0] and res2["pending"] == []
    assert "retrieval" in res2["jobs"]["full-100pct-s0"] and len(res2["speed_quality"]) == 2  # plain, + DWS
    res3, trained3 = sitting(exp)
    assert trained3 == [] and res3["jobs"] == res2["jobs"]
    assert replicate.report(res3, exp, "h") == replicate.report(res2, exp, "h")
    md = replicate.report(res3, exp, "h")
    assert "± " in md and "Not run yet" not in md     # two seeds: a spread; nothing pending

    changed = {**exp, "steps": {"recon": 5, "prior": 4}}
    res4, trained4 = sitting(changed, max_minutes=0)
    assert trained4 == [] and res4["jobs"] == {} and sorted(res4["stale"]) == ["full-100pct-s0", "full-100pct-s1"]
    assert "Not run yet (2 jobs)" in replicate.report(res4, changed, "h")


def test_ledger_key_ignores_speed_only_keys_but_not_changed_numbers():
    """The ledger's canonical config: speed-only train keys and the settings of an encoder the model does not
    use leave the key as it was; a model, sample or data value that changes the numbers changes it."""
    from bench._ledger import canonical_config

    from pdmcli.config import resolve_config
    from pdmcli.configtools import to_dict

    frozen = Path(__file__).resolve().parents[1] / "configs" / "experiments" / "demo-labelled.yaml"
    now = to_dict(resolve_config([frozen]))                   # the replication's preset
    assert now["model"]["encoder"] not in ("vit", "timm")
    same = {**now, "model": {**now["model"], "encoder_name": "vit_small_patch16_224_msn", "encoder_patch_size": 8},
            "train": {**now["train"], "num_workers": 3, "compile": True, "feature_cache_mb": 1}}
    assert canonical_config(same) == canonical_config(now)
    assert "encoder_name" not in canonical_config(now)["model"] and "compile" not in canonical_config(now)["train"]
    for path, value in (("model.drop_path", 0.2), ("model.hfinet_point_input", "xyz"), ("model.lga_k", 8),
                        ("sample.fusion", "bdm"), ("sample.fusion", "none"), ("sample.center_noise", True),
                        ("train.lr", 0.01), ("data.up_axis", "+z")):
        section, key = path.split(".")
        changed = {**now, section: {**now[section], key: value}}
        assert canonical_config(changed) != canonical_config(now), path


def test_rekey_records_the_current_key_and_keeps_the_old_one(tmp_path):
    """bench/experiments/replicate.py --rekey: an entry under another key gets the current one (the key it had is kept
    under ``rekeyed``) and is then read as finished; an entry already current and a job without an entry are
    left alone."""
    import json

    from bench._ledger import read_entry, rekey_entries, write_entry

    write_entry(tmp_path, "a", {"key": "old-a", "metrics": {"cd": 1.0}})
    write_entry(tmp_path, "b", {"key": "new-b", "metrics": {"cd": 2.0}})
    before_b = (tmp_path / "b.json").read_bytes()
    assert read_entry(tmp_path, "a", "new-a") is None
    assert rekey_entries(tmp_path, {"a": "new-a", "b": "new-b", "c": "new-c"}, "v1") == ["a"]
    assert read_entry(tmp_path, "a", "new-a") == {"key": "new-a", "metrics": {"cd": 1.0},
                                                  "rekeyed": [{"from": "old-a", "code_version": "v1"}]}
    assert (tmp_path / "b.json").read_bytes() == before_b and not (tmp_path / "c.json").exists()
    assert rekey_entries(tmp_path, {"a": "newer-a"}, "v2") == ["a"]
    assert [r["from"] for r in json.loads((tmp_path / "a.json").read_text())["rekeyed"]] == ["old-a", "new-a"]


def test_cpu_step_bench_alternatives_compute_the_same():
    """bench/cpu_step.py times alternatives of the same computation: the sync-free scan form must give the
    CPU form's output and gradients, and channels-last Linear + BatchNorm over (B*N, C) the Conv1d layers'
    output, gradients and running statistics (BatchNorm1d's statistics over B and N are those over B*N rows)."""
    import torch

    from bench import cpu_step

    inputs = cpu_step.scan_inputs(2, 8, 12, 4, seed=1)
    (y0, g0), (y1, g1) = cpu_step.scan_grads(inputs, False), cpu_step.scan_grads(inputs, True)
    torch.testing.assert_close(y1, y0, rtol=1e-4, atol=1e-5)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)

    conv_layers, lin_layers = cpu_step.per_point_layers([5, 7, 3]), cpu_step.per_point_layers([5, 7, 3])
    x = torch.randn(3, 5, 11, requires_grad=True)
    out_c = cpu_step.run_conv(conv_layers, x)
    (gc,) = torch.autograd.grad(out_c.square().sum(), x)
    out_l = cpu_step.run_linear(lin_layers, x)
    (gl,) = torch.autograd.grad(out_l.square().sum(), x)
    torch.testing.assert_close(out_l, out_c, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gl, gc, rtol=1e-4, atol=1e-5)
    for (_, bn_c), (_, bn_l) in zip(conv_layers, lin_layers):
        torch.testing.assert_close(bn_l.running_mean, bn_c.running_mean)
        torch.testing.assert_close(bn_l.running_var, bn_c.running_var)


def test_fidelity_bench_recovers_the_reference_s_camera_translation():
    """bench/experiments/fidelity.py rebuilds the reference's T' = R m / s + T from pdm's exact fold (R s, R m + T):
    equal to the exact one at m = 0, off by R m (1 / s - 1) otherwise."""
    import torch

    from bench.experiments import fidelity

    from pdmcli.geometry.cameras import Camera, camera_from_r2n2

    raw = camera_from_r2n2(40.0, 25.0, 0.8, image_size=64)
    R0, T0 = raw.R[0].double(), raw.T[0].double()
    mean, scale = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64), 0.16
    exact = Camera(R0[None], T0[None], raw.K.double(), (64, 64)).fold_normalization(mean, scale)
    got = fidelity.reference_translation(exact.R[0], exact.T[0], mean, scale)
    torch.testing.assert_close(got, R0 @ mean / scale + T0)                  # the reference's formula
    zero = Camera(R0[None], T0[None], raw.K.double(), (64, 64)).fold_normalization(torch.zeros(3), scale)
    torch.testing.assert_close(fidelity.reference_translation(zero.R[0], zero.T[0], torch.zeros(3,
                                                                 dtype=torch.float64), scale), zero.T[0])


def test_fusion_bench_report_pairs_each_fusion_with_direct_by_seed():
    from bench.experiments import fusion

    def m(cd, f1):
        return {"cd": cd, "f1": f1}

    scores = {"10pct": {"none": {0: m(90.0, 0.25), 1: m(92.0, 0.24)},
                        "bdm": {0: m(89.0, 0.25), 1: m(93.0, 0.26)},
                        "dws": {0: m(88.0, 0.26), 1: m(91.0, 0.25)}}}
    md = fusion.report(scores)
    assert "| Direct Sampling | 0.245 ± 0.005 | 91.00 ± 1.00 | 90.00, 92.00 | – |" in md
    assert "| BDM sampling | 0.255 ± 0.005 | 91.00 ± 2.00 | 89.00, 93.00 | 1 / 1 of 2 |" in md
    assert "| Our Sampling (DWS) | 0.255 ± 0.005 | 89.50 ± 1.50 | 88.00, 91.00 | 2 / 2 of 2 |" in md


def test_every_ledger_entry_is_keyed_as_today_s_code_keys_its_job(tmp_path):
    """The replication ledger in the repository stays valid: the key today's code computes for each of the 18
    jobs of configs/experiments/replication.yaml (the preset frozen now, each job's prior by its split) is the
    key its entry was written under, so no finished job is silently stale."""
    import json

    from pdmcli.atomic import write_text
    from pdmcli.config import dump_config, find_config_file, resolve_config

    root = Path(__file__).resolve().parents[1]
    exp = replicate.load_experiment(root / "configs" / "experiments" / "replication.yaml", False)
    frozen = tmp_path / "preset.yaml"
    write_text(frozen, dump_config(resolve_config([find_config_file(exp["preset"])])))
    jobs = replicate.plan_jobs(exp)
    keys = replicate.job_keys(exp, jobs, frozen, root=None, dataset="r2n2", common_set=["device=cpu"], sample_set=[])
    ledger = root / "docs" / "replication" / "ledger"
    stored = {j.name: json.loads((ledger / f"{j.name}.json").read_text())["key"] for j in jobs}
    assert len(jobs) == 18 and stored == keys
    assert all(json.loads((ledger / f"{j.name}.json").read_text())["prior"]["source"].endswith(f"prior-{j.split}")
               for j in jobs if j.split == "10pct")


def test_sampling_bench_configs_name_the_sampler_and_its_guidance():
    plain = {"timestep_spacing": "trailing", "guidance_every": "1", "silhouette": "0", "candidates": "1",
             "draws": "1"}
    assert parse_config("ddim-25") == ("ddim", "25", plain)
    assert parse_config("ddim-25-sil1-best4") == ("ddim", "25", {**plain, "silhouette": "1", "candidates": "4"})
    assert parse_config("ddim-25-sil1-draws2") == ("ddim", "25", {**plain, "silhouette": "1", "draws": "2"})
    assert parse_config("dpm-sde-12-sil1") == ("dpm-sde", "12", {**plain, "silhouette": "1"})
    assert parse_config("dpm-sde-14-quad-every2-sil1") == (
        "dpm-sde", "14", {**plain, "timestep_spacing": "quadratic", "guidance_every": "2", "silhouette": "1"})
    assert sample_sets(parse_config("dpm-12-quad")[2])[0] == "sample.timestep_spacing=quadratic"
    assert parse_config("dpm-12")[:2] == ("dpm", "12")
    with pytest.raises(SystemExit, match="none of quad, everyK, silS, bestK, drawsD"):
        parse_config("ddim-25-x")


@pytest.mark.slow  # pdm synth + preprocess + 20 training steps, ~30 s
def test_instance_ladder_scores_with_one_guidance_scale_only(tmp_path):
    """bench/experiments/instance.py with a single guidance scale != 1 (the ladder's usual --guidance 2): the curve's
    headline CD / F1 are that scale's, and the instance metrics and the swapped row are there."""
    import json

    from bench.experiments import instance

    out = tmp_path / "r.json"
    assert instance.main(["--quick", "--make-data", str(tmp_path / "d"), "--guidance", "2", "--json", str(out)]) == 0
    last = json.loads(out.read_text())["curve"][-1]
    assert last["cd"] == pytest.approx(last["g2_cd"], abs=0.005) and last["cd"] > 0
    assert last["f1"] == pytest.approx(last["g2_f1"], abs=5e-5)
    assert 0.0 <= last["g2_ident"] <= 1.0 and last["g2_swapped_cd"] > 0 and len(last["g2_per_category"]) == 3


def test_identification_headroom_degradations_and_the_nearest_training_row():
    """bench/experiments/identification_headroom.py: level 0 is the cut truth itself (identified 100 %, like the model's
    CD of a perfect cloud); jitter and proportions are what they say (hand-checked: the RMS radius of the jitter,
    a pure axis scaling); identification falls as the jitter grows; the nearest-training row picks, for a
    training set that holds each test object itself, that object (100 %, the cut truth's CD); the crossing CD
    interpolates between the two rows around the target."""
    import numpy as np

    from bench.experiments import identification_headroom as ih

    rng = np.random.default_rng(0)
    p = rng.standard_normal((2000, 3)) * np.array([1.0, 2.0, 3.0])
    j = ih.degrade(p, "jitter", 0.1, np.random.default_rng(1))
    radius = np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean())
    assert np.std(j - p) == pytest.approx(0.1 * radius, rel=0.05)
    s = ih.degrade(p, "proportions", 0.2, np.random.default_rng(1))
    ratio = (s - s.mean(0)) / (p - p.mean(0))
    assert np.allclose(ratio, ratio[0], rtol=1e-9)                 # one factor per axis, every point
    assert np.allclose(ih.degrade(p, "toward-mean", 0.0, rng, mean_shape=p[:10]), p)
    # a one-point mean shape, placed at the object's centre: half the points land there
    half = ih.degrade(p, "toward-mean", 0.5, np.random.default_rng(2), mean_shape=np.ones((1, 3)))
    assert np.isclose(half, p.mean(0)).all(axis=1).sum() == 1000
    with pytest.raises(ValueError, match="unknown kind"):
        ih.degrade(p, "nope", 0.1, rng)

    gts, means = ih.quick_objects(n_per_category=5, n_points=600)
    rows = ih.headroom(gts, "jitter", (0.0, 0.1, 0.4), n_points=200, mean_shapes=means)
    assert rows[0]["identification"] == 1.0
    assert rows[0]["cd"] < rows[1]["cd"] < rows[2]["cd"]
    assert rows[2]["identification"] < rows[0]["identification"]
    own = ih.nearest_training(gts, gts, n_points=200)
    assert own["identification"] == 1.0 and own["cd"] == pytest.approx(rows[0]["cd"])

    fake = [{"cd": 10.0, "identification": 1.0}, {"cd": 20.0, "identification": 0.9},
            {"cd": 40.0, "identification": 0.7}, {"cd": 80.0, "identification": 0.75}]
    assert ih.cd_at_identification(fake, 0.8) == pytest.approx(30.0)
    assert ih.cd_at_identification(fake, 0.5) is None
