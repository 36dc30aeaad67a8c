"""Batch mode of ``pdm reconstruct`` planned (``pdm reconstruct DIR | GLOB | IMAGE...``): which files, what goes
with each, where each writes; nothing here reads a photo or a model.

1. :func:`find_images`: the inputs (files, folders, quoted globs) -> the image files, sorted, without the
   files that belong to another image (``<stem>_mask.png``, ``<stem>.mask.png``) or that ``pdm reconstruct``
   wrote itself (``*.preview.png``, the automatic masks ``*.automask.png``), so a rerun into the input folder
   does not pick up its own outputs as photos.
2. :func:`plan_jobs`: one :class:`ImageJob` per image: its mask and camera (:func:`decide_mask`,
   :func:`decide_camera`: the per-image files beside it) and its output path (``OUTDIR/<stem>.ply``, mirroring
   the sub-folders below the images' common folder; beside the image without ``OUTDIR``); :func:`plan_batch`:
   both, and every output checked before any work.
3. :func:`assign_categories`: each job's category. The loop that frames, samples and writes the jobs is
   :mod:`pdmcli.inference.batch_run`.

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
Nothing here prints: the caller reports failures.
"""

from __future__ import annotations

import glob
import json
import os
from pathlib import Path
from typing import Any, NamedTuple, Sequence

from ..atomic import check_not_input, check_writable
from ..errors import UserError, Worded, marked, option, shown
from ..rundir import check_not_run_file
from .outputs import AUTOMASK_SUFFIX, CLOUD_SUFFIX, output_paths

#: File name endings (lower case) read as images.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Endings of a per-image mask beside ``<stem>.<ext>``, in the order they are looked for.
MASK_SUFFIXES = ("_mask.png", ".mask.png")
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


def plan_batch(images: list[Any], out: Path | None, *, segment: bool, mesh_suffix: str | None) -> list[Any]:
    """The :class:`ImageJob` of every photo ``images`` name (files, folders, globs), each
    output checked: ``out`` must be a folder, no output may be one of the inputs (a photo, its mask or camera
    file), ``out`` must be writable. UserError (one line) before any work."""
    found = find_images(images)
    if out is not None and (out.is_file() or out.suffix.lower() == CLOUD_SUFFIX):
        raise UserError(f"{option('out')} {out}: with a folder or a glob of images {option('out')} is an output "
                        "folder; pass a folder path")
    jobs = plan_jobs(found, out)
    inputs = [(p, "image") for j in jobs for p in (j.image, j.mask, j.camera) if p is not None]
    outputs = [p for j in jobs for p in output_paths(j.out, automask=segment and j.mask is None,
                                                    mesh_suffix=mesh_suffix)]
    check_not_input(outputs, inputs)
    check_not_run_file(outputs)
    if out is not None:
        check_writable(out / "probe.ply", option("out"))
    return jobs
