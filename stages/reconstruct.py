"""``pdm reconstruct IMAGE``: one photo in, a point cloud (``.ply``) and a preview PNG out.

Steps (each failure is one UserError line, exit 2, nothing written):

1. the image (PNG/JPEG, RGB or RGBA, any size) via :func:`pdmcli.images.load_image`;
2. the object's mask: ``--mask FILE``, else ``--bbox x0,y0,x1,y1`` (a rectangle), else the alpha channel
   (foreground where alpha > 0), else the whole image (with a warning);
3. a square crop centred on the mask's bounding box, of side ``max(w, h) / FILL`` (FILL = 0.7: in the R2N2
   renders the object spans about 0.5-0.8 of the frame, so the crop shows it at the size the model was trained
   on), padded with black where it leaves the image, resized to 224 (as preprocessing does for Pix3D);
4. the camera: ``--camera FILE`` (JSON with ``R``, ``T``, ``K`` for the *original* image, OpenCV convention as
   in :mod:`pdmcli.geometry.cameras`; or an R2N2 metadata row ``{"azimuth", "elevation", "distance_ratio"}``
   for an R2N2-style render, taken as given for the cropped frame), else a canonical R2N2 camera (azimuth 0,
   elevation 30°, distance ratio 0.8). Either way the model's normalisation (stored in the checkpoint) is
   folded in. A photo's azimuth is unknown, so with the canonical camera the reconstruction is expressed in
   that camera's object frame: its pose relative to the camera is what the model inferred, the absolute
   orientation is the canonical camera's;
5. sampling with the checkpoint (``--run RUN`` uses ``RUN/<split>/recon`` and, with DWS on, ``RUN/prior``;
   ``--checkpoint`` a checkpoint file or training folder), in the model's normalised units. A model trained
   with a category embedding needs ``--category NAME`` (one of the categories stored in its checkpoint).

Outputs: ``OUT.ply`` (default: ``<image stem>.ply`` beside the image) and ``OUT.preview.png``: the crop | the
reconstruction from two views.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.errors import UserError
from pdmcli.stage import get_ui

#: Share of the crop's side the object's bounding box spans (see step 3).
FILL = 0.7
IMAGE_SIZE = 224
CANONICAL_VIEW = {"azimuth": 0.0, "elevation": 30.0, "distance_ratio": 0.8}


def parse_bbox(text: str, width: int, height: int) -> tuple[int, int, int, int]:
    """``"x0,y0,x1,y1"`` (pixels, x1/y1 exclusive) -> ints clipped to the image; UserError when malformed or
    empty."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 4:
        raise UserError(f"--bbox {text!r}: expected four numbers x0,y0,x1,y1 in pixels, e.g. --bbox 10,20,200,220")
    x0, y0 = max(0, int(round(vals[0]))), max(0, int(round(vals[1])))
    x1, y1 = min(width, int(round(vals[2]))), min(height, int(round(vals[3])))
    if x1 <= x0 or y1 <= y0:
        raise UserError(f"--bbox {text!r}: empty inside the {width}x{height} image; give x0 < x1 and y0 < y1 "
                        "within the image")
    return x0, y0, x1, y1


def object_mask(rgba, mask_path: Path | None, bbox: str | None, warn) -> Any:
    """(H, W) uint8 {0, 1} mask of the object (step 2 of the module docstring)."""
    import numpy as np

    from pdmcli.errors import DataError
    from pdmcli.images import load_mask

    H, W = rgba.shape[:2]
    if mask_path is not None:
        return load_mask(mask_path, size=(H, W))
    if bbox is not None:
        x0, y0, x1, y1 = parse_bbox(bbox, W, H)
        m = np.zeros((H, W), dtype=np.uint8)
        m[y0:y1, x0:x1] = 1
        return m
    alpha = rgba[..., 3]
    if alpha.min() < 255:
        m = (alpha > 0).astype(np.uint8)
        if not m.any():
            raise DataError("the image's alpha channel is empty (fully transparent); pass --mask or --bbox")
        return m
    warn("no mask (no --mask, no --bbox, no transparency): using the whole image as the object's box")
    return np.ones((H, W), dtype=np.uint8)


