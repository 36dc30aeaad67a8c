"""``pdm eval``: CD / F1 of a run's samples (Table 1 layout), the efficiency report (Table 3), comparisons.

Three forms:

* ``pdm eval --run RUN [--split 10pct|all] [--name NAME]`` scores one sample set (``--name``) or every set of
  each split, each into ``RUN/<split>/eval/<NAME>/{metrics.json, per_object.csv, table.md}`` (manifest entry
  ``eval:<split>:<NAME>``), then writes the split's summary ``RUN/<split>/eval/{metrics.json, per_object.csv,
  table.md}``: the main set's record (the named one, else the newest) with every evaluated set side by side
  (``sets`` in metrics.json, one table row per set). For several splits, also ``RUN/eval/summary.{md,json}``.
  Resumable: scores are cached per object in ``RUN/<split>/eval/<NAME>/scores.jsonl``; a rerun after resampling
  rescores what changed. A set in which no object could be scored is refused (exit 2), leaving no file.
  A run written before named sets (samples directly in ``RUN/<split>/samples/``) is scored as the set
  ``default``.
  ``--mesh [--mesh-method poisson|ball-pivoting|alpha]`` also meshes every cloud of each scored set, samples the
  mesh's surface with as many points as the ground truth (seeded per object) and scores those points with the
  clouds' metric settings (:mod:`pdmcli.eval.mesh_scores`), into ``RUN/<split>/eval/<NAME>+mesh-<METHOD>/`` (the
  same four files; manifest entry ``eval:<split>:<NAME>+mesh-<METHOD>``, whose parameters hold the method, so
  the cloud and mesh scores coexist). A cloud that cannot be meshed is a failed object with its reason. The
  tables show the set's cloud row, its mesh row and their difference side by side; the split's summary lists
  each set's current mesh scores (of the same samples and settings) under its own row.
* ``pdm eval --pred DIR --gt DIR [--json OUT]``: any two folders of clouds matched by file name.
* ``pdm eval --compare RUN_A RUN_B [...] [--split S|all] [--json OUT]``: one table of evaluated runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import ConfigOption, ForceOption, SetOption, get_ui


def _eval_config(config: list[str] | None, set_: list[str] | None, run: Path | None):
    from pdmcli.config import resolve_config
    from pdmcli.rundir import RunDir

    saved = RunDir(run).saved_config() if run is not None and RunDir(run).config_path.is_file() else None
    return resolve_config(list(config or ()), list(set_ or ()), base=saved).eval


class EvalStage:
    name = "eval"
    help = "Score samples against the ground truth: CD (x1000) and F1 per category, efficiency report."
    example = "pdm eval --run runs/demo/run --split 10pct   (runs/demo/run: the run pdm demo makes)"
    config_sections = ("eval",)
    reads = ("data/", "<split>/samples/<NAME>/", "<split>/recon/")
    writes = ("<split>/eval/<NAME>/", "<split>/eval/<NAME>+mesh-<METHOD>/", "<split>/eval/", "eval/")
    redo_message = "re-scoring what changed"  # the runner's words when only the samples changed

    @property
    def cli(self):
        def command(ctx: typer.Context,
                    run: Annotated[Optional[Path], typer.Option("--run", "-r", help="Run directory.")] = None,
                    split: Annotated[str, typer.Option(
                        "--split", help="Training fraction (10pct, 50pct, ...) or 'all' (every split with samples).")] = "all",
                    pred: Annotated[Optional[Path], typer.Option(help="Folder of predicted clouds (with --gt).")] = None,
                    gt: Annotated[Optional[Path], typer.Option(help="Folder of ground-truth clouds (with --pred).")] = None,
                    json_out: Annotated[Optional[Path], typer.Option(
                        "--json", help="Also write the scores (--pred/--gt) or the table (--compare) here.")] = None,
                    compare: Annotated[bool, typer.Option(
                        "--compare", help="Compare the evaluated runs given as arguments in one table.")] = False,
                    runs: Annotated[Optional[list[Path]], typer.Argument(
                        help="Run directories to compare (with --compare).", show_default=False)] = None,
                    label: Annotated[Optional[str], typer.Option(
                        "--label", help="Name of the model's row in the all-splits table (default: the run "
                                        "folder's name).")] = None,
                    name: Annotated[Optional[str], typer.Option(
                        "--name", help="Score only this sample set (default: every set of the split, side by "
                                       "side).")] = None,
                    mesh: Annotated[bool, typer.Option(
                        "--mesh", help="Also mesh each cloud, sample the mesh's surface (as many points as the "
                                       "ground truth) and score it the same way: cloud and mesh rows side by "
                                       "side (needs open3d).")] = False,
                    mesh_method: Annotated[Optional[str], typer.Option(
                        "--mesh-method", help="Meshing method of --mesh (implies it): poisson (default), "
                                              "ball-pivoting or alpha (pdm mesh --help).")] = None,
                    config: ConfigOption = None, set_: SetOption = None, force: ForceOption = False) -> None:
            ui = get_ui(ctx)
            from pdmcli.atomic import check_writable
            from pdmcli.errors import UserError

            if json_out is not None:
                check_writable(json_out, "--json")
            method = _mesh_method(mesh, mesh_method, other_form=compare or pred is not None or gt is not None)
            if compare:
                if not runs or len(runs) < 1 or pred or gt:
                    raise UserError("pdm eval --compare needs run directories, e.g. pdm eval --compare runs/a runs/b")
                return _compare(runs, split, json_out, ui)
            if runs:
                raise UserError(f"unexpected argument {runs[0]}; use --run RUN, or --compare RUN_A RUN_B")
            if pred is not None or gt is not None:
                if pred is None or gt is None:
                    raise UserError("pdm eval --pred needs --gt too (two folders of clouds matched by file name)")
                return _folders(pred, gt, json_out, _eval_config(config, set_, None), ui)
            if run is None:
                raise UserError("pdm eval needs --run RUN (or --pred DIR --gt DIR, or --compare RUN_A RUN_B)")
            if name is not None:
                from pdmcli.samplesets import check_name

                check_name(name)
            _run_splits(self, run, split, config, set_, force, ui, label=label, name=name, mesh=method)

        return command

    def run(self, ctx) -> dict[str, Any]:
        from pdmcli.atomic import write_json, write_text
        from pdmcli.errors import DataError
        from pdmcli.eval.efficiency import efficiency_report, efficiency_table_rich
        from pdmcli.eval.evaluate import evaluate_samples
        from pdmcli.eval.tables import category_table_rich, metrics_record, per_object_csv, split_table_md

        if ctx.params.get("mesh"):
            return _run_mesh(ctx)
        split, name = ctx.params["split"], ctx.params["name"]
        cfg = ctx.config.eval
        out = ctx.run.eval_files(split, name)
        n_total = _count_samples(ctx.run.sample_index_path(split, name))
        with ctx.ui.progress(f"eval {split} {name}", total=n_total) as bar:
            res = evaluate_samples(ctx.run.path, split, cfg, name=name,
                                   progress=lambda row: bar.advance(1, cd=row.cd, f1=row.f1))
        if not any(r.ok for r in res.rows):
            # Nothing to report: a table of dashes that exits 0 would pass for a result.
            first = res.rows[0]
            raise DataError(f"nothing could be scored in sample set {name} of {ctx.run.path}/{split}: all "
                            f"{len(res.rows)} samples failed (first: {first.uid}: {first.status}); resample with "
                            f"`pdm sample --run {ctx.run.path} --split {split} --name {name} --force`")
        if res.n_cached:
            ctx.ui.info(f"eval {split}: {res.n_cached} of {len(res.rows)} objects taken from the score cache")
        params, prior_params = _parameter_counts(ctx, split, res.sample_index.uses_prior,
                                                 res.sample_index.get("prior_checkpoint"))
        eff = efficiency_report(res.sample_index, params, prior_params).to_record()
        metrics = metrics_record(res.rows, split=split, settings=_metric_settings(cfg),
                                 baseline_rows=res.baseline_rows,
                                 medoids=res.medoids,
                                 extra={"set": name, "efficiency": eff,
                                        "condition": (res.sample_index.get("settings") or {}).get("condition",
                                                                                                  "image")},
                                 chance_rows=res.chance_rows, instance=res.instance,
                                 baseline_instance=res.baseline_instance)
        write_text(out.per_object, per_object_csv(res.rows, res.baseline_rows))
        write_json(out.metrics, metrics)
        write_text(out.table, split_table_md(metrics, run_name=f"{ctx.run.path.name} [{name}]"))
        ctx.ui.print(category_table_rich(metrics, title=f"{ctx.run.path.name} {split} [{name}]: CD↓ (x1000) / F1↑"))
        ctx.ui.print(efficiency_table_rich(eff))
        for f in metrics["failed"][:10]:
            ctx.ui.warn(f"{f['uid']}: {f['status']}")
        if len(metrics["failed"]) > 10:
            ctx.ui.warn(f"... {len(metrics['failed']) - 10} more failed objects, see {out.per_object}")
        mean = metrics["class_mean"]
        return {"metrics": str(out.metrics), "cd": mean["cd"], "f1": mean["f1"],
                "n_failed": metrics["n_failed"]}


def _metric_settings(cfg) -> dict[str, Any]:
    """The ``settings`` of a metrics.json: the eval config values a score depends on (and the NN backend)."""
    return {"threshold": cfg.threshold, "center": cfg.center, "cd_scale": cfg.cd_scale,
            "min_points": cfg.min_points, "backend": cfg.backend}


def _mesh_method(mesh: bool, method: str | None, *, other_form: bool) -> str | None:
    """The meshing method of ``--mesh`` / ``--mesh-method`` (None: no mesh scores); UserError for an unknown
    method or the folder / compare forms, which score no sample sets."""
    from pdmcli.errors import UserError
    from pdmcli.geometry.meshing import METHODS

    if not mesh and method is None:
        return None
    if other_form:
        raise UserError("--mesh scores the meshes of a run's sample sets; use it with --run RUN, not with "
                        "--pred/--gt or --compare")
    method = "poisson" if method is None else method
    if method not in METHODS:
        raise UserError(f"--mesh-method {method!r} is not one of {', '.join(METHODS)}; e.g. --mesh-method poisson")
    return method


def _run_mesh(ctx) -> dict[str, Any]:
    """``eval:<split>:<NAME>+mesh-<METHOD>``: the set's clouds meshed, sampled and scored
    (:mod:`pdmcli.eval.mesh_scores`) into ``RUN/<split>/eval/<NAME>+mesh-<METHOD>/``, next to the set's cloud
    scores (which :func:`_run_splits` computes first)."""
    from pdmcli.atomic import write_json, write_text
    from pdmcli.errors import DataError
    from pdmcli.eval.evaluate import load_json
    from pdmcli.eval.mesh_scores import evaluate_meshes
    from pdmcli.eval.tables import (mesh_table_md, mesh_vs_cloud_table, metrics_record, paper_table_rich,
                                    per_object_csv)

    split, name, method = ctx.params["split"], ctx.params["name"], ctx.params["mesh"]
    rd = ctx.run
    mesh_name = rd.mesh_eval_name(name, method)
    out = rd.mesh_eval_files(split, name, method)
    cloud = load_json(rd.eval_files(split, name).metrics, "metrics",
                      f"run `pdm eval --run {rd.path} --split {split} --name {name}` first")
    with ctx.ui.progress(f"eval {split} {mesh_name}", total=_count_samples(rd.sample_index_path(split, name))) as bar:
        res = evaluate_meshes(rd.path, split, ctx.config.eval, name=name, method=method,
                              progress=lambda row: bar.advance(1, cd=row.cd, f1=row.f1))
    if not any(r.ok for r in res.rows):
        first = res.rows[0]
        raise DataError(f"no cloud of sample set {name} of {rd.path}/{split} could be meshed by {method} and "
                        f"scored (first: {first.uid}: {first.status}); try another --mesh-method")
    if res.n_cached:
        ctx.ui.info(f"eval {split} {mesh_name}: {res.n_cached} of {len(res.rows)} objects taken from the score "
                    "cache")
    metrics = metrics_record(res.rows, split=split, settings=_metric_settings(ctx.config.eval),
                             extra={"set": name, "mesh": res.summary()})
    write_text(out.per_object, per_object_csv(res.rows))
    write_json(out.metrics, metrics)
    write_text(out.table, mesh_table_md(cloud, metrics, run_name=rd.path.name, split=split, cloud_name=name,
                                        mesh_name=mesh_name))
    ctx.ui.print(paper_table_rich(mesh_vs_cloud_table(cloud, metrics, split=split, cloud_name=name,
                                                      mesh_name=mesh_name),
                                  title=f"{rd.path.name} {split}: clouds vs {method} meshes, CD↓ (x1000) / F1↑"))
    for f in metrics["failed"][:10]:
        ctx.ui.warn(f"{f['uid']}: {f['status']}")
    if len(metrics["failed"]) > 10:
        ctx.ui.warn(f"... {len(metrics['failed']) - 10} more failed objects, see {out.per_object}")
    mean = metrics["class_mean"]
    return {"metrics": str(out.metrics), "cd": mean["cd"], "f1": mean["f1"], "n_failed": metrics["n_failed"],
            "method": method}


def _count_samples(index_path: Path) -> int | None:
    """The number of samples the set lists (for the progress bar), None when its index can't be read (the eval
    itself then says why)."""
    from pdmcli.errors import UserError
    from pdmcli.sampleindex import read_sample_index

    try:
        return len(read_sample_index(index_path, fix="").rows)
    except UserError:
        return None


def _parameter_counts(ctx, split: str, uses_prior: bool, prior_checkpoint: str | None = None):
    """Parameter counts of the split's trained reconstruction model (and of the prior when the samples fused
    one: the checkpoint their index names, run-relative, else the split's prior), from their checkpoints; None
    with a warning where a checkpoint cannot be loaded."""
    from pdmcli.errors import UserError
    from pdmcli.eval.efficiency import ParameterCounts
    from pdmcli.models.pdm import count_parameters
    from pdmcli.inference.loading import load_trained

    out = []
    prior = ctx.run.path / prior_checkpoint if prior_checkpoint else ctx.run.prior(split).path
    for folder in [ctx.run.recon(split).path] + ([prior] if uses_prior else []):
        try:
            model = load_trained(folder, "cpu").model
        except UserError as err:
            ctx.ui.warn(f"parameter count unavailable: {err}")
            out.append(None)
            continue
        total = count_parameters(model)
        out.append(ParameterCounts(total, total - count_parameters(model, include_encoder=False)))
    return out[0], (out[1] if uses_prior else None)


def _run_splits(stage, run: Path, split: str, config, set_, force: bool, ui, label: str | None = None,
                name: str | None = None, mesh: str | None = None) -> None:
    """Score the sample sets of each split (``name``, or every set), with ``mesh`` (a meshing method) their
    meshes too, write each split's summary, and for several splits the all-splits summary."""
    from pdmcli.errors import UserError
    from pdmcli.data.splits import parse_fraction
    from pdmcli.eval.evaluate import iter_splits
    from pdmcli.rundir import RunDir, refuse_demo_folder
    from pdmcli.runner import execute

    run = Path(run)
    refuse_demo_folder(run)
    rd = RunDir(run)
    if split == "all":
        splits = list(iter_splits(run))
        if not splits:
            raise UserError(f"run {run} has no samples (no <split>/samples/<NAME>/index.json); run `pdm sample "
                            f"--run {run} --split 10pct` first")
    else:
        parse_fraction(split, "--split")
        splits = [split]
    if name is not None:
        missing = [s for s in splits if name not in rd.sample_sets(s)]
        if (split != "all" and missing) or len(missing) == len(splits):
            sets = ", ".join(rd.sample_sets(splits[0])) or "none"
            raise UserError(f"split {missing[0]} of run {run} has no sample set {name!r} (sets: {sets}); run "
                            f"`pdm sample --run {run} --split {missing[0]} --name {name}` first")
        splits = [s for s in splits if s not in missing]
    for s in splits:
        names = [name] if name is not None else rd.sample_sets(s)
        if not names:
            raise UserError(f"split {s} of run {run} has no samples; run `pdm sample --run {run} --split {s}` "
                            "first")
        for n in names:
            # The samples and the ground truth are inputs: a resampled set is re-scored (what changed: the score
            # cache keeps the rest), a changed eval config is refused without --force.
            inputs = {rd.rel(rd.samples_dir(s, n)): rd.sample_index_path(s, n), rd.rel(rd.data.index_path):
                      rd.data.index_path}
            execute(stage, run=run, config_files=config, overrides=set_, force=force, key=_key(s, n),
                    params={"split": s, "name": n}, ui=ui, clean=[rd.rel(rd.eval_dir(s, n))], inputs=inputs)
            if mesh is not None:
                # Its own entry (the method a parameter): with and without --mesh both stay done, no --force.
                m = rd.mesh_eval_name(n, mesh)
                execute(stage, run=run, config_files=config, overrides=set_, force=force, key=_key(s, m),
                        params={"split": s, "name": n, "mesh": mesh}, ui=ui, clean=[rd.rel(rd.eval_dir(s, m))],
                        inputs=inputs)
        _write_split_summary(rd, s, main=name, ui=ui, show=len(names) > 1)
    if len(splits) > 1:
        _write_run_summary(rd, splits, label or run.name, ui)


