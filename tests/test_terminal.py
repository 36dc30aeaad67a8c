"""What reaches a terminal 80 columns wide: tables and help that read there.

Every check compares the 80-column text with the same output at 250 columns: no line is longer than 80, and
every word of the narrow text is a word of the wide one (a word cut with an ellipsis, or broken across two
lines, is not), and the cells all survive. Tables: ``pdm stages``, ``pdm status``, the batch summary, the eval
tables (with more methods and columns than today's, as the instance metrics add) and any wide table
(:func:`pdmcli.console.fit_table` stacks it or turns rows into blocks). Help: every command's ``--help``
(flags shown without a type, no docs file the wheel does not ship, the demo's time).
"""

from __future__ import annotations

import io
import re

import pytest
from rich.console import Console
from rich.table import Table

from pdmcli.cli import run_cli
from pdmcli.console import UI, fit_table

_BOX = re.compile(r"[\u2500-\u257f]")


def _words(text: str) -> list[str]:
    return _BOX.sub(" ", text).split()


def _render(obj, width: int) -> str:
    buf = io.StringIO()
    console = Console(width=width, file=buf, force_terminal=False, color_system=None, highlight=False)
    UI(console=console, err_console=console).print(obj)
    return buf.getvalue()


def _check_fits(narrow: str, wide: str, *, parts: bool = True) -> None:
    lines = narrow.splitlines()
    assert lines and max(len(ln) for ln in lines) <= 80, max(lines, key=len)
    known = set(_words(wide))
    # "(2/3)": the part labels of a stacked table's titles
    broken = [w for w in _words(narrow) if w not in known and not (parts and re.fullmatch(r"\(\d+/\d+\)", w))]
    assert not broken, broken[:10]
    assert "…" not in narrow


def _wide_table(n_methods: int = 6) -> Table:
    """An eval-like table: two key columns and a CD / F1 / identification / own-other pair per method."""
    t = Table(title="run 100pct: CD↓ (x1000) / F1↑, all splits")
    t.add_column("category", no_wrap=True)
    t.add_column("split", no_wrap=True)
    methods = ["PDM (shipped demo weights, 90 CPU-min)", "prior only", "image swapped", "mean shape (train medoid)",
               "chance (random train shape)", "nearest training shape"][:n_methods]
    for m in methods:
        for metric in ("CD↓", "F1↑", "ident.↑", "own/other↓"):
            t.add_column(f"{m}\n{metric}", justify="right")
    for cat in ("airplane", "car", "chair", "mean"):
        for split in ("10%", "100%"):
            t.add_row(cat, split, *[f"{(i * 7.31 + len(cat)) % 900:.2f}" for i in range(4 * len(methods))],
                      end_section=cat == "mean")
    return t


def test_a_wide_table_is_stacked_with_every_cell_and_its_keys():
    t = _wide_table()
    narrow, wide = _render(t, 80), _render(t, 250)
    _check_fits(narrow, wide)
    assert "(1/" in narrow                                       # stacked into parts...
    for cell in (c for col in t.columns[2:] for c in col._cells):
        assert cell in narrow                                    # ...that keep every value
    assert narrow.count("airplane") >= 2 * 2                     # the key columns repeat in every part


def test_a_table_of_long_text_becomes_blocks():
    t = Table(title="pdm stages")
    for col in ("command", "kind", "reads", "writes", "summary"):
        t.add_column(col)
    t.add_row("reconstruct", "command", "RUN/<split>/recon/, the run's prior (or --checkpoint)",
              "OUT.ply, OUT.preview.png, OUT.automask.png (segmented photos), OUT.mesh.ply (--mesh)",
              "Reconstruct an image, a folder or a glob of images: a .ply point cloud and a preview PNG each")
    narrow, wide = _render(t, 80), _render(t, 250)
    _check_fits(narrow, wide)
    assert "reconstruct command" in narrow and re.search(r"^\s+writes\s+OUT\.ply", narrow, re.M)


def test_a_table_that_fits_is_left_alone():
    t = Table(title="small")
    t.add_column("a")
    t.add_column("b", justify="right")
    t.add_row("x", "1.00")
    assert fit_table(t, Console(width=80)) is t


