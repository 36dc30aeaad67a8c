"""The synthetic-dataset job runner behind :func:`pdmcli.data.synth.synthesize`.

Work is split into jobs (one R2N2 object, or one Pix3D model with its photos). Every job draws its random
numbers from a generator seeded by ``(seed, category, index, stream)`` only, so the bytes written do not
depend on the number of workers or the order in which jobs run. A job writes its files atomically and its
marker (``.synth/<fmt>/<category>/<key>.json``, holding the job's record) last; a rerun skips jobs whose marker
exists, so an interrupted run resumes. The index files (split json, taxonomy, ``pix3d.json``) are written
from the markers once all jobs are done. ``synth.json`` at the root records the parameters; a rerun with
other parameters into the same directory is refused.
"""

from __future__ import annotations

import json
import os
import time
import zlib
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from ... import atomic
from ...errors import DataError, UserError, option

FORMATS = ("r2n2", "pix3d")
MANIFEST = "synth.json"
MARKERS = ".synth"
#: Random streams of one job (so that e.g. the number of views does not change the object).
STREAM_SHAPE, STREAM_VIEWS, STREAM_POINTS, STREAM_PHOTOS, STREAM_SHARES, STREAM_SPLIT = 0, 1, 2, 3, 4, 5
#: R2N2 layouts: pdm's own (ROOT holds everything, a sorted split) or the real downloads' with their quirks.
LAYOUTS = ("pdm", "reference")
#: Photos per Pix3D model are drawn from these counts with these weights (Pix3D reuses models across photos).
PHOTOS_PER_MODEL, PHOTOS_PER_MODEL_P = (1, 2, 3), (0.5, 0.3, 0.2)
#: Every this-many-th Pix3D photo is a truncated one (object crossing the image border).
TRUNCATED_EVERY = 5


class SynthReport(NamedTuple):
    """What :func:`synthesize` did.

    out_dir: the dataset root. fmt: "r2n2" or "pix3d". categories: the category names.
    objects: R2N2 objects or Pix3D photos in the dataset. written / skipped: jobs run now / found done.
    seconds: wall time. index: the main index file (split json or pix3d.json).
    """

    out_dir: Path
    fmt: str
    categories: tuple[str, ...]
    objects: int
    written: int
    skipped: int
    seconds: float
    index: Path


def job_rng(seed: int, category: str, index: int, stream: int) -> np.random.Generator:
    """The generator of one (category, index, stream); independent of everything else in the run."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(category.encode()), index, stream]))


# ------------------------------------------------------------------------------------------ jobs
def _marker(out_dir: Path, fmt: str, category: str, key: str) -> Path:
    return out_dir / MARKERS / fmt / category / f"{key}.json"


def _r2n2_job(job: dict[str, Any]) -> dict[str, Any]:
    from . import r2n2_writer
    from .shapes import make_object

    seed, cat, idx = job["seed"], job["category"], job["index"]
    mesh = make_object(cat, job_rng(seed, cat, idx, STREAM_SHAPE))
    out = Path(job["out_dir"])
    layout = {}
    if job.get("layout") == "reference":   # the downloads' layout (r2n2_writer.reference_plan)
        out = out / r2n2_writer.R2N2_DIR
        layout = {"pc15k": Path(job["out_dir"]) / r2n2_writer.PC15K_DIR, "cloud": job["cloud"] is not None,
                  "mesh_v2": job["mesh_v2"]}
    return r2n2_writer.write_object(out, category=cat, synset=job["synset"], oid=job["key"],
                                    split=job.get("cloud") or job["split"], mesh=mesh, views=job["views"],
                                    view_rng=job_rng(seed, cat, idx, STREAM_VIEWS),
                                    point_rng=job_rng(seed, cat, idx, STREAM_POINTS), **layout)


def _pix3d_job(job: dict[str, Any]) -> dict[str, Any]:
    from . import pix3d_writer
    from .shapes import make_object

    seed, cat, idx = job["seed"], job["category"], job["index"]
    root = Path(job["out_dir"])
    mesh = make_object(cat, job_rng(seed, cat, idx, STREAM_SHAPE))
    fields = pix3d_writer.write_model(root, cat, job["key"], mesh, job_rng(seed, cat, idx, STREAM_POINTS))
    entries = []
    for number in job["photos"]:
        rng = job_rng(seed, cat, number, STREAM_PHOTOS)
        entries.append(pix3d_writer.write_photo(root, category=cat, number=number, mesh=mesh, model_fields=fields,
                                                rng=rng, truncated=number % TRUNCATED_EVERY == 0))
    return {"category": cat, "model": job["key"], "entries": entries,
            "faces": int(len(mesh.faces)), "parts": int(mesh.metadata.get("parts", 0))}


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Run one job and write its marker last. Module level, picklable: the worker entry point."""
    record = (_r2n2_job if job["fmt"] == "r2n2" else _pix3d_job)(job)
    atomic.write_json(Path(job["marker"]), record)
    return record


