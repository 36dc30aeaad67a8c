"""``Reconstructor``: a trained model (and the optional DWS prior), loaded once, that turns photos into clouds.

    rec = Reconstructor.from_run("runs/demo", overrides=["sample.sampler=ddim"])   # the demo's run, best split
    rec.notes    # what was chosen: ["using split 100pct of runs/demo/run (...)", ...]
    res = rec.reconstruct("photo.png", bbox=(10, 20, 200, 220), category="chair")
    res.points   # (N, 3) float32, in the model's normalised units
    many = rec.reconstruct_many([rec.frame(p) for p in paths], seeds=0, batch_size=8)   # one call per 8

The models come from :func:`pdmcli.inference.loading.load_for_sampling` (``RUN/<split>/recon`` and, with DWS on,
``RUN/<split>/prior``; or one checkpoint file or training folder), the sampler settings from the run's saved config
plus ``--set``-style overrides. ``from_run`` takes a run directory or the folder of ``pdm demo --out`` (its run
``OUT/run``), and without a split the largest trained fraction (:func:`locate_run`). The photo is framed by
:func:`pdmcli.inference.framing.frame_image` (mask, crop, camera) with the background the model was trained on
(:attr:`Reconstructor.fill`: only the masked object reaches the model); the model's normalisation (stored in
the checkpoint) is folded into the crop's camera; a model trained with a category embedding needs
``category`` (one of the categories stored in its checkpoint; :meth:`Reconstructor.check_category` refuses a
missing or unknown one before any work), a model without one takes none: the image decides.
``reconstruct_many`` samples several framed photos per sampler call, each with its own seeded generator, so
batching changes a photo's cloud by float rounding only. Nothing here writes a file: ``pdm reconstruct``
writes the cloud and the preview.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

from ..errors import UserError, Worded, option, shown
from ..rundir import RunDir, demo_run
from ..config import resolve_config
from ..configtools import deep_merge, from_dict, parse_override, to_dict
from ..diffusion.config import SampleConfig
from ..device import resolve_device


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
    """Index of ``name`` in the checkpoint's category list; UserError when a reconstruction model that uses
    categories gets none (or an unknown one). None when neither model uses categories (then ``name`` is
    ignored), or when only the prior does and no name is given (the photo alone decides; the prior, which
    cannot be fused without its category, is then left out). That recon and prior share one list is checked
    when they are loaded (:func:`pdmcli.inference.loading.check_prior`)."""

    uses = [m for m in (recon, prior) if m is not None and m.arch.num_categories > 0]
    if not uses:
        return None
    known = list(uses[0].categories)
    example = known[0] if known else "NAME"
    if name is None and recon.arch.num_categories == 0:
        return None
    if name is None:
        raise UserError(f"this model ({uses[0].path}) was trained with a category per object: pass the photo's "
                        f"category with {option('category')} NAME (one of {', '.join(known) or 'none recorded'}), e.g. "
                        f"{option('category')} {example}")
    if name not in known:
        raise UserError(f"{option('category')} {shown(name)} is not one the model was trained on; choose one of "
                        f"{', '.join(known)}, e.g. {option('category')} {example}")
    return known.index(name)


def locate_run(run: str | Path, split: str | None = None) -> tuple[Path, str, list[str]]:
    """``(run directory, split, notes)`` for ``--run RUN [--split S]``: ``RUN`` may be the folder of ``pdm demo
    --out`` (its run is ``RUN/run``); without ``split`` the largest training fraction with a finished
    reconstruction model (:meth:`pdmcli.rundir.RunDir.trained_splits`; ``10pct`` when none is trained, so the
    loader's "no trained model" message names it). ``notes``: one line per choice made for the user."""

    run = Path(run)
    notes = []
    inner = demo_run(run)
    if inner is not None:
        notes.append(f"{run} is the folder of pdm demo: using its run {inner}")
        run = inner
    if split is None:
        trained = RunDir(run).trained_splits()
        started = RunDir(run).unfinished_splits() if not trained else []
        if started:   # name the training that was started, not a split never asked for
            raise UserError(f"no finished model in {run}: the training of split {started[-1]} has not finished; "
                            f"rerun `pdm train --run {run} --split {started[-1]}` to resume it (or pass "
                            f"{option('split')} {started[-1]} to use its last checkpoint anyway)")
        split = trained[-1] if trained else "10pct"
        if len(trained) > 1:
            notes.append(Worded(f"using split {split}, the largest trained fraction of {run} (also trained: "
                                f"{', '.join(trained[:-1])}; {option('split')} to choose)"))
        elif trained:
            notes.append(f"using split {split}, the one trained in {run}")
    return run, split, notes


class Reconstructor:
    """A reconstruction model, its optional DWS prior and the sampler settings, on one device.

    models: :class:`~pdmcli.inference.loading.SamplingModels` (already checked against each other). sample_cfg:
    a :class:`~pdmcli.diffusion.config.SampleConfig` (sampler, steps, DWS schedule). device: where the models
    are."""

    def __init__(self, models: Any, sample_cfg: Any, device: Any, notes: Sequence[str] = (), *,
                 normalization: dict | None = None, renders: Any = None, threads: int = 0) -> None:
        from .pipeline import SamplingPipeline

        self.recon = models.recon
        self.prior = models.prior
        self.sample_cfg = sample_cfg
        self.device = device
        #: The models, the scheduler and the fusion, put together once for every photo.
        self.pipeline = SamplingPipeline.from_models(self.recon, self.prior, sample_cfg)
        #: What was chosen for the caller (the run, the split, the sampler's steps): one line each, to print.
        self.notes = list(notes)
        #: The normalisation of photos, per category and typical (:mod:`pdmcli.data.photo_normalization`): the
        #: run's data's when loaded from a run, else the checkpoint's.
        self.normalization = normalization if normalization is not None else self.recon.normalization
        #: The run's own renders (:class:`~pdmcli.inference.known_renders.RunRenders`), None without a run.
        self.renders = renders
        #: torch CPU threads while sampling (0: leave torch's setting), as ``pdm sample`` sets them.
        self.threads = int(threads)

    @classmethod
    def from_run(cls, run: str | Path, split: str | None = None, *, dws: bool = True,
                 overrides: Sequence[str] = (), sampler: str | None = None, steps: int | None = None,
                 warn: Callable[[str], None] | None = None) -> "Reconstructor":
        """The model of ``RUN/<split>/recon`` and, when ``dws`` (fusion on: ``sample.fusion`` says DWS or BDM) and
        ``RUN/<split>/prior`` holds a checkpoint, the split's prior; sampler settings from ``RUN/config.yaml``
        (when present) + ``overrides`` (``"sample.steps=50"``, ...) + ``sampler`` / ``steps``
        (:func:`sampler_settings`). ``run``, ``split``: see :func:`locate_run`."""
        from pdmcli.inference.loading import load_for_sampling, split_prior

        run, split, notes = locate_run(run, split)
        rd = RunDir(run)
        saved = rd.saved_config()                  # None when the run has no config.yaml
        cfg, device, note = _config(overrides, saved, sampler, steps)
        fuse = dws and cfg.sample.fusion != "none"
        models = load_for_sampling(rd.recon(split).path, split_prior(rd, split) if fuse else None, device=device,
                                   warn=warn,
                                   missing_fix=f"run `pdm train --run {run} --split {split}` first or pass "
                                               f"{option('checkpoint')}")
        from pdmcli.data.photo_normalization import photo_normalization

        from .known_renders import RunRenders

        # The run's data normalises a photo exactly as it normalised its test objects (checkpoints written
        # before per-category normalisation hold only one category's).
        return cls(models, cfg.sample, device, notes + ([note] if note else []),
                   normalization=photo_normalization(rd.data.path), renders=RunRenders(rd.data.path),
                   threads=_threads(cfg))

    @classmethod
    def from_pretrained(cls, source: str | Path = "demo", split: str | None = None, *, dws: bool = True,
                        overrides: Sequence[str] = (), sampler: str | None = None, steps: int | None = None,
                        warn: Callable[[str], None] | None = None) -> "Reconstructor":
        """The models of a model folder (:mod:`pdmcli.inference.model_folder`: ``pdm export``,
        :meth:`save_pretrained`), or ``"demo"``: the weights ``pdm demo`` ships (``split`` ``100pct``, the
        default, or ``10pct``), with the demo preset's sampler and the demo data's normalisation. Sampler
        settings: the folder's + ``overrides`` + ``sampler`` / ``steps``; ``dws``: fuse the prior when there is
        one and ``sample.fusion`` is not ``none``. Nothing is unpickled."""
        from pdmcli.inference import demo_weights
        from pdmcli.inference.loading import SamplingModels

        from .model_folder import load_model_folder

        # Read on the CPU: the folder's sampler settings are part of the config that names the device.
        if str(source) == "demo" and not Path(source).exists():
            folder = demo_weights.pretrained(split or "100pct")
            notes = [f"the shipped demo weights, split {split or '100pct'} (pdmcli/assets/demo/MODEL_CARD.md)"]
        else:
            if split is not None:
                raise UserError(f"a model folder holds one split; {option('split')} is for \"demo\" (or a run)")
            folder, notes = load_model_folder(source), []
        cfg, device, note = _config(overrides, {"sample": folder.sample}, sampler, steps)
        fuse = dws and cfg.sample.fusion != "none"
        recon, prior = folder.models
        for m in (recon, prior):
            if m is not None:
                m.model.to(device)
        return cls(SamplingModels(recon, prior if fuse else None), cfg.sample, device,
                   notes + ([note] if note else []), normalization=folder.normalization, threads=_threads(cfg))

    def save_pretrained(self, out: str | Path, *, preprocess_hash: str | None = None) -> Path:
        """Write these models as a model folder ``out`` (:func:`~pdmcli.inference.model_folder.save_model_folder`:
        safetensors + config.json with the sampler settings and the photo normalisation) that
        :meth:`from_pretrained` loads back to the same clouds. Returns ``out``."""
        from .model_folder import save_model_folder

        return save_model_folder(out, self.recon, self.prior, sample=to_dict(self.sample_cfg),
                                 normalization=self.normalization, preprocess_hash=preprocess_hash)

    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path, *, overrides: Sequence[str] = (), sampler: str | None = None,
                        steps: int | None = None, warn: Callable[[str], None] | None = None) -> "Reconstructor":
        """The model of one checkpoint file or training folder (no prior: DWS needs a run's prior), or of a model
        folder (:meth:`from_pretrained`); sampler settings from the defaults + ``overrides`` + ``sampler`` /
        ``steps``."""
        from pdmcli.inference.loading import load_for_sampling

        from .model_folder import is_model_folder

        if is_model_folder(checkpoint):
            return cls.from_pretrained(checkpoint, overrides=overrides, sampler=sampler, steps=steps, warn=warn)
        cfg, device, note = _config(overrides, None, sampler, steps)
        return cls(load_for_sampling(checkpoint, device=device, warn=warn), cfg.sample, device,
                   [note] if note else [], threads=_threads(cfg))

    @classmethod
    def load(cls, run: str | Path | None = None, split: str | None = None, checkpoint: str | Path | None = None, *,
             dws: bool = True, overrides: Sequence[str] = (), sampler: str | None = None, steps: int | None = None,
             warn: Callable[[str], None] | None = None) -> "Reconstructor":
        """:meth:`from_run` when ``run`` is given (``dws``: fuse the split's prior), else :meth:`from_checkpoint`."""
        if run is not None:
            return cls.from_run(run, split, dws=dws, overrides=overrides, sampler=sampler, steps=steps, warn=warn)
        return cls.from_checkpoint(checkpoint, overrides=overrides, sampler=sampler, steps=steps, warn=warn)

    @property
    def categories(self) -> list[str]:
        """The category names ``reconstruct(category=...)`` accepts (empty when the models use none)."""
        uses = [m for m in (self.recon, self.prior) if m is not None and m.arch.num_categories > 0]
        return list(uses[0].categories) if uses else []

    @property
    def needs_category(self) -> bool:
        """Whether a photo needs its category (a reconstruction model with a category embedding); else the
        image decides (a category given anyway lets a prior with categories be fused, DWS)."""
        return self.recon.arch.num_categories > 0

    def check_category(self, name: str | None) -> int | None:
        """:func:`category_index` for these models: the index of ``name``, None for a model without categories;
        UserError (one line saying how to pass it) for a missing or unknown one. Cheap: call it before any
        work on the photo."""
        return category_index(name, self.recon, self.prior)

    def category_note(self, category: str | None) -> str | None:
        """:meth:`check_category` for a model that needs a category (UserError for a missing or unknown one),
        and the line to tell the user how a given or missing one is used, None when there is nothing to say."""
        if self.needs_category:
            self.check_category(category)
        elif category is not None and self.categories:    # only the prior embeds categories
            self.check_category(category)
            return Worded(f"{option('category')} {category} goes to the prior only (DWS); the reconstruction model "
                          "has no category embedding: the image decides")
        elif category is not None:
            return Worded(f"{option('category')} {category} is not used: this model has no category embedding (the "
                          "image decides)")
        elif self.categories and self.prior is not None:
            return Worded(f"no {option('category')}: the prior (which needs one) is not fused; the image alone decides")
        return None

    @property
    def fill(self) -> str:
        """What fills a photo outside its mask (:func:`pdmcli.inference.framing.fill_background`): the
        background the reconstruction model was trained on (``black`` renders, ``photo`` for Pix3D)."""
        return self.recon.background

    @property
    def steps(self) -> int:
        """Sampler steps per photo (the grid's length)."""
        return self.sample_cfg.resolved_steps(self.recon.diffusion.num_train_steps)

    def frame(self, image: str | Path | Any, **options: Any) -> Any:
        """:func:`~pdmcli.inference.framing.frame_image` with this model's :attr:`fill` (options: mask, bbox,
        camera, warn, segment), :meth:`identify`-ed."""
        from .framing import frame_image

        return self.identify(frame_image(image, fill=self.fill, **options), image)

    def identify(self, framed: Any, image: Any) -> Any:
        """``framed`` (the FramedImage of ``image``) with ``known`` set when ``image`` is one of the run's own
        renders (:mod:`pdmcli.inference.known_renders`): it is then sampled as ``pdm sample`` samples that
        object (its category, its split's normalisation, its sample-set seed)."""
        known = self.renders.find(image) if self.renders is not None else None
        return framed._replace(known=known) if known is not None else framed

    def known_note(self, framed: Any, seed: int | None = None) -> str | None:
        """The line that tells the user a photo is one of the run's renders and what that decides, or None."""
        k = framed.known
        if k is None:
            return None
        return Worded(f"this is the render of {k.split} object {k.uid} of {self.renders.data_dir}: sampled as pdm "
                      f"sample does (category {k.category}, its normalisation, seed "
                      f"{self.sample_cfg.seed if seed is None else seed} with the object's uid)")

    def photo_normalization(self, category: str | None, known: Any = None) -> dict:
        """``{"mean": [3], "scale"}`` folded into a photo's camera: a known render's split and category, else the
        category's, else the typical one (:func:`pdmcli.data.photo_normalization.pick`)."""
        from pdmcli.data.photo_normalization import pick

        split = known.split if known is not None and known.category == category else None
        return pick(self.normalization, category, split)

    def reconstruct(self, image: str | Path | Any, *, mask: str | Path | Any | None = None,
                    bbox: str | Sequence[float] | None = None, camera: str | Path | dict | Any | None = None,
                    category: str | None = None, seed: int | None = None,
                    warn: Callable[[str], None] | None = None, segment: bool = True,
                    note: Callable[[str], None] | None = None,
                    progress: Callable[[float], None] | None = None) -> Reconstruction:
        """One photo -> one cloud (what ``pdm reconstruct IMAGE`` runs). image: a file or an (H, W, 3|4) uint8
        array; mask, bbox, camera, segment: see :func:`~pdmcli.inference.framing.frame_image` (a photo without
        mask or real alpha is segmented automatically: ``res.framed.segmentation``); category: the object's
        category name (needed by a model trained with categories, refused before the photo is read when missing
        or unknown; it picks the photo's normalisation and lets a category prior be fused); seed: the noise seed
        (same seed, same cloud; None: 0, or for one of the run's own renders ``sample.seed``, which makes its
        cloud the one ``pdm sample`` drew for that object). warn(line): framing warnings. note(line): what was
        decided for this photo, before it is sampled (how its category is used, a render's own camera row, one
        of the run's own renders). progress(done): the share of the sampling done, after every sampler step."""
        say = note or (lambda line: None)
        decided = self.category_note(category)              # a bad category: refused before the photo is read
        framed = self.frame(image, mask=mask, bbox=bbox, camera=camera, warn=warn, segment=segment)
        # One of the run's own renders brings its category: then what a missing one would mean does not apply.
        if category is None and framed.known is not None:
            decided = None
        for line in (decided, framed.camera_note, self.known_note(framed, seed)):
            if line:
                say(line)
        return self.reconstruct_many([framed], categories=category, seeds=seed, batch_size=1, progress=progress)[0]

    def reconstruct_framed(self, framed: Any, *, category: str | None = None, seed: int | None = None,
                           progress: Callable[[float], None] | None = None) -> Reconstruction:
        """:meth:`reconstruct` for an already framed photo (a FramedImage from ``frame_image``)."""
        return self.reconstruct_many([framed], categories=category, seeds=seed, batch_size=1, progress=progress)[0]

    def reconstruct_many(self, framed: Sequence[Any], *, categories: str | None | Sequence[str | None] = None,
                         seeds: int | None | Sequence[int | None] = None, batch_size: int | None = None,
                         progress: Callable[[float], None] | None = None) -> list[Reconstruction]:
        """Many framed photos -> one Reconstruction each, in order, ``batch_size`` photos per sampler call
        (default ``sample.batch_size``).

        progress(done): called after every sampler step with the photos done so far in this call, counting
        the current batch's share of its steps (a batch of 4 half-way through adds 2.0), so a bar can move
        while one sampler call covers several photos.
        categories: one name for all, or one per photo (None: unknown, or a known render's own). seeds: one
        seed for all, or one per photo (None: see :meth:`reconstruct`). Each photo's noise comes from its own
        generator seeded by its seed alone (a known render's by the seed and its uid, as in its sample set),
        so its cloud does not depend on its batch-mates: ``reconstruct_many(fs, seeds=s)[i]`` is
        ``reconstruct_framed(fs[i], seed=s[i])`` up to float rounding: a batched matmul may round the last bit
        differently from a batch of one (the noise itself is identical). A Reconstruction's ``seconds`` is its
        batch's sampling time divided by the batch's size."""
        framed = list(framed)
        n = len(framed)
        cats = [categories] * n if categories is None or isinstance(categories, str) else list(categories)
        # A known render takes its own category unless one is given.
        cats = [c if c is not None or f.known is None else f.known.category for c, f in zip(cats, framed)] \
            if len(cats) == n else cats
        seed_list = [seeds] * n if seeds is None or isinstance(seeds, int) else list(seeds)
        if len(cats) != n or len(seed_list) != n:
            raise ValueError(f"reconstruct_many: {n} photos but {len(cats)} categories and {len(seed_list)} seeds")
        bs = int(batch_size if batch_size is not None else self.sample_cfg.batch_size)
        if bs < 1:
            raise ValueError(f"reconstruct_many: batch_size must be >= 1, got {bs}")
        # Every category is checked before the first sampler call, so a bad one costs no sampling.
        indices = [category_index(c, self.recon, self.prior) for c in cats]
        out: list[Reconstruction] = []
        for lo in range(0, n, bs):
            size = len(framed[lo:lo + bs])
            tick = None if progress is None else (
                lambda i, total, lo=lo, size=size: progress(lo + size * i / max(total, 1)))
            out.extend(self._sample_batch(framed[lo:lo + bs], cats[lo:lo + bs], indices[lo:lo + bs],
                                          seed_list[lo:lo + bs], tick))
        return out

    def _sample_batch(self, framed: Sequence[Any], cats: Sequence[str | None], cat_indices: Sequence[int | None],
                      seeds: Sequence[int | None], progress: Callable[[int, int], None] | None = None
                      ) -> list[Reconstruction]:
        """One sampler call for B framed photos: images (B, 3, 224, 224), masks (B, 1, 224, 224), cameras with
        the normalisation folded in (B), categories (B,), one generator per photo."""
        import torch

        from pdmcli.diffusion.seeding import generator_for
        from pdmcli.geometry.cameras import Camera

        pipe, device = self.pipeline, self.device
        # A prior with categories cannot be fused without them: the photo alone (no DWS) for this batch.
        fuse = pipe.fused and not (pipe.prior_use_category and any(c is None for c in cat_indices))
        cams, gens = [], []
        for f, name, seed in zip(framed, cats, seeds):
            norm = self.photo_normalization(name, f.known)
            # Folded in float64 and then rounded, as preprocessing stores a record's camera.
            c = f.camera.to(dtype=torch.float64).fold_normalization(norm["mean"], norm["scale"])
            cams.append(c.to(device, torch.float32))
            if f.known is not None:
                gens.append(generator_for(self.sample_cfg.seed if seed is None else seed, f.known.uid))
            else:
                gens.append(generator_for("reconstruct", 0 if seed is None else seed))
        images = torch.stack([torch.from_numpy(f.crop_rgb.copy()).permute(2, 0, 1).float().div(255.0)
                              for f in framed]).to(device)
        mask_t = torch.stack([torch.from_numpy(f.crop_mask.astype("float32"))[None] for f in framed]).to(device)
        cat_t = torch.tensor([c if c is not None else 0 for c in cat_indices], dtype=torch.long, device=device)
        cond, pcond = pipe.photo_conditions(images, mask_t, Camera.stack(cams), cat_t)
        t0 = time.perf_counter()
        with cpu_threads(self.threads if device.type == "cpu" else 0):
            res = pipe.sample(cond, gens, prior_cond=pcond, fuse=fuse, progress=progress)
        seconds = (time.perf_counter() - t0) / len(framed)
        points = res.points.float().cpu()
        return [Reconstruction(points[b], f, cams[b], res.nfe, seconds, fuse)
                for b, f in enumerate(framed)]


