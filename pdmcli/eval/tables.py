"""Eval outputs: ``metrics.json``, ``per_object.csv``, ``table.md`` and the printed tables.

Three table layouts:

* the paper's Table 1 (:func:`paper_table`): one row per method/run (plus the "mean shape" baseline),
  column groups category x split, each with ``CD↓`` and ``F1↑``, and a final ``mean`` group (the unweighted
  mean of the category means). ``pdm eval --split all`` and ``--compare RUN_A RUN_B`` print this one
  side by side;
* the per-split detail (:func:`category_table_md`): one row per category (objects scored and failed, CD,
  F1, precision, recall, and the baseline's CD/F1), then a ``mean`` row (class mean) and an ``all objects``
  row (object-weighted mean);
* a set's clouds vs their meshes (:func:`mesh_vs_cloud_table`, ``pdm eval --mesh``): the paper layout with the
  cloud row, the mesh row and their difference; :func:`mesh_table_md` is the mesh evaluation's ``table.md``.

CD is printed with 2 decimals, F1 with 3, as in the paper; a value that could not be computed is ``–``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from .metrics import ObjectScore, summarize, summary_to_record

DASH = "–"
#: the row name of the baseline in every table.
BASELINE_NAME = "mean shape (train medoid)"
#: the row name of the chance level (a random training shape of any category).
CHANCE_NAME = "chance (random train shape)"
#: the row names of the reference sample sets (``sample.condition``: swapped / none).
SWAPPED_NAME = "image swapped"
PRIOR_ONLY_NAME = "prior only"
REFERENCE_NAMES = {"swapped": SWAPPED_NAME, "none": PRIOR_ONLY_NAME}


def fmt_cd(x: Any) -> str:
    return f"{x:.2f}" if isinstance(x, (int, float)) and math.isfinite(x) else DASH


def fmt_f1(x: Any) -> str:
    return f"{x:.3f}" if isinstance(x, (int, float)) and math.isfinite(x) else DASH


def fmt_pct(x: Any) -> str:
    return f"{100 * x:.0f}%" if isinstance(x, (int, float)) and math.isfinite(x) else DASH


def fmt_ratio(x: Any) -> str:
    return f"{x:.2f}" if isinstance(x, (int, float)) and math.isfinite(x) else DASH


def set_condition(metrics: Mapping[str, Any]) -> str:
    """What a set's reconstructions were conditioned on (``image``, ``swapped`` or ``none``; metrics.json's
    ``condition``, ``image`` for records written before it existed)."""
    return str(metrics.get("condition") or "image")


def set_rows(run_name: str, records: Mapping[str, Mapping[str, Any]]) -> list[tuple[str, str]]:
    """(row label, set name) for a split's or a run's sample sets: the model's sets first, named ``run_name``
    (``run_name [SET]`` when there are several), then the reference sets as ``image swapped`` / ``prior
    only`` (with ``[SET]`` when a condition has several sets). records: {set name: a metrics.json of it}."""
    groups: dict[str, list[str]] = {"image": [], "swapped": [], "none": []}
    for n, m in records.items():
        groups.setdefault(set_condition(m), []).append(n)
    out = []
    for cond, names in groups.items():
        base = run_name if cond == "image" else REFERENCE_NAMES.get(cond, cond)
        out += [(f"{base} [{n}]" if len(names) > 1 else base, n) for n in names]
    return out


def set_label(name: str, metrics: Mapping[str, Any]) -> str:
    """A set's row name in a split's tables: its name, prefixed by ``image swapped`` / ``prior only`` for the
    reference sets."""
    ref = REFERENCE_NAMES.get(set_condition(metrics))
    return f"{ref} [{name}]" if ref else name


def _n_instance(metrics: Mapping[str, Any]) -> str:
    n = [g.get("n") for g in ((metrics.get("instance") or {}).get("per_category") or {}).values()]
    return "/".join(str(v) for v in n) if n else "0"


def split_label(split: str) -> str:
    """``"10pct"`` -> ``"10%"`` (the paper's column label); other names unchanged."""
    return split[:-3] + "%" if split.endswith("pct") else split


# ------------------------------------------------------------------------------------------ files
PER_OBJECT_COLUMNS = ("uid", "category", "cd", "f1", "precision", "recall", "n_pred", "n_gt", "status",
                      "baseline_cd", "baseline_f1")


def per_object_csv(rows: Sequence[ObjectScore], baseline_rows: Sequence[ObjectScore] = ()) -> str:
    """CSV text, one line per object (failed ones included, with empty scores and the reason in ``status``)."""
    base = {r.uid: r for r in baseline_rows}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(PER_OBJECT_COLUMNS)

    def num(x: float, digits: int) -> str:
        return f"{x:.{digits}f}" if math.isfinite(x) else ""

    for r in rows:
        b = base.get(r.uid)
        w.writerow([r.uid, r.category, num(r.cd, 6), num(r.f1, 6), num(r.precision, 6), num(r.recall, 6),
                    r.n_pred, r.n_gt, r.status, num(b.cd, 6) if b else "", num(b.f1, 6) if b else ""])
    return buf.getvalue()


def metrics_record(rows: Sequence[ObjectScore], *, split: str, settings: Mapping[str, Any],
                   baseline_rows: Sequence[ObjectScore] = (), medoids: Mapping[str, str] | None = None,
                   extra: Mapping[str, Any] | None = None, chance_rows: Sequence[ObjectScore] = (),
                   instance: Mapping[str, Any] | None = None,
                   baseline_instance: Mapping[str, Any] | None = None) -> dict:
    """The content of ``metrics.json``: settings, counts, per-category and mean scores, the failed objects,
    the baseline's and the chance level's scores (or None), the instance metrics of the model and of the
    baseline (:mod:`pdmcli.eval.instance`; or None) and any ``extra`` sections (e.g. ``efficiency``)."""
    summary = summarize(rows)
    rec: dict[str, Any] = {"split": split, "settings": dict(settings), "n_objects": len(rows),
                           "n_scored": summary.overall.n, "n_failed": summary.overall.n_failed,
                           **summary_to_record(summary),
                           "failed": [{"uid": r.uid, "category": r.category, "status": r.status}
                                      for r in rows if not r.ok]}
    rec["instance"] = dict(instance) if instance else None
    if baseline_rows:
        rec["baseline"] = {"name": BASELINE_NAME, "medoids": dict(medoids or {}),
                           **summary_to_record(summarize(baseline_rows)),
                           "instance": dict(baseline_instance) if baseline_instance else None}
    else:
        rec["baseline"] = None
    rec["chance"] = ({"name": CHANCE_NAME, **summary_to_record(summarize(chance_rows))} if chance_rows
                     else None)
    rec.update(extra or {})
    return rec


# ------------------------------------------------------------------------------------------ paper layout
@dataclass
class PaperTable:
    """The Table 1 layout as data. columns: (category, split) pairs, then ``("mean", split)`` per split;
    rows: (name, cells) with cells[(category, split)] = (cd, f1)."""

    columns: list[tuple[str, str]]
    rows: list[tuple[str, dict[tuple[str, str], tuple[float, float]]]]


def _cells(section: Mapping[str, Any], split: str) -> dict[tuple[str, str], tuple[float, float]]:
    def val(g: Mapping | None, key: str) -> float:
        v = None if g is None else g.get(key)
        return float(v) if v is not None else math.nan

    out = {(c, split): (val(g, "cd"), val(g, "f1")) for c, g in section.get("per_category", {}).items()}
    out[("mean", split)] = (val(section.get("class_mean"), "cd"), val(section.get("class_mean"), "f1"))
    return out


def paper_table(runs: Sequence[tuple[str, Mapping[str, Mapping[str, Any]]]], *,
                baseline_from: int | None = 0) -> PaperTable:
    """Build the Table 1 layout.

    runs: [(row name, {split: metrics.json dict})]. baseline_from: index of the run whose ``baseline``
    and ``chance`` sections give the "mean shape" and "chance" rows (None: no such rows). Categories are
    sorted; splits keep the order of first appearance.
    """
    splits: list[str] = []
    cats: set[str] = set()
    rows = []
    for name, by_split in runs:
        cells: dict[tuple[str, str], tuple[float, float]] = {}
        for split, metrics in by_split.items():
            if split not in splits:
                splits.append(split)
            cats |= set(metrics.get("per_category", {}))
            cells.update(_cells(metrics, split))
        rows.append((name, cells))
    if baseline_from is not None and runs:
        for key, name in (("baseline", BASELINE_NAME), ("between_cd", BETWEEN_NAME), ("nearest_cd", NEAREST_NAME),
                          ("chance", CHANCE_NAME)):
            cells = {}
            for split, metrics in runs[baseline_from][1].items():
                if key.endswith("_cd"):   # a reference row: shown with the others (eval.baseline)
                    if metrics.get("baseline"):
                        cells.update(between_cells(metrics, split, key))
                elif metrics.get(key):
                    cells.update(_cells(metrics[key], split))
            if cells:
                rows.append((name, cells))
    columns = [(c, s) for c in sorted(cats) for s in splits] + [("mean", s) for s in splits]
    return PaperTable(columns, rows)


#: the row name of the between-instances reference (another test object's true shape, same category).
BETWEEN_NAME = "another test object (its true shape)"
#: the row name of the nearest-instance reference (the true shape of the nearest other test object of the
#: category): a reconstruction must score below it to be told apart from that neighbour.
NEAREST_NAME = "nearest other test object (its true shape)"
#: the row name of the chance level of the instance table.
CHANCE_LEVEL_NAME = "chance level"


def between_cells(metrics: Mapping[str, Any], split: str, key: str = "between_cd"
                  ) -> dict[tuple[str, str], tuple[float, float]]:
    """The between-instances CD (``key`` ``between_cd``, or ``nearest_cd``: the nearest instance's) of a
    metrics.json's instance section as paper-table cells (no F1); none where the section lacks the key."""
    inst = metrics.get("instance") or {}
    out = {(c, split): (_f(g.get(key)), math.nan) for c, g in (inst.get("per_category") or {}).items()
           if g.get(key) is not None}
    if inst.get("class_mean") and inst["class_mean"].get(key) is not None:
        out[("mean", split)] = (_f(inst["class_mean"].get(key)), math.nan)
    return out


@dataclass
class InstanceTable:
    """Identification and own/other CD as data, laid out like :class:`PaperTable`: columns (category,
    split) then ("mean", split); rows (name, cells) with cells[col] = (identification, own/other ratio)."""

    columns: list[tuple[str, str]]
    rows: list[tuple[str, dict[tuple[str, str], tuple[float, float]]]]


def _instance_cells(section: Mapping[str, Any] | None, split: str) -> dict[tuple[str, str], tuple[float, float]]:
    section = section or {}
    out = {(c, split): (_f(g.get("identification")), _f(g.get("ratio")))
           for c, g in (section.get("per_category") or {}).items()}
    if section.get("class_mean"):
        out[("mean", split)] = (_f(section["class_mean"].get("identification")),
                                _f(section["class_mean"].get("ratio")))
    return out


def instance_table(runs: Sequence[tuple[str, Mapping[str, Mapping[str, Any]]]], *,
                   baseline_from: int | None = 0) -> InstanceTable | None:
    """The instance metrics of ``runs`` ([(row name, {split: metrics.json})], as :func:`paper_table`), with
    the mean-shape row and the chance level (identification 1/n, own/other 1) from ``runs[baseline_from]``;
    None when no run has instance metrics."""
    splits: list[str] = []
    cats: set[str] = set()
    rows = []
    for name, by_split in runs:
        cells: dict[tuple[str, str], tuple[float, float]] = {}
        for split, metrics in by_split.items():
            if not metrics.get("instance"):
                continue
            if split not in splits:
                splits.append(split)
            cats |= set((metrics["instance"].get("per_category") or {}))
            cells.update(_instance_cells(metrics["instance"], split))
        if cells:
            rows.append((name, cells))
    if not rows:
        return None
    if baseline_from is not None and runs:
        base, chance = {}, {}
        for split, metrics in runs[baseline_from][1].items():
            base.update(_instance_cells((metrics.get("baseline") or {}).get("instance"), split))
            chance.update({col: (v[0], 1.0) for col, v in _instance_cells(
                {"per_category": {c: {"identification": g.get("chance")} for c, g in
                                  ((metrics.get("instance") or {}).get("per_category") or {}).items()},
                 "class_mean": {"identification": ((metrics.get("instance") or {}).get("class_mean") or {})
                                .get("chance")}}, split).items()})
        if base:
            rows.append((BASELINE_NAME, base))
        if chance:
            rows.append((CHANCE_LEVEL_NAME, chance))
    columns = [(c, s) for c in sorted(cats) for s in splits] + [("mean", s) for s in splits]
    return InstanceTable(columns, rows)


def instance_table_md(table: InstanceTable) -> str:
    """Markdown: ``method | chair 10% identified↑ | chair 10% own/other↓ | ...``."""
    return _pair_table_md(table, ("identified↑", "own/other↓"), (fmt_pct, fmt_ratio))


def _pair_table_md(table: "PaperTable | InstanceTable", heads: tuple[str, str], fmts) -> str:
    """Markdown of a table whose cells are pairs of numbers: two columns per (category, split), named
    ``<category> <split> <head>``, each value written by its ``fmts`` function (a missing cell: NaN)."""
    head = ["method"] + [f"{c} {split_label(s)} {m}" for c, s in table.columns for m in heads]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":--"] + ["--:"] * (len(head) - 1)) + "|"]
    for name, cells in table.rows:
        vals = []
        for col in table.columns:
            pair = cells.get(col, (math.nan, math.nan))
            vals += [fmts[0](pair[0]), fmts[1](pair[1])]
        lines.append("| " + " | ".join([_md_escape(name)] + vals) + " |")
    return "\n".join(lines) + "\n"


