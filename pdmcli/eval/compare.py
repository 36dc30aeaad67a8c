"""``pdm eval``'s comparisons outside one sample set: evaluated runs side by side (``--compare``) and any two
folders of clouds (``--pred DIR --gt DIR``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..atomic import write_json
from ..errors import DataError, UserError, option
from ..rundir import RunDir
from .config import metric_settings
from .evaluate import evaluate_folders, iter_splits, load_json
from .tables import category_table_rich, metrics_record, paper_table, paper_table_md, paper_table_rich


def compare_runs(runs: list[Path], split: str, json_out: Path | None, ui: Any) -> None:
    """``pdm eval --compare``: one table of the runs' split summaries (each split's main set), optionally
    written to ``json_out``."""
    entries = []
    names = []
    for run in runs:
        run = Path(run)
        rd = RunDir(run)
        # Each split's summary: its main sample set (see :func:`pdmcli.eval.summary.write_split_summary`).
        splits = [s for s in iter_splits(run) if rd.eval_files(s).metrics.is_file()] \
            if split == "all" else [split]
        if not splits:
            raise UserError(f"run {run} has no evaluated split; run `pdm eval --run {run}` first")
        by_split = {s: load_json(rd.eval_files(s).metrics, "metrics",
                                 f"run `pdm eval --run {run} --split {s}` first") for s in splits}
        name = run.name if run.name not in names else str(run)
        names.append(name)
        entries.append((name, by_split))
    table = paper_table(entries)
    ui.print(paper_table_rich(table, title="CD↓ (x1000) / F1↑"))
    if json_out is not None:
        write_json(json_out, {"runs": [str(r) for r in runs], "table_md": paper_table_md(table),
                              "metrics": {n: {s: {k: m.get(k) for k in ("per_category", "class_mean", "mean",
                                                                        "baseline", "chance", "efficiency")}
                                              for s, m in bs.items()} for n, bs in entries}})
        ui.info(f"wrote {json_out}")


def score_folders(pred: Path, gt: Path, json_out: Path | None, cfg: Any, ui: Any) -> None:
    """``pdm eval --pred DIR --gt DIR``: two folders of clouds matched by file name, scored and printed,
    optionally written to ``json_out``; DataError when nothing could be scored."""
    with ui.progress("eval", total=None) as bar:
        res = evaluate_folders(pred, gt, cfg, progress=lambda row: bar.advance(1))
    for name in res.only_pred:
        ui.warn(f"{name}: in {option('pred')} {pred} but not in {option('gt')} {gt}; not scored")
    for name in res.only_gt:
        ui.warn(f"{name}: in {option('gt')} {gt} but not in {option('pred')} {pred}; not scored")
    rec = metrics_record(res.rows, split="folders", settings=metric_settings(cfg))
    if rec["n_scored"] == 0:
        first = res.rows[0]
        raise DataError(f"nothing could be scored: all {len(res.rows)} clouds matched between {option('pred')} {pred} "
                        f"and {option('gt')} {gt} failed (first: {first.uid}: {first.status}); fix the clouds")
    for f in rec["failed"]:
        ui.warn(f"{f['uid']}: {f['status']}")
    ui.print(category_table_rich(rec, title=f"{pred} vs {gt}: CD↓ (x1000) / F1↑"))
    if json_out is not None:
        write_json(json_out, {"pred": str(pred), "gt": str(gt), **rec,
                              "objects": [r.to_record() for r in res.rows],
                              "only_pred": res.only_pred, "only_gt": res.only_gt})
        ui.info(f"wrote {json_out}")
