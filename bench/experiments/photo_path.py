"""The user's path against the evaluation's, on the demo: does ``pdm reconstruct`` of a test render give what
``pdm sample`` gives for that object, and what does not knowing its category cost?

    .venv/bin/python -m bench.experiments.photo_path [--demo runs/demo] [--split 100pct] [--every 2]

Needs the demo's output folder (``make demo``). For every ``--every``-th test object of the split it scores
(CD x1000, the eval's convention, against the object's ground truth): the demo's own sample set for it; the
render given to the Reconstructor as ``pdm reconstruct RENDER --run DEMO`` does (recognised as the run's
object: its category, normalisation, prior and sample seed); and the same render as a photo like any other
(not recognised; its R2N2 row as camera, seed 0), once with its category (its normalisation, the prior fused)
and once without (the typical normalisation, no prior). Printed: one row per arm, CD per category and the class
mean. The figures are in docs/results.md (the user's path).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, default=Path("runs/demo"), help="pdm demo's --out folder")
    ap.add_argument("--split", default="100pct")
    ap.add_argument("--every", type=int, default=2, help="every K-th test object")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from pdmcli.data.dataset import PointCloudDataset
    from pdmcli.eval.metrics import score_clouds
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.inference.reconstructor import Reconstructor
    from pdmcli.rundir import RunDir, demo_run

    torch.set_num_threads(1)
    run = demo_run(args.demo) or args.demo
    test = PointCloudDataset(run / "data", "test")
    rec = Reconstructor.from_run(run, args.split)
    renders = rec.renders
    sets = [json.loads(p.read_text()) | {"dir": p.parent}
            for p in sorted(RunDir(run).path.glob(f"{args.split}/samples/*/index.json"))]
    own = next(s for s in sets if (s.get("settings") or {}).get("condition", "image") == "image")
    root = Path(json.loads((run / "data" / "datacard.json").read_text())["root"])
    arms = ("the demo's sample set", "pdm reconstruct RENDER (recognised)", "photo with --category",
            "photo without a category")
    cds: dict[str, dict[str, list[float]]] = {a: {} for a in arms}
    for i, row in enumerate(test.rows):
        if i % args.every:
            continue
        gt, cat = test[i]["points"].numpy(), row["category"]
        _, synset, obj, view = row["source_id"].split("/")
        render = root / "ShapeNetRendering" / synset / obj / "rendering" / f"{view}.png"
        rec.renders = renders
        clouds = [read_cloud(Path(own["dir"]) / f"{row['uid']}.ply"), rec.reconstruct(render).points.numpy()]
        rec.renders = None                      # the same pixels as a photo like any other
        clouds += [rec.reconstruct(render, category=cat).points.numpy(), rec.reconstruct(render).points.numpy()]
        for arm, cloud in zip(arms, clouds):
            cds[arm].setdefault(cat, []).append(score_clouds(cloud, gt).cd)
    out = {}
    cats = sorted(next(iter(cds.values())))
    print(f"{args.split}, every {args.every}th test object ({sum(len(v) for v in cds[arms[0]].values())}), CD x1000")
    print(f"{'':40s}" + "".join(f"{c:>10s}" for c in cats) + f"{'class mean':>12s}")
    for arm in arms:
        per = {c: float(np.mean(cds[arm][c])) for c in cats}
        out[arm] = {**per, "class_mean": float(np.mean(list(per.values())))}
        print(f"{arm:40s}" + "".join(f"{per[c]:10.2f}" for c in cats) + f"{out[arm]['class_mean']:12.2f}")
    return out


if __name__ == "__main__":
    main()
