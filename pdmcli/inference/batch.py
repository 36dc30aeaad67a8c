"""Many photos at once (``pdm reconstruct DIR | GLOB | IMAGE...``): which files, what goes with each, the loop.

1. :func:`find_images`: the inputs (files, folders, quoted globs) -> the image files, sorted, without the
   files that belong to another image (``<stem>_mask.png``, ``<stem>.mask.png``) or that ``pdm reconstruct``
   wrote itself (``*.preview.png``, the automatic masks ``*.automask.png``), so a rerun into the input folder
   does not pick up its own outputs as photos.
2. :func:`plan_jobs`: one :class:`ImageJob` per image: its mask and camera (:func:`decide_mask`,
   :func:`decide_camera`: the per-image files beside it) and its output path (``OUTDIR/<stem>.ply``, mirroring
   the sub-folders below the images' common folder; beside the image without ``OUTDIR``).
3. :func:`reconstruct_jobs`: ``batch_size`` jobs at a time: frame each (a bad one becomes a failed
   :class:`JobResult`, the others go on), sample the framed ones in one sampler call
   (:meth:`~pdmcli.inference.reconstructor.Reconstructor.reconstruct_many`), hand each cloud to ``write`` (the
   caller's "write outputs" step); yields one result per job, in order.

Per-image masks: ``<stem>_mask.png``, else ``<stem>.mask.png`` (foreground where gray >= 128), else the
image's alpha channel (when real: some pixel below 255), else the object segmented automatically (GrabCut,
:func:`pdmcli.segmentation.segment_object`; a photo where it finds nothing or the whole frame fails alone),
or with ``segment=False`` the whole image (a warning). A saved ``<stem>.automask.png`` is never read back as a
mask: rename an edited one to ``<stem>_mask.png`` to use it. Per-image cameras: ``<stem>.json`` (the ``--camera``
format), else the canonical camera. Every image gets the same seed, so a photo's cloud is the one
``pdm reconstruct PHOTO --seed S`` gives (up to float rounding). Nothing here prints: the caller reports
failures and progress.
"""

from __future__ import annotations

import glob
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

#: File name endings (lower case) read as images.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Endings of a per-image mask beside ``<stem>.<ext>``, in the order they are looked for.
MASK_SUFFIXES = ("_mask.png", ".mask.png")
#: Ending of the automatic mask ``pdm reconstruct`` saves beside a cloud it segmented the photo for.
AUTOMASK_SUFFIX = ".automask.png"
#: Endings of files that are not inputs: masks and the previews and automatic masks ``pdm reconstruct`` writes.
_NOT_INPUTS = (*MASK_SUFFIXES, ".preview.png", AUTOMASK_SUFFIX)
_GLOB_CHARS = frozenset("*?[")


class ImageJob(NamedTuple):
    """One image of a batch. image: the photo. mask, camera: its mask and camera files (None: the alpha
    channel or the automatic segmentation / the canonical camera). out: the ``.ply`` to write (the preview, and
    any automatic mask or mesh, go beside it). name: how reports
    call it (its path below the images' common folder)."""

    image: Path
    mask: Path | None
    camera: Path | None
    out: Path
    name: str


class JobResult(NamedTuple):
    """The outcome of one job. ok: reconstructed and written. reason: the one-line error when not ok.
    points: the cloud's point count (0 on failure). seconds: framing + its share of the batch's sampling +
    writing. outputs: what ``write`` returned (e.g. ``{"ply": Path, "preview": Path}``)."""

    job: ImageJob
    ok: bool
    reason: str | None
    points: int
    seconds: float
    outputs: dict


def is_batch(inputs: Sequence[str | Path]) -> bool:
    """Whether ``inputs`` asks for batch mode: several paths, a folder, or a pattern that is not a file."""
    if len(inputs) != 1:
        return True
    p = str(inputs[0])
    return Path(p).is_dir() or (not Path(p).exists() and any(c in p for c in _GLOB_CHARS))


def is_image_name(path: str | Path) -> bool:
    """An image by its name: one of IMAGE_SUFFIXES, and not a mask, a preview or an automatic mask (see the
    module docstring)."""
    name = Path(path).name.lower()
    return name.endswith(IMAGE_SUFFIXES) and not name.endswith(_NOT_INPUTS)


def find_images(inputs: Sequence[str | Path]) -> list[Path]:
    """The image files ``inputs`` name, sorted, each once. An input is a file (taken as given: the image loader
    judges it), a folder (its images, not its sub-folders) or a glob (``**`` recurses; quote it so the shell
    does not expand it). UserError (one line) when nothing matches."""
    from pdmcli.errors import UserError

    found: set[Path] = set()
    for item in inputs:
        text = str(item)
        p = Path(text)
        if p.is_dir():
            found.update(c for c in p.iterdir() if c.is_file() and is_image_name(c))
        elif p.exists() or not any(c in text for c in _GLOB_CHARS):
            found.add(p)                   # a missing plain path fails as that image, with the loader's message
        else:
            found.update(Path(m) for m in glob.glob(text, recursive=True) if Path(m).is_file() and is_image_name(m))
    if not found:
        shown = " ".join(str(i) for i in inputs)
        raise UserError(f"pdm reconstruct {shown}: no image matched ({', '.join(s[1:] for s in IMAGE_SUFFIXES)}); "
                        "check the folder or the pattern (quote a glob so the shell does not expand it)")
    return sorted(found)