def square_crop(mask) -> Any:
    """The :class:`~pdmcli.geometry.cameras.SquareCrop` around the mask's bounding box (step 3)."""
    import numpy as np

    from pdmcli.geometry.cameras import SquareCrop

    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0) / FILL
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return SquareCrop(float(cx - side / 2), float(cy - side / 2), float(side), IMAGE_SIZE)


def load_camera(path: Path | None, crop, image_hw: tuple[int, int]):
    """The camera of the 224 crop (step 4), before folding the normalisation in."""
    import numpy as np

    from pdmcli.errors import DataError
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2

    if path is None:
        v = CANONICAL_VIEW
        return camera_from_r2n2(v["azimuth"], v["elevation"], v["distance_ratio"], image_size=IMAGE_SIZE)
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"--camera {path}: not found; pass a JSON file with R, T, K or azimuth/elevation/"
                        "distance_ratio") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"--camera {path}: not valid JSON ({type(err).__name__}); fix the file") from None
    try:
        if isinstance(data, dict) and {"R", "T", "K"} <= set(data):
            R, T, K = (np.asarray(data[k], dtype=np.float32) for k in ("R", "T", "K"))
            cam = Camera.from_numpy(R.reshape(3, 3), T.reshape(3), K.reshape(3, 3), image_hw)
            return cam.crop_resize(crop.x0, crop.y0, crop.side, IMAGE_SIZE)
        if isinstance(data, dict) and {"azimuth", "elevation", "distance_ratio"} <= set(data):
            return camera_from_r2n2(float(data["azimuth"]), float(data["elevation"]), float(data["distance_ratio"]),
                                    image_size=IMAGE_SIZE)
    except (TypeError, ValueError) as err:
        raise DataError(f"--camera {path}: bad values ({str(err).splitlines()[0][:100]}); R and K must be 3x3, "
                        "T 3 numbers") from None
    raise DataError(f"--camera {path}: needs keys R, T, K (OpenCV, for the original image) or azimuth, "
                    "elevation, distance_ratio (an R2N2 metadata row)")


def write_preview(path: Path, crop_rgb, points) -> None:
    """crop | reconstruction from two views, side by side (viz splatter)."""
    import numpy as np
    from PIL import Image

    from pdmcli.atomic import write_bytes
    from pdmcli.viz.splat import framing, splat

    pts = np.asarray(points, dtype=np.float32)
    center, extent = framing(pts)
    views = [splat(pts, azimuth=az, elevation=20.0, image_size=IMAGE_SIZE, extent=extent, center=center).image
             for az in (30.0, 120.0)]
    strip = np.concatenate([np.asarray(crop_rgb, dtype=np.uint8)] + views, axis=1)
    import io

    buf = io.BytesIO()
    Image.fromarray(strip).save(buf, format="PNG")
    write_bytes(path, buf.getvalue())


def category_index(name: str | None, recon: Any, prior: Any = None) -> int | None:
    """Index of ``--category`` in the checkpoint's category list; UserError when a model that uses categories
    gets none (or an unknown one). None when neither model uses categories (then --category is ignored)."""
    uses = [m for m in (recon, prior) if m is not None and m.arch.num_categories > 0]
    if not uses:
        return None
    known = list(uses[0].categories)
    if name is None:
        raise UserError(f"{uses[0].path} was trained with categories: pass --category, one of "
                        f"{', '.join(known) or '(none recorded)'}")
    if name not in known:
        raise UserError(f"--category {name!r} is not one the model was trained on; choose one of "
                        f"{', '.join(known)}")
    for m in uses[1:]:
        if list(m.categories) != known:
            raise UserError(f"{m.path} and {uses[0].path} were trained on different category lists; "
                            "retrain the prior on the same data or pass --no-dws")
    return known.index(name)


