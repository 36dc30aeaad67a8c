"""A miniature replication of the paper's Tables 1, 4 (left) and 5 (right), plus the sampler speed/quality
curve, driven through the real CLI.

    .venv/bin/python -m bench.experiments.replicate --experiment configs/experiments/mini-paper.yaml \\
        --out runs/mini-paper
        [--quick] [--device cpu|cuda] [--dataset r2n2 --root DIR] [--categories a,b] [--preset NAME] [--recon-steps S]
        [--prior-steps S] [--results docs/results.md] [--ledger DIR] [--max-minutes M] [--shard i/n]

Pipeline (every step a ``pdm`` command through :func:`pdmcli.cli.run_cli`):

1. ``pdm synth`` (or the real ``--root``) and ``pdm preprocess`` into ``OUT/base``; ``pdm train --prior --split
   S`` there for each split S: one preprocessed data folder and one prior per split (trained on the split's own
   shapes) that every variant links (symlinks ``data/``, ``<split>/prior/``).
2. One run directory per job under ``OUT/runs/``: the full model at every split (the first split with every
   seed), each ablation at ``ablation_split`` with the first seed; ``pdm train`` -> ``pdm sample`` (the preset's
   sampler, DWS with the split's prior) -> ``pdm eval``. The full model at ``ablation_split`` is also sampled
   directly (``--no-dws``) in a run that links its checkpoints (Table 5 right).
3. Baselines, scored like ``pdm eval`` (same threshold, centring, CD scale) on the same test objects: the
   per-category training medoid (``pdm eval``'s "mean shape (train medoid)") and nearest-training-shape
   retrieval by image: the training object (of the split's training subset, any category) whose image is
   closest in L2 in the encoder's feature space, or, for ``encoder: none``, in raw pixels + mask average-pooled
   to 28x28 (stated in the output).
4. The speed/quality curve (``bench/sampling.py``) on the full model at ``ablation_split``, first seed.

The preset is resolved once into ``OUT/preset.yaml`` and every command uses that copy.
Everything lands in ``OUT/results.json`` and ``OUT/results.md`` (and ``--results FILE`` when given). A rerun
with the same ``--out`` skips what is finished (the stages' own resume).

An experiment larger than one sitting: ``--ledger DIR`` keeps one JSON per finished job (its scores and the
baselines that need its checkpoint; see ``bench/_ledger.py``), skips the jobs already there, and reports
the rest as not run yet; ``--max-minutes M`` starts no job after M minutes and ``--shard i/n`` splits the
unfinished jobs between n processes. ``prior: shipped`` (experiment file) uses the shipped demo priors (one
per split) instead of training them in every sitting, when the experiment's synthetic data is the demo's.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence


FULL = "FULL"


class Job(NamedTuple):
    """One trained model: ``name`` (its run directory), the variant label, split, seed and --set overrides."""

    name: str
    variant: str
    split: str
    seed: int
    overrides: tuple[str, ...]


class Score(NamedTuple):
    """Mean CD (x1000) and F1 of a method: over seeds when several, with ``spread`` = (max - min) / 2 of
    the seed means (0 for one seed) and ``n_seeds``."""

    cd: float
    f1: float
    cd_spread: float = 0.0
    f1_spread: float = 0.0
    n_seeds: int = 1


# ---------------------------------------------------------------------------------------------- planning
def plan_jobs(exp: Mapping[str, Any]) -> list[Job]:
    """The training jobs of an experiment spec (see configs/experiments/mini-paper.yaml).

    Default: the full model at every split (the first split with every seed, the others with the first),
    each ablation at ``ablation_split`` with the first seed. ``all_seeds: true``: every job with every seed,
    ordered seed by seed (all variants of seed 0 first), so an experiment cut short still has whole seeds."""
    splits, seeds = list(exp["splits"]), [int(s) for s in exp["seeds"]]
    if not splits or not seeds:
        raise ValueError("the experiment needs at least one split and one seed")
    ab_split = exp.get("ablation_split", splits[0])
    ablations = list((exp.get("ablations") or {}).items())
    if exp.get("all_seeds"):
        return [job for seed in seeds for job in (
            *(Job(f"full-{split}-s{seed}", FULL, split, seed, ()) for split in splits),
            *(Job(f"{_slug(label)}-{ab_split}-s{seed}", label, ab_split, seed, tuple(ov)) for label, ov in ablations))]
    jobs = []
    for split in splits:
        for seed in (seeds if split == splits[0] else seeds[:1]):
            jobs.append(Job(f"full-{split}-s{seed}", FULL, split, seed, ()))
    for label, overrides in ablations:
        jobs.append(Job(f"{_slug(label)}-{ab_split}-s{seeds[0]}", label, ab_split, seeds[0], tuple(overrides)))
    return jobs


def shard(jobs: Sequence[Job], spec: str | None) -> list[Job]:
    """``"i/n"``: every n-th job starting at the i-th (0-based), for n processes sharing one ledger."""
    if not spec:
        return list(jobs)
    try:
        i, n = (int(v) for v in spec.split("/"))
    except ValueError:
        raise ValueError(f"--shard {spec!r}: give i/n with 0 <= i < n, e.g. 0/2") from None
    if not 0 <= i < n:
        raise ValueError(f"--shard {spec!r}: give i/n with 0 <= i < n, e.g. 0/2")
    return list(jobs[i::n])


def recon_steps_for(steps: Mapping[str, Any], split: str) -> int:
    """``steps.recon`` for ``split``: one number for every split, or a {split: steps} mapping (0: the
    preset's own schedule)."""
    recon = steps.get("recon", 0)
    if isinstance(recon, Mapping):
        if split not in recon:
            raise ValueError(f"steps.recon has no entry for split {split}; add one")
        return int(recon[split])
    return int(recon or 0)


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in label.lower()).strip("-").replace("--", "-")