def _plain(text: str) -> str:
    """A table title or header as rich markup that shows ``text`` as it is: a set name in brackets (``run 10pct
    [ddim50-dws]``) is not a style tag."""
    from rich.markup import escape

    return escape(text)


def instance_table_rich(table: InstanceTable, title: str = "Does each reconstruction follow its photo?"):
    """A rich Table of the same numbers, transposed for a terminal: a row per (category, split), one column
    per method holding ``identified own/other``."""
    from rich.table import Table

    t = Table(title=_plain(title), header_style="bold")
    t.add_column("category", no_wrap=True)
    t.add_column("split", no_wrap=True)
    for name, _ in table.rows:
        dim = "dim" if name in (BASELINE_NAME, CHANCE_LEVEL_NAME) else None
        t.add_column(f"{_plain(name)}\nident. own/other", justify="right", style=dim)
    for col in table.columns:
        c, s = col
        vals = []
        for _, cells in table.rows:
            ident, ratio = cells.get(col, (math.nan, math.nan))
            vals.append(f"{fmt_pct(ident)} {fmt_ratio(ratio)}")
        t.add_row(c, split_label(s), *vals, end_section=c == "mean")
    return t


INSTANCE_NOTE = ("identified: share of test objects whose own reconstruction is nearer (CD) to their ground "
                 "truth than every other test object's reconstruction of their category (chance 1/n); "
                 "own/other: their mean CD to the own ground truth over the mean CD to the other objects' "
                 "(1 = the photo is ignored)")


