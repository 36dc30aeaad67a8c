"""The diagnostic ladder: can the denoiser learn at all, and where does it stop?

Three rungs on the demo's synthetic data (chair / airplane / car, made with ``pdm synth`` + ``pdm preprocess``):

* ``one``:   overfit ONE training shape (``--cond none``: unconditional, ``--cond image``: with its image);
* ``eight``: overfit 8 training shapes with their images (and categories when the preset has them);
* ``demo``:  the demo's 100pct training set, scored on its test objects (held-out generalisation).

Each rung trains the real model (:func:`pdmcli.models.pdm.build_model` of the resolved preset) with the
trainer's objective, optimiser and LR schedule, and scores samples (CD x1000 / F1, the ``pdm eval`` metric,
against the full 4096-point ground truth) at the steps of ``--eval-at``. The *floor* is the score of a random
``num_points`` subset of the ground truth itself: no model with that many points can do better on average.

    python -m bench.experiments.learn --rung one --cond none --steps 600 --eval-at 200,400,600 [--set model.x=y ...]
    python -m bench.experiments.learn --quick        # tiny preset, seconds (the test suite runs this)

Prints one line per evaluation and a final JSON record (``--json PATH`` writes it too).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from bench._machine import describe
from bench._pipeline import pdm


def emit_record(record: dict, path: Path | None) -> None:
    """Print the run's JSON record on one line, and write it (indented) to ``path`` when given."""
    print(json.dumps(record))
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")


def make_data(out: Path, preset: str, per_category: int, seed: int = 0) -> Path:
    """Synthesize + preprocess the demo's categories once into ``out`` (reused when present)."""
    from pdmcli.rundir import RunDir

    run = out / "run"
    if not RunDir(run).data.index_path.is_file():
        pdm(["synth", out / "synth", "--format", "r2n2", "--categories", "chair,airplane,car", "--per-category",
             per_category, "--views", 1, "--seed", seed])
        pdm(["preprocess", "--run", run, "--config", preset, "--dataset", "r2n2", "--root", out / "synth"])
    return RunDir(run).data.path


def floor_score(gt, num_points: int, seeds=(0, 1, 2, 3)):
    """Mean CD/F1 of random ``num_points`` subsets of gt (P, 3) numpy against gt itself (the subsets
    ``pdm eval`` cuts its reference rows with)."""
    import numpy as np

    from pdmcli.eval.baseline import points_like
    from pdmcli.eval.metrics import score_clouds

    scores = [score_clouds(points_like(gt, num_points, seed=s), gt) for s in seeds]
    return float(np.mean([s.cd for s in scores])), float(np.mean([s.f1 for s in scores]))


def evaluate(model, cfg, items, samples_per_item: int, seed: int = 1234):
    """Sample ``samples_per_item`` clouds per item with the config's sampler. Returns (mean CD, mean F1, the
    first sample of each item as an (N, 3) array)."""
    import numpy as np
    import torch

    from pdmcli.data.dataset import collate
    from pdmcli.diffusion.sampling import scheduler_for
    from pdmcli.eval.metrics import score_clouds
    from pdmcli.inference.pipeline import SamplingPipeline
    from pdmcli.models.conditioning import condition_from_batch

    pipe = SamplingPipeline(model, scheduler_for(cfg.diffusion, cfg.sample), cfg.model.num_points)
    reps = [it for it in items for _ in range(samples_per_item)]
    cds, f1s, clouds = [], [], []
    for lo in range(0, len(reps), 16):
        chunk = reps[lo:lo + 16]
        batch = collate(chunk)
        cond = condition_from_batch(batch, conditioning=cfg.model.conditioning,
                                    use_category=model.cfg.num_categories > 0)
        gens = [torch.Generator().manual_seed(seed + lo + k) for k in range(len(chunk))]
        pts = pipe.sample(cond, gens).points.numpy()
        for k, (p, it) in enumerate(zip(pts, chunk)):
            s = score_clouds(p, it["points"].numpy())
            cds.append(s.cd)
            f1s.append(s.f1)
            if (lo + k) % samples_per_item == 0:
                clouds.append(p)
    return float(np.mean(cds)), float(np.mean(f1s)), clouds


