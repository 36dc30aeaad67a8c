"""``pdm reconstruct IMAGE``: one photo in, a point cloud (``.ply``) and a preview PNG out; or many photos.

A one-shot :class:`~pdmcli.stage.Command` (no run directory of its own) that parses the options, builds the
:class:`~pdmcli.inference.reconstructor.Reconstructor` and calls the method a Python user calls; every mistake
the user can fix is refused before any work (one UserError line, exit 2, nothing written):

1. the options and the output paths (:func:`pdmcli.inference.outputs.plan_outputs`: ``--out`` must end in
   ``.ply``; each output writable and not one of the inputs: the photo, ``--mask``, ``--camera``);
2. the model: :meth:`~pdmcli.inference.reconstructor.Reconstructor.load` (``--run RUN``: ``RUN/<split>/recon``
   and, with DWS on, ``RUN/<split>/prior``; ``RUN`` may be a ``pdm demo --out`` folder; without ``--split`` the
   largest trained fraction; or ``--checkpoint``), each choice said in one line (``rec.notes``);
3. :meth:`~pdmcli.inference.reconstructor.Reconstructor.reconstruct`: the category (refused before the photo is
   segmented when a model with a category embedding gets none), the photo framed (``--mask``, real alpha, else
   GrabCut; ``--camera``, a render's own row, or the canonical camera; one of the run's own renders is sampled
   as ``pdm sample`` samples that object), then sampled (a progress bar);
4. the files (:func:`pdmcli.inference.outputs.write_reconstruction`, which samples nothing).

Outputs: ``OUT.ply`` (default: beside the image), ``OUT.preview.png``, ``OUT.automask.png`` (segmented photos),
with ``--mesh`` ``OUT.mesh.ply``; a cloud that cannot be meshed keeps its ``.ply`` and preview, one warning
line, exit code 2. Batch mode (``pdm reconstruct DIR | 'GLOB' | IMG ... --out OUTDIR``): the jobs planned
(:mod:`pdmcli.inference.batch_plan`), one model load, ``--batch-size`` photos per
:meth:`~pdmcli.inference.reconstructor.Reconstructor.reconstruct_many` call, one line per failed photo and a
summary table (:mod:`pdmcli.inference.batch_run`); exit 2 when any failed.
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
    example = ("pdm reconstruct photo.jpg --run runs/demo   (the photo decides; --category chair adds the "
               "split's prior, DWS)\n\n"
               "pdm reconstruct photos/ --run runs/demo --out clouds/   (a folder: OUTDIR/<stem>.ply each; "
               "photos/chair/*.jpg takes its category from the folder)\n\n"
               "pdm reconstruct photo.jpg --run runs/demo --category chair --mesh --mesh-format obj\n\n"
               "runs/demo is what `pdm demo` writes (its run: runs/demo/run); a model trained with a category "
               "embedding needs --category, the demo's does not")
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
                            "--sampler", help="ddpm (1000 steps unless --steps), ddim, dpm or dpm-sde (default: "
                                              "the run's config).")] = None,
                        steps: Annotated[Optional[int], typer.Option("--steps", help="Sampler steps.")] = None,
                        seed: Annotated[Optional[int], typer.Option(
                            "--seed", help="Noise seed (batch mode: every image's; default 0, and for one of the "
                                           "run's own renders sample.seed: its cloud is then pdm sample's).")
                        ] = None,
                        batch_size: Annotated[Optional[int], typer.Option(
                            "--batch-size", help="Batch mode: images per sampler call (default sample.batch_size)."
                        )] = None,
                        dws: Annotated[Optional[bool], typer.Option(
                            "--dws/--no-dws", help="Fuse the split's prior, RUN/<split>/prior (DWS or "
                                                   "sample.fusion; default: when there is one).")] = None,
                        category: Annotated[Optional[str], typer.Option(
                            "--category", help="The object's category: it picks the photo's normalisation and "
                                               "lets a category prior be fused (DWS); needed by a model trained "
                                               "with a category embedding (the demo's is not: the photo decides; "
                                               "its prior knows chair, airplane, car); batch mode: the default of "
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
                        draws: Annotated[Optional[int], typer.Option(
                            "--draws", help="Independent draws joined into the cloud: D x the model's points "
                                            "(D times the sampling time; sample.draws).")] = None,
                        set_: Annotated[Optional[list[str]], typer.Option(
                            "--set", "-s", metavar="KEY=VALUE", help="Config override, e.g. sample.eta=0.")] = None
                        ) -> None:
            ui = get_ui(ctx)
            from pdmcli.inference.batch_plan import is_batch
            from pdmcli.stage import check_count

            check_count("--draws", draws, example="--draws 4")
            set_ = [*(set_ or []), *([f"sample.draws={draws}"] if draws is not None else [])]
            if is_batch(images):
                results = stage.reconstruct_batch(images, run=run, split=split, checkpoint=checkpoint, mask=mask,
                                                  bbox=bbox, out=out, camera=camera, sampler=sampler, steps=steps,
                                                  seed=seed, dws=dws, category=category, batch_size=batch_size,
                                                  segment=segment, mesh=mesh, mesh_method=mesh_method,
                                                  mesh_format=mesh_format, overrides=set_, ui=ui)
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
                                    mesh_format=mesh_format, overrides=set_, ui=ui)
            meshed = f", mesh {res['mesh']}" if res.get("mesh") else ""
            ui.line(f"reconstructed {image} -> {res['ply']} (preview {res['preview']}{meshed}, nfe {res['nfe']}, "
                    f"{res['seconds']:.1f} s)")
            if res.get("mesh_error"):   # the cloud and preview are written, the warning line names why not the mesh
                raise typer.Exit(2)

        return reconstruct

    def reconstruct(self, image: Path, *, run: Path | None = None, split: str | None = None,
                    checkpoint: Path | None = None, mask: Path | None = None, bbox: str | None = None,
                    out: Path | None = None, camera: Path | None = None, sampler: str | None = None,
                    steps: int | None = None, seed: int | None = None, dws: bool | None = None,
                    category: str | None = None,
                    segment: bool = True, mesh: bool = False, mesh_method: str | None = None,
                    mesh_format: str | None = None, overrides: list[str] = (), ui=None) -> dict[str, Any]:
        """The work of ``pdm reconstruct`` (see the module docstring); returns the written paths (``ply``,
        ``preview``, ``automask`` and ``mesh``: None when not written), ``mesh_error`` (why ``--mesh`` gave no
        mesh, else None), ``replaced`` (outputs of an earlier run now overwritten) and stats."""
        import contextlib

        from pdmcli.console import UI
        from pdmcli.inference.outputs import mesh_options, plan_outputs, write_reconstruction
        from pdmcli.stage import check_count

        ui = ui or UI()
        _check_source(run, checkpoint)
        check_count("--steps", steps, example="--steps 50")
        method, suffix = mesh_options(mesh, mesh_method, mesh_format)
        ply = plan_outputs(image, out, mask=mask, camera=camera, segment=segment, mesh_suffix=suffix)
        rec = _load(run, split, checkpoint, dws, list(overrides), sampler, steps, ui)
        with contextlib.ExitStack() as stack:
            bar = []     # opened at the first sampler step: the framing (a segmentation) comes before it

            def progress(done: float) -> None:
                if not bar:
                    bar.append(stack.enter_context(ui.progress("sampling", total=rec.steps, unit="steps")))
                bar[0].set_completed(done * rec.steps)

            res = rec.reconstruct(image, mask=mask, bbox=bbox, camera=camera, category=category, seed=seed,
                                  warn=ui.warn, segment=segment, note=ui.line, progress=progress)
        return write_reconstruction(res, ply, mesh_method=method, mesh_suffix=suffix,
                                    inputs=[mask] if mask is not None else [], ui=ui)

    def reconstruct_batch(self, images: list[str | Path], *, run: Path | None = None, split: str | None = None,
                          checkpoint: Path | None = None, mask: Path | None = None, bbox: str | None = None,
                          out: Path | None = None, camera: Path | None = None, sampler: str | None = None,
                          steps: int | None = None, seed: int | None = None, dws: bool | None = None,
                          category: str | None = None, batch_size: int | None = None, segment: bool = True,
                          mesh: bool = False, mesh_method: str | None = None, mesh_format: str | None = None,
                          overrides: list[str] = (), ui=None) -> list[Any]:
        """Batch mode (module docstring): one :class:`~pdmcli.inference.batch_run.JobResult` per image, in the
        order of :func:`~pdmcli.inference.batch_plan.find_images`, after one line per failed image and the
        summary table. UserError (nothing written, the model not loaded) for bad command-line input."""
        from pdmcli.console import UI
        from pdmcli.inference.batch_plan import assign_categories, plan_batch
        from pdmcli.inference.batch_run import run_batch
        from pdmcli.inference.outputs import mesh_options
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
        method, suffix = mesh_options(mesh, mesh_method, mesh_format)
        jobs = plan_batch(images, out, segment=segment, mesh_suffix=suffix)
        rec = _load(run, split, checkpoint, dws, list(overrides), sampler, steps, ui)
        # A bad --category fails before any work; without one each photo's own decides.
        if category is not None and (note := rec.category_note(category)):
            ui.line(note)
        jobs = assign_categories(jobs, rec.categories if rec.needs_category else [], category)
        return run_batch(rec, jobs, mesh_method=method, mesh_suffix=suffix, seed=seed, batch_size=batch_size,
                         segment=segment, ui=ui)


def _check_source(run: Path | None, checkpoint: Path | None) -> None:
    if (run is None) == (checkpoint is None):
        raise UserError("pdm reconstruct needs exactly one of --run RUN or --checkpoint CKPT, e.g. --run runs/demo "
                        "(the folder pdm demo writes)")


def _load(run: Path | None, split: str | None, checkpoint: Path | None, dws: bool | None, overrides: list[str],
          sampler: str | None, steps: int | None, ui) -> Any:
    """:meth:`Reconstructor.load`, one line per choice it made (the run of a demo folder, the split, the steps)."""
    from pdmcli.inference.reconstructor import Reconstructor

    rec = Reconstructor.load(run, split, checkpoint, dws=dws is not False, overrides=overrides, sampler=sampler,
                             steps=steps, warn=ui.warn)
    if dws and rec.prior is None:   # an explicit --dws that cannot be honoured is refused (the default falls back)
        raise UserError("--dws needs the split's prior, and none is there (pdm train --prior); train it first, or "
                        "reconstruct without it (--no-dws)")
    for note in rec.notes:
        ui.line(note)
    return rec


STAGE = ReconstructCommand()