def _key(split: str, name: str) -> str:
    """The manifest key of the evaluation ``name`` (a sample set, or its meshes) of ``split``."""
    return f"eval:{split}:{name}"


def _mesh_records(rd, split: str, name: str, cloud: dict, ui) -> dict[str, dict]:
    """{``<name>+mesh-<method>``: metrics.json} of set ``name``'s mesh evaluations that are current: made from
    the same samples and ground truth (the manifest entries' input fingerprints) with the same settings as the
    cloud record. A stale one is left out of the summary, with a note."""
    from pdmcli.eval.evaluate import load_json

    out = {}
    cloud_entry = rd.stage_entry(_key(split, name)) or {}
    for method in rd.mesh_evals(split, name):
        m = rd.mesh_eval_name(name, method)
        entry = rd.stage_entry(_key(split, m)) or {}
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


def _set_records(rd, split: str) -> dict[str, dict]:
    """{set name: metrics.json} of the split's evaluated sets, oldest sample set first."""
    from pdmcli.eval.evaluate import load_json

    out = {}
    for n in rd.sample_sets(split):
        path = rd.eval_files(split, n).metrics
        if path.is_file():
            out[n] = load_json(path, "metrics", f"rerun `pdm eval --run {rd.path} --split {split} --name {n}`")
    return out


