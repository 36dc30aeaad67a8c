"""Batch mode of ``pdm reconstruct`` planned, run and reported: the photos found and their outputs checked before
any work (:func:`plan_batch`), the loop over the planned photos with its two progress rows
(framed, sampled), each photo's files (:func:`pdmcli.inference.outputs.write_outputs`), one line per failed
photo, the summary table ending the run (image, category, status, points, seconds, output below the outputs'
common folder)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from rich.table import Table
from rich.text import Text

from ..atomic import check_not_input, check_writable
from ..rundir import check_not_run_file
from ..errors import UserError, cli_wording, marked, option
from .batch import find_images, plan_jobs, reconstruct_jobs
from .outputs import CLOUD_SUFFIX, output_paths, write_outputs


def plan_batch(images: list[Any], out: Path | None, *, segment: bool, mesh_suffix: str | None) -> list[Any]:
    """The :class:`~pdmcli.inference.batch.ImageJob` of every photo ``images`` name (files, folders, globs), each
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


def run_batch(rec: Any, jobs: list[Any], *, mesh_method: str | None, mesh_suffix: str | None, seed: int | None,
              batch_size: int | None, segment: bool, ui: Any) -> list[Any]:
    """Reconstruct the planned ``jobs`` (:func:`~pdmcli.inference.batch.plan_jobs`, categories assigned) with the
    Reconstructor ``rec`` and write each photo's files; a photo whose ``--mesh`` failed counts as failed (its
    cloud and preview stay written). Returns one :class:`~pdmcli.inference.batch.JobResult` per job, in order,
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
