"""Console output: one rich Console per command, progress bars, verbosity, tables that fit the terminal.

The :class:`UI` object is created by the CLI from ``--quiet`` / ``--verbose`` and handed to stages through
their context; library code takes an optional ``progress`` callable instead of printing.

Tables: every rich Table printed through :meth:`UI.print` (or :func:`fit_table`) is fitted to the console's
width without breaking a word: a table that fits is printed as built; a wider one is *stacked*: its key columns
(the leading left-aligned ones: category, split, ...; :func:`set_key_columns` to say how many) are repeated in
each of several narrower tables that share the other columns out in order (numbers stay comparable down a
column); when even one value column does not fit beside the keys (long text: paths, summaries), each row
becomes a block of ``header  value`` lines instead. Any table a module builds, with any number of columns, reads
at 80 columns this way (tests/test_terminal.py checks every line <= 80 and no token broken).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any, Iterator

from rich.console import Console, Group, RenderableType
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TaskProgressColumn, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)

from .errors import cli_wording


@dataclass
class UI:
    """Verbosity-aware printing. quiet: only warnings/errors; verbose: extra detail. The CLI's console: the
    library's marked option names (:func:`pdmcli.errors.option`) are worded as its options (``--mask``)."""

    quiet: bool = False
    verbose: bool = False
    console: Console = field(default_factory=lambda: Console(stderr=False, highlight=False))
    err_console: Console = field(default_factory=lambda: Console(stderr=True, highlight=False))

    def info(self, msg: str) -> None:
        if not self.quiet:
            self.console.print(cli_wording(msg))

    def detail(self, msg: str) -> None:
        if self.verbose and not self.quiet:
            self.console.print(f"[dim]{cli_wording(msg)}[/dim]")

    def warn(self, msg: str) -> None:
        self.err_console.print(f"[yellow]warning:[/yellow] {cli_wording(msg)}")

    def print(self, obj: Any) -> None:
        """Print a rich renderable unless quiet; a Table is fitted to the console's width (:func:`fit_table`)."""
        if not self.quiet:
            self.console.print(fit_table(obj, self.console))

    def line(self, text: str) -> None:
        """One stdout line, never wrapped nor read as markup (it may hold paths), unless ``--quiet``."""
        if not self.quiet:
            self.console.print(cli_wording(text), soft_wrap=True, markup=False, highlight=False)

    def warn_line(self, text: str) -> None:
        """One ``warning:`` line on stderr, never wrapped nor read as markup (even under ``--quiet``)."""
        from rich.text import Text

        self.err_console.print(Text.assemble(("warning: ", "yellow"), cli_wording(text)), soft_wrap=True)

    @contextlib.contextmanager
    def progress(self, description: str, total: int | None, *, unit: str = "it",
                 **fields: Any) -> Iterator["ProgressTask"]:
        """A progress bar with count, rate, ETA and free-form fields (e.g. ``loss``). ``unit`` names what
        is counted in the rate (``steps/s``, ``images/s``); the count may advance by fractions (a batch of
        images sampled step by step), and shows whole units done."""
        with self.progress_rows([(description, total, unit)]) as (task,):
            yield task

    @contextlib.contextmanager
    def progress_rows(self, rows: list[tuple[str, int | None, str]]) -> Iterator[list["ProgressTask"]]:
        """Several bars, one row each, in one display: ``rows`` = [(description, total, unit)], e.g. the
        photos framed and the photos sampled of a batch. Shown on a terminal (or with ``--verbose``), never
        under ``--quiet``."""
        if self.quiet:
            yield [ProgressTask(None, None, unit) for _, _, unit in rows]
            return
        columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TaskProgressColumn(), TextColumn("{task.fields[rate]}"), TimeElapsedColumn(),
                   TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[extra]}")]
        with Progress(*columns, console=self.console, transient=False,
                      disable=not self.console.is_terminal and not self.verbose) as prog:
            yield [ProgressTask(prog, prog.add_task(d, total=total, rate="", extra=""), unit)
                   for d, total, unit in rows]


