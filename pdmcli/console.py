"""Console output: one rich Console per command, progress bars, verbosity.

The :class:`UI` object is created by the CLI from ``--quiet`` / ``--verbose`` and handed to stages through
their context; library code takes an optional ``progress`` callable instead of printing.
"""

from __future__ import annotations

import contextlib
import sys
from dataclasses import dataclass, field
from typing import Any, Iterator

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TaskProgressColumn, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)


@dataclass
class UI:
    """Verbosity-aware printing. quiet: only warnings/errors; verbose: extra detail."""

    quiet: bool = False
    verbose: bool = False
    console: Console = field(default_factory=lambda: Console(stderr=False, highlight=False))
    err_console: Console = field(default_factory=lambda: Console(stderr=True, highlight=False))

    def info(self, msg: str) -> None:
        if not self.quiet:
            self.console.print(msg)

    def detail(self, msg: str) -> None:
        if self.verbose and not self.quiet:
            self.console.print(f"[dim]{msg}[/dim]")

    def warn(self, msg: str) -> None:
        self.err_console.print(f"[yellow]warning:[/yellow] {msg}")

    def print(self, obj: Any) -> None:
        """Print a rich renderable (a table) unless quiet."""
        if not self.quiet:
            self.console.print(obj)

    @contextlib.contextmanager
    def progress(self, description: str, total: int | None, **fields: Any) -> Iterator["ProgressTask"]:
        """A progress bar with count, rate, ETA and free-form fields (e.g. ``loss``)."""
        if self.quiet:
            yield ProgressTask(None, None)
            return
        columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TaskProgressColumn(), TextColumn("{task.fields[rate]}"), TimeElapsedColumn(),
                   TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[extra]}")]
        with Progress(*columns, console=self.console, transient=False,
                      disable=not self.console.is_terminal and not self.verbose) as prog:
            task = prog.add_task(description, total=total, rate="", extra="")
            yield ProgressTask(prog, task)


class ProgressTask:
    """Handle to one bar: ``advance(n, loss=0.1)`` updates count and fields."""

    def __init__(self, prog: Progress | None, task: Any):
        self._prog, self._task = prog, task

    def advance(self, n: int = 1, **fields: Any) -> None:
        if self._prog is None:
            return
        self._prog.advance(self._task, n)
        task = self._prog.tasks[self._task]
        rate = task.speed
        extra = " ".join(f"{k}={_fmt(v)}" for k, v in fields.items())
        self._prog.update(self._task, rate=f"{rate:.2f} it/s" if rate else "", extra=extra)

    def set_completed(self, n: int) -> None:
        if self._prog is not None:
            self._prog.update(self._task, completed=n)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def is_interactive() -> bool:
    return sys.stdout.isatty()