def paper_table_md(table: PaperTable) -> str:
    """Markdown: a header row ``method | chair 10% CD↓ | chair 10% F1↑ | ...``."""
    return _pair_table_md(table, ("CD↓", "F1↑"), (fmt_cd, fmt_f1))


def paper_table_rich(table: PaperTable, title: str = "CD↓ (x1000) / F1↑"):
    """A rich Table of the same numbers, transposed for a terminal: a row per (category, split), a CD and an
    F1 column per method (the paper's wide layout is kept for table.md, where width is free)."""
    from rich.table import Table

    t = Table(title=_plain(title), show_lines=False, header_style="bold")
    t.add_column("category", no_wrap=True)
    t.add_column("split", no_wrap=True)
    for name, _ in table.rows:
        dim = "dim" if name in (BASELINE_NAME, CHANCE_NAME, BETWEEN_NAME, NEAREST_NAME) else None
        t.add_column(f"{_plain(name)}\nCD↓", justify="right", style=dim)
        t.add_column(f"{_plain(name)}\nF1↑", justify="right", style=dim)
    for col in table.columns:
        c, s = col
        vals = []
        for _, cells in table.rows:
            cd, f1 = cells.get(col, (math.nan, math.nan))
            vals += [fmt_cd(cd), fmt_f1(f1)]
        t.add_row(c, split_label(s), *vals, end_section=c == "mean")
    return t


