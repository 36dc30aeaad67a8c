"""Photos through ``pdm reconstruct`` on the demo: does the background reach the model, and what does the
automatic mask say?

    .venv/bin/python -m bench.experiments.photos [--demo runs/demo] [--split 100pct] [--steps N] [--limit K] [--quick]

Needs the demo's output folder (``make demo`` = ``pdm demo --out runs/demo``). For each test chair of the demo
(the first ``--limit``) the script takes its R2N2 render (137 px RGBA), scales it 3x and places it in a 480 px
square on (a) black, the background of the training renders (alpha dropped: transparent pixels are 0), and
(b) a procedural brick wall (mortar lines, per-brick colour, sensor noise), saved as a JPEG like a photo and as
a PNG (lossless: the object's pixels are exactly those on black, so the cloud must be too). The perfect mask
(the render's alpha > 0) and the render's own R2N2 camera row go with each. Each photo is reconstructed through
the real CLI (``pdm reconstruct PHOTO --run DEMO --mask ... --camera ... --category chair``, seed 0), and once
more on brick without ``--mask`` (the automatic GrabCut mask); each cloud is scored against the object's ground
truth (``RUN/data``, the eval's convention: CD x1000 after centring). Printed: CD per chair and arm, the means,
the warning lines the automatic masks printed, and which of a few made-up scenes the automatic segmentation
flags as doubtful (a close-up, two objects, one from edge to edge, a centred one). The figures are in the
README's reconstruct section. ``--quick``: one chair, 5 sampler steps (tests/test_demo_weights.py runs it on the
shipped demo).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
from pathlib import Path


SCALE = 3
CANVAS = 480
#: The four ways each chair is given to ``pdm reconstruct`` (photo and mask), in the table's order.
ARMS = ("black+mask", "brick png+mask", "brick+mask", "brick+auto")


def brick_wall(rng, width: int, height: int):
    """(H, W, 3) uint8: running-bond bricks (per-brick red-brown colour), grey mortar, texture and noise."""
    import numpy as np

    bh, bw, mortar = 22, 50, 3
    yy, xx = np.mgrid[0:height, 0:width]
    row = yy // bh
    shifted = xx + (row % 2) * (bw // 2)
    col = shifted // bw
    ids = row * 1000 + col
    palette = rng.uniform([0.45, 0.15, 0.08], [0.75, 0.35, 0.22], size=(int(ids.max()) + 1, 3))
    img = palette[ids]
    img = img * (1 + 0.12 * rng.standard_normal((height, width, 1)))
    is_mortar = ((yy % bh) < mortar) | ((shifted % bw) < mortar)
    img[is_mortar] = np.array([0.62, 0.6, 0.56]) + 0.04 * rng.standard_normal((int(is_mortar.sum()), 3))
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


def place(rgba, background):
    """The render scaled SCALE x (nearest neighbour: edges stay as the render has them), composited on
    ``background`` (straight colour x coverage), centred. Returns (rgb (H, W, 3) uint8, mask (H, W) bool)."""
    import numpy as np

    big = np.repeat(np.repeat(rgba, SCALE, axis=0), SCALE, axis=1).astype(np.float64)
    a = big[..., 3:] / 255.0
    out = background.astype(np.float64).copy()
    h, w = big.shape[:2]
    y0, x0 = (out.shape[0] - h) // 2, (out.shape[1] - w) // 2
    region = out[y0:y0 + h, x0:x0 + w]
    out[y0:y0 + h, x0:x0 + w] = big[..., :3] * a + region * (1 - a)
    mask = np.zeros(out.shape[:2], bool)
    mask[y0:y0 + h, x0:x0 + w] = big[..., 3] > 0
    return np.round(out).astype(np.uint8), mask


def main(argv: list[str] | None = None) -> dict:
    """Print the tables; return ``{"rows": [{uid, ARM: CD} per chair], "warnings": [lines the automatic masks
    printed]}``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, default=Path("runs/demo"), help="pdm demo's --out folder")
    ap.add_argument("--split", default="100pct")
    ap.add_argument("--steps", type=int, default=None, help="sampler steps (default: the run's config)")
    ap.add_argument("--limit", type=int, default=6, help="test chairs to use")
    ap.add_argument("--quick", action="store_true", help="one chair, 5 sampler steps (unless given)")
    args = ap.parse_args(argv)
    if args.quick:
        args.limit, args.steps = 1, args.steps or 5

    import numpy as np
    from PIL import Image

    from bench._machine import describe
    from pdmcli.cli import run_cli
    from pdmcli.data.records import read_record
    from pdmcli.eval.metrics import score_clouds
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.rundir import RunDir

    print(describe())
    run = args.demo / "run"
    rd = RunDir(run)
    if not rd.data.index_path.is_file():
        raise SystemExit(f"{run}: no demo run; run `make demo` (pdm demo --out {args.demo}) first")
    index = json.loads(rd.data.index_path.read_text())
    chairs = [o for o in index["objects"] if o["split"] == "test" and o["category"] == "chair"][:args.limit]
    rng = np.random.default_rng(0)
    wall = brick_wall(rng, CANVAS, CANVAS)
    black = np.zeros_like(wall)
    rows, warnings = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for o in chairs:
            sid = o["source_id"]                      # ShapeNetRendering/<synset>/<id>/<view>
            rdir = args.demo / "data" / Path(sid).parent / "rendering"
            view = int(Path(sid).name)
            rgba = np.asarray(Image.open(rdir / f"{view:02d}.png").convert("RGBA"))
            meta = rdir.joinpath("rendering_metadata.txt").read_text().splitlines()[view].split()
            cam = tmp / f"{o['uid']}.json"
            cam.write_text(json.dumps({"azimuth": float(meta[0]), "elevation": float(meta[1]),
                                       "distance_ratio": float(meta[3])}))
            on_black, mask = place(rgba, black)
            on_brick, _ = place(rgba, wall)
            files = {"black": tmp / f"{o['uid']}-black.png", "brick": tmp / f"{o['uid']}-brick.jpg",
                     "brick-png": tmp / f"{o['uid']}-brick.png"}
            Image.fromarray(on_black).save(files["black"])
            Image.fromarray(on_brick).save(files["brick"], quality=92)
            Image.fromarray(np.where(mask[..., None], on_black, on_brick)).save(files["brick-png"])
            mfile = tmp / f"{o['uid']}-mask.png"
            Image.fromarray(mask.astype(np.uint8) * 255).save(mfile)
            gt = read_record(rd.data.entry_path(o), ("points",))["points"]
            row = {"uid": o["uid"]}
            for arm, photo, extra in (("black+mask", files["black"], ["--mask", str(mfile)]),
                                      ("brick png+mask", files["brick-png"], ["--mask", str(mfile)]),
                                      ("brick+mask", files["brick"], ["--mask", str(mfile)]),
                                      ("brick+auto", files["brick"], [])):
                out = tmp / f"{o['uid']}-{arm}.ply"
                argv = ["reconstruct", str(photo), "--run", str(run), "--split", args.split, "--camera", str(cam),
                        "--category", "chair", "--out", str(out), "--seed", "0", *extra]
                if args.steps:
                    argv += ["--steps", str(args.steps)]
                err = io.StringIO()
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                    code = run_cli(argv)
                if code != 0:
                    raise SystemExit(f"pdm {' '.join(argv)} failed (exit {code}): {err.getvalue().strip()}")
                warnings += [f"{o['uid']} {arm}: {ln}" for ln in err.getvalue().splitlines() if "warning" in ln]
                row[arm] = score_clouds(read_cloud(out), gt).cd
            rows.append(row)
    arms = ARMS
    print(f"\nCD x1000 against the ground truth, split {args.split}, {len(rows)} test chairs of {run}")
    print(f"{'chair':<46} " + " ".join(f"{a:>14}" for a in arms))
    for r in rows:
        print(f"{r['uid']:<46} " + " ".join(f"{r[a]:>14.1f}" for a in arms))
    print(f"{'mean':<46} " + " ".join(f"{np.mean([r[a] for r in rows]):>14.1f}" for a in arms))
    print(f"\nwarnings printed: {len(warnings)}")
    for w in warnings:
        print("  " + w)
    doubts()
    return {"rows": rows, "warnings": warnings}