def _init_worker() -> None:
    # Each worker is one process on one core; torch's own thread pool would oversubscribe.
    import torch

    torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------ planning
def _check_args(fmt: str, categories: Sequence[str], per_category: int, seed: int, views: int,
                workers: int) -> tuple[str, ...]:
    from .shapes import CATEGORY_SYNSETS

    if fmt not in FORMATS:
        raise UserError(f"{option('format')} {fmt!r}: unknown dataset format; use one of {', '.join(FORMATS)}")
    cats = tuple(dict.fromkeys(c.strip() for c in categories if c.strip()))
    unknown = [c for c in cats if c not in CATEGORY_SYNSETS]
    if not cats or unknown:
        raise UserError(f"{option('categories')} {','.join(categories)!s}: unknown or empty; choose from "
                        f"{','.join(CATEGORY_SYNSETS)}")
    if per_category < 1:
        raise UserError(f"{option('per_category')} {per_category}: must be at least 1")
    if seed < 0:
        raise UserError(f"{option('seed')} {seed}: must be a non-negative integer")
    if not 1 <= views <= 24:
        raise UserError(f"{option('views')} {views}: R2N2 has 1 to 24 views per object; pick a value in that range")
    if workers < 1:
        raise UserError(f"{option('workers')} {workers}: must be at least 1")
    return cats


def reference_plan(cat: str, per_category: int, seed: int, test_per_category: int | None = None):
    """The :func:`~.r2n2_writer.reference_plan` of one category (a pure function of its arguments)."""
    from . import r2n2_writer

    ids = [r2n2_writer.object_id(seed, cat, i) for i in range(per_category)]
    return r2n2_writer.reference_plan(ids, job_rng(seed, cat, 0, STREAM_SPLIT), test_per_category)


def _plan(out_dir: Path, fmt: str, cats: tuple[str, ...], per_category: int, seed: int,
          views: int, test_per_category: int | None = None, layout: str = "pdm") -> list[dict[str, Any]]:
    from . import pix3d_writer, r2n2_writer
    from .shapes import CATEGORY_SYNSETS

    jobs = []
    for cat in cats:
        synset = CATEGORY_SYNSETS[cat]
        if fmt == "r2n2":
            ids = [r2n2_writer.object_id(seed, cat, i) for i in range(per_category)]
            train = set(r2n2_writer.split_ids(ids, test_per_category)["train"])
            plan = reference_plan(cat, per_category, seed, test_per_category) if layout == "reference" else None
            for i, oid in enumerate(ids):
                job = {"fmt": fmt, "category": cat, "synset": synset, "index": i, "key": oid, "seed": seed,
                       "views": views, "split": "train" if oid in train else "test"}
                if plan is not None:
                    job.update(layout=layout, split="test" if oid in plan.test else "train",
                               cloud=plan.cloud[oid], mesh_v2=oid in plan.mesh_v2)
                jobs.append(job)
        else:
            rng = job_rng(seed, cat, 0, STREAM_SHARES)
            number, model = 1, 0
            while number <= per_category:
                k = int(rng.choice(PHOTOS_PER_MODEL, p=PHOTOS_PER_MODEL_P))
                photos = list(range(number, min(number + k, per_category + 1)))
                jobs.append({"fmt": fmt, "category": cat, "synset": synset, "index": model, "seed": seed,
                             "key": pix3d_writer.model_name(cat, model), "photos": photos})
                number += len(photos)
                model += 1
    for job in jobs:
        job["out_dir"] = str(out_dir)
        job["marker"] = str(_marker(out_dir, fmt, job["category"], job["key"]))
    return jobs


def _check_manifest(out_dir: Path, params: dict[str, Any]) -> None:
    path = out_dir / MANIFEST
    if not path.exists():
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: unreadable synth manifest ({err}); delete the directory and rerun") from err
    keys = list(params) + [k for k in ("test_per_category", "layout") if k not in params]   # optional: absent = default
    old_params = {k: old.get(k) for k in keys}
    new_params = {k: params.get(k) for k in keys}
    if old_params != new_params:
        diff = ", ".join(f"{k}={old_params[k]!r} (now {new_params[k]!r})" for k in keys
                         if old_params[k] != new_params[k])
        raise UserError(f"{out_dir}: holds a synthetic dataset made with {diff}; choose another output "
                        "directory or rerun with the same parameters")