# ------------------------------------------------------------------------------------------ per-split detail
def category_table_md(metrics: Mapping[str, Any]) -> str:
    """Markdown of one split's metrics.json: a row per category, the mean row and the all-objects row."""
    base = metrics.get("baseline") or {}
    inst = metrics.get("instance") or {}
    head = ["category", "scored", "failed", "CD↓", "F1↑", "precision", "recall"]
    if base:
        head += ["mean shape CD↓", "mean shape F1↑"]
    if inst:
        head += ["identified↑", "chance", "own/other CD↓", "between instances CD", "nearest instance CD"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":--"] + ["--:"] * (len(head) - 1)) + "|"]

    def line(label: str, g: Mapping | None, b: Mapping | None, i: Mapping | None) -> str:
        g = g or {}
        vals = [str(g.get("n", 0)), str(g.get("n_failed", 0)), fmt_cd(_f(g.get("cd"))), fmt_f1(_f(g.get("f1"))),
                fmt_f1(_f(g.get("precision"))), fmt_f1(_f(g.get("recall")))]
        if base:
            b = b or {}
            vals += [fmt_cd(_f(b.get("cd"))), fmt_f1(_f(b.get("f1")))]
        if inst:
            i = i or {}
            vals += [fmt_pct(_f(i.get("identification"))), fmt_pct(_f(i.get("chance"))),
                     fmt_ratio(_f(i.get("ratio"))), fmt_cd(_f(i.get("between_cd"))), fmt_cd(_f(i.get("nearest_cd")))]
        return "| " + " | ".join([_md_escape(label)] + vals) + " |"

    for cat, g in metrics.get("per_category", {}).items():
        lines.append(line(cat, g, base.get("per_category", {}).get(cat), inst.get("per_category", {}).get(cat)))
    lines.append(line("**mean** (of categories)", metrics.get("class_mean"), base.get("class_mean"),
                      inst.get("class_mean")))
    lines.append(line("all objects", metrics.get("mean"), base.get("mean"), None))
    return "\n".join(lines) + "\n"


