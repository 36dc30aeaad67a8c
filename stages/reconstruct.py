"""``pdm reconstruct IMAGE``: one photo in, a point cloud (``.ply``) and a preview PNG out; or many photos.

A one-shot :class:`~pdmcli.stage.Command` (no run directory of its own): it parses the options, frames the
photo (:func:`pdmcli.inference.framing.frame_image`: upright by its EXIF orientation; ``--mask FILE``, else the
alpha channel when the photo has real transparency (``--bbox`` there: a rectangle), else the object segmented
automatically with GrabCut (:mod:`pdmcli.segmentation`, from ``--bbox`` when given; ``--no-segment``: the
``--bbox`` rectangle or the whole image); the square crop; ``--camera FILE`` or the canonical camera), loads a
:class:`pdmcli.inference.reconstructor.Reconstructor` (``--run RUN`` uses ``RUN/<split>/recon`` and, with DWS
on, ``RUN/<split>/prior``; ``--checkpoint`` a checkpoint file or training folder), samples in the model's normalised
units, and writes the files. A model trained with a category embedding needs ``--category NAME``. Each
failure is one UserError line, exit 2, nothing written (every check runs before the first write).

Outputs: ``OUT.ply`` (default: ``<image stem>.ply`` beside the image) and ``OUT.preview.png``: the crop | the
reconstruction from two views (:mod:`pdmcli.viz.preview`), both written by :meth:`ReconstructCommand.write_outputs`;
when the mask was segmented automatically, ``OUT.automask.png`` (the mask used, at the photo's upright size:
edit it and pass ``--mask`` to override) and one line saying so; a segmentation that finds no object or the
whole frame is refused (one line, exit 2, nothing written). With ``--mesh``, ``OUT.mesh.ply`` (``--mesh-format
obj|glb``): the cloud meshed by :func:`pdmcli.geometry.meshing.mesh_from_cloud` (``--mesh-method poisson``,
``ball-pivoting`` or ``alpha``; docs/meshing.md), in the cloud's units. A cloud that cannot be meshed keeps its
``.ply`` and preview; one warning line names the reason and the exit code is 2 (batch mode: that image counts
as failed). Every output path is checked writable before any work.

Batch mode (``pdm reconstruct DIR | 'GLOB' | IMG IMG ... --out OUTDIR``; :mod:`pdmcli.inference.batch`): the
model is loaded once and ``--batch-size`` photos (default ``sample.batch_size``) are sampled per sampler call.
Each photo's mask is ``<stem>_mask.png`` or ``<stem>.mask.png`` beside it, else its alpha channel, else the
automatic segmentation (``OUTDIR/<stem>.automask.png``, one line per image; never read back as an input or a
mask), and its camera ``<stem>.json`` beside it, else the canonical one (``--mask``, ``--bbox`` and
``--camera`` are for one image and refused here); every photo gets the noise of ``--seed``, so
``OUTDIR/<stem>.ply`` is what
``pdm reconstruct <that photo> --seed S`` writes (up to float rounding). Bad command-line input is refused
before the model loads; a photo that fails (unreadable, no object, a bad mask or camera file) prints one line
naming it and the reason and the others go on. A progress bar runs while sampling; a summary table (image,
status, points, seconds, output) ends the run. Exit 0 when every photo was written, 2 when any failed (one
``error:`` line counts them) or nothing matched.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.errors import UserError
from pdmcli.stage import get_ui


class ReconstructCommand:
    """The one-shot ``pdm reconstruct`` (a :class:`pdmcli.stage.Command`: no ``run``, no config hash)."""

    name = "reconstruct"
    help = ("Reconstruct an image, a folder or a glob of images: a .ply point cloud and a preview PNG each "
            "(photos without transparency or --mask are segmented automatically; --mesh adds a mesh).")
    example = "pdm reconstruct photo.png --run runs/demo --split 10pct --sampler ddim --steps 50"
    reads = ("RUN/<split>/recon/, RUN/<split>/prior/ (or --checkpoint)",)
    writes = ("OUT.ply, OUT.preview.png, OUT.automask.png (segmented photos), OUT.mesh.ply (--mesh) "
              "(batch: OUTDIR/<stem>.ply, ...)",)

    @property
    def cli(self):
        stage = self

        def reconstruct(ctx: typer.Context,
                        images: Annotated[list[str], typer.Argument(
                            metavar="IMAGE",
                            help="A photo (PNG/JPEG/BMP/TIFF/WebP, RGB or RGBA); or a folder, a quoted glob "
                                 "('photos/*.jpg', '**' recurses) or several photos: batch mode, one model load, "
                                 "OUTDIR/<stem>.ply each, per-image masks <stem>_mask.png or <stem>.mask.png "
                                 "(else alpha, else segmented) and cameras <stem>.json. Exit code 0 when every "
                                 "image succeeded, 2 when any failed or nothing matched.")],
                        run: Annotated[Optional[Path], typer.Option("--run", "-r", help="Run directory.")] = None,
                        split: Annotated[str, typer.Option("--split", help="Which trained split (with --run).")] = "10pct",
                        checkpoint: Annotated[Optional[Path], typer.Option(
                            "--checkpoint", help="Checkpoint file or training folder (instead of --run).")] = None,
                        mask: Annotated[Optional[Path], typer.Option(
                            "--mask", help="Binary mask image of the upright photo (wins over alpha and "
                                           "segmentation).")] = None,
                        bbox: Annotated[Optional[str], typer.Option("--bbox", help="Object box x0,y0,x1,y1.")] = None,
                        out: Annotated[Optional[Path], typer.Option(
                            "--out", "-o", help="Output .ply (batch mode: an output folder; default: beside each "
                                                "image).")] = None,
                        camera: Annotated[Optional[Path], typer.Option("--camera", help="Camera JSON.")] = None,
                        sampler: Annotated[Optional[str], typer.Option("--sampler", help="ddpm or ddim.")] = None,
                        steps: Annotated[Optional[int], typer.Option("--steps", help="Sampler steps.")] = None,
                        seed: Annotated[int, typer.Option("--seed", help="Noise seed (batch mode: every image's)."
                                                          )] = 0,
                        batch_size: Annotated[Optional[int], typer.Option(
                            "--batch-size", help="Batch mode: images per sampler call (default sample.batch_size)."
                        )] = None,
                        dws: Annotated[bool, typer.Option(
                            "--dws/--no-dws", help="Use RUN/<split>/prior (DWS).")] = True,
                        category: Annotated[Optional[str], typer.Option(
                            "--category", help="Object category (for a model trained with categories).")] = None,
                        segment: Annotated[bool, typer.Option(
                            "--segment/--no-segment",
                            help="A photo without --mask and without transparency: segment the object "
                                 "automatically (GrabCut, from --bbox when given), save the mask as "
                                 "OUT.automask.png and say so; exit 2 when it finds nothing or the whole frame. "
                                 "--no-segment: the --bbox rectangle, else the whole image.")] = True,
                        mesh: Annotated[bool, typer.Option(
                            "--mesh", help="Also mesh each cloud: OUT.mesh.ply (see --mesh-method, --mesh-format). "
                                           "A cloud that cannot be meshed keeps its .ply; one warning line names "
                                           "the reason and the exit code is 2 (batch mode: that image counts as "
                                           "failed).")] = False,
                        mesh_method: Annotated[Optional[str], typer.Option(
                            "--mesh-method", help="With --mesh: poisson (default), ball-pivoting or alpha "
                                                  "(docs/meshing.md).")] = None,
                        mesh_format: Annotated[Optional[str], typer.Option(
                            "--mesh-format", help="With --mesh: ply (default), obj or glb.")] = None,
                        set_: Annotated[Optional[list[str]], typer.Option("--set", "-s", help="Config override.")] = None
                        ) -> None:
            ui = get_ui(ctx)
            from pdmcli.inference.batch import is_batch
            from pdmcli.stage import check_count

            if is_batch(images):
                results = stage.reconstruct_batch(images, run=run, split=split, checkpoint=checkpoint, mask=mask,
                                                  bbox=bbox, out=out, camera=camera, sampler=sampler, steps=steps,
                                                  seed=seed, dws=dws, category=category, batch_size=batch_size,
                                                  segment=segment, mesh=mesh, mesh_method=mesh_method,
                                                  mesh_format=mesh_format, overrides=set_ or [], ui=ui)
                failed = [r for r in results if not r.ok]
                if failed:
                    raise UserError(f"{len(failed)} of {len(results)} images failed (each named above); the other "
                                    f"{len(results) - len(failed)} were written")
                return
            check_count("--batch-size", batch_size, example="--batch-size 8")   # one image: a batch of one
            image = Path(images[0])
            res = stage.reconstruct(image, run=run, split=split, checkpoint=checkpoint, mask=mask, bbox=bbox,
                                    out=out, camera=camera, sampler=sampler, steps=steps, seed=seed, dws=dws,
                                    category=category, segment=segment, mesh=mesh, mesh_method=mesh_method,
                                    mesh_format=mesh_format, overrides=set_ or [], ui=ui)
            meshed = f", mesh {res['mesh']}" if res.get("mesh") else ""
            ui.info(f"[green]reconstructed[/green] {image} -> {res['ply']} (preview {res['preview']}{meshed}, nfe "
                    f"{res['nfe']}, {res['seconds']:.1f} s)")
            if res.get("mesh_error"):
                # The cloud and preview are written; the warning line (printed by write_outputs) names why there
                # is no mesh, and the exit code says that not everything asked for was made.
                raise typer.Exit(2)

        return reconstruct

    def reconstruct(self, image: Path, *, run: Path | None = None, split: str = "10pct",
                    checkpoint: Path | None = None, mask: Path | None = None, bbox: str | None = None,
                    out: Path | None = None, camera: Path | None = None, sampler: str | None = None,
                    steps: int | None = None, seed: int = 0, dws: bool = True, category: str | None = None,
                    segment: bool = True, mesh: bool = False, mesh_method: str | None = None,
                    mesh_format: str | None = None, overrides: list[str] = (), ui=None) -> dict[str, Any]:
        """The work of ``pdm reconstruct`` (see the module docstring); returns the written paths (``ply``,
        ``preview``, ``automask`` and ``mesh``: None when not written), ``mesh_error`` (why ``--mesh`` gave no
        mesh, else None) and stats."""
        from pdmcli.atomic import check_writable
        from pdmcli.console import UI
        from pdmcli.inference.framing import frame_image
        from pdmcli.stage import check_count

        ui = ui or UI()
        if (run is None) == (checkpoint is None):
            raise UserError("pdm reconstruct needs exactly one of --run RUN or --checkpoint CKPT")
        check_count("--steps", steps, example="--steps 50")
        method, suffix = _mesh_options(mesh, mesh_method, mesh_format)
        ply = Path(out) if out is not None else Path(image).with_suffix(".ply")
        # The automatic mask's path is checked whenever segmentation may happen (no --mask): whether it will is
        # known only once the photo is read, and nothing is written or loaded before these checks.
        for path, option in self.output_paths(ply, automask=segment and mask is None, mesh_suffix=suffix):
            check_writable(path, option)
        extra = _sampler_overrides(overrides, sampler, steps)

        # Everything that can fail on user input happens before anything is written: the photo first (cheap,
        # a few seconds when it is segmented), then the models, then the category (checked by the reconstructor
        # before it samples).
        framed = frame_image(image, mask=mask, bbox=bbox, camera=camera, warn=ui.warn, segment=segment)
        rec = _load(run, split, checkpoint, dws, extra, ui)
        res = rec.reconstruct_framed(framed, category=category, seed=seed)

        written = self.write_outputs(res, ply, mesh_method=method, mesh_suffix=suffix, ui=ui)
        if written["mesh_error"]:
            from rich.text import Text

            # One line, never wrapped, the path not read as markup (as batch mode's failure lines).
            ui.err_console.print(Text.assemble(("warning: ", "yellow"), f"no mesh for {ply} (the cloud and its "
                                               f"preview are written): {written['mesh_error']}"), soft_wrap=True)
        return {**written, "nfe": res.nfe, "seconds": res.seconds, "dws": res.dws}

    @staticmethod
    def output_paths(ply: Path, *, automask: bool = False, mesh_suffix: str | None = None
                     ) -> list[tuple[Path, str]]:
        """Every file :meth:`write_outputs` may write for the cloud ``ply``, with the option that named it
        (checked writable before any work): the cloud, its preview, with ``automask`` the automatic mask
        ``<stem>.automask.png``, with ``mesh_suffix`` (``".ply"``, ...) the mesh ``<stem>.mesh<suffix>``."""
        paths = [(ply, "--out"), (ply.with_suffix(".preview.png"), "--out (its preview)")]
        if automask:
            paths.append((_automask_path(ply), "--out (its automatic mask)"))
        if mesh_suffix is not None:
            paths.append((_mesh_path(ply, mesh_suffix), "--out (its mesh)"))
        return paths

    @staticmethod
    def write_outputs(res: Any, ply: Path, *, mesh_method: str | None = None, mesh_suffix: str = ".ply",
                      ui=None, name: str | None = None) -> dict[str, Any]:
        """The per-image "write outputs" step of both modes, each file atomically: the cloud ``ply``, its
        preview beside it; when the mask was segmented automatically (``res.framed.segmentation``) the mask
        as ``<stem>.automask.png`` and one line saying so; with ``mesh_method`` the mesh
        ``<stem>.mesh<mesh_suffix>``. A cloud that cannot be meshed (a one-line DataError from the mesher)
        leaves the other files written and its reason is returned as ``mesh_error`` (the caller reports it:
        a warning line, or batch mode's failure line). name: batch mode's image name (prefixes the line; the
        override hint names the ``<stem>_mask.png`` batch mode reads). Returns ``{"ply", "preview",
        "automask", "mesh", "mesh_error"}`` (None where not written or no error)."""
        from pdmcli.atomic import write_bytes
        from pdmcli.console import UI
        from pdmcli.geometry.pointcloud import write_ply
        from pdmcli.viz.preview import write_preview

        ui = ui or UI()
        prefix = f"{name}: " if name else ""
        preview = ply.with_suffix(".preview.png")
        write_ply(ply, res.points)
        write_preview(preview, res.crop_rgb, res.points.numpy())
        written: dict[str, Any] = {"ply": ply, "preview": preview, "automask": None, "mesh": None,
                                   "mesh_error": None}
        seg = getattr(res.framed, "segmentation", None)
        if seg is not None:
            from pdmcli.segmentation import mask_png_bytes

            written["automask"] = _automask_path(ply)
            write_bytes(written["automask"], mask_png_bytes(seg.mask))
            how = (f"rename it to {Path(name).stem}_mask.png beside the photo" if name
                   else "edit it and pass --mask")
            _line(ui, f"{prefix}{seg.describe()}; mask saved to {written['automask']} ({how} to override)")
        if mesh_method is not None:
            from pdmcli.errors import DataError
            from pdmcli.geometry.meshing import mesh_from_cloud, write_mesh

            try:
                result = mesh_from_cloud(res.points.numpy(), mesh_method)
            except DataError as err:
                written["mesh_error"] = str(err)
            else:
                written["mesh"] = _mesh_path(ply, mesh_suffix)
                write_mesh(written["mesh"], result)
        return written

    def reconstruct_batch(self, images: list[str | Path], *, run: Path | None = None, split: str = "10pct",
                          checkpoint: Path | None = None, mask: Path | None = None, bbox: str | None = None,
                          out: Path | None = None, camera: Path | None = None, sampler: str | None = None,
                          steps: int | None = None, seed: int = 0, dws: bool = True, category: str | None = None,
                          batch_size: int | None = None, segment: bool = True, mesh: bool = False,
                          mesh_method: str | None = None, mesh_format: str | None = None,
                          overrides: list[str] = (), ui=None) -> list[Any]:
        """Batch mode (module docstring): returns one :class:`~pdmcli.inference.batch.JobResult` per image, in
        the order of :func:`~pdmcli.inference.batch.find_images`, after printing one line per failed image and
        the summary table. UserError (nothing written, the model not loaded) for bad command-line input."""
        from pdmcli.atomic import check_writable
        from pdmcli.console import UI
        from pdmcli.inference.batch import find_images, plan_jobs, reconstruct_jobs
        from pdmcli.inference.reconstructor import category_index
        from pdmcli.stage import check_count

        ui = ui or UI()
        if (run is None) == (checkpoint is None):
            raise UserError("pdm reconstruct needs exactly one of --run RUN or --checkpoint CKPT")
        for option, value in (("--mask", mask), ("--bbox", bbox), ("--camera", camera)):
            if value is not None:
                raise UserError(f"{option} is for one image; with a folder or a glob each image uses the files "
                                "beside it (<stem>_mask.png or <stem>.mask.png, else its alpha, else segmented; "
                                "<stem>.json)")
        check_count("--steps", steps, example="--steps 50")
        check_count("--batch-size", batch_size, example="--batch-size 8")
        method, suffix = _mesh_options(mesh, mesh_method, mesh_format)
        found = find_images(images)
        if out is not None and (out.is_file() or out.suffix.lower() == ".ply"):
            raise UserError(f"--out {out}: with a folder or a glob of images --out is an output folder; pass a "
                            "folder path")
        jobs = plan_jobs(found, out)
        if out is not None:
            check_writable(out / "probe.ply", "--out")
        rec = _load(run, split, checkpoint, dws, _sampler_overrides(overrides, sampler, steps), ui)
        category_index(category, rec.recon, rec.prior)           # a bad --category fails before any sampling

        def write(res, job):
            written = self.write_outputs(res, job.out, mesh_method=method, mesh_suffix=suffix, ui=ui,
                                         name=job.name)
            if written["mesh_error"]:
                # --mesh asked for a mesh: this image failed (its cloud and preview stay written).
                raise UserError(f"cloud written to {job.out}, but no mesh: {written['mesh_error']}")
            return written

        results = []
        with ui.progress("reconstruct", total=len(jobs)) as bar:
            for r in reconstruct_jobs(rec, jobs, write, category=category, seed=seed, batch_size=batch_size,
                                      warn=ui.warn, segment=segment):
                results.append(r)
                if not r.ok:
                    _failure_line(ui, r)
                bar.advance(1)
        ui.print(_summary_table(results))
        return results


def _automask_path(ply: Path) -> Path:
    """``<stem>.automask.png`` beside the cloud ``ply`` (batch mode never reads it as a photo or a mask)."""
    from pdmcli.inference.batch import AUTOMASK_SUFFIX

    return ply.with_suffix(AUTOMASK_SUFFIX)


def _mesh_path(ply: Path, suffix: str) -> Path:
    """``<stem>.mesh<suffix>`` beside the cloud ``ply`` (``suffix``: ``".ply"``, ``".obj"`` or ``".glb"``)."""
    return ply.with_suffix(".mesh" + suffix)


def _mesh_options(mesh: bool, method: str | None, fmt: str | None) -> tuple[str | None, str | None]:
    """``(method, ".suffix")`` for ``--mesh [--mesh-method M] [--mesh-format F]``, ``(None, None)`` without
    ``--mesh``; UserError for an unknown method or format, for either option without ``--mesh``, or when
    open3d (the mesher) is missing: all before any work."""
    import importlib.util

    from pdmcli.geometry.meshing import MESH_SUFFIXES, METHODS

    if not mesh:
        for option, value in (("--mesh-method", method), ("--mesh-format", fmt)):
            if value is not None:
                raise UserError(f"{option} {value} needs --mesh; e.g. --mesh {option} {value}")
        return None, None
    method = method if method is not None else METHODS[0]
    if method not in METHODS:
        raise UserError(f"--mesh-method {method!r} is not one of {', '.join(METHODS)}; e.g. --mesh-method poisson")
    fmt = (fmt if fmt is not None else "ply").lower().lstrip(".")
    formats = [s.lstrip(".") for s in MESH_SUFFIXES]
    if fmt not in formats:
        raise UserError(f"--mesh-format {fmt!r} is not one of {', '.join(formats)}; e.g. --mesh-format glb")
    if importlib.util.find_spec("open3d") is None:
        raise UserError("--mesh needs open3d, which is not installed; pip install 'pdm-recon[open3d]' (or open3d)")
    return method, "." + fmt


def _sampler_overrides(overrides: list[str], sampler: str | None, steps: int | None) -> list[str]:
    """``--set`` values plus the sugar options ``--sampler`` / ``--steps``."""
    extra = list(overrides)
    if sampler is not None:
        extra.append(f"sample.sampler={sampler}")
    if steps is not None:
        extra.append(f"sample.steps={steps}")
    return extra


def _load(run: Path | None, split: str, checkpoint: Path | None, dws: bool, overrides: list[str], ui) -> Any:
    """The Reconstructor of ``--run`` (+ prior) or ``--checkpoint``."""
    from pdmcli.inference.reconstructor import Reconstructor

    if run is not None:
        return Reconstructor.from_run(run, split, dws=dws, overrides=overrides, warn=ui.warn)
    return Reconstructor.from_checkpoint(checkpoint, overrides=overrides, warn=ui.warn)


def _line(ui, text: str) -> None:
    """One stdout line, never wrapped nor read as markup (it holds paths), unless ``--quiet``."""
    if not ui.quiet:
        ui.console.print(text, soft_wrap=True, markup=False, highlight=False)


def _failure_line(ui, result) -> None:
    """One stderr line: ``failed NAME: REASON`` (never wrapped, so one failure is one line)."""
    from rich.text import Text

    ui.err_console.print(Text.assemble(("failed ", "red"), f"{result.job.name}: {result.reason}"), soft_wrap=True)


def _summary_table(results: list[Any]) -> Any:
    """The rich table ending a batch: image, status, points, seconds, output (the .ply, or "-")."""
    from rich.table import Table

    ok = sum(r.ok for r in results)
    table = Table(title=f"pdm reconstruct: {ok} of {len(results)} images reconstructed")
    for col, justify in (("image", "left"), ("status", "left"), ("points", "right"), ("seconds", "right"),
                         ("output", "left")):
        table.add_column(col, justify=justify, overflow="fold")
    for r in results:
        table.add_row(r.job.name, "ok" if r.ok else "[red]failed[/red]", str(r.points) if r.ok else "-",
                      f"{r.seconds:.2f}", str(r.outputs["ply"]) if r.ok else "-")
    return table


STAGE = ReconstructCommand()
