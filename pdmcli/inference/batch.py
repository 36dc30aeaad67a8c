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

Per-image categories (a model with a category embedding; :func:`assign_categories`): the ``"category"`` field of
``<stem>.json`` beside the image (the camera file, which may hold only that field), else the name of the
image's folder when it is one of the model's categories (``photos/chair/a.jpg``), else ``--category``. An image
whose category is missing or unknown fails alone; when no image has one the whole batch is refused before any
work, with one line saying how to give them. A model without a category embedding needs none.

Per-image masks: ``<stem>_mask.png``, else ``<stem>.mask.png`` (foreground where gray >= 128), else the
image's alpha channel (when real: some pixel below 255), else the object segmented automatically (GrabCut,
:func:`pdmcli.imaging.segmentation.segment_object`; a photo where it finds nothing or the whole frame fails alone),
or with ``segment=False`` the whole image (a warning). A saved ``<stem>.automask.png`` is never read back as a
mask: rename an edited one to ``<stem>_mask.png`` to use it. Per-image cameras: ``<stem>.json`` (the ``--camera``
format), else a ShapeNet render's own row (``rendering_metadata.txt`` beside it), else the canonical camera.
Every image gets the same seed, so a photo's cloud is the one ``pdm reconstruct PHOTO --seed S`` gives (up to
float rounding). Nothing here prints: the caller reports
failures and progress.
"""

from __future__ import annotations

import glob
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

from ..errors import UserError, Worded, marked, option, shown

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
    any automatic mask or mesh, go beside it). name: how reports call it (its path below the images' common
    folder). category: its category (None: none given or needed); category_from: where it came from
    (``"a.json"``, ``"folder chair/"``, ``"--category"``), or why it has none (:func:`assign_categories`)."""

    image: Path
    mask: Path | None
    camera: Path | None
    out: Path
    name: str
    category: str | None = None
    category_from: str | None = None


