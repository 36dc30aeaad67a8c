"""Data pipeline speed: synthetic-dataset generation (and, later, preprocessing).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.data [--quick] [--device cpu]

Each measurement is one function returning a dict of figures; ``main`` prints them with the machine
description. Ratios are against a baseline measured in the same process (workers=1, or the naive twin).
Objects/s include the worker start-up (spawn imports torch in every worker), as a user would see them.
The data pipeline runs on the CPU only; ``--device`` is accepted for a uniform interface (cuda is refused).
``--quick`` (``make bench``): 2 objects per category instead of 4.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def bench_render(repeats: int = 5) -> dict[str, float]:
    """One 137x137 R2N2 view of a ~3k-face mesh: fast rasteriser (2x supersampling and none) vs the naive twin."""
    import numpy as np
    import torch
    import trimesh

    from pdmcli.data.synth.render import rasterize, rasterize_naive, render_mesh
    from pdmcli.data.synth.shapes import make_object
    from pdmcli.geometry.cameras import camera_from_r2n2

    mesh = make_object("chair", np.random.default_rng(0))
    while len(mesh.faces) < 2000:
        v, f = trimesh.remesh.subdivide(mesh.vertices, mesh.faces)
        colours = np.repeat(mesh.visual.face_colors, 4, axis=0)
        mesh = trimesh.Trimesh(v, f, process=False)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=colours)
    cam = camera_from_r2n2(40.0, 27.0, 0.8, image_size=137, dtype=torch.float64)
    out: dict[str, float] = {"faces": float(len(mesh.faces))}
    for ss in (2, 1):
        render_mesh(mesh, cam, supersample=ss)
        t = time.perf_counter()
        for _ in range(repeats):
            render_mesh(mesh, cam, supersample=ss)
        out[f"render_ms_ss{ss}"] = (time.perf_counter() - t) / repeats * 1e3
    R, T, K = (x[0].numpy() for x in (cam.R, cam.T, cam.K))
    c = mesh.vertices @ R.T + T
    screen = np.c_[(c @ K.T)[:, :2] / c[:, 2:], c[:, 2]]
    t = time.perf_counter()
    rasterize(screen, mesh.faces, (137, 137))
    fast = time.perf_counter() - t
    t = time.perf_counter()
    rasterize_naive(screen, mesh.faces, (137, 137))
    naive = time.perf_counter() - t
    out["rasterize_ms"] = fast * 1e3
    out["rasterize_naive_ms"] = naive * 1e3
    out["speedup_vs_naive"] = naive / fast
    return out


def bench_synth(fmt: str, per_category: int, workers: int, views: int = 24) -> dict[str, float]:
    """Objects (R2N2, ``views`` renders each) or photos (Pix3D) per second, written to a temporary folder."""
    from pdmcli.data.synth import synthesize

    categories = ("chair", "airplane", "car") if fmt == "r2n2" else ("chair", "sofa", "table")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        report = synthesize(Path(tmp) / "out", fmt=fmt, categories=categories, per_category=per_category,
                            seed=0, views=views, workers=workers)
        seconds = time.perf_counter() - t
    return {"objects": float(report.objects), "seconds": seconds, "objects_per_s": report.objects / seconds}


def bench_preprocess(fmt: str, per_category: int, workers_list=(1, 2), views: str = "all") -> dict[int, dict[str, float]]:
    """``pdm preprocess`` samples/s (R2N2: every view of each object; Pix3D: one sample per photo) for each worker
    count, on a synthetic dataset generated once beforehand (its generation is not timed)."""
    from pdmcli.data.config import DataConfig
    from pdmcli.data.preprocess import preprocess
    from pdmcli.data.synth import synthesize

    categories = ("chair", "airplane", "car") if fmt == "r2n2" else ("chair", "sofa", "table")
    out: dict[int, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "src"
        synthesize(root, fmt=fmt, categories=categories, per_category=per_category, seed=0, views=24, workers=2)
        for workers in workers_list:
            t = time.perf_counter()
            rep = preprocess(fmt, root, Path(tmp) / f"data{workers}", cfg=DataConfig(views=views, workers=workers))
            seconds = time.perf_counter() - t
            out[workers] = {"samples": float(rep.total), "seconds": seconds, "samples_per_s": rep.total / seconds,
                            "objects": float(sum(n for c in rep.objects.values() for n in c.values()))}
    return out


def main() -> None:
    from bench._machine import add_common_args, describe

    args = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args()
    if args.device != "cpu":
        raise SystemExit("bench/data.py measures the CPU data pipeline; use --device cpu")
    n = 2 if args.quick else 4
    print(describe("cpu"))
    r = bench_render()
    print(f"render 137x137, {int(r['faces'])} faces: {r['render_ms_ss2']:.1f} ms (2x supersampling), "
          f"{r['render_ms_ss1']:.1f} ms (none); rasterize {r['rasterize_ms']:.1f} ms vs naive "
          f"{r['rasterize_naive_ms']:.0f} ms ({r['speedup_vs_naive']:.0f}x)")
    for fmt, unit in (("r2n2", "objects (24 views)"), ("pix3d", "photos")):
        base = None
        for workers in (1, 2):
            s = bench_synth(fmt, n, workers)
            base = base or s["objects_per_s"]
            print(f"synth {fmt} workers={workers}: {s['objects_per_s']:.2f} {unit}/s "
                  f"({int(s['objects'])} in {s['seconds']:.1f} s; x{s['objects_per_s'] / base:.2f} vs workers=1)")
    for fmt, per_cat in (("r2n2", n), ("pix3d", 2 * n)):
        res = bench_preprocess(fmt, per_cat)
        base = res[1]["samples_per_s"]
        for workers, r in res.items():
            print(f"preprocess {fmt} workers={workers}: {r['samples_per_s']:.1f} samples/s ({int(r['samples'])} "
                  f"samples of {int(r['objects'])} ids in {r['seconds']:.2f} s; x{r['samples_per_s'] / base:.2f} "
                  "vs workers=1)")


if __name__ == "__main__":
    main()