def _threads(cfg: Any) -> int:
    """The CPU threads sampling runs on: ``sample.threads``, else the run's ``threads`` (as ``pdm sample``)."""
    return int(cfg.sample.threads or cfg.threads or 0)


@contextlib.contextmanager
def cpu_threads(n: int) -> Iterator[None]:
    """torch's CPU thread count set to ``n`` inside the block and restored after it (0: left as it is)."""
    import torch

    old = torch.get_num_threads()
    if n and n != old:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if n and n != old:
            torch.set_num_threads(old)


def sampler_settings(cfg: Any, sampler: str | None, steps: int | None) -> tuple[list[str], str | None]:
    """The overrides of ``--sampler`` / ``--steps`` over the resolved config ``cfg``, and a note for the user.

    A sampler named without ``--steps`` that is not the config's own runs at *its* default (``sample.steps=0``:
    DDPM the full 1000-step grid, DDIM 50) rather than the other sampler's step count, and the note says so;
    the config's own sampler keeps the config's steps."""
    out: list[str] = []
    note = None
    if sampler is not None:
        out.append(f"sample.sampler={sampler}")
        if steps is None and sampler != cfg.sample.sampler:
            out.append("sample.steps=0")
            n = 0
            if sampler in ("ddpm", "ddim", "dpm", "dpm-sde"):
                from pdmcli.diffusion.config import SampleConfig

                n = SampleConfig(sampler=sampler).resolved_steps(cfg.diffusion.num_train_steps)
            note = Worded(f"{option('sampler')} {sampler} without {option('steps')}: {n} steps, {sampler.upper()}'s "
                          f"default (the config's {cfg.sample.resolved_steps(cfg.diffusion.num_train_steps)} were for "
                          f"{cfg.sample.sampler}; {option('steps')} N to choose)")
    if steps is not None:
        out.append(f"sample.steps={steps}")
    return out, note


def _config(overrides: Sequence[str], saved: dict | None, sampler: str | None = None,
            steps: int | None = None) -> tuple[Any, Any, str | None]:
    """(the Config, its torch device, the note of :func:`sampler_settings`): defaults <- ``saved`` <- ``overrides``
    resolved once, then ``sampler`` / ``steps`` set in its ``sample`` section (validated as that section)."""
    cfg = resolve_config([], list(overrides), base=saved)
    if steps is None and any(o.split("=", 1)[0].strip() == "sample.steps" for o in overrides):
        steps = cfg.sample.steps          # an override's steps are the caller's word, as --steps
    extra, note = sampler_settings(cfg, sampler, steps)
    if extra:
        section = to_dict(cfg.sample)
        for text in extra:
            section = deep_merge(section, parse_override(text)["sample"])
        cfg = dataclasses.replace(cfg, sample=from_dict(SampleConfig, section, "sample"))
    return cfg, resolve_device(cfg.device), note
