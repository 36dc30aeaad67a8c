"""``Reconstructor``: a trained model (and the optional DWS prior), loaded once, that turns photos into clouds.

    rec = Reconstructor.from_run("runs/demo/run", split="100pct", overrides=["sample.sampler=ddim"])
    res = rec.reconstruct("photo.png", bbox=(10, 20, 200, 220), category="chair")
    res.points   # (N, 3) float32, in the model's normalised units
    many = rec.reconstruct_many([frame_image(p) for p in paths], seeds=0, batch_size=8)   # one call per 8

The models come from :func:`pdmcli.train.loading.load_for_sampling` (``RUN/<split>/recon`` and, with DWS on,
``RUN/<split>/prior``; or one checkpoint file or training folder), the sampler settings from the run's saved config
plus ``--set``-style overrides. The photo is framed by :func:`pdmcli.inference.framing.frame_image` (mask, crop,
camera); the model's normalisation (stored in the checkpoint) is folded into the crop's camera; a model
trained with a category embedding needs ``category`` (one of the categories stored in its checkpoint).
``reconstruct_many`` samples several framed photos per sampler call, each with its own seeded generator, so
batching changes a photo's cloud by float rounding only. Nothing here writes a file: ``pdm reconstruct``
writes the cloud and the preview.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence


class Reconstruction(NamedTuple):
    """points: (N, 3) float32 CPU tensor in the model's normalised units (those of the training clouds).
    framed: the :class:`~pdmcli.inference.framing.FramedImage` the model saw (mask (H, W), crop, crop_rgb
    (224, 224, 3) uint8, ...). camera: the crop's Camera (batch 1) with the normalisation folded in, on the
    model's device. nfe: network evaluations. seconds: wall time of the sampling loop. dws: whether the prior
    was fused (Dynamic Weighted Sampling)."""

    points: Any
    framed: Any
    camera: Any
    nfe: int
    seconds: float
    dws: bool

    @property
    def mask(self):
        """(H, W) uint8 {0, 1}: the object's mask in the input image."""
        return self.framed.mask

    @property
    def crop(self):
        """The SquareCrop of the input image the model saw."""
        return self.framed.crop

    @property
    def crop_rgb(self):
        """(224, 224, 3) uint8: the crop the model saw."""
        return self.framed.crop_rgb


def category_index(name: str | None, recon: Any, prior: Any = None) -> int | None:
    """Index of ``name`` in the checkpoint's category list; UserError when a model that uses categories gets
    none (or an unknown one). None when neither model uses categories (then ``name`` is ignored). That recon
    and prior share one list is checked when they are loaded (:func:`pdmcli.train.loading.check_prior`)."""
    from pdmcli.errors import UserError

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
    return known.index(name)