def _write_split_summary(rd, split: str, *, main: str | None, ui, show: bool) -> None:
    """``RUN/<split>/eval/{metrics.json, per_object.csv, table.md}``: the main set's files (``main``, else the
    newest evaluated set), its metrics.json extended with ``sets`` (every evaluated set's record, each followed
    by its current mesh scores, ``<set>+mesh-<method>``), and with several records a table.md holding one row
    per record. Readers of one set keep reading these files."""
    import json

    from pdmcli.eval.tables import (instance_table, instance_table_rich, paper_table, paper_table_rich,
                                    set_condition, set_label, sets_table_md)

    records = _set_records(rd, split)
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
        rows.update(_mesh_records(rd, split, n, rec, ui))
    records = rows
    table = own.table.read_bytes() if len(records) == 1 else \
        sets_table_md(records, run_name=rd.path.name, split=split).encode("utf-8")
    metrics = json.dumps({**records[main], "set": main, "sets": records}, indent=2, allow_nan=False) + "\n"
    for path, data in ((out.per_object, own.per_object.read_bytes()), (out.table, table),
                       (out.metrics, metrics.encode("utf-8"))):
        _write_if_changed(path, data)
    if show and len(records) > 1:
        rows = [(set_label(n, m), {split: m}) for n, m in records.items()]
        table = paper_table(rows)
        ui.print(paper_table_rich(table, title=f"{rd.path.name} {split}: sample sets side by side, CD↓ (x1000) / F1↑"))
        inst = instance_table([row for row, n in zip(rows, records) if not records[n].get("mesh")])
        if inst is not None:
            ui.print(instance_table_rich(inst, title=f"{rd.path.name} {split}: does each reconstruction follow "
                                                     "its photo? (identified, own/other CD)"))


