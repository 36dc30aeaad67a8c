"""The instance ladder: does the reconstruction follow its photo, or only its category?

Trains the real network (as ``bench/experiments/learn.py`` does: the trainer's objective and step, conditioning
drops and EMA) on the first K training objects of each category of a preprocessed run's data, then samples the
first T test objects of each category and reports, beside CD / F1:

* identification and own/other CD per category (:mod:`pdmcli.eval.instance`: is an object's own reconstruction
  nearer to its ground truth than every other test object's reconstruction of its category?);
* **image swapped**: each object sampled from the next test object's photo, mask and camera of its category
  (same noise), scored against its own ground truth: a model that ignores the photo scores as with its own;
* **image withheld** (when the model was trained with ``train.image_drop`` > 0): the model with no photo;
* the same with image guidance (``--guidance 1,2,3``: eps_u + w (eps_c - eps_u));
* a loss gap: the denoising loss on the test objects at fixed t with the own vs the swapped photo (cheap, no
  sampling): a model that reads the photo has a lower loss with its own.

    python -m bench.experiments.instance --data runs/instance-data/run/data --train-per-category 200 \\
        --test-per-category 20 --steps 4000 --eval-at 2000,4000 [--set model.num_categories=0 --set train.image_drop=0.1] [--guidance 1,2]
    python -m bench.experiments.instance --quick      # tiny preset, seconds (tests/test_bench.py runs it)

Prints one line per evaluation and a final JSON record (``--json PATH`` writes it too).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench._machine import describe
from bench.experiments.learn import emit_record, make_data, sampler_variant, train_and_score

#: the timesteps of the loss-gap diagnostic (training timesteps, 0-based)
GAP_TIMESTEPS = (10, 50, 150, 400, 800)


def first_per_category(dataset, k: int) -> list[int]:
    """Indices of the first ``k`` items of each category of ``dataset``, category by category."""
    by_cat: dict[int, list[int]] = {}
    for i, row in enumerate(dataset.rows):
        by_cat.setdefault(row["category"], []).append(i)
    return [i for c in sorted(by_cat) for i in by_cat[c][:k]]


def swapped_items(items: list[dict]) -> list[dict]:
    """Each item with the photo, mask and camera of the next item of its category (points and uid kept), as
    ``pdm sample --condition swapped`` does."""
    from pdmcli.data.dataset import swap_photos, with_photo_of

    order = swap_photos([int(it["category"]) for it in items])
    return [with_photo_of(it, items[j]) for it, j in zip(items, order)]


def sample_items(model, cfg, items: list[dict], *, seed: int = 1234, guidance: float = 1.0,
                 withhold: bool = False, batch: int = 16):
    """One cloud per item with the config's sampler, each from its own generator seeded by (seed, position):
    the same noise for an item whatever its photo. Returns (len(items), N, 3) numpy."""
    import numpy as np
    import torch

    from pdmcli.data.dataset import collate
    from pdmcli.diffusion.sampling import scheduler_for
    from pdmcli.inference.pipeline import SamplingPipeline
    from pdmcli.models.conditioning import condition_from_batch

    pipe = SamplingPipeline(model, scheduler_for(cfg.diffusion, cfg.sample), cfg.model.num_points,
                            guidance=guidance)
    out = []
    for lo in range(0, len(items), batch):
        chunk = items[lo:lo + batch]
        b = collate(chunk)
        cond = condition_from_batch(b, conditioning="image", use_category=model.cfg.num_categories > 0)
        if withhold:
            cond = cond._replace(keep_image=torch.zeros(len(chunk), dtype=torch.bool))
        gens = [torch.Generator().manual_seed(seed + lo + k) for k in range(len(chunk))]
        out.append(pipe.sample(cond, gens).points.numpy())
    return np.concatenate(out)


def score_set(clouds, items: list[dict]) -> dict:
    """CD / F1 (class means) and the instance metrics of one cloud per item (same order)."""
    import numpy as np

    from pdmcli.eval.instance import cross_cd, instance_scores, summarize_instances
    from pdmcli.eval.metrics import score_clouds

    by_cat: dict = {}
    for k, it in enumerate(items):
        by_cat.setdefault(int(it["category"]), []).append(k)
    cds, f1s, inst = {}, {}, {}
    for c, idx in sorted(by_cat.items()):
        preds = [clouds[k] for k in idx]
        gts = [items[k]["points"].numpy() for k in idx]
        cross = cross_cd(preds, gts)
        cds[c] = float(np.mean(np.diag(cross)))
        f1s[c] = float(np.mean([score_clouds(p, g).f1 for p, g in zip(preds, gts)]))
        if len(idx) >= 2:
            inst[str(c)] = instance_scores(cross)
    summary = summarize_instances(inst)
    m = summary["class_mean"] or {}
    return {"cd": float(np.mean(list(cds.values()))), "f1": float(np.mean(list(f1s.values()))),
            "ident": m.get("identification"), "chance": m.get("chance"), "ratio": m.get("ratio"),
            "per_category": {str(c): {"cd": round(cds[c], 2), "ident": round(inst[str(c)].identification, 3)
                                      if str(c) in inst else None,
                                      "ratio": round(inst[str(c)].ratio, 3) if str(c) in inst else None}
                             for c in cds}}


def loss_gap(model, cfg, items: list[dict], seed: int = 99) -> dict[int, tuple[float, float]]:
    """{t: (loss with the own photo, loss with the swapped photo)} over ``items`` at fixed noise."""
    import torch

    from pdmcli.data.dataset import collate
    from pdmcli.diffusion.schedulers import make_scheduler
    from pdmcli.models.conditioning import condition_from_batch
    from pdmcli.train.batches import draw_training_noise

    sched = make_scheduler(cfg.diffusion)
    swapped = swapped_items(items)
    out = {}
    model.eval()
    with torch.no_grad():
        for t in GAP_TIMESTEPS:
            losses = []
            for its in (items, swapped):
                total, n = 0.0, 0
                for lo in range(0, len(its), 16):
                    b = collate(its[lo:lo + 16])
                    nb = draw_training_noise(b["points"], list(range(lo, lo + len(b["uid"]))), 0, seed,
                                             cfg.diffusion.num_train_steps, cfg.model.num_points,
                                             stream="gap", timesteps=[t] * len(b["uid"]))
                    cond = condition_from_batch(b, conditioning="image",
                                                use_category=model.cfg.num_categories > 0)
                    x_t = sched.add_noise(nb.x0, nb.noise, nb.t)
                    pred = model(x_t, nb.t, cond).float()
                    total += float((pred - sched.training_target(nb.x0, nb.noise, nb.t)).pow(2).mean()) * len(b["uid"])
                    n += len(b["uid"])
                losses.append(total / n)
            out[t] = (round(losses[0], 5), round(losses[1], 5))
    model.train()
    return out


def make_scorer(cfg, test_items: list[dict], guidances: list[float], log=print):
    """The ``scorer`` of :func:`learn.train_and_score`: own photo, swapped photo, withheld photo (when trained
    with image drops), each guidance scale; the loss gap."""
    swapped = swapped_items(test_items)

    def scorer(model, step: int) -> dict:
        t0 = time.perf_counter()
        rec: dict = {}
        for w in guidances:
            own = score_set(sample_items(model, cfg, test_items, guidance=w), test_items)
            key = "" if w == 1 else f"g{w:g}_"
            rec.update({f"{key}{k}": (round(v, 4) if isinstance(v, float) else v) for k, v in own.items()
                        if k != "per_category"})
            rec[f"{key}per_category"] = own["per_category"]
            sw = score_set(sample_items(model, cfg, swapped, guidance=w), test_items)
            rec[f"{key}swapped_cd"] = round(sw["cd"], 2)
        if cfg.train.image_drop > 0:
            rec["withheld_cd"] = round(score_set(sample_items(model, cfg, test_items, withhold=True),
                                                 test_items)["cd"], 2)
        first = "" if guidances[0] == 1 else f"g{guidances[0]:g}_"
        # The curve's headline CD / F1 (learn.train_and_score reads "cd" and "f1"): the first guidance scale's.
        rec["cd"], rec["f1"] = rec[f"{first}cd"], rec[f"{first}f1"]
        rec["loss_gap"] = loss_gap(model, cfg, test_items)
        rec["score_s"] = round(time.perf_counter() - t0, 1)
        return rec

    return scorer


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override (repeatable)")
    ap.add_argument("--data", type=Path, default=None, help="a preprocessed RUN/data (default: made with "
                                                            "pdm synth + preprocess under --make-data)")
    ap.add_argument("--make-data", type=Path, default=Path("runs/instance-data"))
    ap.add_argument("--per-category", type=int, default=250, help="objects per category when making data")
    ap.add_argument("--train-per-category", type=int, default=200)
    ap.add_argument("--test-per-category", type=int, default=20)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--eval-at", default="", help="comma-separated steps (default: the last)")
    ap.add_argument("--sampler", default="ddim:50:1", help="SAMPLER:STEPS[:ETA] of the scoring (learn.py)")
    ap.add_argument("--guidance", default="1", help="comma-separated image guidance scales to score")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="tiny preset, 8 objects per category, 20 steps")
    args = ap.parse_args(argv)

    import torch

    from pdmcli.config import resolve_config
    from pdmcli.data.dataset import PointCloudDataset

    if args.quick:
        args.preset, args.per_category, args.steps = "tiny", 8, min(args.steps, 20)
        args.train_per_category, args.test_per_category = 6, 2
        args.make_data = args.make_data.parent / (args.make_data.name + "-quick")
        args.sampler = "ddim:5:1"
    torch.set_num_threads(args.threads)
    cfg = sampler_variant(resolve_config([args.preset], list(args.overrides)), args.sampler)
    data = args.data or make_data(args.make_data, args.preset, args.per_category)
    train = PointCloudDataset(data, "train", "100pct", cache=True)
    test = PointCloudDataset(data, "test", "100pct", cache=True)
    train_items = [train[i] for i in first_per_category(train, args.train_per_category)]
    test_items = [test[i] for i in first_per_category(test, args.test_per_category)]
    guidances = [float(w) for w in args.guidance.split(",") if w]
    eval_at = sorted({int(s) for s in args.eval_at.split(",") if s}) or [args.steps]
    print(f"# instance ladder, preset {args.preset} {' '.join(args.overrides)} | {len(train_items)} train / "
          f"{len(test_items)} test objects | sampler {args.sampler} | {describe()}", flush=True)
    res = train_and_score(cfg, train_items, test_items, steps=args.steps, eval_at=eval_at, samples_per_item=1,
                          scorer=make_scorer(cfg, test_items, guidances),
                          log=lambda m: print(m, flush=True))
    res.pop("clouds", None)
    record = {"preset": args.preset, "overrides": args.overrides, "train_per_category": args.train_per_category,
              "test_per_category": args.test_per_category, "sampler": args.sampler, **res}
    emit_record(record, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