class Reconstructor:
    """A reconstruction model, its optional DWS prior and the sampler settings, on one device.

    models: :class:`~pdmcli.train.loading.SamplingModels` (already checked against each other). sample_cfg:
    a :class:`~pdmcli.diffusion.config.SampleConfig` (sampler, steps, DWS schedule). device: where the models
    are."""

    def __init__(self, models: Any, sample_cfg: Any, device: Any) -> None:
        self.recon = models.recon
        self.prior = models.prior
        self.sample_cfg = sample_cfg
        self.device = device

    @classmethod
    def from_run(cls, run: str | Path, split: str = "10pct", *, dws: bool = True, overrides: Sequence[str] = (),
                 warn: Callable[[str], None] | None = None) -> "Reconstructor":
        """The model of ``RUN/<split>/recon`` and, when ``dws`` (fusion on: ``sample.fusion`` says DWS or BDM) and
        ``RUN/<split>/prior`` holds a checkpoint, the split's prior; sampler settings from ``RUN/config.yaml``
        (when present) + ``overrides`` (``"sample.steps=50"``, ...)."""
        from pdmcli.rundir import RunDir
        from pdmcli.train.loading import load_for_sampling, split_prior

        run = Path(run)
        rd = RunDir(run)
        saved = rd.saved_config()                  # None when the run has no config.yaml
        cfg, device = _config(overrides, saved)
        fuse = dws and cfg.sample.fusion != "none"
        models = load_for_sampling(rd.recon(split).path, split_prior(rd, split) if fuse else None, device=device,
                                   warn=warn,
                                   missing_fix=f"run `pdm train --run {run} --split {split}` first or pass "
                                               "--checkpoint")
        return cls(models, cfg.sample, device)

    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path, *, overrides: Sequence[str] = (),
                        warn: Callable[[str], None] | None = None) -> "Reconstructor":
        """The model of one checkpoint file or training folder (no prior: DWS needs a run's ``prior/``);
        sampler settings from the defaults + ``overrides``."""
        from pdmcli.train.loading import load_for_sampling

        cfg, device = _config(overrides, None)
        return cls(load_for_sampling(checkpoint, device=device, warn=warn), cfg.sample, device)

    @property
    def categories(self) -> list[str]:
        """The category names ``reconstruct(category=...)`` accepts (empty when the models use none)."""
        uses = [m for m in (self.recon, self.prior) if m is not None and m.arch.num_categories > 0]
        return list(uses[0].categories) if uses else []

    def reconstruct(self, image: str | Path | Any, *, mask: str | Path | Any | None = None,
                    bbox: str | Sequence[float] | None = None, camera: str | Path | dict | Any | None = None,
                    category: str | None = None, seed: int = 0,
                    warn: Callable[[str], None] | None = None, segment: bool = True) -> Reconstruction:
        """One photo -> one cloud. image: a file or an (H, W, 3|4) uint8 array; mask, bbox, camera, segment: see
        :func:`~pdmcli.inference.framing.frame_image` (a photo without mask or real alpha is segmented
        automatically: ``res.framed.segmentation``); category: the object's category name (needed by a model
        trained with categories); seed: the noise seed (same seed, same cloud)."""
        from .framing import frame_image

        framed = frame_image(image, mask=mask, bbox=bbox, camera=camera, warn=warn, segment=segment)
        return self.reconstruct_framed(framed, category=category, seed=seed)

    def reconstruct_framed(self, framed: Any, *, category: str | None = None, seed: int = 0) -> Reconstruction:
        """:meth:`reconstruct` for an already framed photo (a FramedImage from ``frame_image``)."""
        return self.reconstruct_many([framed], categories=category, seeds=seed, batch_size=1)[0]

    def reconstruct_many(self, framed: Sequence[Any], *, categories: str | None | Sequence[str | None] = None,
                         seeds: int | Sequence[int] = 0, batch_size: int | None = None) -> list[Reconstruction]:
        """Many framed photos -> one Reconstruction each, in order, ``batch_size`` photos per sampler call
        (default ``sample.batch_size``).

        categories: one name for all, or one per photo. seeds: one seed for all, or one per photo. Each photo's
        noise comes from its own generator seeded by its seed alone (the sampler takes one generator per
        sample), so its cloud does not depend on its batch-mates: ``reconstruct_many(fs, seeds=s)[i]`` is
        ``reconstruct_framed(fs[i], seed=s[i])`` up to float rounding: a batched matmul may round the last bit
        differently from a batch of one (about 2e-7 of the cloud's scale after a 5-step CPU run; the noise
        itself is identical). A Reconstruction's ``seconds`` is its batch's sampling time
        divided by the batch's size."""
        framed = list(framed)
        n = len(framed)
        cats = [categories] * n if categories is None or isinstance(categories, str) else list(categories)
        seed_list = [int(seeds)] * n if isinstance(seeds, int) else [int(s) for s in seeds]
        if len(cats) != n or len(seed_list) != n:
            raise ValueError(f"reconstruct_many: {n} photos but {len(cats)} categories and {len(seed_list)} seeds")
        bs = int(batch_size if batch_size is not None else self.sample_cfg.batch_size)
        if bs < 1:
            raise ValueError(f"reconstruct_many: batch_size must be >= 1, got {bs}")
        # Every category is checked before the first sampler call, so a bad one costs no sampling.
        indices = [category_index(c, self.recon, self.prior) for c in cats]
        out: list[Reconstruction] = []
        for lo in range(0, n, bs):
            out.extend(self._sample_batch(framed[lo:lo + bs], indices[lo:lo + bs], seed_list[lo:lo + bs]))
        return out

    def _sample_batch(self, framed: Sequence[Any], cat_indices: Sequence[int | None],
                      seeds: Sequence[int]) -> list[Reconstruction]:
        """One sampler call for B framed photos: images (B, 3, 224, 224), masks (B, 1, 224, 224), cameras with
        the normalisation folded in (B), categories (B,), one generator per photo."""
        import torch

        from pdmcli.diffusion.fusion import fusion_plan
        from pdmcli.diffusion.sampling import sample, scheduler_for
        from pdmcli.diffusion.seeding import generator_for
        from pdmcli.geometry.cameras import Camera
        from pdmcli.models.conditioning import Condition

        recon, prior, device = self.recon, self.prior, self.device
        norm = recon.normalization or {"mean": [0.0, 0.0, 0.0], "scale": 1.0}
        cams = []
        for f in framed:
            c = f.camera.fold_normalization(norm["mean"], norm["scale"])
            cams.append(Camera(c.R, c.T, c.K, c.image_size).to(device))
        images = torch.stack([torch.from_numpy(f.crop_rgb.copy()).permute(2, 0, 1).float().div(255.0)
                              for f in framed]).to(device)
        mask_t = torch.stack([torch.from_numpy(f.crop_mask.astype("float32"))[None] for f in framed]).to(device)
        cat_t = torch.tensor([c if c is not None else 0 for c in cat_indices], dtype=torch.long, device=device)
        cond = Condition(images=images, features=None, camera=Camera.stack(cams), mask=mask_t,
                         category=cat_t if recon.arch.num_categories > 0 else None)
        pcond = Condition(category=cat_t) if prior is not None and prior.arch.num_categories > 0 else None
        scheduler = scheduler_for(recon.diffusion, self.sample_cfg)
        t0 = time.perf_counter()
        res = sample(recon.model, scheduler, cond, recon.arch.num_points,
                     prior=prior.model if prior is not None else None, prior_cond=pcond,
                     fusion=fusion_plan(self.sample_cfg) if prior is not None else None,
                     generator=[generator_for("reconstruct", s) for s in seeds],
                     center_noise=self.sample_cfg.center_noise)
        seconds = (time.perf_counter() - t0) / len(framed)
        points = res.points.float().cpu()
        return [Reconstruction(points[b], f, cams[b], res.nfe, seconds, prior is not None)
                for b, f in enumerate(framed)]


def _config(overrides: Sequence[str], saved: dict | None) -> tuple[Any, Any]:
    """(the resolved Config, its torch device)."""
    from pdmcli.config import resolve_config
    from pdmcli.runner import resolve_device

    cfg = resolve_config([], list(overrides), base=saved)
    return cfg, resolve_device(cfg.device)
