"""The training loop: ε-MSE on ``x_t = sqrt(ᾱ_t) x_0 + sqrt(1 - ᾱ_t) ε`` (paper §3.4, docs/design.md §4).

What a :class:`Trainer` owns, and why it resumes exactly
---------------------------------------------------------
* Data order: :class:`~pdmcli.train.batch_order.ResumableBatchSampler` — batch ``k`` is a pure function of
  ``(seed, k)``. Noise, timesteps and point subsets: :func:`~pdmcli.train.batches.draw_training_noise`, a pure
  function of ``(seed, k, position)``. The DataLoader gets its own generator, so creating it draws nothing
  from the global RNG.
* Checkpoints (:mod:`pdmcli.checkpoint`) hold the model, AdamW, the LR schedule, the EMA, the fp16 loss
  scaler, every global RNG state and the step. A killed run rerun with the same command loads the newest
  loadable checkpoint, truncates ``metrics.jsonl`` back to it, and continues; on CPU the final weights equal
  those of an uninterrupted run bit for bit.
* SIGINT/SIGTERM: the current step finishes, a checkpoint is written, and ``KeyboardInterrupt`` is raised
  (the runner records "interrupted"; the CLI says to rerun). A second signal stops at once.
* Data parallel (:mod:`pdmcli.train.distributed`): the loss is computed inside one ``nn.Module``
  (:class:`DenoisingObjective`) so DDP sees every parameter that takes a gradient (including a trainable
  image encoder); ranks agree on stopping through the all-reduce of the step loss; only rank 0 writes.

Outputs in ``out_dir``: ``checkpoints/step-XXXXXXXX.pt``, ``metrics.jsonl`` (one record per ``log_every``
steps: step, loss, lr, it_s, grad_norm, and val_loss when evaluated), and ``model.safetensors`` at the end
(the EMA weights when an EMA is kept).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import torch
from torch import nn

from ..atomic import read_jsonl, write_text, append_jsonl
from ..checkpoint import (capture_rng, check_architecture, export_safetensors, list_checkpoints, load_latest,
                          restore_rng, save_checkpoint)
from ..console import UI
from ..diffusion.schedulers import DDPMScheduler, make_scheduler
from ..diffusion.seeding import derive_seed
from ..rundir import ModelDir
from ..models.conditioning import condition_from_batch
from ..data.dataset import batch_to
from .batches import ConditionDrops, draw_condition_drops, draw_training_noise
from .config import TrainConfig
from .feature_cache import FeatureCache, build_feature_cache, encode_batch_images, keyed_collate
from .distributed import DistInfo, all_reduce_sum, wrap
from .step import TrainStep, resolve_precision  # noqa: F401 (resolve_precision: re-exported)
from .batch_order import ResumableBatchSampler
from ..eval.metrics import score_clouds
from ..inference.pipeline import SamplingPipeline


class TrainResult(NamedTuple):
    """step: steps done; loss / val_loss: the last logged values (None if never computed); checkpoint: the
    newest checkpoint; weights: the exported safetensors (None until training finished)."""

    step: int
    total_steps: int
    loss: float | None
    val_loss: float | None
    checkpoint: Path | None
    weights: Path | None


class DenoisingObjective(nn.Module):
    """``mean((target - model(x_t, t, cond))²)`` for one micro-batch, the target ε unless the scheduler's
    ``prediction_type`` says otherwise; image features included (so DDP tracks the encoder's parameters too)."""

    def __init__(self, model: nn.Module, scheduler: DDPMScheduler, conditioning: str, use_category: bool,
                 feature_cache: FeatureCache | None = None):
        super().__init__()
        self.model = model
        self.scheduler = scheduler
        self.conditioning, self.use_category = conditioning, use_category
        self.feature_cache = feature_cache   # a frozen encoder's per-image features (None: encode every call)

    def forward(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, batch: dict[str, Any],
                drops: ConditionDrops | None = None) -> torch.Tensor:
        features = encode_batch_images(self.model, batch, self.feature_cache) if self.conditioning == "image" else None
        cond = condition_from_batch(batch, conditioning=self.conditioning, use_category=self.use_category,
                                    features=features, drops=drops)
        x_t = self.scheduler.add_noise(x0, noise, t)
        out = self.model(x_t, t, cond)
        return (out.float() - self.scheduler.training_target(x0, noise, t)).pow(2).mean()


def compile_model(model: nn.Module) -> None:
    """``torch.compile`` the model's forward in place (``train.compile``): the module, its parameter names and
    its checkpoints stay the same, and every call of the module (training, validation, the samplers) goes
    through the compiled forward; ``encode_image`` is not compiled. A ConfigError where this torch has no
    ``torch.compile``."""
    if not hasattr(model, "compile") or not hasattr(torch, "compile"):
        from ..errors import ConfigError

        raise ConfigError("train.compile: this torch has no torch.compile; set train.compile: false")
    model.compile()


def resolve_num_workers(value: int | str, device: torch.device) -> int:
    """Data-loader workers for ``train.num_workers``: an integer as given; ``auto`` = 0 on CPU (workers
    compete with the training step for the cores, which a small CPU model needs all of), min(8, CPUs / 2) on
    CUDA."""
    if value != "auto":
        return int(value)
    if device.type != "cuda":
        return 0
    return max(1, min(8, (os.cpu_count() or 2) // 2))


def split_validation(n: int, fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """(train, val) item indices: a seeded random ``floor(fraction * n)`` of the n items is held out (never
    all of them). A training set too small for one item at that fraction gets no validation: at the demo's
    10pct (9 items, 3 per category) holding one out would take a category's object away from training."""
    n_val = min(n - 1, int(math.floor(fraction * n + 1e-9))) if fraction > 0 else 0
    if n_val <= 0:
        return list(range(n)), []
    g = torch.Generator().manual_seed(derive_seed("val-split", seed))
    val = sorted(torch.randperm(n, generator=g)[:n_val].tolist())
    held = set(val)
    return [i for i in range(n) if i not in held], val


class Trainer:
    """Train ``model`` on ``dataset`` for ``total_steps`` optimiser steps into ``out_dir``.

    model: a PDM (``model(x_t, t, cond)``, ``encode_image``). dataset: map-style, items as in
    :class:`pdmcli.data.dataset.PointCloudDataset`; collate: its collate function. conditioning: ``image`` or
    ``none`` (the prior). num_points: points per cloud fed to the model. checkpoint_state: extra plain
    values stored in every checkpoint (``config``, ``config_hash``, ``arch`` — the architecture dict that a
    resume is checked against). val_dataset: a separate validation set (e.g. the data's object-level "val"
    split); without one, ``cfg.val_fraction`` of the training items is held out (by item: with several views
    per object, views of one object may fall on both sides).
    """

    def __init__(self, model: nn.Module, dataset: Any, collate: Callable, *, cfg: TrainConfig,
                 scheduler: DDPMScheduler, total_steps: int, seed: int, out_dir: str | Path,
                 conditioning: str, use_category: bool, num_points: int, dist: DistInfo | None = None,
                 ui: UI | None = None, checkpoint_state: dict[str, Any] | None = None,
                 val_dataset: Any = None):
        self.cfg, self.scheduler = cfg, scheduler
        self.total_steps, self.seed = int(total_steps), int(seed)
        self.out_dir = Path(out_dir)
        self.dist = dist or DistInfo()
        self.device = self.dist.device
        self.ui = ui or UI()
        self.model = model.to(self.device)
        self.dataset, self.collate = dataset, collate
        self.num_points = int(num_points)
        self.conditioning, self.use_category = conditioning, use_category
        self.feature_cache = build_feature_cache(self.model, cfg.feature_cache_mb)   # frozen encoders only
        self.checkpoint_state = dict(checkpoint_state or {})
        self.objective = wrap(DenoisingObjective(self.model, scheduler, conditioning, use_category,
                                                 self.feature_cache), self.dist)
        # The optimiser step (AdamW, schedule, EMA, precision, loss scaler): the one every bench script runs too.
        self.train_step = TrainStep(self.model, self.objective, cfg, self.total_steps, self.device,
                                    distributed=self.dist.enabled)
        ts = self.train_step
        self.optimizer, self.lr_schedule, self.ema = ts.optimizer, ts.lr_schedule, ts.ema
        self.amp_dtype, self.scaler = ts.amp_dtype, ts.scaler
        if cfg.compile:
            compile_model(self.model)
        if val_dataset is not None and len(val_dataset) > 0:
            self.val_dataset = val_dataset
            self.train_idx, self.val_idx = list(range(len(dataset))), list(range(len(val_dataset)))
        else:
            self.val_dataset = dataset
            self.train_idx, self.val_idx = split_validation(len(dataset), cfg.val_fraction, self.seed)
        if not self.train_idx:
            raise ValueError("the training set is empty")
        self._stop_signal: int | None = None

    # ------------------------------------------------------------------ paths
    # The folder's layout is the run directory's (pdmcli.rundir.ModelDir).
    @property
    def checkpoint_dir(self) -> Path:
        return ModelDir(self.out_dir).checkpoints

    @property
    def metrics_path(self) -> Path:
        return ModelDir(self.out_dir).metrics

    @property
    def weights_path(self) -> Path:
        return ModelDir(self.out_dir).weights

    # ------------------------------------------------------------------ state
    def state_dict(self, step: int, sampler: ResumableBatchSampler) -> dict[str, Any]:
        epoch, offset = sampler.position(step)
        return {
            **self.checkpoint_state,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "lr_schedule": self.lr_schedule.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "rng": capture_rng(),
            "extra": {"epoch": epoch, "offset": offset, "total_steps": self.total_steps,
                      "world_size": self.dist.world_size, "seed": self.seed},
        }

    def _resume(self) -> int:
        """Load the newest loadable checkpoint (if any); return the step to continue from."""
        found = load_latest(self.checkpoint_dir, warn=self.ui.warn, map_location=self.device)
        if found is None:
            return 0
        state, path = found
        if "arch" in self.checkpoint_state and "arch" in state:
            check_architecture(state["arch"], self.checkpoint_state["arch"], source=str(path))
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.lr_schedule.load_state_dict(state["lr_schedule"])
        if self.ema is not None and state.get("ema") is not None:
            self.ema.load_state_dict(state["ema"])
        if self.scaler is not None and state.get("scaler") is not None:
            self.scaler.load_state_dict(state["scaler"])
        restore_rng(state["rng"])
        step = int(state["step"])
        if self.dist.is_main:
            # Drop the metrics the killed run logged after this checkpoint: they will be logged again.
            kept = [r for r in read_jsonl(self.metrics_path) if int(r.get("step", 0)) <= step]
            write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in kept))
            self.ui.info(f"[cyan]resume[/cyan] from {path.name} (step {step}/{self.total_steps})")
        return step

    # ------------------------------------------------------------------ signals
    @contextlib.contextmanager
    def _signals(self):
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum, frame):
            if self._stop_signal is not None:     # second signal: stop now
                raise KeyboardInterrupt
            self._stop_signal = signum
            if self.dist.is_main:
                self.ui.warn(f"{signal.Signals(signum).name} received: finishing this step, saving a checkpoint "
                             "(press Ctrl-C again to stop at once)")

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    # ------------------------------------------------------------------ loop
    def fit(self) -> TrainResult:
        # Every global RNG a component might draw from; overwritten by a checkpoint's RNG state on resume.
        random.seed(self.seed)
        np.random.seed(self.seed % 2**32)
        torch.manual_seed(self.seed)
        start = self._resume()
        cfg = self.cfg
        sampler = ResumableBatchSampler(self.train_idx, cfg.batch_size, self.seed, start_step=start,
                                        rank=self.dist.rank, world_size=self.dist.world_size,
                                        grad_accum=cfg.grad_accum)
        last_ckpt = list_checkpoints(self.checkpoint_dir)[-1] if list_checkpoints(self.checkpoint_dir) else None
        loss_val: float | None = None
        val_loss: float | None = None
        if start >= self.total_steps:
            return self._finish(start, sampler, last_ckpt, loss_val, val_loss)

        workers = resolve_num_workers(cfg.num_workers, self.device)
        loader = torch.utils.data.DataLoader(
            self.dataset, batch_sampler=(mb.items for mb in sampler),
            collate_fn=keyed_collate(self.collate, self.feature_cache),   # + image keys for the cache
            num_workers=workers, generator=torch.Generator().manual_seed(self.seed),
            persistent_workers=workers > 0, pin_memory=self.device.type == "cuda")
        self.objective.train()
        step = start
        # Losses and the gradient norm stay on the device between log steps (float64 sums, the same
        # operations as summing Python floats): reading them back every step would stall the GPU queue.
        window_sum: torch.Tensor | float = 0.0
        window_count = 0
        step_loss_all: torch.Tensor | None = None
        shown_loss: float | None = None
        t_log = time.perf_counter()
        steps_since_log = 0
        with self._signals(), self.ui.progress("train", total=self.total_steps) as bar:
            bar.set_completed(start)
            step_loss = 0.0
            for mb, batch in zip(sampler, loader):
                if mb.accum == 0:
                    step_loss = 0.0
                batch = batch_to(batch, self.device)
                nb = draw_training_noise(batch["points"], mb.positions, mb.step, self.seed,
                                         self.scheduler.num_train_steps, self.num_points)
                drops = draw_condition_drops(mb.positions, mb.step, self.seed, cfg.image_drop, cfg.category_drop,
                                             self.device) if self.conditioning == "image" else None
                last_micro = mb.accum == cfg.grad_accum - 1
                loss = self.train_step.accumulate(nb, batch, drops, first=mb.accum == 0, last=last_micro)
                step_loss = step_loss + loss.double() / cfg.grad_accum
                if not last_micro:
                    continue

                grad_norm, lr = self.train_step.update()
                step = mb.step + 1
                steps_since_log += 1

                if self.dist.enabled:
                    # One all-reduce gives the global mean loss and whether any rank was signalled; the ranks
                    # must agree on stopping, so data parallel reads the flag back (one sync per step).
                    flag = torch.tensor([1.0 if self._stop_signal is not None else 0.0], dtype=torch.float64,
                                        device=self.device)
                    shared = all_reduce_sum(torch.cat([step_loss.reshape(1), flag]), self.dist)
                    step_loss_all = shared[0] / self.dist.world_size
                    stop = bool(shared[1] > 0)
                else:
                    step_loss_all, stop = step_loss, self._stop_signal is not None
                window_sum = window_sum + step_loss_all
                window_count += 1

                record: dict[str, Any] | None = None
                if step % cfg.log_every == 0 or step == self.total_steps or stop:
                    now = time.perf_counter()
                    shown_loss = float(window_sum) / window_count                 # the syncs of a log step
                    record = {"step": step, "loss": shown_loss, "lr": lr,
                              "it_s": steps_since_log / max(now - t_log, 1e-9), "grad_norm": float(grad_norm),
                              "time": time.time()}
                    window_sum, window_count, t_log, steps_since_log = 0.0, 0, now, 0
                if self.val_idx and (step % cfg.val_every == 0 or step == self.total_steps):
                    val_loss = self.validate()
                    record = record or {"step": step, "loss": float(step_loss_all), "lr": lr, "time": time.time()}
                    record["val_loss"] = val_loss
                if self._val_cd_due(step):
                    record = record or {"step": step, "loss": float(step_loss_all), "lr": lr, "time": time.time()}
                    record.update(self.validate_cd())
                if record is not None and self.dist.is_main:
                    append_jsonl(self.metrics_path, record)
                extra = {"loss": shown_loss} if val_loss is None else {"loss": shown_loss, "val": val_loss}
                bar.advance(1, **extra)                                 # the loss of the last log step
                if step % cfg.checkpoint_every == 0 or step == self.total_steps or stop:
                    last_ckpt = self._save(step, sampler) or last_ckpt
                if stop:
                    if self.dist.is_main:
                        self.ui.warn(f"interrupted at step {step}/{self.total_steps}; checkpoint "
                                     f"{last_ckpt.name if last_ckpt else '-'} written; rerun the same command "
                                     "to resume")
                    raise KeyboardInterrupt
                if step >= self.total_steps:
                    break
        if step_loss_all is not None:
            loss_val = float(step_loss_all)
        return self._finish(step, sampler, last_ckpt, loss_val, val_loss)

    def _save(self, step: int, sampler: ResumableBatchSampler) -> Path | None:
        if not self.dist.is_main:
            return None
        return save_checkpoint(self.checkpoint_dir, step, self.state_dict(step, sampler),
                               keep_last=self.cfg.keep_last)

    def _finish(self, step: int, sampler: ResumableBatchSampler, last_ckpt: Path | None, loss: float | None,
                val_loss: float | None) -> TrainResult:
        weights = None
        if self.dist.is_main:
            if last_ckpt is None or not last_ckpt.name.endswith(f"{step:08d}.pt"):
                last_ckpt = self._save(step, sampler)
            sd = self.ema.shadow if self.ema is not None else self.model.state_dict()
            meta = {"step": str(step), "ema": str(self.ema is not None)}
            if "arch" in self.checkpoint_state:
                meta["arch"] = json.dumps(self.checkpoint_state["arch"])
            export_safetensors(sd, self.weights_path, metadata=meta)
            weights = self.weights_path
        return TrainResult(step, self.total_steps, loss, val_loss, last_ckpt, weights)

    # ------------------------------------------------------------------ validation
    def _val_cd_due(self, step: int) -> bool:
        every = self.cfg.val_cd_every
        return (every > 0 and bool(self.val_idx) and self.conditioning == "image" and self.dist.is_main
                and (step % every == 0 or step == self.total_steps))

    @torch.no_grad()
    def validate_cd(self) -> dict[str, float]:
        """Mean CD (x1000) / F1 of DDIM-``val_cd_steps`` (eta 1) samples of the first ``val_cd_objects``
        held-out objects against their full ground truth, as ``pdm eval`` scores them; the trajectory of each
        object is seeded from (seed, its position), so the numbers are comparable across steps and runs.

        Sampling draws only from its own generators: the global RNG (and so a resumed run) is untouched."""

        sched = make_scheduler(self.scheduler, "ddim", eta=1.0, timestep_spacing=self.scheduler.timestep_spacing,
                               steps=min(self.cfg.val_cd_steps, self.scheduler.num_train_steps))
        pipe = SamplingPipeline(self.model, sched, self.num_points, use_category=self.use_category)
        idx = self.val_idx[: self.cfg.val_cd_objects]
        batch = batch_to(self.collate([self.val_dataset[i] for i in idx]), self.device)
        cond, _ = pipe.conditions(batch)
        gens = [torch.Generator().manual_seed(derive_seed("val-cd", self.seed, k)) for k in range(len(idx))]
        points = pipe.sample(cond, gens).points.float().cpu().numpy()
        scores = [score_clouds(p, gt) for p, gt in zip(points, batch["points"].float().cpu().numpy())]
        return {"val_cd": float(np.mean([s.cd for s in scores])), "val_f1": float(np.mean([s.f1 for s in scores]))}

    @torch.no_grad()
    def validate(self) -> float:
        """Mean ε-MSE over the held-out items with fixed per-item (t, ε) (comparable across steps), at most
        ``val_batches`` batches of the per-rank micro-batch size; EMA weights are not swapped in.

        The timesteps are spread evenly over [0, T) (stratified, in a fixed shuffled order over the items):
        the ε-MSE ranges from ~1 at small t to ~0 at large t, so a handful of random draws made the validation
        loss a biased, noisy number that could sit far from the training loss."""
        module = self.objective.module if hasattr(self.objective, "module") else self.objective
        was_training = module.training
        module.eval()
        bs = max(1, self.cfg.batch_size // (self.dist.world_size * self.cfg.grad_accum))
        idx = self.val_idx[: bs * self.cfg.val_batches]
        T = self.scheduler.num_train_steps
        order = torch.randperm(len(idx), generator=torch.Generator().manual_seed(derive_seed("val-t", self.seed)))
        stratified = [int((int(k) + 0.5) * T / max(len(idx), 1)) for k in order]
        total, count = 0.0, 0
        try:
            for lo in range(0, len(idx), bs):
                chunk = idx[lo:lo + bs]
                batch = batch_to(self.collate([self.val_dataset[i] for i in chunk]), self.device)
                nb = draw_training_noise(batch["points"], chunk, 0, self.seed, T, self.num_points, stream="val",
                                         timesteps=stratified[lo:lo + bs])
                with self.train_step.autocast():
                    loss = module(nb.x0, nb.t, nb.noise, batch)
                total += float(loss) * len(chunk)
                count += len(chunk)
        finally:
            module.train(was_training)
        return total / max(count, 1)

