"""Batch mode of ``pdm reconstruct`` run and reported: the planned photos (:mod:`pdmcli.inference.batch_plan`)
framed, sampled ``batch_size`` at a time by :meth:`~pdmcli.inference.reconstructor.Reconstructor.reconstruct_many`
and written (:func:`pdmcli.inference.outputs.write_outputs`), with two progress rows (framed, sampled), one line per
failed photo and the summary table ending the run (image, category, status, points, seconds, output below the
outputs' common folder).

Every image gets the same seed, so a photo's cloud is the one ``pdm reconstruct PHOTO --seed S`` gives (up to
float rounding).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

from rich.table import Table
from rich.text import Text

from ..errors import UserError, Worded, cli_wording, marked
from .batch_plan import ImageJob, category_problem
from .outputs import write_outputs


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


def reconstruct_jobs(rec: Any, jobs: Sequence[ImageJob], write: Callable[[Any, ImageJob], dict], *,
                     seed: int | None = None, batch_size: int | None = None, warn: Callable[[str], None] | None = None,
                     segment: bool = True, on_framed: Callable[[int], None] | None = None,
                     on_sampled: Callable[[float], None] | None = None) -> Iterator[JobResult]:
    """Reconstruct ``jobs`` with ``rec`` (a loaded Reconstructor), ``batch_size`` per sampler call (default
    ``rec.sample_cfg.batch_size``), yielding one JobResult per job in order, a batch at a time.

    write(reconstruction, job) -> dict writes a job's outputs. A UserError while framing or writing one image,
    or a category problem (:func:`~pdmcli.inference.batch_plan.category_problem`), fails that image only (its
    message is the result's reason); anything else propagates. Each job's category is its own
    (:func:`~pdmcli.inference.batch_plan.assign_categories`); seed: every image's noise seed. warn(message) receives framing warnings, prefixed with the image's name. segment:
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


def run_batch(rec: Any, jobs: list[Any], *, mesh_method: str | None, mesh_suffix: str | None, seed: int | None,
              batch_size: int | None, segment: bool, ui: Any) -> list[Any]:
    """Reconstruct the planned ``jobs`` (:func:`~pdmcli.inference.batch_plan.plan_jobs`, categories assigned) with the
    Reconstructor ``rec`` and write each photo's files; a photo whose ``--mesh`` failed counts as failed (its
    cloud and preview stay written). Returns one :class:`JobResult` per job, in order,
    after the failure lines, the note on replaced files, the summary table and the outputs' folder."""
    replaced: list[Path] = []

    def write(res, job):
        written = write_outputs(res, job.out, mesh_method=mesh_method, mesh_suffix=mesh_suffix, ui=ui,
                                name=job.name, inputs=[job.mask] if job.mask is not None else [])
        replaced.extend(written["replaced"])
        if written["mesh_error"]:
            raise UserError(f"cloud written to {job.out}, but no mesh: {marked(written['mesh_error'])}")
        return written

    results = []
    with ui.progress_rows([("framed", len(jobs), "images"), ("sampled", len(jobs), "images")]) as (fb, sb):
        for r in reconstruct_jobs(rec, jobs, write, seed=seed, batch_size=batch_size, warn=ui.warn,
                                  segment=segment, on_framed=fb.set_completed, on_sampled=sb.set_completed):
            results.append(r)
            if not r.ok:
                failure_line(ui, r)
    if replaced:
        ui.line(f"replaced {len(replaced)} files of an earlier run (e.g. {replaced[0]})")
    ui.print(summary_table(results, with_category=rec.needs_category))
    written = [Path(r.outputs["ply"]) for r in results if r.ok]
    if written:
        ui.line(f"outputs in {display_path(common_folder(written))} (the output column is relative to it)")
    return results


def failure_line(ui: Any, result: Any) -> None:
    """One stderr line: ``failed NAME: REASON`` (never wrapped, so one failure is one line)."""
    ui.err_console.print(Text.assemble(("failed ", "red"), f"{result.job.name}: {cli_wording(result.reason)}"), soft_wrap=True)


def summary_table(results: list[Any], *, with_category: bool = False) -> Any:
    """The rich table ending a batch: image, (category,) status, points, seconds, output (the .ply below the
    outputs' common folder, named in the line after the table; "-" for a failed image)."""
    ok = sum(r.ok for r in results)
    outs = [Path(r.outputs["ply"]) for r in results if r.ok]
    root = common_folder(outs) if outs else None

    def short(p: Path) -> str:
        return Path(p).absolute().relative_to(root).as_posix()

    table = Table(title=f"pdm reconstruct: {ok} of {len(results)} images reconstructed")
    cols = [("image", "left")] + ([("category", "left")] if with_category else []) + [
        ("status", "left"), ("points", "right"), ("seconds", "right"), ("output", "left")]
    for col, justify in cols:
        table.add_column(col, justify=justify)
    for r in results:
        cat = [str(r.job.category) if r.job.category is not None else "-"] if with_category else []
        table.add_row(r.job.name, *cat, "ok" if r.ok else "[red]failed[/red]", str(r.points) if r.ok else "-",
                      f"{r.seconds:.2f}", short(r.outputs["ply"]) if r.ok else "-")
    return table


def common_folder(paths: list[Path]) -> Path:
    """The deepest folder holding every one of ``paths`` (absolute)."""
    return Path(os.path.commonpath([str(Path(p).absolute().parent) for p in paths]))


def display_path(path: Path) -> str:
    """``path`` relative to the working folder when it lies below it, else absolute."""
    try:
        return Path(path).relative_to(Path.cwd()).as_posix() or "."
    except ValueError:
        return str(path)