# ------------------------------------------------------------------------------------------ entry point
def synthesize(out_dir: str | os.PathLike, fmt: str = "r2n2", categories: Sequence[str] = ("chair",),
               per_category: int = 10, seed: int = 0, views: int = 24, workers: int = 1,
               progress: Callable[[int, int], None] | None = None,
               test_per_category: int | None = None, layout: str = "pdm") -> SynthReport:
    """Generate a synthetic dataset in the R2N2 or the Pix3D layout. See :mod:`pdmcli.data.synth`."""
    t0 = time.perf_counter()
    cats = _check_args(fmt, categories, per_category, seed, views, workers)
    if test_per_category is not None:
        if fmt != "r2n2":
            raise UserError(f"{option('test_per_category')} sets the R2N2 split; Pix3D's split is the 80/20 rule in "
                            "json order")
        if not 1 <= test_per_category < per_category:
            raise UserError(f"{option('test_per_category')} {test_per_category}: must be at least 1 and below "
                            f"{option('per_category')} {per_category}")
    if layout not in LAYOUTS:
        from ...errors import clip

        raise UserError(f"{option('layout')} {clip(layout)!r}: unknown layout; use one of {', '.join(LAYOUTS)}")
    if layout != "pdm" and fmt != "r2n2":
        raise UserError(f"{option('layout')} {layout}: the R2N2 downloads' layout; use it with {option('format')} "
                        "r2n2 (Pix3D has one layout)")
    out = Path(out_dir)
    params = {"format": fmt, "categories": list(cats), "per_category": per_category, "seed": seed,
              "views": views if fmt == "r2n2" else None}
    if test_per_category is not None:    # absent for the default 80/20 split (older manifests have none)
        params["test_per_category"] = int(test_per_category)
    if layout != "pdm":                  # absent for pdm's own layout (older manifests have none)
        params["layout"] = layout
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory; choose another output directory")
    _check_manifest(out, params)
    atomic.write_json(out / MANIFEST, {**params, "generator": "pdm synth", "complete": False})

    jobs = _plan(out, fmt, cats, per_category, seed, views, test_per_category, layout)
    todo = [j for j in jobs if not Path(j["marker"]).exists()]
    total, done = len(jobs), len(jobs) - len(todo)
    if progress is not None:
        progress(done, total)
    if workers == 1 or len(todo) <= 1:
        for job in todo:
            run_job(job)
            done += 1
            if progress is not None:
                progress(done, total)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, len(todo)), initializer=_init_worker) as pool:
            for _ in pool.imap_unordered(run_job, todo):
                done += 1
                if progress is not None:
                    progress(done, total)

    records = [json.loads(Path(j["marker"]).read_text(encoding="utf-8")) for j in jobs]
    if layout == "reference":
        from . import r2n2_writer
        from .shapes import CATEGORY_SYNSETS

        plans = {CATEGORY_SYNSETS[c]: reference_plan(c, per_category, seed, test_per_category) for c in cats}
        r2n2_writer.write_reference_index(out / r2n2_writer.R2N2_DIR, plans,
                                          {CATEGORY_SYNSETS[c]: c for c in cats}, views)
        index = out / r2n2_writer.R2N2_DIR / "R2N2_split.json"
    else:
        index = _write_index(out, fmt, cats, records, test_per_category)
    objects = sum(len(r["entries"]) for r in records) if fmt == "pix3d" else len(records)
    atomic.write_json(out / MANIFEST, {**params, "generator": "pdm synth", "complete": True, "objects": objects})
    return SynthReport(out, fmt, cats, objects, len(todo), len(jobs) - len(todo), time.perf_counter() - t0, index)


def _write_index(out: Path, fmt: str, cats: tuple[str, ...], records: list[dict[str, Any]],
                 test_per_category: int | None = None) -> Path:
    from . import r2n2_writer
    from .shapes import CATEGORY_SYNSETS

    if fmt == "r2n2":
        ids: dict[str, list[str]] = {CATEGORY_SYNSETS[c]: [] for c in cats}
        for r in records:
            ids[r["synset"]].append(r["id"])
        r2n2_writer.write_index(out, ids, {CATEGORY_SYNSETS[c]: c for c in cats}, test_per_category)
        return out / "splits" / "r2n2_split.json"
    entries = sorted((e for r in records for e in r["entries"]),
                     key=lambda e: (cats.index(e["category"]), e["img"]))
    atomic.write_json(out / "pix3d.json", entries)
    return out / "pix3d.json"