class JobResult(NamedTuple):
    """The outcome of one job. ok: reconstructed and written. reason: the one-line error when not ok (a
    :class:`~pdmcli.errors.Worded`: the CLI words it as its options).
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
        from pdmcli.errors import clip

        shown = clip(" ".join(str(i) for i in inputs), 200)
        deeper = next((Path(i) for i in inputs if Path(i).is_dir() and any(
            c.is_file() and is_image_name(c) for c in Path(i).rglob("*"))), None)
        if deeper is not None:
            raise UserError(f"pdm reconstruct {shown}: no image directly in {deeper}, but its sub-folders hold some; "
                            f"pass '{deeper}/**/*' (quoted) to take them all")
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


def _file_category(camera: Path | None) -> tuple[Any, bool]:
    """``(value, found)``: the ``"category"`` field of an image's ``<stem>.json``. A missing or unreadable
    file, or one without the field, is ``(None, False)`` (an unreadable one fails the image when it is framed,
    with the camera's message)."""

    if camera is None:
        return None, False
    try:
        data = json.loads(camera.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None, False
    if isinstance(data, dict) and "category" in data:
        return data["category"], True
    return None, False


def assign_categories(jobs: Sequence[ImageJob], known: Sequence[str], default: str | None) -> list[ImageJob]:
    """Each job with its category (the module docstring's rule): its ``<stem>.json`` field, else its folder's
    name when that is in ``known``, else ``default`` (``--category``). ``known``: the model's categories; empty
    for a model without a category embedding (then every job keeps None: the image decides).

    A job whose category is missing, not a string, or not in ``known`` keeps ``category`` as found and
    ``category_from`` saying why (:func:`category_problem` then fails it alone). UserError (one line, before
    any work) when the model needs categories and not one job has any."""

    if not known:
        return list(jobs)
    out = []
    for job in jobs:
        value, found = _file_category(job.camera)
        if found:
            out.append(job._replace(category=value, category_from=job.camera.name))
        elif job.image.parent.name in known:
            out.append(job._replace(category=job.image.parent.name, category_from=f"folder {job.image.parent.name}/"))
        elif default is not None:
            out.append(job._replace(category=default, category_from=Worded(option("category"))))
        else:
            out.append(job._replace(category=None, category_from=None))
    if all(j.category_from is None for j in out):
        raise UserError(f"this model was trained with a category per object and none of the {len(out)} images "
                        f"has one: pass {option('category')} NAME for all (one of {', '.join(known)}), or per image "
                        f'{{"category": "{known[0]}"}} in <stem>.json beside it or a sub-folder named by its '
                        f"category (photos/{known[0]}/a.jpg)")
    return out


def category_problem(job: ImageJob, known: Sequence[str]) -> str | None:
    """Why ``job`` cannot be reconstructed by a model with categories ``known`` (one line), or None."""

    if not known:
        return None
    if job.category_from is None:
        return Worded(f"no category (the model needs one): put {{\"category\": \"{known[0]}\"}} in "
                      f"{job.image.with_suffix('.json').name} beside it, move it into a sub-folder named by its "
                      f"category, or pass {option('category')}")
    if not isinstance(job.category, str) or job.category not in known:
        return Worded(f"category {shown(job.category)} from {marked(job.category_from)} is not one the model was "
                      f"trained on; use one of {', '.join(known)}")
    return None


def plan_jobs(images: Sequence[Path], out_dir: Path | None) -> list[ImageJob]:
    """One job per image. With ``out_dir``: ``out_dir/<path below the common folder>.ply`` (for one folder:
    ``out_dir/<stem>.ply``); without: ``<image stem>.ply`` beside the image. UserError when two images would
    write one file (e.g. ``a.png`` and ``a.jpg``)."""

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
                     seed: int | None = None, batch_size: int | None = None, warn: Callable[[str], None] | None = None,
                     segment: bool = True, on_framed: Callable[[int], None] | None = None,
                     on_sampled: Callable[[float], None] | None = None) -> Iterator[JobResult]:
    """Reconstruct ``jobs`` with ``rec`` (a loaded Reconstructor), ``batch_size`` per sampler call (default
    ``rec.sample_cfg.batch_size``), yielding one JobResult per job in order, a batch at a time.

    write(reconstruction, job) -> dict writes a job's outputs. A UserError while framing or writing one image,
    or a category problem (:func:`category_problem`), fails that image only (its message is the result's
    reason); anything else propagates. Each job's category is its own (:func:`assign_categories`); seed: every
    image's noise seed. warn(message) receives framing warnings, prefixed with the image's name. segment:
    segment photos without mask file or real alpha automatically (:func:`frame_job`). on_framed(n): called
    after each image is framed (or failed), with the images framed so far; on_sampled(done): the images
    sampled so far, fractions included (progress bars)."""

    bs = int(batch_size if batch_size is not None else rec.sample_cfg.batch_size)
    if bs < 1:
        raise ValueError(f"reconstruct_jobs: batch_size must be >= 1, got {bs}")
    known = rec.categories if rec.needs_category else []
    for lo in range(0, len(jobs), bs):
        chunk = list(jobs[lo:lo + bs])
        results: list[JobResult | None] = [None] * len(chunk)
        framed, where, spent = [], [], {}
        for k, job in enumerate(chunk):
            t0 = time.perf_counter()
            problem = category_problem(job, known)
            try:
                if problem is not None:
                    raise UserError(problem)
                framed.append(rec.identify(frame_job(job, warn, segment=segment, fill=rec.fill), job.image))
                where.append(k)
            except UserError as err:
                results[k] = JobResult(job, False, Worded(err), 0, time.perf_counter() - t0, {})
            spent[k] = time.perf_counter() - t0
            if on_framed is not None:
                on_framed(lo + k + 1)
        tick = None if on_sampled is None else (lambda done, lo=lo, skipped=len(chunk) - len(framed):
                                               on_sampled(lo + skipped + done))
        cats = [chunk[k].category if known else None for k in where]
        recs = rec.reconstruct_many(framed, categories=cats, seeds=seed, batch_size=len(framed),
                                    progress=tick) if framed else []
        if on_sampled is not None:
            on_sampled(lo + len(chunk))
        for k, res in zip(where, recs):
            job = chunk[k]
            t0 = time.perf_counter()
            try:
                outputs = write(res, job)
            except UserError as err:
                results[k] = JobResult(job, False, Worded(err), 0, spent[k] + res.seconds + time.perf_counter() - t0, {})
            else:
                results[k] = JobResult(job, True, None, int(res.points.shape[0]),
                                       spent[k] + res.seconds + time.perf_counter() - t0, outputs)
        yield from results


def frame_job(job: ImageJob, warn: Callable[[str], None] | None = None, *, segment: bool = True,
              fill: str = "black") -> Any:
    """The FramedImage of one job: its image with the mask and camera the plan chose (no mask file and no real
    alpha: segmented automatically unless ``segment`` is False; see ``FramedImage.segmentation``), the
    background filled as ``fill`` says (the model's, :attr:`Reconstructor.fill`)."""
    from .framing import frame_image

    named = (lambda msg: warn(f"{job.name}: {msg}")) if warn is not None else None
    return frame_image(job.image, mask=job.mask, camera=job.camera, warn=named, segment=segment, fill=fill)