def split_table_md(metrics: Mapping[str, Any], *, run_name: str = "this run") -> str:
    """The whole ``table.md`` of one split: settings line, the paper layout, the detail, failures, efficiency."""
    split = str(metrics.get("split", "?"))
    st = metrics.get("settings", {})
    parts = [f"# Evaluation: {_md_escape(run_name)}, split {_md_escape(split)}\n",
             f"CD x{st.get('cd_scale', 1000):g} (squared distances, mean per direction, summed); F1 with squared "
             f"NN distance < {st.get('threshold', 0.01):g}; clouds mean-centred: {st.get('center', True)}. "
             f"{metrics.get('n_scored', 0)} of {metrics.get('n_objects', 0)} objects scored."
             + (f" Train / test split: {_md_escape(str(metrics['data_split']))}." if metrics.get("data_split")
                else "") + "\n",
             paper_table_md(paper_table([(run_name, {split: metrics})])), "## Per category\n",
             category_table_md(metrics)]
    if metrics.get("instance"):
        parts.append(f"Instance metrics over the first {_n_instance(metrics)} scored test objects per category: "
                     f"{INSTANCE_NOTE}. *between instances*: the mean CD of another test object's true shape "
                     "(cut to the model's point count) to an object's ground truth.\n")
    base = metrics.get("baseline")
    if base:
        meds = ", ".join(f"{_md_escape(c)}: `{_md_escape(u)}`" for c, u in base.get("medoids", {}).items())
        parts.append(f"Baseline *{BASELINE_NAME}*: per category, the training shape with the smallest summed CD "
                     f"to the other training shapes, predicted for every test object ({meds}). *{CHANCE_NAME}*: "
                     "the mean score of every candidate training shape, of any category. Both are cut to the "
                     "number of points of the model's sample.\n")
    parts += _failed_md(metrics.get("failed", []))
    if metrics.get("failed"):
        parts.append("")
    eff = metrics.get("efficiency")
    if eff:
        from .efficiency import efficiency_table_md

        parts += ["## Efficiency\n", efficiency_table_md(eff)]
    return "\n".join(parts)


