"""Meshing settings on the demo's reconstructed clouds: which keep the thin parts (chair legs, slats)?

    .venv/bin/python -m bench.experiments.meshing [--demo runs/demo] [--split 100pct] [--categories chair] [--quick]

``--quick``: the first 2 objects only (tests/test_demo_weights.py runs it on the shipped demo).

Needs the demo's output folder (``make demo``). Each test object's cloud of the demo's sample set (the shipped
weights' reconstruction, 512 points, ``RUN/<split>/samples/<set>/``) is meshed with every setting below; each
mesh's surface is sampled with as many points as the ground truth (seeded per object) and scored against the
object's ground-truth cloud exactly as ``pdm eval`` scores clouds (CD x1000 after centring, F1 at 0.01). The
cloud's own score is the reference row: a mesh can only add error where it invents surface (Poisson's caps and
bridges) or lose it where it leaves the cloud's points uncovered. Also printed: vertices, watertight share,
seconds. The figures and the choice of defaults are in docs/meshing.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


#: (label, method, options) of every setting tried; h = the cloud's mean nearest-neighbour spacing.
SETTINGS = [
    ("poisson (depth auto, trim 6 h)", "poisson", {}),
    ("poisson trim 3 h", "poisson", {"trim": 3.0}),
    ("poisson trim 2 h", "poisson", {"trim": 2.0}),
    ("poisson depth +1, trim 3 h", "poisson", {"trim": 3.0, "depth_delta": 1}),
    ("poisson density q 0.1", "poisson", {"density_quantile": 0.1}),
    ("ball-pivoting 1.5, 3, 6 h", "ball-pivoting", {}),
    ("ball-pivoting 1, 2, 4 h", "ball-pivoting", {"radii_h": (1.0, 2.0, 4.0)}),
    ("ball-pivoting 2, 4, 8 h", "ball-pivoting", {"radii_h": (2.0, 4.0, 8.0)}),
    ("ball-pivoting 3, 6, 12 h", "ball-pivoting", {"radii_h": (3.0, 6.0, 12.0)}),
    ("alpha default (2 h, fallback)", "alpha", {}),
    ("alpha watertight (old default)", "alpha", {"watertight": True}),
    ("alpha 1.5 h", "alpha", {"alpha_h": 1.5}),
    ("alpha 2 h", "alpha", {"alpha_h": 2.0}),
    ("alpha 2.5 h", "alpha", {"alpha_h": 2.5}),
    ("alpha 3 h", "alpha", {"alpha_h": 3.0}),
    ("alpha 4 h", "alpha", {"alpha_h": 4.0}),
    ("alpha 6 h", "alpha", {"alpha_h": 6.0}),
]


def mesh_with(points, method: str, opts: dict):
    """mesh_from_cloud with the options of one setting (spacing-relative ones turned absolute)."""
    from pdmcli.geometry.meshing import mean_spacing, mesh_from_cloud, poisson_depth

    h = mean_spacing(points)
    kw = {k: v for k, v in opts.items() if k in ("trim", "density_quantile")}
    if "depth_delta" in opts:
        kw["depth"] = min(12, poisson_depth(points, h) + opts["depth_delta"])
    if "radii_h" in opts:
        kw["radii"] = [f * h for f in opts["radii_h"]]
    if "alpha_h" in opts:
        kw["alpha"] = opts["alpha_h"] * h
    if opts.get("watertight"):
        kw["alpha"] = "watertight"
    return mesh_from_cloud(points, method, **kw)


def main(argv: list[str] | None = None) -> dict:
    """Print the table; return ``{"set": the sample set, "objects": {uid: (cloud CD, cloud F1)}, "settings":
    {label: {cd, f1, vertices, watertight, seconds, failed}}}`` (means over the objects each setting meshed)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, default=Path("runs/demo"), help="pdm demo's --out folder")
    ap.add_argument("--split", default="100pct")
    ap.add_argument("--categories", default="chair", help="comma-separated, or 'all'")
    ap.add_argument("--quick", action="store_true", help="the first 2 objects only")
    args = ap.parse_args(argv)

    import numpy as np

    from bench._machine import describe
    from pdmcli.data.records import read_record
    from pdmcli.errors import DataError
    from pdmcli.eval.metrics import score_clouds
    from pdmcli.geometry.meshing import sample_mesh_surface
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.rundir import RunDir
    from pdmcli.samplesets.index import read_sample_index

    print(describe())
    rd = RunDir(args.demo / "run")
    name = rd.newest_sample_set(args.split)
    if name is None:
        raise SystemExit(f"{rd.path}: no samples of {args.split}; run `make demo` first")
    index = read_sample_index(rd.sample_index_path(args.split, name), fix="rerun make demo")
    data = {o["uid"]: o for o in json.loads(rd.data.index_path.read_text())["objects"]}
    wanted = None if args.categories == "all" else set(args.categories.split(","))
    rows = [r for r in index.rows if wanted is None or r.category in wanted]
    if args.quick:
        rows = rows[:2]
    scores: dict[str, list] = {label: [] for label, _, _ in SETTINGS}
    cloud_scores = []
    by_object = {}
    for k, row in enumerate(rows):
        uid = row.uid
        pred = read_cloud(index.cloud_path(row)).astype(np.float64)
        gt = read_record(rd.data.entry_path(data[uid]), ("points",))["points"]
        c = score_clouds(pred, gt)
        cloud_scores.append((c.cd, c.f1))
        by_object[uid] = (c.cd, c.f1)
        for label, method, opts in SETTINGS:
            t0 = time.perf_counter()
            try:
                m = mesh_with(pred, method, opts)
            except DataError as err:
                scores[label].append((np.nan, np.nan, 0, False, time.perf_counter() - t0, str(err)))
                continue
            dt = time.perf_counter() - t0
            surf = sample_mesh_surface(m, len(gt), seed=k)
            s = score_clouds(surf, gt)
            scores[label].append((s.cd, s.f1, len(m.vertices), m.watertight, dt, None))
    print(f"\n{len(rows)} test objects ({args.categories}) of {rd.path} {args.split}, set {name}: CD x1000 / F1 of "
          "each mesh's surface samples vs the ground truth (the eval's convention)")
    head = f"{'setting':<32} {'CD':>7} {'F1':>6} {'verts':>6} {'tight':>6} {'s':>5} {'failed':>6}"
    print(head)
    cd, f1 = np.mean([c for c, _ in cloud_scores]), np.mean([f for _, f in cloud_scores])
    print(f"{'the cloud itself (512 points)':<32} {cd:>7.1f} {f1:>6.3f} {'':>6} {'':>6} {'':>5} {'':>6}")
    table = {}
    for label, _, _ in SETTINGS:
        got = [r for r in scores[label] if r[5] is None]
        failed = len(scores[label]) - len(got)
        if not got:
            print(f"{label:<32} {'-':>7} {'-':>6} {'-':>6} {'-':>6} {'-':>5} {failed:>6}")
            table[label] = {"failed": failed}
            continue
        arr = np.array([r[:5] for r in got], dtype=float)
        print(f"{label:<32} {arr[:, 0].mean():>7.1f} {arr[:, 1].mean():>6.3f} {arr[:, 2].mean():>6.0f} "
              f"{arr[:, 3].mean():>6.2f} {arr[:, 4].mean():>5.2f} {failed:>6}")
        table[label] = dict(zip(("cd", "f1", "vertices", "watertight", "seconds"), arr.mean(0).tolist()),
                            failed=failed)
    return {"set": name, "objects": by_object, "settings": table}


if __name__ == "__main__":
    main()
