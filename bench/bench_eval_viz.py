"""Speed of the eval metrics and the splatter, against their naive twins, measured in this process.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_eval_viz [--points 4096] [--repeat 3] [--quick]

Prints the machine, then per-object scoring time of a 4096-vs-4096 pair (k-d tree and torch backends vs the
brute-force numpy twin) and the time to splat one 4096-point cloud into a 192 px image (vectorised vs the
per-point loop), with ratios. Scoring and splatting are CPU code (``--device`` accepts cpu only);
``--quick`` takes 1 repeat.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    from bench._machine import add_common_args, describe

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if args.device != "cpu":
        raise SystemExit("bench/bench_eval_viz.py measures CPU code; use --device cpu")
    if args.quick:
        args.repeat = 1

    from pdmcli.eval.metrics import score_clouds, score_clouds_naive
    from pdmcli.viz.splat import splat, splat_naive

    print(describe("cpu"))
    rng = np.random.default_rng(0)
    n = args.points
    pred, gt = rng.normal(size=(n, 3)) * 0.4, rng.normal(size=(n, 3)) * 0.4

    naive = best_of(lambda: score_clouds_naive(pred, gt), args.repeat)
    kd = best_of(lambda: score_clouds(pred, gt, backend="kdtree"), args.repeat)
    tt = best_of(lambda: score_clouds(pred, gt, backend="torch"), args.repeat)
    print(f"score one pair {n} vs {n} points: naive numpy {naive * 1e3:8.1f} ms | kdtree {kd * 1e3:7.1f} ms "
          f"({naive / kd:5.1f}x) | torch {tt * 1e3:7.1f} ms ({naive / tt:5.1f}x)")
    a, b = score_clouds(pred, gt, backend="kdtree"), score_clouds_naive(pred, gt)
    print(f"  agreement: CD {a.cd:.6f} vs {b.cd:.6f}, F1 {a.f1:.6f} vs {b.f1:.6f}")

    kw = dict(azimuth=30.0, elevation=20.0, image_size=192, extent=1.5, point_radius=1)
    fast = best_of(lambda: splat(pred, **kw), args.repeat)
    slow = best_of(lambda: splat_naive(pred, **kw), 1)
    print(f"splat {n} points into 192x192, radius 1: loop {slow * 1e3:8.1f} ms | vectorised {fast * 1e3:6.2f} ms "
          f"({slow / fast:5.1f}x)")


if __name__ == "__main__":
    main()
