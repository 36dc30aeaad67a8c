"""``pdm visualize``: comparison grids, turntable GIFs, training curves, CD histograms and ``RUN/viz/index.html``.

It only reads what other stages wrote, so it redraws by itself when those inputs change (sample indexes,
eval metrics, training metrics); a change of the ``viz`` config is refused like any stage's unless
``--force``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import ConfigOption, ForceOption, RunOption, SetOption, get_ui


class VisualizeStage:
    name = "visualize"
    help = "Draw a run: input | reconstruction | ground truth grids, turntables, curves, an HTML report."
    example = "pdm visualize --run runs/demo --split 10pct --n 8"
    config_sections = ("viz",)
    reads = ("data/", "<split>/samples/", "<split>/eval/", "<split>/recon/metrics.jsonl", "prior/metrics.jsonl")
    writes = ("viz/",)

    @property
    def cli(self):
        def command(ctx: typer.Context, run: RunOption,
                    split: Annotated[str, typer.Option(
                        "--split", help="Training fraction (10pct, ...) or 'all' (every split with samples).")] = "all",
                    n: Annotated[Optional[int], typer.Option("--n", help="Objects in the grid (viz.n_objects).")] = None,
                    config: ConfigOption = None, set_: SetOption = None, force: ForceOption = False) -> None:
            from pdmcli.errors import UserError
            from pdmcli.eval.evaluate import iter_splits, split_fraction
            from pdmcli.eval.fingerprint import INPUTS, files_fingerprint, only_inputs_changed
            from pdmcli.runner import execute

            ui = get_ui(ctx)
            run_dir = Path(run)
            if split == "all":
                splits = list(iter_splits(run_dir))
                if not splits:
                    raise UserError(f"run {run_dir} has no samples to draw; run `pdm sample --run {run_dir} "
                                    "--split 10pct` first")
            else:
                split_fraction(split)
                splits = [split]
            overrides = list(set_ or ()) + ([f"viz.n_objects={n}"] if n is not None else [])
            inputs = [run_dir / "data" / "index.json", run_dir / "prior" / "metrics.jsonl"]
            for s in splits:
                inputs += [run_dir / s / "samples" / "index.json", run_dir / s / "eval" / "metrics.json",
                           run_dir / s / "recon" / "metrics.jsonl"]
            params = {"splits": splits, INPUTS: files_fingerprint(inputs)}
            key = "visualize" if split == "all" else f"visualize:{split}"
            redo = force or only_inputs_changed(run_dir, key, params, config or (), overrides, self.config_sections)
            execute(self, run=run_dir, config_files=config, overrides=overrides, force=redo, key=key,
                    params=params, ui=ui, clean=["viz"] if force else [])

        return command

    def run(self, ctx) -> dict[str, Any]:
        from pdmcli.viz.visualize import visualize_run

        out = visualize_run(ctx.run.path, ctx.params["splits"], ctx.config.viz, log=ctx.ui.detail)
        ctx.ui.info(f"wrote {len(out['files'])} files under {ctx.path('viz')}; open {out['index']}")
        return {"index": out["index"], "n_files": len(out["files"])}


STAGE = VisualizeStage()