def sets_table_md(records: Mapping[str, Mapping[str, Any]], *, run_name: str, split: str) -> str:
    """The split summary's ``table.md`` for several sample sets: the paper layout with one row per set (and
    the reference rows), then a line per set with its sampler, cost and counts. records: {set name:
    metrics.json}, in the order the rows should appear."""
    first = next(iter(records.values()))
    st = first.get("settings", {})
    n_mesh = sum(1 for m in records.values() if m.get("mesh"))  # pdm eval --mesh records (mesh_table_md)
    n_sets = len(records) - n_mesh
    what = f"{n_sets} sample set{'s' * (n_sets != 1)}" + \
        (f", {n_mesh} mesh evaluation{'s' * (n_mesh != 1)}" if n_mesh else "")
    parts = [f"# Evaluation: {_md_escape(run_name)}, split {_md_escape(split)}, {what}\n",
             f"CD x{st.get('cd_scale', 1000):g}; F1 with squared NN distance < {st.get('threshold', 0.01):g}; "
             f"clouds mean-centred: {st.get('center', True)}. Each set's detail is in `<set>/table.md`.\n",
             paper_table_md(paper_table([(set_label(n, m), {split: m}) for n, m in records.items()]))]
    inst = instance_table([(set_label(n, m), {split: m}) for n, m in records.items() if not m.get("mesh")])
    if inst is not None:
        parts += ["## Does each reconstruction follow its photo?\n", instance_table_md(inst),
                  f"{INSTANCE_NOTE}.\n"]
    parts.append("## Sets\n")
    for n, m in records.items():
        eff = m.get("efficiency") or {}
        how = ", ".join(str(x) for x in (eff.get("sampler"), f"NFE {eff['nfe_per_sample']:g}"
                                         if isinstance(eff.get("nfe_per_sample"), (int, float)) else None) if x)
        if m.get("mesh"):
            how = f"set {m.get('set', '?')}'s clouds meshed by {(m.get('mesh') or {}).get('method', '?')}"
        parts.append(f"- **{_md_escape(n)}**: {m.get('n_scored', 0)} of {m.get('n_objects', 0)} objects scored"
                     + (f" ({_md_escape(how)})" if how else ""))
    return "\n".join(parts) + "\n"


#: the row name of the mesh-minus-cloud difference in the cloud vs mesh tables.
DELTA_NAME = "Δ mesh − cloud"


def mesh_vs_cloud_table(cloud: Mapping[str, Any], mesh: Mapping[str, Any], *, split: str, cloud_name: str,
                        mesh_name: str) -> PaperTable:
    """The paper layout of one split with the cloud row, the mesh row (metrics.json of ``pdm eval --mesh``) and
    their difference (mesh minus cloud: a positive CD, a negative F1 is what meshing costs)."""
    table = paper_table([(cloud_name, {split: cloud}), (mesh_name, {split: mesh})], baseline_from=None)
    (_, c), (_, m) = table.rows
    nan = (math.nan, math.nan)
    delta = {col: (m.get(col, nan)[0] - c.get(col, nan)[0], m.get(col, nan)[1] - c.get(col, nan)[1])
             for col in table.columns}
    table.rows.append((DELTA_NAME, delta))
    return table


