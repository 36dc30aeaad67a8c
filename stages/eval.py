"""``pdm eval``: CD / F1 of a run's samples (Table 1 layout), the efficiency report (Table 3), comparisons.

Three forms:

* ``pdm eval --run RUN [--split 10pct|all] [--name NAME]`` scores one sample set (``--name``) or every set of
  each split, each into ``RUN/<split>/eval/<NAME>/{metrics.json, per_object.csv, table.md}`` (manifest entry
  ``eval:<split>:<NAME>``), then writes the split's summary ``RUN/<split>/eval/{metrics.json, per_object.csv,
  table.md}``: the main set's record (the named one, else the newest) with every evaluated set side by side
  (``sets`` in metrics.json, one table row per set). For several splits, also ``RUN/eval/summary.{md,json}``.
  Resumable: scores are cached per object in ``RUN/<split>/eval/<NAME>/scores.jsonl``; a rerun after resampling
  rescores what changed. A set in which no object could be scored is refused (exit 2), leaving no file. A run
  written before named sets (samples in ``RUN/<split>/samples/``) is refused, naming ``samples/default/``.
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

from pdmcli.errors import UserError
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
            from pdmcli.rundir import check_output

            if json_out is not None:   # never an input, a file in an input folder or a run's own file
                check_output(json_out, "--json",
                             [(pred, "--pred"), (gt, "--gt"), *((r, "RUN") for r in runs or ())])
            method = _mesh_method(mesh, mesh_method, other_form=compare or pred is not None or gt is not None)
            if compare:
                if not runs or len(runs) < 1 or pred or gt:
                    raise UserError("pdm eval --compare needs run directories, e.g. pdm eval --compare runs/a runs/b")
                from pdmcli.eval.compare import compare_runs

                return compare_runs(runs, split, json_out, ui)
            if runs:
                raise UserError(f"unexpected argument {runs[0]}; use --run RUN, or --compare RUN_A RUN_B")
            if pred is not None or gt is not None:
                if pred is None or gt is None:
                    raise UserError("pdm eval --pred needs --gt too (two folders of clouds matched by file name)")
                from pdmcli.eval.compare import score_folders

                return score_folders(pred, gt, json_out, _eval_config(config, set_, None), ui)
            if run is None:
                raise UserError("pdm eval needs --run RUN (or --pred DIR --gt DIR, or --compare RUN_A RUN_B)")
            if name is not None:
                from pdmcli.samplesets.names import check_name

                check_name(name)
            _run_splits(self, run, split, config, set_, force, ui, label=label, name=name, mesh=method)

        return command

    def run(self, ctx) -> dict[str, Any]:
        from pdmcli.atomic import write_json, write_text
        from pdmcli.errors import DataError
        from pdmcli.eval.efficiency import efficiency_report, efficiency_table_rich
        from pdmcli.eval.evaluate import evaluate_samples
        from pdmcli.eval.config import metric_settings
        from pdmcli.eval.mesh_scores import write_mesh_scores
        from pdmcli.eval.tables import category_table_rich, metrics_record, per_object_csv, split_table_md
        from pdmcli.samplesets.index import count_samples

        if ctx.params.get("mesh"):
            return write_mesh_scores(ctx)
        split, name = ctx.params["split"], ctx.params["name"]
        cfg = ctx.config.eval
        out = ctx.run.eval_files(split, name)
        n_total = count_samples(ctx.run.sample_index_path(split, name))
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
        condition = (res.sample_index.get("settings") or {}).get("condition", "image")
        metrics = metrics_record(res.rows, split=split, settings=metric_settings(cfg),
                                 baseline_rows=res.baseline_rows, medoids=res.medoids,
                                 extra={"set": name, "efficiency": eff, **_data_split(ctx.run), "condition": condition},
                                 chance_rows=res.chance_rows, instance=res.instance,
                                 baseline_instance=res.baseline_instance)
        write_text(out.per_object, per_object_csv(res.rows, res.baseline_rows))
        write_json(out.metrics, metrics)
        write_text(out.table, split_table_md(metrics, run_name=f"{ctx.run.path.name} [{name}]"))
        ctx.ui.print(category_table_rich(metrics, title=f"{ctx.run.path.name} {split} [{name}]: CD↓ (x1000) / F1↑"))
        ctx.ui.print(efficiency_table_rich(eff, title=f"{ctx.run.path.name} {split} [{name}]: efficiency (Table 3)"))
        for f in metrics["failed"][:10]:
            ctx.ui.warn(f"{f['uid']}: {f['status']}")
        if len(metrics["failed"]) > 10:
            ctx.ui.warn(f"... {len(metrics['failed']) - 10} more failed objects, see {out.per_object}")
        mean = metrics["class_mean"]
        return {"metrics": str(out.metrics), "cd": mean["cd"], "f1": mean["f1"],
                "n_failed": metrics["n_failed"]}


def _data_split(run) -> dict:
    """``{"data_split": ...}``: the train / test split the run's data was cut by (the split file, or the 80/20
    rule that is not the published split), as ``pdm preprocess`` recorded it; {} for data that names none."""
    import json

    try:
        index = json.loads(run.data.index_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    source = index.get("split_source") if isinstance(index, dict) else None
    return {"data_split": str(source)} if source else {}


def _mesh_method(mesh: bool, method: str | None, *, other_form: bool) -> str | None:
    """The meshing method of ``--mesh`` / ``--mesh-method`` (None: no mesh scores); UserError for an unknown
    method or the folder / compare forms, which score no sample sets."""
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


def _parameter_counts(ctx, split: str, uses_prior: bool, prior_checkpoint: str | None = None):
    """Parameter counts of the split's reconstruction model and of the prior when the samples fused one (the
    checkpoint their index names, run-relative, else the split's prior); None with a warning where unloadable."""
    from pdmcli.inference.loading import trained_parameter_counts

    prior = ctx.run.path / prior_checkpoint if prior_checkpoint else ctx.run.prior(split).path
    return (trained_parameter_counts(ctx.run.recon(split).path, ctx.ui.warn),
            trained_parameter_counts(prior, ctx.ui.warn) if uses_prior else None)


def _run_splits(stage, run: Path, split: str, config, set_, force: bool, ui, label: str | None = None,
                name: str | None = None, mesh: str | None = None) -> None:
    """Score the sample sets of each split (``name``, or every set), with ``mesh`` (a meshing method) their
    meshes too, write each split's summary, and for several splits the all-splits summary."""
    from pdmcli.eval.evaluate import iter_splits
    from pdmcli.eval.summary import eval_key, write_run_summary, write_split_summary
    from pdmcli.rundir import RunDir, parse_fraction, refuse_demo_folder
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
            execute(stage, run=run, config_files=config, overrides=set_, force=force, key=eval_key(s, n),
                    params={"split": s, "name": n}, ui=ui, clean=[rd.rel(rd.eval_dir(s, n))], inputs=inputs)
            if mesh is not None:
                # Its own entry (the method a parameter): with and without --mesh both stay done, no --force.
                m = rd.mesh_eval_name(n, mesh)
                execute(stage, run=run, config_files=config, overrides=set_, force=force, key=eval_key(s, m),
                        params={"split": s, "name": n, "mesh": mesh}, ui=ui, clean=[rd.rel(rd.eval_dir(s, m))],
                        inputs=inputs)
        write_split_summary(rd, s, main=name, ui=ui, show=len(names) > 1)
    if len(splits) > 1:
        write_run_summary(rd, splits, label or run.name, ui)


STAGE = EvalStage()
