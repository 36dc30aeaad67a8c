"""Two of the reference's data conventions measured on a preprocessed data folder (docs/fidelity.md):

    .venv/bin/python -m bench.experiments.fidelity --data RUN/data          # e.g. the demo's: runs/demo/run/data

1. The R2N2 camera: pixels between the projections of each test object's normalised ground truth through the
   reference's camera and through pdm's exact one.
2. A training subset's statistics: the reference normalises a subset (``subset_ratio``) by the subset's own mean
   and std, pdm by the whole training split's; how far apart the two are, per category, for ``--subset``.

The reference (BDM / PC^2's ``build_camera_from_R2N2``) folds the normalisation p_n = (p - m) / s into the
camera as R' = R s and T' = R m / s + T (in pdm's column convention); the exact fold (pdm,
:meth:`pdmcli.geometry.cameras.Camera.fold_normalization`) is T' = R m + T. The two agree for m = 0 and differ
by R m (1 / s - 1) in the translation otherwise. pdm stores the exact camera (R', T') and (m, s) per record, from
which the reference's translation is T' + R m (1 / s - 1) with R = R' / s.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def reference_translation(R: "torch.Tensor", T: "torch.Tensor", mean: "torch.Tensor", scale: float):
    """The reference's translation for the camera whose exact fold is (R, T): (3, 3), (3,), mean (3,) -> (3,)."""
    return T + (R / scale) @ mean * (1.0 / scale - 1.0)


def offsets(data_dir: Path, split: str = "test") -> dict[str, list[float]]:
    """{category: [mean pixel distance between the two projections of each object's points]}."""
    import numpy as np
    import torch

    from pdmcli.data.records import read_record
    from pdmcli.geometry.cameras import Camera
    from pdmcli.rundir import DataDir

    dd = DataDir(Path(data_dir))
    index = json.loads(dd.index_path.read_text(encoding="utf-8"))
    out: dict[str, list[float]] = defaultdict(list)
    for entry in index["objects"]:
        if entry["split"] != split:
            continue
        z = read_record(dd.entry_path(entry), ("points", "R", "T", "K", "image", "norm_mean", "norm_scale"))
        R, T, K = (torch.as_tensor(np.asarray(z[k]), dtype=torch.float64) for k in ("R", "T", "K"))
        size = tuple(np.asarray(z["image"]).shape[:2])
        mean = torch.as_tensor(np.asarray(z["norm_mean"]), dtype=torch.float64).reshape(3)
        ref_T = reference_translation(R, T, mean, float(z["norm_scale"]))
        pts = torch.as_tensor(np.asarray(z["points"]), dtype=torch.float64)[None]
        exact = Camera(R[None], T[None], K[None], size).project(pts).uv
        ref = Camera(R[None], ref_T[None], K[None], size).project(pts).uv
        out[entry["category"]].append(float((exact - ref).norm(dim=-1).mean()))
    return dict(out)


def subset_statistics(data_dir: Path, subset: str) -> dict[str, dict[str, float]]:
    """{category: {"objects", "subset_objects", "std_ratio", "mean_shift"}}: the subset's std over the split's,
    and the largest component of (subset mean - split mean) / split std, over the records' points in the
    dataset's units (``norm_scale * p + norm_mean``; 4096 points per object, the reference uses all 15k)."""
    import numpy as np

    from pdmcli.data.dataset import PointCloudDataset
    from pdmcli.data.records import read_record
    from pdmcli.rundir import DataDir

    def clouds(ds, category):
        out = []
        for row in ds.rows:
            if row["category"] == category:
                z = read_record(DataDir(Path(data_dir)).entry_path(row), ("points", "norm_mean", "norm_scale"))
                out.append(np.asarray(z["points"], np.float64) * float(z["norm_scale"]) + np.asarray(z["norm_mean"]))
        return out

    split = PointCloudDataset(Path(data_dir), "train", "100pct")
    part = PointCloudDataset(Path(data_dir), "train", subset)
    res = {}
    for cat in split.categories:
        a, b = np.concatenate(clouds(split, cat)), clouds(part, cat)
        bb = np.concatenate(b)
        s = a.reshape(-1).std(ddof=1)
        res[cat] = {"objects": len(clouds(split, cat)), "subset_objects": len(b),
                    "std_ratio": float(bb.reshape(-1).std(ddof=1) / s),
                    "mean_shift": float(np.abs((bb.mean(0) - a.mean(0)) / s).max())}
    return res


def main() -> None:
    from bench._machine import describe

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="a preprocessed data folder (RUN/data)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--subset", default="10pct", help="the training subset whose statistics are compared")
    args = ap.parse_args()
    print(describe("cpu"))
    print("\nReference camera fold vs exact (test objects):\n")
    print("| category | objects | mean offset (px) | largest (px) |\n|:--|--:|--:|--:|")
    for cat, vals in sorted(offsets(args.data, args.split).items()):
        print(f"| {cat} | {len(vals)} | {sum(vals) / len(vals):.1f} | {max(vals):.1f} |")
    print(f"\n{args.subset} subset statistics vs the training split's:\n")
    print("| category | split objects | subset objects | std ratio | largest mean shift (split stds) |")
    print("|:--|--:|--:|--:|--:|")
    for cat, r in sorted(subset_statistics(args.data, args.subset).items()):
        print(f"| {cat} | {r['objects']} | {r['subset_objects']} | {r['std_ratio']:.3f} | {r['mean_shift']:.3f} |")


if __name__ == "__main__":
    main()