def sampler_variant(cfg, spec: str):
    """``cfg`` with the sampler of ``spec``: ``SAMPLER:STEPS[:ETA][:clip=X][:var=fixed_large]``, e.g.
    ``ddim:50:1``, ``ddpm:1000:var=fixed_large``, ``ddim:50:0:clip=3``."""
    import dataclasses

    parts = spec.split(":")
    sample = dataclasses.replace(cfg.sample, sampler=parts[0], steps=int(parts[1]))
    diffusion = cfg.diffusion
    for p in parts[2:]:
        if p.startswith("clip="):
            diffusion = dataclasses.replace(diffusion, clip_sample=float(p[5:]))
        elif p.startswith("var="):
            diffusion = dataclasses.replace(diffusion, variance=p[4:])
        else:
            sample = dataclasses.replace(sample, eta=float(p))
    return dataclasses.replace(cfg, sample=sample, diffusion=diffusion)


def train_and_score(cfg, train_items, eval_items, *, steps: int, eval_at, samples_per_item: int, log=print,
                    samplers=(), scorer=None):
    """Train a fresh model of ``cfg`` on ``train_items`` for ``steps`` steps (batches of cfg.train.batch_size
    drawn with replacement; the config's conditioning drops and EMA as the trainer applies them), scoring
    ``eval_items`` at each step of ``eval_at``: with :func:`evaluate`, or ``scorer(model, step) -> dict`` of
    figures (``cd`` and ``f1`` among them) when given. Returns the curve."""
    import copy
    import dataclasses

    import torch

    from pdmcli.data.dataset import collate
    from pdmcli.diffusion.schedulers import make_scheduler
    from pdmcli.models.config import for_role
    from pdmcli.models.pdm import build_model, count_parameters
    from pdmcli.train.batches import draw_condition_drops, draw_training_noise
    from pdmcli.train.step import TrainStep
    from pdmcli.train.trainer import DenoisingObjective

    torch.manual_seed(cfg.seed)
    model = build_model(for_role(cfg.model, cfg.model.conditioning == "none"))
    d = cfg.diffusion
    sched = make_scheduler(d)
    objective = DenoisingObjective(model, sched, cfg.model.conditioning, model.cfg.num_categories > 0)
    g = torch.Generator().manual_seed(cfg.seed)
    bs = cfg.train.batch_size
    tc = dataclasses.replace(cfg.train, grad_accum=1)        # one micro-batch of the whole batch per step
    train_step = TrainStep(model, objective, tc, steps)      # the trainer's step: AdamW groups, schedule, EMA
    ema = train_step.ema
    curve, t0, losses, clouds = [], time.perf_counter(), [], []
    train_seconds = 0.0
    for step in range(1, steps + 1):
        ts = time.perf_counter()
        pick = torch.randint(0, len(train_items), (bs,), generator=g).tolist()
        batch = collate([train_items[i] for i in pick])
        nb = draw_training_noise(batch["points"], list(range(bs)), step, cfg.seed, d.num_train_steps,
                                 cfg.model.num_points)
        drops = (draw_condition_drops(list(range(bs)), step, cfg.seed, tc.image_drop, tc.category_drop)
                 if cfg.model.conditioning == "image" else None)
        objective.train()
        loss, _ = train_step.step(nb, batch, drops)
        losses.append(float(loss))
        train_seconds += time.perf_counter() - ts
        if step in eval_at:
            scored = model
            if ema is not None:   # sample the averaged weights, as pdm sample does with an EMA checkpoint
                scored = copy.deepcopy(model)
                scored.load_state_dict(ema.shadow)
            if scorer is not None:
                extra = scorer(scored, step)
                cd, f1 = extra["cd"], extra["f1"]
            else:
                cd, f1, clouds = evaluate(scored, cfg, eval_items, samples_per_item)
                extra = {}
            rec = {"step": step, **extra, "cd": round(cd, 2), "f1": round(f1, 4),
                   "loss": round(sum(losses[-50:]) / len(losses[-50:]), 4), "train_s": round(train_seconds, 1)}
            curve.append(rec)
            log(f"  step {step:6d}  CD {cd:8.2f}  F1 {f1:.3f}  loss {rec['loss']:.4f}  "
                f"train {train_seconds:6.1f} s  ({time.perf_counter() - t0:.0f} s with scoring)"
                + ("".join(f"  {k} {v}" for k, v in extra.items() if k not in ("cd", "f1")) if extra else ""))
    if ema is not None:
        model.load_state_dict(ema.shadow)
    by_sampler = {}
    for spec in samplers:           # the final model under other samplers (same objects, same seeds)
        t_s = time.perf_counter()
        cd, f1, _ = evaluate(model, sampler_variant(cfg, spec), eval_items, samples_per_item)
        by_sampler[spec] = {"cd": round(cd, 2), "f1": round(f1, 4), "seconds": round(time.perf_counter() - t_s, 1)}
        log(f"  sampler {spec:24s} CD {cd:8.2f}  F1 {f1:.3f}")
    return {"curve": curve, "params": count_parameters(model), "it_s": round(steps / max(train_seconds, 1e-9), 2),
            "samplers": by_sampler, "clouds": clouds}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rung", choices=("one", "eight", "demo"), default="one")
    ap.add_argument("--cond", choices=("none", "image"), default="image", help="rung one: unconditional or not")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override (repeatable)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--eval-at", default="", help="comma-separated steps (default: 4 evenly spaced)")
    ap.add_argument("--samples", type=int, default=0, help="samples per object (default 4 for one, 1 else)")
    ap.add_argument("--data", type=Path, default=Path("runs/learn-data"))
    ap.add_argument("--per-category", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None, help="grid of the last samples (first 8 objects)")
    ap.add_argument("--samplers", default="", help="also score the final model with these samplers, comma-"
                                                  "separated SAMPLER:STEPS[:ETA][:clip=X][:var=V]")
    ap.add_argument("--quick", action="store_true", help="tiny preset, 6 objects per category, 20 steps")
    args = ap.parse_args(argv)

    import torch

    from pdmcli.config import resolve_config
    from pdmcli.data.dataset import PointCloudDataset

    if args.quick:
        args.preset, args.per_category, args.steps = "tiny", 6, min(args.steps, 20)
        args.data = args.data.parent / (args.data.name + "-quick")
    torch.set_num_threads(args.threads)
    overrides = list(args.overrides)
    if args.rung == "one" and args.cond == "none":
        overrides.append("model.conditioning=none")
    cfg = resolve_config([args.preset], overrides)
    data = make_data(args.data, args.preset, args.per_category)
    train = PointCloudDataset(data, "train", "100pct", cache=True)
    if args.rung == "one":
        # One chair (the category with thin parts), four samples of it.
        first = next(i for i, r in enumerate(train.rows) if r["category"] == "chair")
        train_items = eval_items = [train[first]]
    elif args.rung == "eight":
        by_cat: dict[str, list[int]] = {}
        for i, r in enumerate(train.rows):
            by_cat.setdefault(r["category"], []).append(i)
        cats = sorted(by_cat)
        picks = [by_cat[cats[k % len(cats)]][k // len(cats)] for k in range(8)]
        train_items = eval_items = [train[i] for i in picks]
    else:
        train_items = [train[i] for i in range(len(train))]
        test = PointCloudDataset(data, "test", "100pct", cache=True)
        eval_items = [test[i] for i in range(len(test))]
    samples = args.samples or (4 if args.rung == "one" else 1)
    eval_at = sorted({int(s) for s in args.eval_at.split(",") if s}) or \
        sorted({max(1, round(args.steps * k / 4)) for k in (1, 2, 3, 4)})
    floors = [floor_score(it["points"].numpy(), cfg.model.num_points) for it in eval_items]
    floor = (sum(f[0] for f in floors) / len(floors), sum(f[1] for f in floors) / len(floors))
    print(f"# ladder rung {args.rung} ({args.cond if args.rung == 'one' else 'image'}), preset {args.preset} "
          f"{' '.join(args.overrides)} | {len(train_items)} train / {len(eval_items)} eval objects | "
          f"floor CD {floor[0]:.2f} F1 {floor[1]:.3f} | {describe()}")
    res = train_and_score(cfg, train_items, eval_items, steps=args.steps, eval_at=eval_at,
                          samples_per_item=samples, samplers=[s for s in args.samplers.split(",") if s])
    clouds = res.pop("clouds")
    if args.png:
        from pdmcli.eval.metrics import score_clouds
        from pdmcli.viz.grid import GridItem, render_grid, save_png

        rows = []
        for it, p in list(zip(eval_items, clouds))[:8]:
            s = score_clouds(p, it["points"].numpy())
            image = (it["image"].permute(1, 2, 0).numpy() * 255).astype("uint8")
            rows.append(GridItem(f"{it['uid']}  CD {s.cd:.1f}  F1 {s.f1:.3f}", image, p, it["points"].numpy()))
        save_png(args.png, render_grid(rows, cell=160))
    last = res["curve"][-1]
    record = {"rung": args.rung, "cond": args.cond if args.rung == "one" else "image", "preset": args.preset,
              "overrides": args.overrides, "floor_cd": round(floor[0], 2), "floor_f1": round(floor[1], 4),
              "ratio_to_floor": round(last["cd"] / floor[0], 3), **res}
    emit_record(record, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