# ---------------------------------------------------------------------------------------------- table logic
def aggregate(per_seed: Sequence[Mapping[str, float]]) -> Score:
    """Mean over seeds of ``{"cd", "f1"}`` dicts, with the half-range of the seeds as the spread."""
    if not per_seed:
        raise ValueError("no scores to aggregate")
    cds, f1s = [float(s["cd"]) for s in per_seed], [float(s["f1"]) for s in per_seed]
    return Score(sum(cds) / len(cds), sum(f1s) / len(f1s), (max(cds) - min(cds)) / 2, (max(f1s) - min(f1s)) / 2,
                 len(per_seed))


def fmt_score(s: Score | None, what: str) -> str:
    """``"82.41"`` / ``"0.419"``, with ``" ± spread"`` when the score comes from several seeds."""
    if s is None:
        return "–"
    v, sp, digits = (s.cd, s.cd_spread, 2) if what == "cd" else (s.f1, s.f1_spread, 3)
    if isinstance(v, float) and math.isnan(v):
        return "–"
    return f"{v:.{digits}f}" + (f" ± {sp:.{digits}f}" if s.n_seeds > 1 else "")


def table1(methods: Mapping[str, Mapping[tuple[str, str], Score]], categories: Sequence[str],
           splits: Sequence[str]) -> str:
    """The paper's Table 1 layout: one row per method, per category x split columns of CD↓ and F1↑.
    ``methods[name][(category, split)] -> Score``."""
    head = ["method"] + [f"{c} {s.replace('pct', '%')} {m}" for c in categories for s in splits
                         for m in ("CD↓", "F1↑")]
    lines = ["| " + " | ".join(head) + " |", "|:--|" + "--:|" * (len(head) - 1)]
    for name, cells in methods.items():
        vals = [fmt_score(cells.get((c, s)), m) for c in categories for s in splits for m in ("cd", "f1")]
        lines.append("| " + " | ".join([name, *vals]) + " |")
    return "\n".join(lines)


def two_column_table(rows: Mapping[str, Score | None], first: str) -> str:
    """Tables 4 (left) and 5 (right): ``| <first> | F1↑ | CD↓ |`` (the paper's column order)."""
    lines = [f"| {first} | F1↑ | CD↓ |", "|:--|--:|--:|"]
    for name, s in rows.items():
        lines.append(f"| {name} | {fmt_score(s, 'f1')} | {fmt_score(s, 'cd')} |")
    return "\n".join(lines)


def beyond_spread(a: Score, b: Score, what: str) -> bool:
    """Whether the gap between ``a`` and ``b`` exceeds the seed spread of either (their larger one)."""
    gap = abs(getattr(a, what) - getattr(b, what))
    return gap > max(getattr(a, f"{what}_spread"), getattr(b, f"{what}_spread"))