def doubts() -> None:
    """Which made-up scenes the automatic segmentation flags (Segmentation.warnings), and its share of the frame."""
    import numpy as np

    from pdmcli.errors import UserError
    from pdmcli.imaging.segmentation import segment_object

    def scene(*boxes):
        img = np.full((300, 400, 3), (200, 205, 210), np.uint8)
        img += np.random.default_rng(0).integers(0, 6, img.shape, dtype=np.uint8)
        for y0, y1, x0, x1 in boxes:
            img[y0:y1, x0:x1] = (160, 40, 30)
        return img

    print("\nautomatic masks of made-up scenes (a red object on a grey wall):")
    for name, img in (("centred object, 8 % of the frame", scene((100, 200, 150, 250))),
                      ("close-up, 80 % of the frame (a coffee cup held to the lens)", scene((20, 285, 20, 380))),
                      ("two objects side by side", scene((100, 200, 40, 140), (100, 200, 260, 360))),
                      ("one object from edge to edge", scene((120, 180, 10, 390)))):
        try:
            seg = segment_object(img)
            print(f"  {name}: {100 * seg.foreground_fraction:.1f} % segmented; "
                  f"{'warning: ' + seg.doubt() if seg.doubt() else 'no warning'}")
        except UserError as err:
            print(f"  {name}: refused: {err}")


if __name__ == "__main__":
    main()