def mesh_table_md(cloud: Mapping[str, Any], mesh: Mapping[str, Any], *, run_name: str, split: str,
                  cloud_name: str, mesh_name: str) -> str:
    """The ``table.md`` of a mesh evaluation: how the clouds were meshed and sampled, the clouds and their meshes
    side by side (:func:`mesh_vs_cloud_table`), the meshes' per-category detail and the objects that failed."""
    info = mesh.get("mesh") or {}
    st = mesh.get("settings", {})
    secs = info.get("seconds_per_mesh")
    faces = info.get("faces_mean")
    parts = [f"# Evaluation: {_md_escape(run_name)}, split {_md_escape(split)}, set {_md_escape(cloud_name)}: "
             f"clouds vs their meshes ({_md_escape(info.get('method', '?'))})\n",
             f"Each cloud meshed by `{_md_escape(info.get('method', '?'))}` (pdm mesh's defaults, "
             "docs/meshing.md), its surface sampled with as many points as the ground truth (seeded per object) "
             f"and scored like the clouds: CD x{st.get('cd_scale', 1000):g}, F1 with squared NN distance < "
             f"{st.get('threshold', 0.01):g}, clouds mean-centred: {st.get('center', True)}. "
             f"{info.get('n_meshed', 0)} of {mesh.get('n_objects', 0)} clouds meshed, "
             f"{info.get('n_watertight', 0)} watertight"
             + (f", {faces:.0f} faces and {secs:.2f} s per mesh on average" if faces is not None and secs is not None
                else "") + ".\n",
             paper_table_md(mesh_vs_cloud_table(cloud, mesh, split=split, cloud_name=cloud_name,
                                                mesh_name=mesh_name)),
             "## Per category (meshes)\n", category_table_md(mesh)]
    parts += _failed_md(mesh.get("failed", []))
    return "\n".join(parts) + "\n"


def category_table_rich(metrics: Mapping[str, Any], title: str = ""):
    from rich.table import Table

    base = metrics.get("baseline") or {}
    inst = metrics.get("instance") or {}
    t = Table(title=_plain(title or f"split {metrics.get('split', '?')}"), header_style="bold")
    for col in ["category", "scored", "failed", "CD↓", "F1↑"] + (["mean shape CD↓", "mean shape F1↑"] if base else []) \
            + (["identified↑ (chance)", "own/other↓"] if inst else []):
        t.add_column(col, justify="left" if col == "category" else "right")

    def add(label: str, g: Mapping | None, b: Mapping | None, i: Mapping | None, **kw: Any) -> None:
        g = g or {}
        vals = [str(g.get("n", 0)), str(g.get("n_failed", 0)), fmt_cd(_f(g.get("cd"))), fmt_f1(_f(g.get("f1")))]
        if base:
            vals += [fmt_cd(_f((b or {}).get("cd"))), fmt_f1(_f((b or {}).get("f1")))]
        if inst:
            i = i or {}
            vals += [f"{fmt_pct(_f(i.get('identification')))} ({fmt_pct(_f(i.get('chance')))})",
                     fmt_ratio(_f(i.get("ratio")))]
        t.add_row(label, *vals, **kw)

    for cat, g in metrics.get("per_category", {}).items():
        add(cat, g, base.get("per_category", {}).get(cat), inst.get("per_category", {}).get(cat))
    add("mean", metrics.get("class_mean"), base.get("class_mean"), inst.get("class_mean"), style="bold")
    return t


def _f(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) else math.nan


def _md_escape(text: Any) -> str:
    """Keep user text (uids, categories, reasons) from breaking a Markdown table."""
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def _failed_md(failed: list[dict]) -> list[str]:
    """The "Failed objects" section of a table.md (the first 50 and a count of the rest); [] when none failed."""
    if not failed:
        return []
    lines = [f"## Failed objects ({len(failed)})\n"]
    lines += [f"- `{_md_escape(f['uid'])}` ({_md_escape(f['category'])}): {_md_escape(f['status'])}"
              for f in failed[:50]]
    lines.append("" if len(failed) <= 50 else f"- ... and {len(failed) - 50} more (see per_object.csv)")
    return lines