def seed_wins(variant: Mapping[int, Mapping[str, float]], full: Mapping[int, Mapping[str, float]],
              what: str) -> tuple[int, int]:
    """Paired by training seed: in how many of the seeds both have, ``variant`` scores better than ``full``
    (lower CD, higher F1). ``variant[seed] -> {"cd", "f1"}``. Returns ``(wins, common seeds)``: with the same
    data and seed, 3 of 3 one way is a sign the half-range alone may miss (and 0 of 3 the other way)."""
    if what not in ("cd", "f1"):
        raise ValueError(f"what={what!r}: give 'cd' or 'f1'")
    common = sorted(set(variant) & set(full))
    better = (lambda a, b: a < b) if what == "cd" else (lambda a, b: a > b)
    return sum(better(float(variant[s][what]), float(full[s][what])) for s in common), len(common)


# ---------------------------------------------------------------------------------------------- baselines
def retrieval_baseline(data_dir: Path, split: str, eval_cfg: Any, model: Any | None = None,
                       pool: int = 28, num_points: int | None = None) -> tuple[dict[str, dict[str, float]], str]:
    """Nearest-training-shape retrieval by image, scored on every test object.

    Features: ``model.encode_image`` average-pooled to 7x7 when the model has an image encoder; otherwise
    the raw image (3,224,224) and mask (1,224,224) average-pooled to ``pool`` x ``pool``. Candidates: the
    training objects of ``split``'s subset, all categories. Returns ({category: {"cd", "f1", "n"}} plus
    "mean", a description of the features). num_points: hand over that many of the retrieved shape's points
    (a fixed seeded subset, as ``pdm eval`` does for its reference rows), not all of them."""
    import numpy as np
    import torch

    from pdmcli.data.dataset import PointCloudDataset
    from pdmcli.rundir import parse_fraction
    from pdmcli.eval.baseline import points_like
    from pdmcli.eval.metrics import score_clouds

    train = PointCloudDataset(data_dir, "train", fraction=parse_fraction(split))
    test = PointCloudDataset(data_dir, "test")

    def features(ds) -> torch.Tensor:
        out = []
        for i in range(len(ds)):
            item = ds[i]
            img = item["image"][None]
            with torch.no_grad():
                f = model.encode_image(img) if model is not None else None
            if f is not None:
                out.append(torch.nn.functional.adaptive_avg_pool2d(f.float(), 7).flatten())
            else:
                x = torch.cat([img, item["mask"][None]], dim=1)
                out.append(torch.nn.functional.adaptive_avg_pool2d(x, pool).flatten())
        return torch.stack(out)

    use_encoder = model is not None and model.encode_image(train[0]["image"][None]) is not None
    if not use_encoder:
        model = None
    what = ("encoder features (model.encode_image, pooled 7x7)" if use_encoder
            else f"raw pixels + mask, average-pooled to {pool}x{pool}")
    ftr, fte = features(train), features(test)
    nearest = torch.cdist(fte, ftr).argmin(dim=1).tolist()
    per_cat: dict[str, list[tuple[float, float]]] = {}
    for i, j in enumerate(nearest):
        gt, pred = test[i], train[j]
        pred_pts = pred["points"].numpy().astype(np.float64)
        if num_points is not None:
            pred_pts = points_like(pred_pts, num_points)
        s = score_clouds(pred_pts, gt["points"].numpy().astype(np.float64),
                         threshold=eval_cfg.threshold, center=eval_cfg.center, cd_scale=eval_cfg.cd_scale,
                         backend=eval_cfg.backend)
        per_cat.setdefault(test.categories[int(gt["category"])], []).append((s.cd, s.f1))
    res = {c: {"cd": float(np.mean([v[0] for v in vs])), "f1": float(np.mean([v[1] for v in vs])), "n": len(vs)}
           for c, vs in sorted(per_cat.items())}
    allv = [v for vs in per_cat.values() for v in vs]
    res["mean"] = {"cd": float(np.mean([v[0] for v in allv])), "f1": float(np.mean([v[1] for v in allv])),
                   "n": len(allv)}
    return res, what


# ---------------------------------------------------------------------------------------------- the run
def load_experiment(path: Path, quick: bool) -> dict:
    import yaml

    exp = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    if quick:
        q = exp.get("quick", {})
        exp["preset"] = q.get("preset", exp["preset"])
        exp["synth"] = {**exp["synth"], "per_category": q.get("per_category", exp["synth"]["per_category"])}
        exp["steps"] = {"recon": q.get("recon_steps", exp["steps"]["recon"]),
                        "prior": q.get("prior_steps", exp["steps"]["prior"])}
        exp["prior"] = q.get("prior", exp.get("prior", "train"))
        exp["speed_quality"] = {**exp["speed_quality"], "limit": q.get("limit", 4),
                                "ddpm_limit": q.get("ddpm_limit", 1)}
    # A preset file beside the experiment (a frozen experiment preset, not a user preset) by its file name.
    beside = Path(path).resolve().parent / str(exp["preset"])
    if beside.suffix == ".yaml" and beside.is_file():
        exp["preset"] = str(beside)
    return exp


