"""``pdm reconstruct IMAGE``: one photo in, a point cloud (``.ply``) and a preview PNG out; or many photos.

A one-shot :class:`~pdmcli.stage.Command` (no run directory of its own). In order, so that every mistake the
user can fix is refused before any work (one UserError line, exit 2, nothing written):

1. the options, the output paths (``--out`` must end in ``.ply``: a point cloud; each output checked writable
   and refused when it is one of the inputs: the photo, ``--mask``, ``--camera``);
2. the model: :class:`pdmcli.inference.reconstructor.Reconstructor` (``--run RUN`` uses ``RUN/<split>/recon``
   and, with DWS on, the split's prior ``RUN/<split>/prior``; ``RUN`` may be the folder of ``pdm demo --out``,
   whose run is ``RUN/run``; without ``--split`` the largest trained fraction; ``--checkpoint`` a checkpoint file or
   training folder), each choice said in one line; ``--sampler ddpm`` without ``--steps`` runs DDPM's own 1000
   steps and says so;
3. the category: a model trained with a category embedding needs ``--category NAME`` (refused here, before
   the photo is segmented, with one line saying how); a model without one needs none (the image decides);
4. the photo (:func:`pdmcli.inference.framing.frame_image`: upright by its EXIF orientation; ``--mask FILE``,
   else the alpha channel when the photo has real transparency (``--bbox`` there: a rectangle), else the object
   segmented automatically with GrabCut (:mod:`pdmcli.segmentation`, from ``--bbox`` when given;
   ``--no-segment``: the ``--bbox`` rectangle or the whole image); only the masked object reaches the model,
   the rest filled as in its training data; the square crop; ``--camera FILE`` or the canonical camera);
5. sampling (a progress bar over the sampler's steps on a terminal), then the files.

Outputs: ``OUT.ply`` (default: ``<image stem>.ply`` beside the image) and ``OUT.preview.png``: the crop the
model saw | the reconstruction from two views (:mod:`pdmcli.viz.preview`), both written by
:func:`pdmcli.inference.outputs.write_outputs`; when the mask was segmented automatically, ``OUT.automask.png`` (the
mask used, at the photo's upright size: edit it and pass ``--mask`` to override) and one line saying so, plus
one warning line naming ``--bbox`` / ``--mask`` when the mask looks doubtful (a large share of the frame,
reaching several edges, several large regions); a segmentation that finds no object or the whole frame is
refused. With ``--mesh``, ``OUT.mesh.ply`` (``--mesh-format obj|glb``): the cloud meshed by
:func:`pdmcli.geometry.meshing.mesh_from_cloud` (``--mesh-method``), in the cloud's units. A cloud that cannot
be meshed keeps its ``.ply`` and preview; one warning line names the reason and the exit code is 2 (batch
mode: that image counts as failed). Files of an earlier run that are replaced are named in one line; an
earlier ``OUT.automask.png`` this run does not rewrite (its mask came from elsewhere) is named as stale.

Batch mode (``pdm reconstruct DIR | 'GLOB' | IMG IMG ... --out OUTDIR``; :mod:`pdmcli.inference.batch`): the
model is loaded once and ``--batch-size`` photos (default ``sample.batch_size``) are sampled per sampler call.
Each photo's mask is ``<stem>_mask.png`` or ``<stem>.mask.png`` beside it, else its alpha channel, else the
automatic segmentation (``OUTDIR/<stem>.automask.png``, one line per image; never read back as an input or a
mask), its camera ``<stem>.json`` beside it, else the canonical one, and (a model with categories) its
category the ``"category"`` field of ``<stem>.json``, else its folder's name when that is a category, else
``--category`` (``--mask``, ``--bbox`` and ``--camera`` are for one image and refused here); every photo gets
the noise of ``--seed``, so ``OUTDIR/<stem>.ply`` is what ``pdm reconstruct <that photo> --seed S`` writes (up
to float rounding). Bad command-line input is refused before the model loads; a photo that fails (unreadable,
no object, a bad mask, camera file or category) prints one line naming it and the reason and the others go on.
Progress bars count the photos framed and sampled; a summary table (image, status, points, seconds, output)
ends the run. Exit 0 when every photo was written, 2 when any failed (one ``error:`` line counts them) or
nothing matched.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.errors import UserError
from pdmcli.stage import get_ui

#: The one output format of a point cloud (``--out``); meshes: ``--mesh --mesh-format``.
CLOUD_SUFFIX = ".ply"


class ReconstructCommand:
    """The one-shot ``pdm reconstruct`` (a :class:`pdmcli.stage.Command`: no ``run``, no config hash)."""

    name = "reconstruct"
    help = ("Reconstruct an image, a folder or a glob of images: a .ply point cloud and a preview PNG each "
            "(photos without transparency or --mask are segmented automatically; --mesh adds a mesh).")
    example = ("pdm reconstruct photo.jpg --run runs/demo --category chair\n\n"
               "pdm reconstruct photos/ --run runs/demo --out clouds/ --category chair   (a folder: "
               "OUTDIR/<stem>.ply each; photos/chair/*.jpg takes its category from the folder)\n\n"
               "pdm reconstruct photo.jpg --run runs/demo --category chair --mesh --mesh-format obj\n\n"
               "runs/demo is what `pdm demo` writes (its run: runs/demo/run); --category is needed by a model "
               "trained with categories, as the demo's is")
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
                                 "(else alpha, else segmented), cameras and categories in <stem>.json. Exit code "
                                 "0 when every image succeeded, 2 when any failed or nothing matched.")],
                        run: Annotated[Optional[Path], typer.Option(
                            "--run", "-r", help="Run directory, or the folder of pdm demo --out (its run "
                                                "OUT/run).")] = None,
                        split: Annotated[Optional[str], typer.Option(
                            "--split", help="Which trained split (with --run; default: the largest trained "
                                            "fraction, e.g. 100pct).")] = None,
                        checkpoint: Annotated[Optional[Path], typer.Option(
                            "--checkpoint", help="Checkpoint file or training folder (instead of --run).")] = None,
                        mask: Annotated[Optional[Path], typer.Option(
                            "--mask", help="Binary mask image of the upright photo (wins over alpha and "
                                           "segmentation).")] = None,
                        bbox: Annotated[Optional[str], typer.Option(
                            "--bbox", metavar="X0,Y0,X1,Y1", help="Object box in pixels.")] = None,
                        out: Annotated[Optional[Path], typer.Option(
                            "--out", "-o", help="Output .ply (batch mode: an output folder; default: beside each "
                                                "image).")] = None,
                        camera: Annotated[Optional[Path], typer.Option("--camera", help="Camera JSON.")] = None,
                        sampler: Annotated[Optional[str], typer.Option(
                            "--sampler", help="ddpm (1000 steps unless --steps) or ddim (default: the run's "
                                              "config).")] = None,
                        steps: Annotated[Optional[int], typer.Option("--steps", help="Sampler steps.")] = None,
                        seed: Annotated[int, typer.Option("--seed", help="Noise seed (batch mode: every image's)."
                                                          )] = 0,
                        batch_size: Annotated[Optional[int], typer.Option(
                            "--batch-size", help="Batch mode: images per sampler call (default sample.batch_size)."
                        )] = None,
                        dws: Annotated[bool, typer.Option("--dws/--no-dws", help="Fuse the split's prior, "
                                                          "RUN/<split>/prior (DWS or sample.fusion).")] = True,
                        category: Annotated[Optional[str], typer.Option(
                            "--category", help="The object's category, for a model trained with categories "
                                               "(the demo's: chair, airplane, car); batch mode: the default of "
                                               "images without their own.")] = None,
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
                            "--mesh-method", help="With --mesh: alpha (default: keeps thin parts), ball-pivoting "
                                                  "or poisson (see pdm mesh --help).")] = None,
                        mesh_format: Annotated[Optional[str], typer.Option(
                            "--mesh-format", help="With --mesh: ply (default), obj or glb.")] = None,
                        set_: Annotated[Optional[list[str]], typer.Option(
                            "--set", "-s", metavar="KEY=VALUE", help="Config override, e.g. sample.eta=0.")] = None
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
            ui.line(f"reconstructed {image} -> {res['ply']} (preview {res['preview']}{meshed}, nfe {res['nfe']}, "
                    f"{res['seconds']:.1f} s)")
            if res.get("mesh_error"):
                # The cloud and preview are written; the warning line (printed by reconstruct) names why there
                # is no mesh, and the exit code says that not everything asked for was made.
                raise typer.Exit(2)

        return reconstruct

    def reconstruct(self, image: Path, *, run: Path | None = None, split: str | None = None,
                    checkpoint: Path | None = None, mask: Path | None = None, bbox: str | None = None,
                    out: Path | None = None, camera: Path | None = None, sampler: str | None = None,
                    steps: int | None = None, seed: int = 0, dws: bool = True, category: str | None = None,
                    segment: bool = True, mesh: bool = False, mesh_method: str | None = None,
                    mesh_format: str | None = None, overrides: list[str] = (), ui=None) -> dict[str, Any]:
        """The work of ``pdm reconstruct`` (see the module docstring); returns the written paths (``ply``,
        ``preview``, ``automask`` and ``mesh``: None when not written), ``mesh_error`` (why ``--mesh`` gave no
        mesh, else None), ``replaced`` (outputs of an earlier run now overwritten) and stats."""
        from pdmcli.atomic import check_not_input, check_writable
        from pdmcli.console import UI
        from pdmcli.inference.outputs import output_paths, write_outputs
        from pdmcli.stage import check_count

        ui = ui or UI()
        _check_source(run, checkpoint)
        check_count("--steps", steps, example="--steps 50")
        method, suffix = _mesh_options(mesh, mesh_method, mesh_format)
        ply = _cloud_path(Path(out) if out is not None else Path(image).with_suffix(CLOUD_SUFFIX), out is not None)
        # The automatic mask's path is checked whenever segmentation may happen (no --mask): whether it will is
        # known only once the photo is read, and nothing is written or loaded before these checks.
        outputs = output_paths(ply, automask=segment and mask is None, mesh_suffix=suffix)
        check_not_input(outputs, [(image, "IMAGE"), (mask, "--mask"), (camera, "--camera")])
        for path, option in outputs:
            check_writable(path, option)

        # Everything that can fail on user input happens before anything is written: the model (its category
        # need is known only from it), the category, then the photo (a few seconds when it is segmented).
        rec = _load(run, split, checkpoint, dws, list(overrides), sampler, steps, ui)
        _check_category(rec, category, ui)
        framed = rec.frame(image, mask=mask, bbox=bbox, camera=camera, warn=ui.warn, segment=segment)
        with ui.progress("sampling", total=rec.steps, unit="steps") as bar:
            res = rec.reconstruct_framed(framed, category=category, seed=seed,
                                         progress=lambda done: bar.set_completed(done * rec.steps))

        written = write_outputs(res, ply, mesh_method=method, mesh_suffix=suffix, ui=ui,
                                     inputs=[mask] if mask is not None else [])
        if written["replaced"]:
            ui.line(f"replaced the earlier {', '.join(str(p) for p in written['replaced'])}")
        if written["mesh_error"]:
            ui.warn_line(f"no mesh for {ply} (the cloud and its preview are written): {written['mesh_error']}")
        return {**written, "nfe": res.nfe, "seconds": res.seconds, "dws": res.dws}

    def reconstruct_batch(self, images: list[str | Path], *, run: Path | None = None, split: str | None = None,
                          checkpoint: Path | None = None, mask: Path | None = None, bbox: str | None = None,
                          out: Path | None = None, camera: Path | None = None, sampler: str | None = None,
                          steps: int | None = None, seed: int = 0, dws: bool = True, category: str | None = None,
                          batch_size: int | None = None, segment: bool = True, mesh: bool = False,
                          mesh_method: str | None = None, mesh_format: str | None = None,
                          overrides: list[str] = (), ui=None) -> list[Any]:
        """Batch mode (module docstring): returns one :class:`~pdmcli.inference.batch.JobResult` per image, in
        the order of :func:`~pdmcli.inference.batch.find_images`, after printing one line per failed image and
        the summary table. UserError (nothing written, the model not loaded) for bad command-line input."""
        from pdmcli.atomic import check_not_input, check_writable
        from pdmcli.console import UI
        from pdmcli.inference.batch import assign_categories, find_images, plan_jobs, reconstruct_jobs
        from pdmcli.inference.batch_report import common_folder, display_path, failure_line, summary_table
        from pdmcli.inference.outputs import output_paths, write_outputs
        from pdmcli.stage import check_count

        ui = ui or UI()
        _check_source(run, checkpoint)
        for option, value in (("--mask", mask), ("--bbox", bbox), ("--camera", camera)):
            if value is not None:
                raise UserError(f"{option} is for one image; with a folder or a glob each image uses the files "
                                "beside it (<stem>_mask.png or <stem>.mask.png, else its alpha, else segmented; "
                                "<stem>.json)")
        check_count("--steps", steps, example="--steps 50")
        check_count("--batch-size", batch_size, example="--batch-size 8")
        method, suffix = _mesh_options(mesh, mesh_method, mesh_format)
        found = find_images(images)
        if out is not None and (out.is_file() or out.suffix.lower() == CLOUD_SUFFIX):
            raise UserError(f"--out {out}: with a folder or a glob of images --out is an output folder; pass a "
                            "folder path")
        jobs = plan_jobs(found, out)
        inputs = [(p, "image") for j in jobs for p in (j.image, j.mask, j.camera) if p is not None]
        check_not_input([p for j in jobs for p in output_paths(j.out, automask=segment and j.mask is None,
                                                                     mesh_suffix=suffix)], inputs)
        if out is not None:
            check_writable(out / "probe.ply", "--out")
        rec = _load(run, split, checkpoint, dws, list(overrides), sampler, steps, ui)
        if category is not None:
            _check_category(rec, category, ui)                # a bad --category fails before any work
        jobs = assign_categories(jobs, rec.categories if rec.needs_category else [], category)

        replaced: list[Path] = []

        def write(res, job):
            written = write_outputs(res, job.out, mesh_method=method, mesh_suffix=suffix, ui=ui,
                                         name=job.name, inputs=[job.mask] if job.mask is not None else [])
            replaced.extend(written["replaced"])
            if written["mesh_error"]:
                # --mesh asked for a mesh: this image failed (its cloud and preview stay written).
                raise UserError(f"cloud written to {job.out}, but no mesh: {written['mesh_error']}")
            return written

        results = []
        with ui.progress_rows([("framed", len(jobs), "images"), ("sampled", len(jobs), "images")]) as (fb, sb):
            for r in reconstruct_jobs(rec, jobs, write, seed=seed, batch_size=batch_size, warn=ui.warn,
                                      segment=segment, on_framed=fb.set_completed, on_sampled=sb.set_completed):
                results.append(r)
                if not r.ok:
                    failure_line(ui, r)
        if replaced:
            ui.line(f"replaced {len(replaced)} files of an earlier run (e.g. {replaced[0]})")
        ui.print(summary_table(results, with_category=rec.needs_category))
        written = [Path(r.outputs["ply"]) for r in results if r.ok]
        if written:
            ui.line(f"outputs in {display_path(common_folder(written))} (the output column is relative to it)")
        return results


def _check_source(run: Path | None, checkpoint: Path | None) -> None:
    if (run is None) == (checkpoint is None):
        raise UserError("pdm reconstruct needs exactly one of --run RUN or --checkpoint CKPT, e.g. --run runs/demo "
                        "(the folder pdm demo writes)")


def _cloud_path(ply: Path, given: bool) -> Path:
    """``--out``'s cloud path, refused (one line) unless it ends in ``.ply``: a point cloud is written as PLY,
    and a name that promises another format (``chair.obj``) would hold a PLY."""
    if ply.suffix.lower() == CLOUD_SUFFIX or ply.is_dir():   # a folder: check_writable names that
        return ply
    if not given:
        return ply.with_suffix(CLOUD_SUFFIX)
    hint = (f"; for an {ply.suffix.lstrip('.').upper()} mesh add --mesh --mesh-format {ply.suffix.lower().lstrip('.')}"
            if ply.suffix.lower() in (".obj", ".glb") else "")
    shown = ply.suffix or "no extension"
    raise UserError(f"--out {ply}: a point cloud is written as .ply, not {shown}; pass --out "
                    f"{ply.with_suffix(CLOUD_SUFFIX)}{hint}")


def _check_category(rec: Any, category: str | None, ui) -> None:
    """Refuse a missing or unknown --category for a model that needs one (before any work); say that a given
    one is not used by a model without a category embedding."""
    if rec.needs_category:
        rec.check_category(category)
    elif category is not None and rec.categories:    # only the prior embeds categories
        rec.check_category(category)
        ui.line(f"--category {category} goes to the prior only (DWS); the reconstruction model has no category "
                "embedding: the image decides")
    elif category is not None:
        ui.line(f"--category {category} is not used: this model has no category embedding (the image decides)")
    elif rec.categories and rec.prior is not None:
        ui.line("no --category: the prior (which needs one) is not fused; the image alone decides")


def _mesh_options(mesh: bool, method: str | None, fmt: str | None) -> tuple[str | None, str | None]:
    """``(method, ".suffix")`` for ``--mesh [--mesh-method M] [--mesh-format F]``, ``(None, None)`` without
    ``--mesh``; UserError for an unknown method or format, for either option without ``--mesh``, or when
    open3d (the mesher) is missing: all before any work."""
    from pdmcli.errors import clip, shown
    from pdmcli.geometry.meshing import DEFAULT_METHOD, MESH_SUFFIXES, METHODS, check_mesher

    if not mesh:
        for option, value in (("--mesh-method", method), ("--mesh-format", fmt)):
            if value is not None:
                raise UserError(f"{option} {clip(value)} needs --mesh; e.g. --mesh {option} {clip(value)}")
        return None, None
    method = method if method is not None else DEFAULT_METHOD
    if method not in METHODS:
        raise UserError(f"--mesh-method {shown(method)} is not one of {', '.join(METHODS)}; e.g. --mesh-method "
                        f"{DEFAULT_METHOD}")
    fmt = (fmt if fmt is not None else "ply").lower().lstrip(".")
    formats = [s.lstrip(".") for s in MESH_SUFFIXES]
    if fmt not in formats:
        raise UserError(f"--mesh-format {shown(fmt)} is not one of {', '.join(formats)}; e.g. --mesh-format glb")
    check_mesher()                   # open3d missing or broken: refused before any work
    return method, "." + fmt


def _load(run: Path | None, split: str | None, checkpoint: Path | None, dws: bool, overrides: list[str],
          sampler: str | None, steps: int | None, ui) -> Any:
    """The Reconstructor of ``--run`` (+ prior) or ``--checkpoint``; one line per choice it made (the run of a
    demo folder, the split, the sampler's steps)."""
    from pdmcli.inference.reconstructor import Reconstructor

    if run is not None:
        rec = Reconstructor.from_run(run, split, dws=dws, overrides=overrides, sampler=sampler, steps=steps,
                                     warn=ui.warn)
    else:
        rec = Reconstructor.from_checkpoint(checkpoint, overrides=overrides, sampler=sampler, steps=steps,
                                            warn=ui.warn)
    for note in rec.notes:
        ui.line(note)
    return rec


STAGE = ReconstructCommand()