def _write_if_changed(path: Path, data: bytes) -> None:
    """Write ``path`` atomically unless it already holds ``data`` (a skipped eval leaves its files as they
    were, mtimes included)."""
    from pdmcli.atomic import write_bytes

    if not (path.is_file() and path.read_bytes() == data):
        write_bytes(path, data)


def _write_run_summary(rd, splits: list[str], name: str, ui) -> None:
    """``RUN/eval/summary.{md,json}``: every split side by side, one row per sample set (named ``NAME [SET]``
    when a split has several); ``metrics`` holds each split's main set, ``sets`` every set."""
    from pdmcli.atomic import write_json, write_text
    from pdmcli.eval.evaluate import load_json
    from pdmcli.eval.tables import (INSTANCE_NOTE, instance_table, instance_table_md, instance_table_rich,
                                    paper_table, paper_table_md, paper_table_rich, set_rows)

    by_split = {s: load_json(rd.eval_files(s).metrics, "metrics", f"rerun pdm eval --run {rd.path}")
                for s in splits}
    sets_by_split = {s: m.get("sets") or {m.get("set", "default"): m} for s, m in by_split.items()}
    first: dict[str, dict] = {}     # each set name's first record (its condition names its row)
    for sets in sets_by_split.values():
        for n, m in sets.items():
            first.setdefault(n, m)
    rows = [(label, {s: sets[n] for s, sets in sets_by_split.items() if n in sets})
            for label, n in set_rows(name, first)]
    table = paper_table(rows)
    ui.print(paper_table_rich(table, title=f"{name}: CD↓ (x1000) / F1↑, all splits"))
    text = f"# {name}: all splits\n\n" + paper_table_md(table)
    inst = instance_table([(label, by) for (label, by), (_, n) in zip(rows, set_rows(name, first))
                           if not first[n].get("mesh")])
    if inst is not None:
        ui.print(instance_table_rich(inst, title=f"{name}: does each reconstruction follow its photo? "
                                                 "(identified, own/other CD)"))
        text += "\n## Does each reconstruction follow its photo?\n\n" + instance_table_md(inst) + \
            f"\n{INSTANCE_NOTE}.\n"
    write_text(rd.run_summary_md, text)
    keep = ("per_category", "class_mean", "mean", "baseline", "chance", "instance", "condition")
    write_json(rd.run_summary_json, {
        "runs": [name], "splits": splits,
        "metrics": {s: {k: m.get(k) for k in keep} for s, m in by_split.items()},
        "sets": {s: {n: {k: m.get(k) for k in keep} for n, m in sets.items()} for s, sets in sets_by_split.items()}})