def _priors(exp: Mapping[str, Any], base: Path, root: Path | None, cfg_args, log: list,
            splits: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Each of ``splits`` gets its own prior in ``base`` (``RUN/<split>/prior``): trained on the split's shapes
    (``pdm train --prior --split S``), or, with ``prior: shipped``, the shipped demo prior of that split when
    the demos were trained on exactly this experiment's synthetic data. Returns {split: what the ledger
    records of its prior}."""
    from bench._pipeline import pdm

    from pdmcli.inference import demo_weights

    out: dict[str, dict[str, Any]] = {}
    if exp.get("prior") == "shipped":
        sy = exp["synth"]
        plan = {k: sy[k] for k in ("categories", "per_category", "views", "seed")}
        if root is not None or not demo_weights.available(plan):
            raise SystemExit("replicate: prior: shipped needs the synthetic data the demo weights were trained on "
                             f"(pdmcli/assets/demo/card.json); this experiment has {plan}; set prior: train")
        names = {s: demo_weights.model_name(s, True) for s in splits}
        missing = sorted(n for n in names.values() if n not in demo_weights.MODELS)
        if missing:
            raise SystemExit(f"replicate: prior: shipped has no {', '.join(missing)} (the demo ships "
                             f"{', '.join(demo_weights.MODELS)}); set prior: train")
        card = demo_weights.card() or {}
        demo_weights.install(base, names=tuple(names.values()))
        for split, name in names.items():
            m = card["models"][name]
            out[split] = {"source": f"shipped demo prior {name}", "step": m["step"],
                          "code_version": m.get("code_version", card.get("code_version"))}
        return out
    steps = exp["steps"].get("prior")
    for split in splits:
        pdm(["train", "--run", base, "--prior", "--split", split,
             *cfg_args([f"train.steps={steps}"] if steps else [])], log=log)
        out[split] = {"source": "trained", "steps": steps, "split": split}
    return out


def job_keys(exp: Mapping[str, Any], jobs: Sequence[Job], frozen: Path, *, root: Path | None, dataset: str,
             common_set: Sequence[str], sample_set: Sequence[str]) -> dict[str, str]:
    """{job name: ledger key}: a hash of what decides the job's numbers (see ``bench/_ledger.py``): the frozen
    preset (canonical form), data, prior, sampler overrides, speed/quality settings, the job and its steps."""
    import yaml
    from bench._ledger import canonical_config, job_key

    common = {"preset": canonical_config(yaml.safe_load(Path(frozen).read_text(encoding="utf-8"))),
              "synth": exp["synth"], "root": str(root) if root is not None else None, "dataset": dataset,
              "overrides": list(common_set), "sample_overrides": list(sample_set), "prior": exp.get("prior", "train"),
              "prior_steps": exp["steps"].get("prior"), "speed_quality": exp["speed_quality"]}
    def spec(j: Job) -> dict[str, Any]:
        return {**common, "job": j._asdict(), "steps": recon_steps_for(exp["steps"], j.split), "prior_split": j.split}

    return {j.name: job_key(spec(j)) for j in jobs}


def freeze_preset(exp: Mapping[str, Any], out: Path) -> Path:
    """``OUT/preset.yaml``, written once: every run of the experiment uses this one resolved copy of its preset,
    so an edit of the preset file while the experiment runs (or between a run and its resume) cannot mix two
    architectures."""
    from pdmcli.atomic import write_text
    from pdmcli.config import dump_config, find_config_file, resolve_config

    frozen = Path(out).resolve() / "preset.yaml"
    if not frozen.is_file():
        src = find_config_file(exp["preset"])
        write_text(frozen, dump_config(resolve_config([src]),
                                       header=f"frozen copy of {src} (bench/experiments/replicate.py)"))
    return frozen


def run_overrides(exp: Mapping[str, Any], device: str) -> tuple[list[str], list[str]]:
    """The ``--set`` values of every command of the experiment (device + the experiment's overrides) and the
    extra ones of its sampling commands: part of each job's key, so the run and ``--rekey`` take them here."""
    return [f"device={device}", *exp.get("overrides", [])], list(exp.get("sample_overrides", []))


def rekey(exp: Mapping[str, Any], ledger: Path, *, device: str, dataset: str, root: Path | None) -> list[str]:
    """Record each job's current key in its existing ledger entry (``--rekey``): for a change of the code that
    changed the keys but not the numbers (a config key added at its former behaviour). Returns the names of
    the entries re-keyed."""
    import tempfile

    from bench._ledger import code_version, rekey_entries

    jobs = plan_jobs(exp)
    common_set, sample_set = run_overrides(exp, device)
    # The preset as today's code resolves it, not OUT/preset.yaml: a copy frozen before the change would give the
    # old keys back (and re-key nothing).
    with tempfile.TemporaryDirectory(prefix="pdm-rekey-") as tmp:
        keys = job_keys(exp, jobs, freeze_preset(exp, Path(tmp)), root=root, dataset=dataset,
                        common_set=common_set, sample_set=sample_set)
    return rekey_entries(ledger, keys, code_version(Path(__file__).resolve().parents[2]))


def run_experiment(exp: dict, out: Path, *, device: str, dataset: str, root: Path | None, log: list,
                   ledger: Path | None = None, shard_spec: str | None = None,
                   max_minutes: float | None = None) -> dict:
    """Run (or, with a ``ledger``, complete) the experiment; returns the results mapping that
    :func:`report` reads. Jobs already in the ledger under their current key are not rerun; with
    ``max_minutes`` no new job starts after that many minutes; ``shard_spec`` "i/n" runs only every n-th job."""
    from bench._ledger import code_version, json_safe, read_entry, stale_entries, write_entry
    from bench._pipeline import link, pdm, read_json, set_args

    from pdmcli.config import resolve_config
    from pdmcli.rundir import RunDir

    out = Path(out).resolve()
    base = out / "base"
    frozen = freeze_preset(exp, out)
    preset = str(frozen)
    common_set, sample_set = run_overrides(exp, device)

    def cfg_args(extra: Sequence[str] = ()) -> list[str]:
        return ["--config", preset, *set_args([*common_set, *extra])]

    t_start = time.time()
    version = code_version(Path(__file__).resolve().parents[2])
    jobs = plan_jobs(exp)
    keys = job_keys(exp, jobs, frozen, root=root, dataset=dataset, common_set=common_set, sample_set=sample_set)
    ab_split, seeds = exp.get("ablation_split", exp["splits"][0]), [int(s) for s in exp["seeds"]]
    results: dict[str, Any] = {"jobs": {}, "retrieval": {}, "speed_quality": [], "code_versions": []}
    todo = []
    for job in jobs:
        entry = read_entry(ledger, job.name, keys[job.name])
        if entry is not None:
            results["jobs"][job.name] = entry
        else:
            todo.append(job)
    mine = set(j.name for j in shard(todo, shard_spec))
    todo = [j for j in todo if j.name in mine]
    results["stale"] = stale_entries(ledger, keys)
    print(f"[replicate] {len(jobs)} jobs: {len(results['jobs'])} in the ledger, {len(todo)} to run here"
          + (f", stale entries ignored: {', '.join(results['stale'])}" if results["stale"] else ""), flush=True)

    # 1. data + prior (needed for the report's data counts and categories even when no job is left)
    # A real root: take the experiment's categories from it (synthetic data holds only those).
    cats = ["--categories", ",".join(exp["synth"]["categories"])] if root is not None else []
    if root is None:
        sy = exp["synth"]
        root_dir = out / "synth"
        pdm(["synth", root_dir, "--format", "r2n2", "--categories", ",".join(sy["categories"]), "--per-category",
             sy["per_category"], "--views", sy["views"], "--seed", sy["seed"]], log=log)
        pdm(["preprocess", "--run", base, "--dataset", "r2n2", "--root", root_dir, *cfg_args()], log=log)
    else:
        pdm(["preprocess", "--run", base, "--dataset", dataset, "--root", root, *cats, *cfg_args()], log=log)
    results["categories"] = read_json(RunDir(base).data.index_path)["categories"]
    results["data"] = RunDir(base).manifest()["stages"]["preprocess"]["outputs"].get("counts")
    priors = _priors(exp, base, root, cfg_args, log, sorted({j.split for j in todo})) if todo else {}

    # 2. jobs
    from pdmcli.inference.loading import load_trained

    ev = resolve_config([preset], common_set).eval
    for job in todo:
        if max_minutes is not None and time.time() - t_start > 60 * max_minutes:
            print(f"[replicate] --max-minutes {max_minutes:g} reached; {job.name} and later jobs left for a "
                  f"later run", flush=True)
            break
        d = out / "runs" / job.name
        link(base / "data", d / "data")
        link(RunDir(base).prior(job.split).path, RunDir(d).prior(job.split).path)
        steps = recon_steps_for(exp["steps"], job.split)
        args = cfg_args([*([f"train.steps={steps}"] if steps else []), f"seed={job.seed}", *job.overrides,
                         *sample_set])
        t0 = time.time()
        pdm(["train", "--run", d, "--split", job.split, *args], log=log)
        pdm(["sample", "--run", d, "--split", job.split, *args], log=log)
        pdm(["eval", "--run", d, "--split", job.split, *args], log=log)
        entry: dict[str, Any] = {"key": keys[job.name], "job": job._asdict(), "steps": steps,
                                 "metrics": _slim(read_json(RunDir(d).eval_dir(job.split) / "metrics.json")),
                                 "prior": priors[job.split]}
        if job.variant == FULL and job.split == ab_split:      # Table 5 right: direct sampling
            dd = out / "runs" / f"{job.name}-direct"
            link(base / "data", dd / "data")
            link(RunDir(d).recon(job.split).path, RunDir(dd).recon(job.split).path)
            pdm(["sample", "--run", dd, "--split", job.split, "--no-dws", *args], log=log)
            pdm(["eval", "--run", dd, "--split", job.split, *args], log=log)
            entry["metrics_direct"] = _slim(read_json(RunDir(dd).eval_dir(job.split) / "metrics.json"))
        if job.variant == FULL and job.seed == seeds[0]:
            # Baselines that need this model's checkpoint are computed now, while it exists: a later run
            # that reads the entry from the ledger may not have it.
            model = load_trained(RunDir(d).recon(job.split).path, "cpu").model.eval()
            # as many points of the retrieved shape as the model predicts: F1's recall grows with the point
            # count, so handing over the whole 4096-point cloud would favour retrieval
            entry["retrieval"], entry["retrieval_features"] = retrieval_baseline(
                base / "data", job.split, ev, model, num_points=model.cfg.num_points)
            entry["retrieval_points"] = model.cfg.num_points
            if job.split == ab_split:
                from bench.sampling import speed_quality

                sq = exp["speed_quality"]
                rows = speed_quality(d, ab_split, out / "speed", configs=sq["configs"], limit=sq["limit"],
                                     ddpm_limit=sq["ddpm_limit"], device=device, log=log)
                entry["speed_quality"] = [r._asdict() for r in rows]
        from bench._machine import describe

        entry.update(seconds=round(time.time() - t0, 1), code_version=version, machine=describe(device),
                     finished=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()))
        write_entry(ledger, job.name, entry)
        results["jobs"][job.name] = json_safe(entry)     # as a later run reads it from the ledger
        print(f"[replicate] {job.name} done in {time.time() - t0:.0f} s (total {time.time() - t_start:.0f} s)",
              flush=True)

    # 3. what the report reads from the first-seed full models' entries
    for split in exp["splits"]:
        first = results["jobs"].get(f"full-{split}-s{seeds[0]}")
        if first is not None and "retrieval" in first:
            results["retrieval"][split] = first["retrieval"]
            results["retrieval_features"] = first["retrieval_features"]
            if split == ab_split:
                results["speed_quality"] = first.get("speed_quality", [])
    results["pending"] = [j.name for j in jobs if j.name not in results["jobs"]]
    results["code_versions"] = sorted({e.get("code_version", "unknown") for e in results["jobs"].values()})
    results["total_s"] = round(time.time() - t_start, 1)
    return results