def decide_mask(image: Path) -> Path | None:
    """The mask file of ``image`` in batch mode: ``<stem>_mask.png`` or ``<stem>.mask.png`` beside it, else None:
    then framing uses the alpha channel, or for a photo without real alpha segments the object automatically
    (:func:`pdmcli.inference.framing.object_mask`, the same rule as one image). The one place a per-image mask
    *file* is chosen; ``<stem>.automask.png`` (what a previous run saved) is deliberately not one."""
    for suffix in MASK_SUFFIXES:
        cand = image.with_name(image.stem + suffix)
        if cand.is_file():
            return cand
    return None


def decide_camera(image: Path) -> Path | None:
    """The camera file of ``image`` in batch mode: ``<stem>.json`` beside it, else None (the canonical view)."""
    cand = image.with_suffix(".json")
    return cand if cand.is_file() else None


def plan_jobs(images: Sequence[Path], out_dir: Path | None) -> list[ImageJob]:
    """One job per image. With ``out_dir``: ``out_dir/<path below the common folder>.ply`` (for one folder:
    ``out_dir/<stem>.ply``); without: ``<image stem>.ply`` beside the image. UserError when two images would
    write one file (e.g. ``a.png`` and ``a.jpg``)."""
    from pdmcli.errors import UserError

    images = [Path(p) for p in images]
    root = Path(os.path.commonpath([str(p.absolute().parent) for p in images])) if images else Path(".")
    jobs, seen = [], {}
    for p in images:
        rel = p.absolute().relative_to(root)
        out = (out_dir / rel).with_suffix(".ply") if out_dir is not None else p.with_suffix(".ply")
        if out in seen:
            raise UserError(f"{seen[out]} and {p} would both be written to {out}; rename one or reconstruct them "
                            "separately")
        seen[out] = p
        jobs.append(ImageJob(p, decide_mask(p), decide_camera(p), out, str(rel)))
    return jobs


def reconstruct_jobs(rec: Any, jobs: Sequence[ImageJob], write: Callable[[Any, ImageJob], dict], *,
                     category: str | None = None, seed: int = 0, batch_size: int | None = None,
                     warn: Callable[[str], None] | None = None, segment: bool = True) -> Iterator[JobResult]:
    """Reconstruct ``jobs`` with ``rec`` (a loaded Reconstructor), ``batch_size`` per sampler call (default
    ``rec.sample_cfg.batch_size``), yielding one JobResult per job in order, a batch at a time.

    write(reconstruction, job) -> dict writes a job's outputs. A UserError while framing or writing one image
    fails that image only (its message is the result's reason); anything else propagates. category: the one
    category of all images (checked before the first sampler call); seed: every image's noise seed.
    warn(message) receives framing warnings, prefixed with the image's name. segment: segment photos without
    mask file or real alpha automatically (:func:`frame_job`)."""
    from pdmcli.errors import UserError

    bs = int(batch_size if batch_size is not None else rec.sample_cfg.batch_size)
    if bs < 1:
        raise ValueError(f"reconstruct_jobs: batch_size must be >= 1, got {bs}")
    for lo in range(0, len(jobs), bs):
        chunk = list(jobs[lo:lo + bs])
        results: list[JobResult | None] = [None] * len(chunk)
        framed, where, spent = [], [], {}
        for k, job in enumerate(chunk):
            t0 = time.perf_counter()
            try:
                framed.append(frame_job(job, warn, segment=segment))
                where.append(k)
            except UserError as err:
                results[k] = JobResult(job, False, str(err), 0, time.perf_counter() - t0, {})
            spent[k] = time.perf_counter() - t0
        recs = rec.reconstruct_many(framed, categories=category, seeds=seed, batch_size=len(framed)) if framed else []
        for k, res in zip(where, recs):
            job = chunk[k]
            t0 = time.perf_counter()
            try:
                outputs = write(res, job)
            except UserError as err:
                results[k] = JobResult(job, False, str(err), 0, spent[k] + res.seconds + time.perf_counter() - t0, {})
            else:
                results[k] = JobResult(job, True, None, int(res.points.shape[0]),
                                       spent[k] + res.seconds + time.perf_counter() - t0, outputs)
        yield from results


def frame_job(job: ImageJob, warn: Callable[[str], None] | None = None, *, segment: bool = True) -> Any:
    """The FramedImage of one job: its image with the mask and camera the plan chose (no mask file and no real
    alpha: segmented automatically unless ``segment`` is False; see ``FramedImage.segmentation``)."""
    from .framing import frame_image

    named = (lambda msg: warn(f"{job.name}: {msg}")) if warn is not None else None
    return frame_image(job.image, mask=job.mask, camera=job.camera, warn=named, segment=segment)