def _compare(runs: list[Path], split: str, json_out: Path | None, ui) -> None:
    from pdmcli.atomic import write_json
    from pdmcli.errors import UserError
    from pdmcli.eval.evaluate import iter_splits, load_json
    from pdmcli.eval.tables import paper_table, paper_table_md, paper_table_rich

    from pdmcli.rundir import RunDir

    entries = []
    names = []
    for run in runs:
        run = Path(run)
        rd = RunDir(run)
        # Each split's summary: its main sample set (see _write_split_summary).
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


def _folders(pred: Path, gt: Path, json_out: Path | None, cfg, ui) -> None:
    from pdmcli.atomic import write_json
    from pdmcli.eval.evaluate import evaluate_folders
    from pdmcli.eval.tables import metrics_record, category_table_rich

    with ui.progress("eval", total=None) as bar:
        res = evaluate_folders(pred, gt, cfg, progress=lambda row: bar.advance(1))
    for name in res.only_pred:
        ui.warn(f"{name}: in --pred {pred} but not in --gt {gt}; not scored")
    for name in res.only_gt:
        ui.warn(f"{name}: in --gt {gt} but not in --pred {pred}; not scored")
    settings = {"threshold": cfg.threshold, "center": cfg.center, "cd_scale": cfg.cd_scale,
                "min_points": cfg.min_points, "backend": cfg.backend}
    rec = metrics_record(res.rows, split="folders", settings=settings)
    if rec["n_scored"] == 0:
        from pdmcli.errors import DataError

        first = res.rows[0]
        raise DataError(f"nothing could be scored: all {len(res.rows)} clouds matched between --pred {pred} and "
                        f"--gt {gt} failed (first: {first.uid}: {first.status}); fix the clouds")
    for f in rec["failed"]:
        ui.warn(f"{f['uid']}: {f['status']}")
    ui.print(category_table_rich(rec, title=f"{pred} vs {gt}: CD↓ (x1000) / F1↑"))
    if json_out is not None:
        write_json(json_out, {"pred": str(pred), "gt": str(gt), **rec,
                              "objects": [r.to_record() for r in res.rows],
                              "only_pred": res.only_pred, "only_gt": res.only_gt})
        ui.info(f"wrote {json_out}")


STAGE = EvalStage()