def _slim(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """What the report needs of an eval's metrics.json: the class mean, per category, and the baselines."""
    return {k: metrics[k] for k in ("n_objects", "class_mean", "per_category", "baseline", "chance") if k in metrics}


# ---------------------------------------------------------------------------------------------- report
def _finished(results: Mapping, variant: str, split: str, key: str) -> list[Mapping]:
    """The finished jobs of ``variant`` at ``split`` that carry ``key`` (e.g. "metrics", "metrics_direct")."""
    return [j for j in results["jobs"].values()
            if j["job"]["variant"] == variant and j["job"]["split"] == split and key in j]


def _job_scores(results: Mapping, variant: str, split: str, key: str = "metrics") -> list[Mapping]:
    return [j[key] for j in _finished(results, variant, split, key)]


def _scores_by_seed(results: Mapping, variant: str, split: str, key: str = "metrics") -> dict[int, Mapping]:
    """``{seed: class-mean {"cd", "f1"}}`` of a variant's finished jobs."""
    return {int(j["job"]["seed"]): j[key]["class_mean"] for j in _finished(results, variant, split, key)}


def _cat(m: Mapping, c: str) -> dict:
    return m["per_category"][c] if c != "mean" else m["class_mean"]


def _maybe(scores: Sequence[Mapping[str, float]]) -> Score | None:
    """:func:`aggregate`, or None when no job has finished yet (a pending cell)."""
    return aggregate(scores) if scores else None


def report(results: Mapping, exp: Mapping, header: str) -> str:
    """The markdown tables (Tables 1, 4 left, 5 right, speed/quality) from ``results``; cells of jobs not
    run yet show "–" and are listed under the tables."""
    from bench.sampling import SamplerRow, format_rows

    cats, splits = list(results["categories"]), list(exp["splits"])
    ab_split = exp.get("ablation_split", splits[0])
    cols = [*cats, "mean"]
    methods: dict[str, dict] = {"mean shape (train medoid)": {}, "retrieval (nearest training image)": {},
                                "PDM (mini)": {}}
    for s in splits:
        full = _job_scores(results, FULL, s)
        for c in cols:
            methods["PDM (mini)"][(c, s)] = _maybe([_cat(m, c) for m in full])
            methods["mean shape (train medoid)"][(c, s)] = _maybe([_cat(full[0]["baseline"], c)] if full else [])
            retrieval = results["retrieval"].get(s)
            methods["retrieval (nearest training image)"][(c, s)] = _maybe([retrieval[c]] if retrieval else [])
    full_ab = _maybe([_cat(m, "mean") for m in _job_scores(results, FULL, ab_split)])
    t4 = {label: _maybe([_cat(m, "mean") for m in _job_scores(results, label, ab_split)])
          for label in (exp.get("ablations") or {})}
    t4[FULL] = full_ab
    direct = _maybe([_cat(m, "mean") for m in _job_scores(results, FULL, ab_split, "metrics_direct")])
    t5 = {"Direct Sampling": direct, "Our Sampling (DWS)": full_ab}
    # the ledger stores a NaN score (nothing scored) as null
    rows = [SamplerRow(**{k: math.nan if v is None else v for k, v in r.items()}) for r in results["speed_quality"]]
    n_seeds = len(exp["seeds"])
    ab_seeds = n_seeds if exp.get("all_seeds") else 1
    spread = f"mean ± half-range of the finished seeds (of {n_seeds})"
    ab_note = spread if ab_seeds > 1 else f"FULL: {spread}; ablations: seed {exp['seeds'][0]}"

    def gap(v: Score | None, what: str) -> str:
        if v is None or full_ab is None or min(v.n_seeds, full_ab.n_seeds) < 2:
            return "pending"
        return "yes" if beyond_spread(v, full_ab, what) else "no"

    lines = [header,
             f"### Table 1 layout: CD↓ (x1000) / F1↑ per category and training fraction (class mean in 'mean'; "
             f"PDM: {spread})", "",
             table1(methods, cols, splits), "",
             f"### Table 4 (left) layout: architecture ablations at {ab_split}, class mean over {', '.join(cats)}"
             f" ({ab_note})",
             "", two_column_table(t4, "Method"), "",
             f"### Table 5 (right) layout: sampling strategy, full model at {ab_split} ({spread})", "",
             two_column_table(t5, "Strategy"), ""]
    if rows:
        lines += [f"### Speed / quality: full model at {ab_split}, seed {exp['seeds'][0]}", "",
                  format_rows(rows, int(exp["speed_quality"]["ddpm_limit"])), ""]
    lines += ["Gaps vs FULL larger than the larger seed spread of the two (F1 / CD; 'pending' until both have "
              "two seeds): " + ", ".join(f"{k} {gap(v, 'f1')} / {gap(v, 'cd')}" for k, v in {**t4, **t5}.items()
                                         if k not in (FULL, "Our Sampling (DWS)")), ""]
    full_seeds = _scores_by_seed(results, FULL, ab_split)
    paired = {label: _scores_by_seed(results, label, ab_split) for label in (exp.get("ablations") or {})}
    paired["Direct Sampling"] = _scores_by_seed(results, FULL, ab_split, "metrics_direct")

    def wins(label: str) -> str:
        (cw, n), (fw, _) = (seed_wins(paired[label], full_seeds, w) for w in ("cd", "f1"))
        return f"{label} CD {cw}/{n}, F1 {fw}/{n}" if n else f"{label} pending"

    lines += ["Seed by seed (same data and training seed; how often each scores better than FULL, lower CD / "
              "higher F1): " + ", ".join(wins(k) for k in paired), ""]
    if results.get("pending"):
        lines += [f"Not run yet ({len(results['pending'])} jobs): {', '.join(results['pending'])}.", ""]
    if results.get("code_versions"):
        lines += [f"Code versions of the finished jobs: {', '.join(results['code_versions'])}.", ""]
    return "\n".join(lines)


def main() -> None:
    from bench._machine import add_common_args, describe, resolve

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--experiment", type=Path, default=Path("configs/experiments/mini-paper.yaml"))
    ap.add_argument("--out", type=Path, default=Path("runs/mini-paper"))
    ap.add_argument("--dataset", default="r2n2", help="with --root: r2n2 or pix3d")
    ap.add_argument("--root", type=Path, default=None, help="a real dataset root (default: synthetic data)")
    ap.add_argument("--categories", default=None,
                    help="comma-separated categories replacing the experiment's (e.g. chair,sofa,table for Pix3D)")
    ap.add_argument("--preset", default=None, help="replace the experiment's pdm preset (e.g. default)")
    ap.add_argument("--recon-steps", type=int, default=None, help="replace steps.recon (0: the preset's)")
    ap.add_argument("--prior-steps", type=int, default=None, help="replace steps.prior (0: the preset's)")
    ap.add_argument("--results", type=Path, default=None, help="also write the markdown tables here")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads on the CPU (default 1: 2 threads oversubscribe the shared 2-core machine)")
    ap.add_argument("--ledger", type=Path, default=None,
                    help="a folder of finished jobs (one JSON each): jobs found there are not rerun, new ones are "
                         "added, so the experiment can be completed over several runs or machines")
    ap.add_argument("--shard", default=None, help="i/n: run only every n-th unfinished job (n processes, one ledger)")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="start no new job after this many minutes (the report marks the rest as not run yet)")
    ap.add_argument("--rekey", action="store_true",
                    help="with --ledger: record today's keys in the existing entries and stop (after a change "
                         "that changed the keys, not the numbers: a config key added at its former behaviour)")
    args = ap.parse_args()
    if args.rekey and not args.ledger:
        ap.error("--rekey needs --ledger")
    if args.shard:
        shard([], args.shard)  # validates i/n before any work

    import torch

    from pdmcli.atomic import write_json, write_text

    if args.device == "cpu":
        torch.set_num_threads(args.threads)
    resolve(args.device)
    exp = load_experiment(args.experiment, args.quick)
    if args.preset:
        exp["preset"] = args.preset
    if args.categories:
        exp["synth"]["categories"] = [c.strip() for c in args.categories.split(",") if c.strip()]
    if args.recon_steps is not None:
        exp["steps"]["recon"] = args.recon_steps
    if args.prior_steps is not None:
        exp["steps"]["prior"] = args.prior_steps
    if args.rekey:
        done = rekey(exp, args.ledger.resolve(), device=args.device, dataset=args.dataset, root=args.root)
        print(f"[replicate] re-keyed {len(done)} entries: {', '.join(done) or 'none'}", flush=True)
        return
    machine = describe(args.device)
    print(machine, flush=True)
    log: list = []
    results = run_experiment(exp, args.out, device=args.device, dataset=args.dataset, root=args.root, log=log,
                             ledger=args.ledger.resolve() if args.ledger else None, shard_spec=args.shard,
                             max_minutes=args.max_minutes)
    results.update(machine=machine, experiment=exp, commands=log, argv=sys.argv)
    write_json(Path(args.out) / "results.json", results)
    header = (f"Command: `{' '.join(['python', *sys.argv])}`  \n{machine}  \nwall time {results['total_s']:.0f} s; "
              f"preset {exp['preset']}, steps recon {exp['steps']['recon']} / prior {exp['steps']['prior']}, "
              f"seeds {exp['seeds']}; test/train objects per category {results['data']}; retrieval features: "
              f"{results.get('retrieval_features', 'not computed yet')}\n")
    md = report(results, exp, header)
    write_text(Path(args.out) / "results.md", md)
    if args.results:
        write_text(args.results, md)
    print(md)


if __name__ == "__main__":
    main()
