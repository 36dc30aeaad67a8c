"""``pdm visualize``: comparison grids, turntable GIFs, training curves, CD histograms and ``RUN/viz/index.html``.

It only reads what other stages wrote, so it redraws by itself when those inputs change (sample indexes,
eval metrics, training metrics, or which sample set it draws); a change of the ``viz`` config is refused like
any stage's unless ``--force``. ``--name NAME`` picks the sample set drawn in each split (default: the newest
set, or the only one); the report's table lists every evaluated set of the split side by side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import ConfigOption, ForceOption, RunOption, SetOption, get_ui


class VisualizeStage:
    name = "visualize"
    help = "Draw a run: input | reconstruction | ground truth grids, turntables, curves, an HTML report."
    example = "pdm visualize --run runs/demo/run --split 10pct --n 8"
    config_sections = ("viz",)
    reads = ("data/", "<split>/samples/<NAME>/", "<split>/eval/", "<split>/recon/metrics.jsonl",
             "<split>/prior/metrics.jsonl")
    writes = ("viz/",)
    redo_message = "redrawing"  # the runner's words when only the inputs changed

    @property
    def cli(self):
        def command(ctx: typer.Context, run: RunOption,
                    split: Annotated[str, typer.Option(
                        "--split", help="Training fraction (10pct, ...) or 'all' (every split with samples).")] = "all",
                    n: Annotated[Optional[int], typer.Option("--n", help="Objects in the grid (viz.n_objects).")] = None,
                    name: Annotated[Optional[str], typer.Option(
                        "--name", help="Sample set to draw (default: the newest of each split).")] = None,
                    config: ConfigOption = None, set_: SetOption = None, force: ForceOption = False) -> None:
            from pdmcli.errors import UserError
            from pdmcli.rundir import parse_fraction
            from pdmcli.eval.evaluate import iter_splits
            from pdmcli.rundir import RunDir, refuse_demo_folder
            from pdmcli.runner import execute
            from pdmcli.samplesets.names import check_name
            from pdmcli.stage import check_count

            ui = get_ui(ctx)
            check_count("--n", n, example="--n 8")
            run_dir = Path(run)
            refuse_demo_folder(run_dir)
            rd = RunDir(run_dir)
            if split == "all":
                splits = list(iter_splits(run_dir))
                if not splits:
                    raise UserError(f"run {run_dir} has no samples to draw; run `pdm sample --run {run_dir} "
                                    "--split 10pct` first")
            else:
                parse_fraction(split, "--split")
                splits = [split]
            overrides = list(set_ or ()) + ([f"viz.n_objects={n}"] if n is not None else [])
            sets = {}
            for s in splits:
                available = rd.sample_sets(s)
                if name is not None and name not in available:
                    check_name(name)
                    raise UserError(f"split {s} of run {run_dir} has no sample set {name!r} (sets: "
                                    f"{', '.join(available) or 'none'}); pick one with --name")
                sets[s] = name if name is not None else rd.newest_sample_set(s)
                if sets[s] is None:
                    raise UserError(f"split {s} of run {run_dir} has no samples to draw; run `pdm sample --run "
                                    f"{run_dir} --split {s}` first")
            files = [rd.data.index_path]
            for s in splits:
                files += [rd.sample_index_path(s, sets[s]), rd.eval_files(s, sets[s]).metrics,
                          rd.eval_files(s).metrics, rd.recon(s).metrics, rd.prior(s).metrics]
            # The drawn sets are inputs too: drawing another set redraws, it is not "another config".
            inputs = {**{rd.rel(f): f for f in files}, "sets": sets}
            key = "visualize" if split == "all" else f"visualize:{split}"
            execute(self, run=run_dir, config_files=config, overrides=overrides, force=force, key=key,
                    params={"splits": splits}, ui=ui, clean=[rd.rel(rd.viz_dir)], inputs=inputs)

        return command

    def run(self, ctx) -> dict[str, Any]:
        from pdmcli.viz.visualize import visualize_run

        sets = ctx.inputs["sets"]
        out = visualize_run(ctx.run.path, ctx.params["splits"], ctx.config.viz, log=ctx.ui.detail, sets=sets)
        ctx.ui.info(f"wrote {len(out['files'])} files under {ctx.run.viz_dir}; open {out['index']}")
        return {"index": out["index"], "n_files": len(out["files"])}


STAGE = VisualizeStage()
