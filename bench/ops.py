"""Speed of the point-cloud ops at realistic sizes, against their naive twins and scipy / open3d.

Run: ``.venv/bin/python -m bench.ops [--device cpu|cuda] [--quick]``. Sizes: B=16 clouds of N=4096 points,
S=128 FPS centres, k=32 neighbours (docs/design.md §3); evaluation of 1000 pairs of 4096-point clouds (timed on a
subset and extrapolated, stated in the output); projection of B=16 x 4096 points at 224 px. Naive twins are
timed on smaller sizes (stated) since they are Python loops.
"""

from __future__ import annotations

import argparse
import time

import torch  # noqa: E402

from bench._machine import add_common_args, describe, resolve, sync

from pdmcli.geometry.cameras import Camera, camera_from_r2n2  # noqa: E402
from pdmcli.geometry.projection import project_features, project_features_naive  # noqa: E402
from pdmcli.ops import (chamfer_and_f_score, farthest_point_sample, farthest_point_sample_naive,  # noqa: E402
                        gather_points, group, knn, knn_naive, nn_sqdist_naive, three_nn_interpolate,
                        three_nn_interpolate_naive)


DEVICE = torch.device("cpu")  # set once by main() from --device; the timers synchronise on it


def timeit(fn, repeat: int = 5, warmup: int = 1) -> float:
    """Median seconds of ``repeat`` calls after ``warmup`` calls (GPU work included on CUDA)."""
    for _ in range(warmup):
        fn()
    sync(DEVICE)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        sync(DEVICE)
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def row(name: str, seconds: float, note: str = "") -> None:
    print(f"  {name:<58s} {seconds * 1e3:10.2f} ms  {note}")