class ProgressTask:
    """Handle to one bar: ``advance(n, loss=0.1)`` updates count and fields."""

    def __init__(self, prog: Progress | None, task: Any, unit: str = "it"):
        self._prog, self._task, self._unit = prog, task, unit

    def advance(self, n: float = 1, **fields: Any) -> None:
        if self._prog is None:
            return
        self._prog.advance(self._task, n)
        task = self._prog.tasks[self._task]
        rate = task.speed
        extra = " ".join(f"{k}={_fmt(v)}" for k, v in fields.items())
        self._prog.update(self._task, rate=f"{rate:.2f} {self._unit}/s" if rate else "", extra=extra)

    def set_completed(self, n: int) -> None:
        if self._prog is not None:
            self._prog.update(self._task, completed=n)


# ------------------------------------------------------------------------------------------------ tables
#: A column narrower than this (and than its content) reads badly: one or two words a line.
WRAP_WIDTH = 24


def set_key_columns(table: Any, n: int) -> Any:
    """Mark the first ``n`` columns of a rich Table as its keys (repeated in every stacked part, see the module
    docstring); returns the table. Without it the keys are its leading left-aligned columns (at most 2)."""
    table._pdm_key_columns = int(n)
    return table


def fit_table(obj: Any, console: Console | None = None, width: int | None = None) -> RenderableType:
    """``obj`` fitted to ``width`` (default: the console's) columns: a rich Table that fits, or anything that
    is not a Table, comes back as it is; a wider Table is stacked into narrower ones or turned into blocks of
    ``header  value`` lines (the module docstring), so no word is cut or broken."""
    from rich.table import Table

    if not isinstance(obj, Table) or not obj.columns:
        return obj
    console = console or Console()
    width = int(width or console.width)
    if _natural_width(console, obj) <= width:
        return obj
    widths = [_column_width(console, c) for c in obj.columns]
    # Wide enough that every column keeps WRAP_WIDTH characters (or all it needs): rich wraps the long cells
    # at spaces, and the table stays one table.
    if sum(min(w, WRAP_WIDTH) for w in widths) + 3 * len(widths) + 1 <= width and _least_width(console, obj) <= width:
        return obj
    keys = _key_count(obj, console, width)
    key_w = sum(widths[:keys]) + 3 * keys + 1
    groups: list[list[int]] = []
    for i in range(keys, len(obj.columns)):
        if key_w + widths[i] + 3 > width:
            return _records(obj, console, keys)
        if groups and key_w + sum(widths[j] + 3 for j in groups[-1]) + widths[i] + 3 <= width:
            groups[-1].append(i)
        else:
            groups.append([i])
    groups = _balanced(groups, widths, width - key_w)
    cols = [i for g in groups for i in g]
    # rich may still lay a part out wider than its words need (it stops shrinking equally wide columns): more,
    # narrower parts until each is laid out within the width, else one block per row.
    for k in range(len(groups), len(cols) + 1):
        groups = _even_groups(cols, k) if k > len(groups) else groups
        parts = [_subtable(obj, list(range(keys)) + g, j, len(groups), widths) for j, g in enumerate(groups)]
        if all(_laid_out_width(console, p, width) <= width for p in parts):
            return Group(*parts)
    return _records(obj, console, keys)


