"""A run to draw, made without a model: ``RUN/data`` (box chairs, ellipsoid cars, each with a splatted image),
``RUN/10pct/samples/default`` (the ground truth plus noise) and torn-ended training ``metrics.jsonl`` files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pdmcli.viz.splat import splat


def _cloud(category: str, rng: np.random.Generator, n: int = 2048) -> np.ndarray:
    if category == "chair":  # a box surface
        p = rng.uniform(-1, 1, size=(n, 3))
        ax = rng.integers(0, 3, size=n)
        p[np.arange(n), ax] = np.sign(p[np.arange(n), ax])
        return (p * np.array([0.6, 1.0, 0.6])).astype(np.float32)
    v = rng.normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True) * np.array([1.2, 0.5, 0.7])).astype(np.float32)


def make_run(root: Path, n_test: int = 3) -> Path:
    """A tiny run: RUN/data, RUN/10pct/samples (GT + noise), training metrics.jsonl for the recon model and
    prior of 10pct."""
    from pdmcli.geometry.pointcloud import write_ply

    rng = np.random.default_rng(0)
    run = root / "run"
    (run / "data" / "objects").mkdir(parents=True)
    objs, samples = [], []
    for cat in ("car", "chair"):
        for split, count in (("train", 3), ("test", n_test)):
            for i in range(count):
                uid = f"{cat}/<{split}> {i}" if (cat, split, i) == ("chair", "test", 0) else f"{cat}_{split}_{i}"
                pts = _cloud(cat, rng)
                image = splat(pts, azimuth=40, elevation=25, image_size=224, point_radius=2).image
                fname = f"objects/{cat}_{split}_{i}.npz"
                np.savez(run / "data" / fname, points=pts, image=image)
                objs.append({"uid": uid, "category": cat, "split": split, "order": i, "file": fname})
                if split == "test":
                    write_ply(run / "10pct" / "samples" / "default" / f"{cat}_{split}_{i}.ply",
                              pts + rng.normal(scale=0.03, size=pts.shape).astype(np.float32))
                    samples.append({"uid": uid, "category": cat, "file": f"{cat}_{split}_{i}.ply", "seed": i,
                                    "sampler": "ddim", "steps": 50, "nfe": 50, "seconds": 0.5})
    (run / "data" / "index.json").write_text(json.dumps({"dataset": "synth", "objects": objs}))
    (run / "10pct" / "samples" / "default" / "index.json").write_text(json.dumps({"objects": samples}))
    for sub in ("10pct/recon", "10pct/prior"):
        (run / sub).mkdir(parents=True, exist_ok=True)
        lines = [json.dumps({"step": s, "loss": 1.0 / (1 + s / 10) + 0.01 * rng.random(), "lr": 1e-3 * min(1, s / 20),
                             **({"val_loss": 1.0 / (1 + s / 10)} if s % 25 == 0 else {})}) for s in range(0, 200, 5)]
        (run / sub / "metrics.jsonl").write_text("\n".join(lines) + "\n{\"step\": 20")  # torn last line
    return run
