"""``pdm sample``: one point cloud per test object with the split's trained model, with the split's prior fused
in when ``RUN/<split>/prior/`` holds a checkpoint: ``sample.fusion`` (``--fusion``) ``dws`` (the default),
``bdm`` (BDM's blending) or ``none`` (``--no-dws``: direct sampling); :mod:`pdmcli.diffusion.fusion`.

Outputs the sample set ``RUN/<split>/samples/<NAME>/``: ``<uid>.ply`` (normalised units, as the training
clouds) and ``index.json`` (its fields: :mod:`pdmcli.samplesets.index`, which writes and reads it). Each object's
noise comes from its own generator seeded with (sample.seed, uid), so results do not depend on the batch size
or on which objects were already done. Resumable: objects listed in index.json with their file present are
skipped; index.json is rewritten atomically after every batch. The loop is
:func:`pdmcli.inference.dataset_sampling.write_sample_set`; the models meet the scheduler in
:class:`pdmcli.inference.pipeline.SamplingPipeline`.

``--name NAME`` picks the set; the default is derived from the sampler settings (``ddpm1000-dws``,
``ddpm1000-bdm``, ``ddim50``, the rule is in :mod:`pdmcli.samplesets.names`), so sampling another configuration adds
a set beside the others instead of needing ``--force``. Each set is its own manifest entry ``sample:<split>:<NAME>``.

The options (``--sampler``, ``--steps``, ``--fusion``, ``--guidance``, ``--silhouette``, ``--candidates``,
``--draws``, ``--condition``, ``--limit``) hold for the call that gives them: the set records them in its
index.json, the run's config.yaml does not, so the next ``pdm sample`` without them samples with the run's own
settings again.
``--set sample.KEY=VALUE`` edits the run's config, as for every stage.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import ConfigOption, ForceOption, RunOption, SetOption, SplitOption, check_count, get_ui


class SampleStage:
    name = "sample"
    help = ("Sample a point cloud for every test object with the trained model (the split's prior fused in by "
            "DWS, or BDM / none, when one exists).")
    example = "pdm sample --run runs/demo/run --split 10pct --sampler ddim --steps 50"
    config_sections = ("sample",)
    reads = ("data/", "<split>/recon/", "<split>/prior/")
    writes = ("<split>/samples/<NAME>/",)
    hash_exclude = ("sample.threads",)   # how, not what

    @property
    def cli(self):
        stage = self

        def sample(ctx: typer.Context, run: RunOption, split: SplitOption = "10pct",
                   sampler: Annotated[Optional[str], typer.Option(
                       "--sampler", help="ddpm (the reference, 1000 steps), ddim, dpm or dpm-sde.")] = None,
                   steps: Annotated[Optional[int], typer.Option(
                       "--steps", help="Sampler steps (default: 1000 for ddpm, 50 for ddim, 25 for dpm).")] = None,
                   fusion: Annotated[Optional[str], typer.Option(
                       "--fusion", help="How the split's prior (RUN/<split>/prior) is fused in: dws, bdm or none "
                                        "(sample.fusion).")] = None,
                   dws: Annotated[Optional[bool], typer.Option(
                       "--dws/--no-dws", help="Shorthands for --fusion dws / --fusion none.")] = None,
                   condition: Annotated[str, typer.Option(
                       "--condition", help="image (each object's photo), swapped (each object from the next "
                                           "test object's photo of its category) or none (no photo: the "
                                           "split's prior alone): the last two are the reference rows of pdm "
                                           "eval. Not kept in the run's config: each call says its own.")]
                   = "image",
                   guidance: Annotated[Optional[float], typer.Option(
                       "--guidance", help="Image guidance scale (1 = none; > 1 follows the photo more, two "
                                          "network calls per step; needs train.image_drop > 0).")] = None,
                   silhouette: Annotated[Optional[float], typer.Option(
                       "--silhouette", help="Silhouette guidance strength in [0, 1] (0 = off): each step moves "
                                            "the predicted cloud toward the photo's mask outline.")] = None,
                   candidates: Annotated[Optional[int], typer.Option(
                       "--candidates", help="Draws per object; the one whose projection fits the photo's mask "
                                            "best is kept (K times the sampling time).")] = None,
                   draws: Annotated[Optional[int], typer.Option(
                       "--draws", help="Independent draws joined into each cloud (D x the model's points, D "
                                       "times the sampling time; every reference set too).")] = None,
                   limit: Annotated[Optional[int], typer.Option(
                       "--limit", help="Only the first K test objects (0 = all).")] = None,
                   name: Annotated[Optional[str], typer.Option(
                       "--name", help="Sample set to write, RUN/<split>/samples/NAME/ (default: from the sampler "
                                      "settings, e.g. ddim50-dws).")] = None,
                   models: Annotated[Optional[Path], typer.Option(
                       "--models", help="Sample RUN's data with the models of another run (or pdm demo --out "
                                        "folder): its <split>/recon and <split>/prior, and its sampler settings "
                                        "unless given here (options or --set sample.KEY=...).")] = None,
                   config: ConfigOption = None, set_: SetOption = None, force: ForceOption = False) -> None:
            from pdmcli.rundir import parse_fraction
            from pdmcli.errors import UserError
            from pdmcli.rundir import RunDir
            from pdmcli.runner import execute

            ui = get_ui(ctx)
            parse_fraction(split, "--split")
            check_count("--steps", steps, example="--steps 50")
            check_count("--limit", limit, minimum=0, example="--limit 10 (0 = all)")
            check_count("--candidates", candidates, example="--candidates 4")
            check_count("--draws", draws, example="--draws 2")
            # --set edits the run's config; the options below say this call's sampling only (not kept in
            # RUN/config.yaml, so a later call without them samples with the run's own settings again).
            overrides, options = list(set_ or []), []
            if fusion is not None and dws is not None:
                raise UserError("--fusion and --dws/--no-dws say the same thing; give one of them")
            if dws is not None:
                fusion = "dws" if dws else "none"
            if condition not in ("image", "swapped", "none"):
                raise UserError(f"--condition {condition!r} is not one of image, swapped, none; e.g. "
                                "--condition swapped")
            for key, value in (("sampler", sampler), ("steps", steps), ("limit", limit), ("fusion", fusion),
                               ("condition", condition), ("guidance", guidance), ("silhouette", silhouette),
                               ("candidates", candidates), ("draws", draws)):
                if value is not None:
                    options.append(f"sample.{key}={value}")
            source = None
            if models is not None:
                from pdmcli.inference.other_models import models_source, sampler_overrides

                source, given = models_source(models, run), [o.split("=", 1)[0] for o in overrides + options]
                ui.line(f"models and their sampler settings from {source} (options and --set sample.KEY=... win)")
                options = [*sampler_overrides(source, given), *options]
            if fusion not in (None, "none"):
                _refuse_fusion_without_prior(source or run, split, "--dws" if dws else f"--fusion {fusion}")
            name = _set_name(run, split, name, config, overrides + options, source)
            rd = RunDir(run)
            params = {"split": split, "name": name, **({"models": str(source)} if source is not None else {})}
            res = execute(stage, run=run, config_files=config, overrides=overrides, call_overrides=options,
                          force=force, key=f"sample:{split}:{name}", params=params, ui=ui,
                          clean=[rd.rel(rd.samples_dir(split, name))])
            if not res.skipped and res.outputs:
                o = res.outputs
                ui.info(f"[green]sampled[/green] {o.get('objects')} objects ({o.get('new')} new, nfe "
                        f"{o.get('nfe')}) -> {o.get('dir')}")

        return sample

    def run(self, ctx) -> dict[str, Any]:
        from pdmcli.configtools import to_dict
        from pdmcli.data.dataset import PointCloudDataset
        from pdmcli.errors import UserError
        from pdmcli.inference.loading import category_ids
        from pdmcli.inference.other_models import source_models
        from pdmcli.inference.pipeline import SamplingPipeline
        from pdmcli.inference.dataset_sampling import write_sample_set
        from pdmcli.device import resolve_device
        from pdmcli.rundir import RunDir

        cfg = ctx.config
        sc = cfg.sample
        split = ctx.params["split"]
        name = ctx.params["name"]
        device = resolve_device(cfg.device)
        if sc.threads and device.type == "cpu":
            import torch

            torch.set_num_threads(sc.threads)     # the runner set the run's threads; sampling may want more
        # One loader and one set of checks with pdm reconstruct: a prior that cannot be fused is refused (naming
        # the file and the fix), not silently dropped.
        alone = sc.condition == "none"     # the "prior only" reference: no photo at all
        src = RunDir(ctx.params["models"]) if ctx.params.get("models") else ctx.run   # whose models
        recon, prior = source_models(src, split, prior=sc.fusion != "none" or alone, device=device,
                                     warn=ctx.ui.warn)
        if alone and prior is None and recon.image_drop <= 0:
            raise UserError(f"--condition none needs the split's prior (RUN/{split}/prior/) or a reconstruction "
                            f"model trained with train.image_drop > 0; run `pdm train --run {src.path} --prior "
                            f"--split {split}` first")
        if sc.guidance != 1.0 and recon.image_drop <= 0:
            ctx.ui.warn(f"{recon.path} was trained without train.image_drop: image guidance {sc.guidance:g} uses a "
                        "withheld-image branch it never learned")
        if sc.fusion != "none" and prior is None and not alone:
            ctx.ui.info(f"no prior in RUN/{split}/prior/ (pdm train --prior --split {split}): sampling without "
                        f"{sc.fusion.upper()}")
        pipe = SamplingPipeline.from_models(recon, prior, sc, condition="none" if alone else "image")
        fusion = sc.fusion if pipe.fused else "none"
        dataset = PointCloudDataset(ctx.run.data.path, "test")
        # The data's categories meet the models' by name (recon and prior share one list when both embed one).
        embeds = [m for m in (recon, prior) if m is not None and m.arch.num_categories > 0]
        ids = category_ids(dataset.categories, embeds[0], ctx.run.data.path) if embeds else None
        out_dir = ctx.run.samples_dir(split, name)
        # Batch size and limit do not change an object's cloud; every other sample setting does.
        settings = {k: v for k, v in to_dict(sc).items() if k not in ("batch_size", "limit", "threads")}
        settings["checkpoint"] = str(recon.path.name)
        if src is not ctx.run:
            settings["models"] = str(src.path)
        header = {"settings": settings, "name": name, "split": split, "sampler": sc.sampler, "steps": pipe.steps,
                  "fusion": fusion, "dws": fusion == "dws",
                  "dws_schedule": sc.dws_schedule if fusion == "dws" else None,
                  "checkpoint": _where(recon.path, ctx.run.path),
                  "prior_checkpoint": _where(prior.path, ctx.run.path) if prior is not None else None,
                  "condition": sc.condition, "guidance": sc.guidance, "silhouette": sc.silhouette,
                  "candidates": pipe.candidates, "draws": pipe.draws}
        total = min(sc.limit, len(dataset)) if sc.limit else len(dataset)
        with ctx.ui.progress(f"sample {split}", total=total) as bar:
            res = write_sample_set(pipe, dataset, out_dir, ctx.run.sample_index_path(split, name), header,
                                   seed=sc.seed, sampler=sc.sampler, batch_size=sc.batch_size, device=device,
                                   limit=sc.limit, swapped=sc.condition == "swapped", warn=ctx.ui.warn, progress=bar,
                                   category_ids=ids)
        return {"objects": res.objects, "new": res.new, "nfe": res.nfe, "fusion": fusion, "dws": fusion == "dws",
                "name": name, "dir": str(out_dir.relative_to(ctx.run.path))}


def _where(path: Path, run: Path) -> str:
    """``path`` relative to the run when inside it, else as it is (models of another run)."""
    try:
        return str(Path(path).relative_to(run))
    except ValueError:
        return str(path)


def _refuse_fusion_without_prior(models, split: str, given: str) -> None:
    """An explicit fusion (``--dws``, ``--fusion bdm``) that cannot be honoured is refused, not replaced by
    direct sampling (which the config's default may fall back to, with a line). ``models``: the run (or model
    folder) whose models sample."""
    from pdmcli.errors import UserError
    from pdmcli.inference.other_models import source_has_prior
    from pdmcli.rundir import RunDir

    if not source_has_prior(RunDir(models), split):
        raise UserError(f"{given} needs the split's prior, and {RunDir(models).prior(split).path} holds none; run "
                        f"`pdm train --run {models} --prior --split {split}` first, or sample without it (--no-dws)")


def _set_name(run, split: str, name: str | None, config, overrides: list[str], models: Path | None = None) -> str:
    """The sample set this command writes: ``--name`` checked, or the name derived from the resolved sample
    config and whether ``<split>/prior`` of the models' run holds a checkpoint (the same test ``run`` uses to turn
    DWS on)."""
    from pdmcli.config import resolve_config
    from pdmcli.inference.other_models import source_has_prior
    from pdmcli.rundir import RunDir
    from pdmcli.samplesets.names import check_name, default_name

    rd = RunDir(run)
    rd.sample_sets(split)                      # refuses a split in the layout before named sets (one line)
    if name is not None:
        check_name(name)
        return name
    saved = rd.saved_config() if rd.config_path.is_file() else None
    cfg = resolve_config(list(config or ()), overrides, base=saved)
    has_prior = source_has_prior(RunDir(models or run), split)
    return default_name(cfg.sample, cfg.diffusion.num_train_steps, has_prior)


STAGE = SampleStage()
