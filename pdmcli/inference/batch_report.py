"""What batch mode of ``pdm reconstruct`` prints about its photos: one line per failed photo, the summary table
ending the run (image, category, status, points, seconds, output below the outputs' common folder)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from rich.table import Table
from rich.text import Text


def failure_line(ui: Any, result: Any) -> None:
    """One stderr line: ``failed NAME: REASON`` (never wrapped, so one failure is one line)."""
    ui.err_console.print(Text.assemble(("failed ", "red"), f"{result.job.name}: {result.reason}"), soft_wrap=True)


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