@pytest.fixture
def columns_80(monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")


def _cli(argv, capsys, monkeypatch, width: int) -> str:
    monkeypatch.setenv("COLUMNS", str(width))
    capsys.readouterr()
    code = run_cli(argv)
    out = capsys.readouterr().out
    assert code == 0, out
    return out


@pytest.mark.parametrize("argv", [["stages"], ["status", "--run", "RUN"]], ids=["stages", "status"])
def test_stages_and_status_at_80_columns(argv, trained_run_source, capsys, monkeypatch):
    argv = [str(trained_run_source) if a == "RUN" else a for a in argv]
    _check_fits(_cli(argv, capsys, monkeypatch, 80), _cli(argv, capsys, monkeypatch, 250))


def test_eval_tables_at_80_columns():
    from pdmcli.eval.tables import category_table_rich, paper_table, paper_table_rich

    group = {"n": 6, "n_failed": 0, "cd": 81.02, "f1": 0.255}
    metrics = {"split": "100pct", "per_category": {"airplane": group, "car": group, "chair": group},
               "class_mean": group, "baseline": {"per_category": {"chair": group}, "class_mean": group},
               "chance": {"per_category": {"chair": group}, "class_mean": group}}
    runs = [(name, {"10pct": metrics, "100pct": metrics}) for name in
            ("PDM (shipped demo weights, 90 CPU-min)", "prior only", "image swapped")]
    for table in (paper_table_rich(paper_table(runs)), category_table_rich(metrics, title="run 100pct [set]")):
        _check_fits(_render(table, 80), _render(table, 250))


def test_the_instance_table_at_80_columns():
    """The identification table of pdm eval, five methods wide (each header a long set name over "ident.
    own/other"): rich would lay a part of it out wider than the console and cut its last column."""
    from pdmcli.eval.tables import InstanceTable, instance_table_rich

    cols = [(c, "10pct") for c in ("airplane", "car", "chair", "mean")]
    names = ["ddim25-eta1-g2-sil1-dws", "image swapped", "prior only", "mean shape (train medoid)", "chance level"]
    table = InstanceTable(cols, [(n, {col: (0.7 - 0.1 * k, 0.2 + 0.1 * k) for col in cols})
                                 for k, n in enumerate(names)])
    rich_table = instance_table_rich(table, title="run 10pct: does each reconstruction follow its photo? "
                                                  "(identified, own/other CD)")
    narrow = _render(rich_table, 80)
    _check_fits(narrow, _render(rich_table, 250))
    for k in range(len(names)):
        assert narrow.count(f"{70 - 10 * k}% {0.2 + 0.1 * k:.2f}") == 4, k      # every cell, whole


def test_eval_of_a_run_at_80_columns(trained_run, capsys, monkeypatch):
    """``pdm eval`` of a run with its model's set and both reference sets: every table it prints reads at 80."""
    for extra in ([], ["--condition", "swapped"], ["--condition", "none"]):
        assert run_cli(["sample", "--run", str(trained_run), "--split", "100pct", "--steps", "2", *extra,
                        "--quiet"]) == 0
    assert run_cli(["eval", "--run", str(trained_run), "--split", "100pct", "--quiet"]) == 0
    wide = _cli(["eval", "--run", str(trained_run), "--split", "100pct"], capsys, monkeypatch, 250)  # skipped: tables
    narrow = _cli(["eval", "--run", str(trained_run), "--split", "100pct"], capsys, monkeypatch, 80)
    assert "follow its photo" in narrow
    _check_fits(narrow, wide)


def test_the_batch_summary_at_80_columns(tmp_path):
    from pdmcli.inference.batch_plan import ImageJob
    from pdmcli.inference.batch_run import JobResult
    from pdmcli.inference.batch_run import summary_table as _summary_table

    out = tmp_path / "a-rather-long-output-folder-name" / "clouds"
    results = [JobResult(ImageJob(tmp_path / f"{n}.jpg", None, None, out / f"{n}.ply", f"{n}.jpg", "chair",
                                  "--category"), ok, None if ok else "image x: truncated", 512 if ok else 0,
                         12.5, {"ply": out / f"{n}.ply"} if ok else {})
               for n, ok in (("kitchen-chair-seen-from-the-left", True), ("b", False), ("c", True))]
    table = _summary_table(results, with_category=True)
    narrow, wide = _render(table, 80), _render(table, 250)
    _check_fits(narrow, wide)
    assert "kitchen-chair-seen-from-the-left.ply" in narrow


def _commands() -> list[str]:
    from pdmcli.stage import discover_stages

    return ["stages", "status"] + sorted(d.stage.name for d in discover_stages()[0])


@pytest.mark.parametrize("command", [None] + _commands())
def test_help_at_80_columns(command, capsys, monkeypatch):
    argv = ([command] if command else []) + ["--help"]
    narrow, wide = _cli(argv, capsys, monkeypatch, 80), _cli(argv, capsys, monkeypatch, 250)
    _check_fits(narrow, wide, parts=False)
    assert "<bool>" not in narrow                                      # flags are shown as flags
    assert not re.search(r"\bdocs/\S+\.md", narrow)                    # the wheel ships no docs/ folder


def test_demo_help_tells_the_shipped_weights_time(capsys, monkeypatch):
    text = " ".join(_cli(["demo", "--help"], capsys, monkeypatch, 250).split())
    assert "with the shipped weights: about 4 minutes" in text and "--train: about 10 minutes" in text