def _even_groups(cols: list[int], k: int) -> list[list[int]]:
    """``cols`` in order, cut into ``k`` groups of near-equal size."""
    sizes = [len(cols) // k + (1 if j < len(cols) % k else 0) for j in range(k)]
    return [cols[sum(sizes[:j]):sum(sizes[:j + 1])] for j in range(k)]


def _laid_out_width(console: Console, table: Any, width: int) -> int:
    """The width rich gives ``table`` on a ``width``-column console (the columns it computes, plus borders and
    padding); its least width with every word whole where rich's layout cannot be asked."""
    try:
        extra = table._extra_width          # borders and padding; rich lays the columns out in the rest
        options = console.options.update(width=width - extra)
        return sum(table._calculate_column_widths(console, options)) + extra
    except (AttributeError, TypeError):
        return _least_width(console, table)


def _balanced(groups: list[list[int]], widths: list[int], room: int) -> list[list[int]]:
    """The columns of ``groups`` (greedy, in order) re-cut into as many groups of near-equal size, when each
    still fits in ``room`` (3 characters of border and padding per column); else ``groups`` as they are."""
    out = _even_groups([i for g in groups for i in g], len(groups))
    return out if all(sum(widths[i] + 3 for i in g) <= room for g in out) else groups


def _natural_width(console: Console, renderable: Any) -> int:
    from rich.measure import Measurement

    return Measurement.get(console, console.options.update(width=10_000), renderable).maximum


def _least_width(console: Console, renderable: Any) -> int:
    """The narrowest a renderable gets with every word whole (a Table: its headers wrapped at spaces)."""
    from rich.measure import Measurement

    return Measurement.get(console, console.options.update(width=10_000), renderable).minimum


def _column_width(console: Console, column: Any) -> int:
    """The width a column takes unwrapped: its widest cell, or its header's longest word (headers wrap)."""
    from rich.measure import Measurement

    opts = console.options.update(width=10_000)
    cells = [Measurement.get(console, opts, c).maximum for c in column._cells if c is not None]
    head = Measurement.get(console, opts, column.header).minimum if column.header else 0
    return max([head, 1, *cells])


def _key_count(table: Any, console: Console, width: int) -> int:
    """How many leading columns are keys: the table's mark, else its leading left-aligned columns (at most 2,
    never all of them, and together at most 40 % of the width)."""
    marked = getattr(table, "_pdm_key_columns", None)
    if marked is not None:
        return max(0, min(int(marked), len(table.columns) - 1))
    n = 0
    total = 1
    for col in table.columns[:2]:
        w = _column_width(console, col) + 3
        if col.justify not in ("left", "default") or total + w > 0.4 * width:
            break
        n, total = n + 1, total + w
    return max(1, min(n, len(table.columns) - 1))


def _subtable(table: Any, cols: list[int], part: int, parts: int, widths: list[int]) -> Any:
    """A copy of ``table`` with only the columns ``cols`` (same cells, styles, row sections), each at least
    its ``widths`` entry wide (so rich wraps headers at spaces rather than cutting a word); the title says
    which part of how many it is."""
    from rich.table import Table

    title = table.title if table.title is None or parts == 1 else f"{table.title} ({part + 1}/{parts})"
    t = Table(title=title, box=table.box, show_header=table.show_header, header_style=table.header_style,
              show_lines=table.show_lines, show_edge=table.show_edge, padding=table.padding,
              title_style=table.title_style)
    for i in cols:
        c = table.columns[i]
        t.add_column(c.header, justify=c.justify, style=c.style, header_style=c.header_style,
                     no_wrap=c.no_wrap, overflow=c.overflow, vertical=c.vertical, min_width=widths[i])
    columns = [table.columns[i]._cells for i in cols]
    for r, row in enumerate(table.rows):
        t.add_row(*(cells[r] if r < len(cells) else "" for cells in columns), style=row.style,
                  end_section=row.end_section)
    return t


def _records(table: Any, console: Console, keys: int) -> RenderableType:
    """Each row of ``table`` as a block: its key cells on one line, then one ``header  value`` line per other
    column (values wrap at spaces under themselves)."""
    from rich.padding import Padding
    from rich.table import Table
    from rich.text import Text

    def plain(cell: Any) -> Any:
        return Text.from_markup(cell) if isinstance(cell, str) else cell

    heads = [" ".join(str(c.header).split()) for c in table.columns]
    blocks: list[Any] = []
    if table.title is not None:
        blocks.append(Text(str(table.title), style="bold"))
    n_rows = len(table.rows)
    for r in range(n_rows):
        cell = [c._cells[r] if r < len(c._cells) else "" for c in table.columns]
        head = Text(" ").join(plain(v) for v in cell[:keys])
        head.stylize("bold")
        grid = Table.grid(padding=(0, 2), pad_edge=False)
        grid.add_column(no_wrap=True, style="dim")
        grid.add_column(overflow="fold")
        for i in range(keys, len(table.columns)):
            grid.add_row(heads[i] or "-", plain(cell[i]))
        blocks.append(Group(head, Padding(grid, (0, 0, 0, 2))))
    return Group(*blocks)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
