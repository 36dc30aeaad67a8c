"""A run to evaluate, made without a model: ``RUN/data`` (boxes for chairs, spheres for cars) and
``RUN/10pct/samples/default`` (the ground truth plus noise), for the evaluation tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _shape(category: str, rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Points of a box (chair) or a sphere (car) with a random size, so categories differ."""
    if category == "chair":
        p = rng.uniform(-1, 1, size=(n, 3))
        axis = rng.integers(0, 3, size=n)
        p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
        return (p * rng.uniform(0.5, 1.0, size=3)).astype(np.float32)
    v = rng.normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0.6, 1.0)).astype(np.float32)


def samples_of(run: Path, split: str = "10pct", name: str = "default") -> Path:
    """The folder of the sample set :func:`make_run` writes (``RUN/<split>/samples/<name>``)."""
    return run / split / "samples" / name


def make_run(root: Path, *, n_test: int = 3, n_train: int = 4, noise: float = 0.02, seed: int = 0) -> Path:
    """RUN/data (index.json, objects/*.npz) and the sample set ``default`` of RUN/10pct (:func:`samples_of`:
    *.ply, index.json): samples are the ground truth plus Gaussian noise."""
    from pdmcli.geometry.pointcloud import write_ply

    rng = np.random.default_rng(seed)
    run = root / "run"
    (run / "data" / "objects").mkdir(parents=True)
    objs, samples = [], []
    for cat in ("car", "chair"):
        for split, count in (("train", n_train), ("test", n_test)):
            for i in range(count):
                uid = f"{cat}_{split}_{i}"
                pts = _shape(cat, rng)
                np.savez(run / "data" / "objects" / f"{uid}.npz", points=pts,
                         image=np.full((224, 224, 3), 200, np.uint8), category=np.array(cat))
                objs.append({"uid": uid, "category": cat, "split": split, "order": i,
                             "file": f"objects/{uid}.npz"})
                if split == "test":
                    write_ply(samples_of(run) / f"{uid}.ply",
                              pts + rng.normal(scale=noise, size=pts.shape).astype(np.float32))
                    samples.append({"uid": uid, "category": cat, "seed": i, "sampler": "ddim", "steps": 50,
                                    "nfe": 50, "seconds": 0.5 + i})
    (run / "data" / "index.json").write_text(json.dumps({"dataset": "synth", "categories": ["car", "chair"],
                                                          "objects": objs}))
    (samples_of(run) / "index.json").write_text(json.dumps({"objects": samples}))
    return run


def invoke_eval(args: list[str]) -> None:
    """Run ``pdm eval ARGS``: the eval stage's command line (without needing the entry point to be installed)."""
    import typer

    from pdmcli.console import UI
    from pdmcli.stages.eval import STAGE

    app = typer.Typer()
    app.command(STAGE.name)(STAGE.cli)
    app.command("_unused")(lambda: None)  # two commands keep the sub-command name in argv
    typer.main.get_command(app).main(args=[STAGE.name, *args], prog_name="pdm", obj=UI(quiet=True),
                                     standalone_mode=False)