def main() -> None:
    global DEVICE
    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    args = ap.parse_args()
    DEVICE = dev = resolve(args.device)
    rep = 3 if args.quick else 5
    g = torch.Generator().manual_seed(0)
    B, N, S, K = 16, 4096, 128, 32
    pts_cpu = torch.randn(B, N, 3, generator=g) * 0.3
    pts = pts_cpu.to(dev)
    print(describe(args.device))
    print("the open3d / scipy baselines, the naive twins and the metrics run on the CPU whatever --device is")

    # ------------------------------------------------------------------ FPS
    print(f"\nFPS {N} -> {S}, B={B}")
    t_fps = timeit(lambda: farthest_point_sample(pts, S), rep)
    row("farthest_point_sample (torch, batched)", t_fps)
    small = pts_cpu[:2, :512]
    t_naive = timeit(lambda: farthest_point_sample_naive(small, 32), 1, 0)
    t_fast_small = timeit(lambda: farthest_point_sample(small, 32), rep)
    row("naive twin at B=2, N=512, k=32", t_naive, f"fast/naive speed-up {t_naive / t_fast_small:.0f}x")
    try:
        import numpy as np
        import open3d as o3d

        clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.double().numpy())) for p in pts_cpu]

        def o3d_fps():
            for c in clouds:
                c.farthest_point_down_sample(S)

        t_o3d = timeit(o3d_fps, rep)
        row(f"open3d {o3d.__version__} farthest_point_down_sample, per cloud x{B}", t_o3d,
            f"torch/open3d = {t_fps / t_o3d:.2f} (target <= 2)")
        # Same result? open3d starts at point 0 as well.
        # open3d also starts at point 0 but returns the points in index order: compare as sets.
        theirs = {tuple(p) for p in np.asarray(clouds[0].farthest_point_down_sample(S).points).tolist()}
        ours = {tuple(p) for p in pts_cpu[0, farthest_point_sample(pts_cpu[:1], S)[0]].double().numpy().tolist()}
        print(f"  open3d picks the same set of points as ours on cloud 0: {theirs == ours}")
    except ImportError as err:  # open3d needs libusb etc.; the bench goes on without it
        print(f"  open3d unavailable ({err}); no open3d baseline")

    # ------------------------------------------------------------------ KNN / grouping
    print(f"\nKNN {S} centres x {N} points, k={K}, B={B}")
    centers = gather_points(pts, farthest_point_sample(pts, S))
    centers_cpu = centers.cpu()
    t_knn = timeit(lambda: knn(centers, pts, K), rep)
    row("knn exact (xyz)", t_knn)
    t_knn_mm = timeit(lambda: knn(centers, pts, K, exact=False), rep)
    row("knn expanded formula (matrix product)", t_knn_mm)
    feats = torch.randn(B, N, 8, generator=g).to(dev)
    row("group (knn + gather xyz and 8 features)", timeit(lambda: group(pts, feats, centers, K), rep))
    qs, ps = centers_cpu[:1, :16], pts_cpu[:1, :1024]
    t_kn = timeit(lambda: knn_naive(qs, ps, K), 1, 0)
    t_kf = timeit(lambda: knn(qs, ps, K), rep)
    row("naive twin at B=1, 16 x 1024", t_kn, f"fast/naive speed-up {t_kn / t_kf:.0f}x")
    from scipy.spatial import cKDTree
    t_sp = timeit(lambda: [cKDTree(p.numpy()).query(c.numpy(), k=K) for p, c in zip(pts_cpu, centers_cpu)], rep)
    row("scipy cKDTree build + query, per cloud x16", t_sp, f"torch/scipy = {t_knn / t_sp:.2f}")
    tok = torch.randn(B, S, 384, generator=g).to(dev)
    row("knn over tokens (B=16, 128 x 128, C=384, k=16)", timeit(lambda: knn(tok, tok, 16), rep))

    # ------------------------------------------------------------------ interpolation
    print(f"\nthree_nn_interpolate {S} -> {N} points, C=384, B={B}")
    tf = torch.randn(B, S, 384, generator=g).to(dev)
    t_int = timeit(lambda: three_nn_interpolate(pts, centers, tf), rep)
    row("three_nn_interpolate", t_int)
    t_in = timeit(lambda: three_nn_interpolate_naive(pts_cpu[:1, :64], centers_cpu[:1], tf[:1].cpu()), 1, 0)
    t_if = timeit(lambda: three_nn_interpolate(pts_cpu[:1, :64], centers_cpu[:1], tf[:1].cpu()), rep)
    row("naive twin at B=1, 64 targets", t_in, f"fast/naive speed-up {t_in / t_if:.0f}x")

    # ------------------------------------------------------------------ metrics
    pairs = 50 if args.quick else 200
    print(f"\nchamfer + F-score, pairs of {N}-point clouds (timed on {pairs} pairs, extrapolated to 1000)")
    pred = torch.randn(pairs, N, 3, generator=g) * 0.3
    gt = torch.randn(pairs, N, 3, generator=g) * 0.3
    t = time.perf_counter()
    for i in range(pairs):
        chamfer_and_f_score(pred[i:i + 1], gt[i:i + 1], backend="kdtree", center=True)
    t_kd = (time.perf_counter() - t) / pairs * 1000
    row("kdtree backend (scipy cKDTree, 1 worker), 1000 pairs", t_kd, "(target <= 10 s)")
    t = time.perf_counter()
    nt = min(pairs, 10)
    for i in range(nt):
        chamfer_and_f_score(pred[i:i + 1], gt[i:i + 1], backend="torch", center=True)
    row(f"torch backend on CPU, 1000 pairs (timed on {nt})", (time.perf_counter() - t) / nt * 1000)
    t_nv = timeit(lambda: nn_sqdist_naive(pred[:1, :256], gt[:1, :256]), 1, 0)
    t_nf = timeit(lambda: chamfer_and_f_score(pred[:1, :256], gt[:1, :256]), rep)
    row("naive twin at 256 x 256 points", t_nv, f"torch/naive speed-up {t_nv / t_nf:.0f}x")

    # ------------------------------------------------------------------ projection
    print(f"\nvisible-point projection, B={B} x {N} points at 224 px")
    cams = Camera.stack([camera_from_r2n2(22.5 * i, 25.0, 0.8, image_size=224) for i in range(B)]).to(dev)
    for C in (3, 32, 384):
        if C == 384 and args.quick:
            continue
        fmap = torch.rand(B, C, 224, 224, generator=g).to(dev)
        t_p = timeit(lambda: project_features(pts, cams, fmap), rep)
        vis = project_features(pts, cams, fmap).visible.float().mean()
        note = "(target <= 30 ms)" if C <= 32 else "(feature map alone is 1.2 GB: memory bound)"
        row(f"project_features, C={C} bilinear (visible {vis:.0%})", t_p, note)
        if C == 32:
            row("project_features, C=32 nearest", timeit(lambda: project_features(pts, cams, fmap,
                                                                                  mode="nearest"), rep))
        del fmap
    c2 = cams[:1].to("cpu")
    f2 = torch.rand(1, 3, 224, 224, generator=g)
    t_pn = timeit(lambda: project_features_naive(pts_cpu[:1, :512], c2, f2), 1, 0)
    t_pf = timeit(lambda: project_features(pts_cpu[:1, :512], c2, f2), rep)
    row("naive twin at B=1, 512 points, C=3", t_pn, f"fast/naive speed-up {t_pn / t_pf:.0f}x")


if __name__ == "__main__":
    main()