class ReconstructStage:
    name = "reconstruct"
    help = "Reconstruct one image: a .ply point cloud and a preview PNG."
    example = "pdm reconstruct photo.png --run runs/demo --split 10pct --sampler ddim --steps 50"
    config_sections = ("sample",)
    reads = ("<split>/recon/", "prior/")
    writes = ()

    @property
    def cli(self):
        stage = self

        def reconstruct(ctx: typer.Context,
                        image: Annotated[Path, typer.Argument(help="PNG/JPEG photo (RGB or RGBA).")],
                        run: Annotated[Optional[Path], typer.Option("--run", "-r", help="Run directory.")] = None,
                        split: Annotated[str, typer.Option("--split", help="Which trained split (with --run).")] = "10pct",
                        checkpoint: Annotated[Optional[Path], typer.Option(
                            "--checkpoint", help="Checkpoint file or training folder (instead of --run).")] = None,
                        mask: Annotated[Optional[Path], typer.Option("--mask", help="Binary mask image.")] = None,
                        bbox: Annotated[Optional[str], typer.Option("--bbox", help="Object box x0,y0,x1,y1.")] = None,
                        out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output .ply.")] = None,
                        camera: Annotated[Optional[Path], typer.Option("--camera", help="Camera JSON.")] = None,
                        sampler: Annotated[Optional[str], typer.Option("--sampler", help="ddpm or ddim.")] = None,
                        steps: Annotated[Optional[int], typer.Option("--steps", help="Sampler steps.")] = None,
                        seed: Annotated[int, typer.Option("--seed", help="Noise seed.")] = 0,
                        dws: Annotated[bool, typer.Option("--dws/--no-dws", help="Use RUN/prior (DWS).")] = True,
                        category: Annotated[Optional[str], typer.Option(
                            "--category", help="Object category (for a model trained with categories).")] = None,
                        set_: Annotated[Optional[list[str]], typer.Option("--set", "-s", help="Config override.")] = None
                        ) -> None:
            ui = get_ui(ctx)
            res = stage.reconstruct(image, run=run, split=split, checkpoint=checkpoint, mask=mask, bbox=bbox,
                                    out=out, camera=camera, sampler=sampler, steps=steps, seed=seed, dws=dws,
                                    category=category, overrides=set_ or [], ui=ui)
            ui.info(f"[green]reconstructed[/green] {image} -> {res['ply']} (preview {res['preview']}, nfe "
                    f"{res['nfe']}, {res['seconds']:.1f} s)")

        return reconstruct

    def run(self, ctx) -> dict[str, Any]:
        raise UserError("pdm reconstruct is a one-shot command: call it as `pdm reconstruct IMAGE --run RUN`")

    def reconstruct(self, image: Path, *, run: Path | None = None, split: str = "10pct",
                    checkpoint: Path | None = None, mask: Path | None = None, bbox: str | None = None,
                    out: Path | None = None, camera: Path | None = None, sampler: str | None = None,
                    steps: int | None = None, seed: int = 0, dws: bool = True, category: str | None = None,
                    overrides: list[str] = (), ui=None) -> dict[str, Any]:
        """The work of ``pdm reconstruct`` (see the module docstring); returns the written paths and stats."""
        import torch

        from pdmcli.config import resolve_config
        from pdmcli.console import UI
        from pdmcli.data.pix3d import crop_square
        from pdmcli.diffusion.dws import DWS
        from pdmcli.diffusion.sampling import sample, scheduler_for
        from pdmcli.diffusion.seeding import generator_for
        from pdmcli.geometry.cameras import Camera
        from pdmcli.geometry.pointcloud import write_ply
        from pdmcli.images import load_image
        from pdmcli.models.conditioning import Condition
        from pdmcli.rundir import RunDir
        from pdmcli.runner import resolve_device
        from pdmcli.checkpoint import list_checkpoints
        from pdmcli.train.loading import load_trained

        ui = ui or UI()
        if (run is None) == (checkpoint is None):
            raise UserError("pdm reconstruct needs exactly one of --run RUN or --checkpoint CKPT")
        from pdmcli.atomic import check_writable
        from pdmcli.stage import check_count

        check_count("--steps", steps, example="--steps 50")
        ply_out = Path(out) if out is not None else Path(image).with_suffix(".ply")
        check_writable(ply_out, "--out")
        check_writable(ply_out.with_suffix(".preview.png"), "--out (its preview)")
        extra = list(overrides)
        if sampler is not None:
            extra.append(f"sample.sampler={sampler}")
        if steps is not None:
            extra.append(f"sample.steps={steps}")
        saved = RunDir(run).saved_config() if run is not None and (Path(run) / "config.yaml").is_file() else None
        cfg = resolve_config([], extra, base=saved)
        device = resolve_device(cfg.device)

        # Everything that can fail on user input happens before anything is written.
        rgba = load_image(image, mode="RGBA")
        m = object_mask(rgba, mask, bbox, ui.warn)
        crop = square_crop(m)
        cam = load_camera(camera, crop, rgba.shape[:2])
        source = Path(run) / split / "recon" if run is not None else Path(checkpoint)
        if run is not None and not source.is_dir():
            raise UserError(f"no trained model in {source}; run `pdm train --run {run} --split {split}` first "
                            "or pass --checkpoint")
        recon = load_trained(source, device, warn=ui.warn)
        if recon.arch.conditioning != "image":
            raise UserError(f"{recon.path} is the unconditional prior; pass a reconstruction checkpoint")
        prior = None
        if run is not None and dws and list_checkpoints(Path(run) / "prior" / "checkpoints"):
            prior = load_trained(Path(run) / "prior", device, warn=ui.warn)
            if prior.diffusion.prediction != recon.diffusion.prediction:
                ui.warn(f"prior predicts {prior.diffusion.prediction}, recon {recon.diffusion.prediction}: DWS off")
                prior = None
        cat_index = category_index(category, recon, prior)
        norm = recon.normalization or {"mean": [0.0, 0.0, 0.0], "scale": 1.0}
        cam = cam.fold_normalization(norm["mean"], norm["scale"])

        rgb = crop_square(rgba[..., :3], crop)
        msk = crop_square(m * 255, crop) >= 128
        images = torch.from_numpy(rgb.copy()).permute(2, 0, 1).float().div(255.0)[None].to(device)
        mask_t = torch.from_numpy(msk.astype("float32"))[None, None].to(device)
        cam = Camera(cam.R, cam.T, cam.K, cam.image_size).to(device)
        cat_t = torch.tensor([cat_index if cat_index is not None else 0], dtype=torch.long, device=device)
        cond = Condition(images=images, features=None, camera=cam, mask=mask_t,
                         category=cat_t if recon.arch.num_categories > 0 else None)
        pcond = None
        if prior is not None and prior.arch.num_categories > 0:
            pcond = Condition(category=cat_t)
        scheduler = scheduler_for(recon.diffusion, cfg.sample)
        t0 = time.perf_counter()
        res = sample(recon.model, scheduler, cond, recon.arch.num_points,
                     prior=prior.model if prior is not None else None, prior_cond=pcond,
                     dws=DWS.from_config(cfg.sample) if prior is not None else None,
                     generator=[generator_for("reconstruct", seed)])
        seconds = time.perf_counter() - t0
        points = res.points[0].float().cpu()

        ply = Path(out) if out is not None else Path(image).with_suffix(".ply")
        preview = ply.with_suffix(".preview.png")
        write_ply(ply, points)
        write_preview(preview, rgb, points.numpy())
        return {"ply": ply, "preview": preview, "nfe": res.nfe, "seconds": seconds, "dws": prior is not None}


STAGE = ReconstructStage()
