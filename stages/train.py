"""``pdm train``: train the image-conditioned reconstruction model, or (``--prior``) the generative prior.

Outputs: ``RUN/<split>/recon/`` or (``--prior``) ``RUN/<split>/prior/`` with ``checkpoints/``, ``metrics.jsonl``
and ``model.safetensors`` (see :mod:`pdmcli.train.trainer`). The prior trains on the split's own training
shapes, as the reference trains its prior on the same subset as the reconstruction model (a prior of all
shapes would hand a 10pct model ten times the shapes the split allows), with ``model.conditioning`` forced to
``none``. Both default to ``--split 10pct``. Steps default to 1000 x the split's percentage (10k / 50k / 100k
for 10 / 50 / 100 %, the prior's as the reconstruction model's, as in the reference). Rerunning an
interrupted ``pdm train`` with the same command resumes from its last checkpoint, and a larger
``--set train.steps=N`` continues a finished one (recorded under ``extended`` in the manifest entry); under
``torchrun --nproc_per_node=K -m pdmcli train ...`` it trains data-parallel with the same global batch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import ConfigOption, ForceOption, RunOption, SetOption, get_ui

DEFAULT_SPLIT = "10pct"


class TrainStage:
    name = "train"
    help = "Train the reconstruction model on a split (or --prior: the unconditional prior)."
    example = "pdm train --run runs/demo --split 10pct  (then: pdm train --run runs/demo --prior --split 10pct)"
    config_sections = ("seed", "data", "model", "diffusion", "train")
    # how, not what: worker counts and the preprocess error policy never change the trained weights
    hash_exclude = ("data.workers", "data.on_error", "train.num_workers", "train.feature_cache_mb")
    # More steps continue a run from its last checkpoint (the cosine stretched to the new end, as a resumed
    # run rebuilds it from the config); fewer, or any other change, still needs --force.
    extendable = ("train.steps",)
    reads = ("data/",)
    writes = ("<split>/recon/", "<split>/prior/")

    @property
    def cli(self):
        stage = self

        def train(ctx: typer.Context, run: RunOption,
                  split: Annotated[Optional[str], typer.Option(
                      "--split", help="Training fraction, e.g. 10pct (default 10pct); the prior trains on the "
                                      "same shapes.")] = None,
                  prior: Annotated[bool, typer.Option("--prior", help="Train the split's unconditional generative "
                                                                      "prior (for DWS / BDM) instead.")] = False,
                  config: ConfigOption = None, set_: SetOption = None, force: ForceOption = False) -> None:
            from pdmcli.rundir import parse_fraction
            from pdmcli.rundir import RunDir
            from pdmcli.runner import execute

            ui = get_ui(ctx)
            split_name = split or DEFAULT_SPLIT
            parse_fraction(split_name, "--split")            # a bad --split is a UserError before any work
            key = RunDir.train_key(split_name, prior)
            res = execute(stage, run=run, config_files=config, overrides=set_, force=force, key=key,
                          params={"split": split_name, "prior": prior}, ui=ui,
                          clean=[RunDir(run).rel(RunDir(run).model(split_name, prior).path)])
            if not res.skipped and res.outputs:
                o = res.outputs
                ui.info(f"[green]trained[/green] {key}: {o.get('step')} steps, loss {o.get('loss')}, "
                        f"val {o.get('val_loss')} -> {o.get('weights')}")

        return train

    def run(self, ctx) -> dict[str, Any]:
        import torch

        from pdmcli.configtools import to_dict
        from pdmcli.data.dataset import PointCloudDataset, collate
        from pdmcli.rundir import parse_fraction
        from pdmcli.diffusion.schedulers import make_scheduler
        from pdmcli.errors import ConfigError
        from pdmcli.models.config import for_role
        from pdmcli.models.pdm import build_model
        from pdmcli.device import resolve_device
        from pdmcli.train import distributed
        from pdmcli.train.trainer import Trainer

        cfg = ctx.config
        split, prior = ctx.params["split"], bool(ctx.params["prior"])
        model_cfg = for_role(cfg.model, prior)
        info = distributed.init(resolve_device(cfg.device))
        try:
            data_dir = ctx.run.data.path
            dataset = PointCloudDataset(data_dir, "train", split)
            val = PointCloudDataset(data_dir, "val") if float(dataset.index.get("val_fraction", 0) or 0) > 0 else None
            if 0 < model_cfg.num_categories < len(dataset.categories):
                raise ConfigError(f"model.num_categories: {model_cfg.num_categories} but the data has "
                                  f"{len(dataset.categories)} categories ({', '.join(dataset.categories)}); set "
                                  f"model.num_categories={len(dataset.categories)} (or 0 for none)")
            total = cfg.train.resolved_steps(parse_fraction(split) * 100)
            scheduler = make_scheduler(cfg.diffusion)      # the forward process of training: a DDPM
            torch.manual_seed(cfg.seed)                    # the same initial weights on every rank and rerun
            model = build_model(model_cfg)
            out = ctx.run.model(split, prior).path
            state = {"kind": "prior" if prior else "recon", "split": split, "arch": to_dict(model_cfg),
                     "diffusion": to_dict(cfg.diffusion), "config": to_dict(cfg),
                     "categories": list(dataset.categories),
                     "normalization": _normalization(dataset)}
            trainer = Trainer(model, dataset, collate, cfg=cfg.train, scheduler=scheduler, total_steps=total,
                              seed=cfg.seed, out_dir=out, conditioning=model_cfg.conditioning,
                              use_category=model_cfg.num_categories > 0, num_points=model_cfg.num_points,
                              dist=info, ui=ctx.ui, checkpoint_state=state, val_dataset=val)
            if info.is_main:
                ctx.ui.info(f"train {'prior' if prior else 'recon'} on {split}: {len(trainer.train_idx)} items "
                            f"({len(trainer.val_idx)} for validation), {total} steps, batch "
                            f"{cfg.train.batch_size}, device {info.device}, world {info.world_size}")
            res = trainer.fit()
        finally:
            distributed.shutdown()
        rel = lambda p: str(Path(p).relative_to(ctx.run.path)) if p else None  # noqa: E731
        return {"step": res.step, "loss": _round(res.loss), "val_loss": _round(res.val_loss),
                "checkpoint": rel(res.checkpoint), "weights": rel(res.weights), "items": len(trainer.train_idx)}


def _normalization(dataset) -> dict[str, Any] | None:
    """What maps the training clouds' normalised units back to the dataset's, per category (the statistics the
    data gave each category's test objects) and typical (their mean), for photos
    (:func:`pdmcli.data.photo_normalization.photo_normalization`). Stored in checkpoints for ``pdm reconstruct``."""
    from pdmcli.data.photo_normalization import photo_normalization

    return photo_normalization(dataset.data_dir)


def _round(x: float | None) -> float | None:
    return None if x is None else round(float(x), 6)


STAGE = TrainStage()
