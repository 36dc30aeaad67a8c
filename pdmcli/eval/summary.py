"""The summaries ``pdm eval`` writes over the sample sets it scored: a split's (``RUN/<split>/eval/{metrics.json,
per_object.csv, table.md}``: the main set's files, every set side by side, each with its current mesh scores) and
the run's (``RUN/eval/summary.{md,json}``: every split side by side). ``ui``: the console (tables printed, notes).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..atomic import write_bytes, write_json, write_text
from ..errors import option
from .evaluate import load_json
from .tables import (INSTANCE_NOTE, instance_table, instance_table_md, instance_table_rich, paper_table,
                     paper_table_md, paper_table_rich, set_condition, set_label, set_rows, sets_table_md)


def eval_key(split: str, name: str) -> str:
    """The manifest key of the evaluation ``name`` (a sample set, or its meshes) of ``split``."""
    return f"eval:{split}:{name}"


def mesh_records(rd: Any, split: str, name: str, cloud: dict, ui: Any) -> dict[str, dict]:
    """{``<name>+mesh-<method>``: metrics.json} of set ``name``'s mesh evaluations that are current: made from
    the same samples and ground truth (the manifest entries' input fingerprints) with the same settings as the
    cloud record. A stale one is left out of the summary, with a note."""
    out = {}
    cloud_entry = rd.stage_entry(eval_key(split, name)) or {}
    for method in rd.mesh_evals(split, name):
        m = rd.mesh_eval_name(name, method)
        entry = rd.stage_entry(eval_key(split, m)) or {}
        rec = load_json(rd.mesh_eval_files(split, name, method).metrics, "metrics",
                        f"rerun `pdm eval --run {rd.path} --split {split} --name {name} --mesh-method {method}`")
        if entry.get("status") == "done" and entry.get("inputs") == cloud_entry.get("inputs") \
                and rec.get("settings") == cloud.get("settings"):
            out[m] = rec
        else:
            ui.info(f"{split}: the {method} mesh scores of {name} are older than its samples or eval settings, "
                    f"left out of the summary; `pdm eval --run {rd.path} --split {split} --name {name} "
                    f"--mesh-method {method}` updates them")
    return out


def set_records(rd, split: str) -> dict[str, dict]:
    """{set name: metrics.json} of the split's evaluated sets, oldest sample set first."""
    out = {}
    for n in rd.sample_sets(split):
        path = rd.eval_files(split, n).metrics
        if path.is_file():
            out[n] = load_json(path, "metrics", f"rerun `pdm eval --run {rd.path} --split {split} --name {n}`")
    return out


def write_split_summary(rd, split: str, *, main: str | None, ui, show: bool) -> None:
    """``RUN/<split>/eval/{metrics.json, per_object.csv, table.md}``: the main set's files (``main``, else the
    newest evaluated set), its metrics.json extended with ``sets`` (every evaluated set's record, each followed
    by its current mesh scores, ``<set>+mesh-<method>``), and with several records a table.md holding one row
    per record. Readers of one set keep reading these files."""
    records = set_records(rd, split)
    if not records:
        return
    if main not in records:   # the newest set of the model's own photos (not a reference set)
        own = [n for n in records if set_condition(records[n]) == "image"]
        main = (own or list(records))[-1]
    out = rd.eval_files(split)
    own = rd.eval_files(split, main)
    rows: dict[str, dict] = {}
    for n, rec in records.items():
        rows[n] = rec
        rows.update(mesh_records(rd, split, n, rec, ui))
    records = rows
    table = own.table.read_bytes() if len(records) == 1 else \
        sets_table_md(records, run_name=rd.path.name, split=split).encode("utf-8")
    metrics = json.dumps({**records[main], "set": main, "sets": records}, indent=2, allow_nan=False) + "\n"
    for path, data in ((out.per_object, own.per_object.read_bytes()), (out.table, table),
                       (out.metrics, metrics.encode("utf-8"))):
        write_if_changed(path, data)
    if show and len(records) > 1:
        rows = [(set_label(n, m), {split: m}) for n, m in records.items()]
        table = paper_table(rows)
        ui.print(paper_table_rich(table, title=f"{rd.path.name} {split}: sample sets side by side, CD↓ (x1000) / F1↑"))
        inst = instance_table([row for row, n in zip(rows, records) if not records[n].get("mesh")])
        if inst is not None:
            ui.print(instance_table_rich(inst, title=f"{rd.path.name} {split}: does each reconstruction follow "
                                                     "its photo? (identified, own/other CD)"))


def write_if_changed(path: Path, data: bytes) -> None:
    """Write ``path`` atomically unless it already holds ``data`` (a skipped eval leaves its files as they
    were, mtimes included)."""
    if not (path.is_file() and path.read_bytes() == data):
        write_bytes(path, data)


def _run_tables(rd, splits: list[str], name: str) -> tuple[Any, Any, dict, dict]:
    """(the PaperTable of every split, one row per sample set; its InstanceTable or None; {split: main
    metrics.json}; {split: {set: metrics.json}}) of the run summary."""
    by_split = {s: load_json(rd.eval_files(s).metrics, "metrics", f"rerun `pdm eval --run {rd.path}`")
                for s in splits}
    sets_by_split = {s: m.get("sets") or {m.get("set", "default"): m} for s, m in by_split.items()}
    first: dict[str, dict] = {}     # each set name's first record (its condition names its row)
    for sets in sets_by_split.values():
        for n, m in sets.items():
            first.setdefault(n, m)
    rows = [(label, {s: sets[n] for s, sets in sets_by_split.items() if n in sets})
            for label, n in set_rows(name, first)]
    inst = instance_table([(label, by) for (label, by), (_, n) in zip(rows, set_rows(name, first))
                           if not first[n].get("mesh")])
    return paper_table(rows), inst, by_split, sets_by_split


def print_run_summary(rd, splits: list[str], name: str, ui) -> None:
    """The run summary's two tables (CD / F1 of every split and set; does each reconstruction follow its photo),
    printed from the evaluated splits' files, as :func:`write_run_summary` prints them."""
    _print_tables(*_run_tables(rd, splits, name)[:2], name, ui)


def _print_tables(table: Any, inst: Any, name: str, ui) -> None:
    ui.print(paper_table_rich(table, title=f"{name}: CD↓ (x1000) / F1↑, all splits"))
    if inst is not None:
        ui.print(instance_table_rich(inst, title=f"{name}: does each reconstruction follow its photo? "
                                                 "(identified, own/other CD)"))


def write_run_summary(rd, splits: list[str], name: str, ui) -> None:
    """``RUN/eval/summary.{md,json}``: every split side by side, one row per sample set (named ``NAME [SET]``
    when a split has several); ``metrics`` holds each split's main set, ``sets`` every set. Its two tables are
    printed (:func:`print_run_summary`)."""
    table, inst, by_split, sets_by_split = _run_tables(rd, splits, name)
    _print_tables(table, inst, name, ui)
    text = f"# {name}: all splits\n\n" + paper_table_md(table)
    if inst is not None:
        text += "\n## Does each reconstruction follow its photo?\n\n" + instance_table_md(inst) + \
            f"\n{INSTANCE_NOTE}.\n"
    write_text(rd.run_summary_md, text)
    keep = ("per_category", "class_mean", "mean", "baseline", "chance", "instance", "condition")
    write_json(rd.run_summary_json, {
        "runs": [name], "splits": splits,
        "metrics": {s: {k: m.get(k) for k in keep} for s, m in by_split.items()},
        "sets": {s: {n: {k: m.get(k) for k in keep} for n, m in sets.items()} for s, sets in sets_by_split.items()}})
