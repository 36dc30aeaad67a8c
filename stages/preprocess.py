"""``pdm preprocess --run RUN --dataset r2n2|pix3d|meshes --root DIR``: cache a dataset as ``RUN/data/``.

Thin wrapper around :func:`pdmcli.data.preprocess.preprocess`: the command-line options become ``data.*``
overrides of the run's config (so they enter the stage's hash and later stages see them), the runner handles
skip / resume / refuse / ``--force``, and the library does the work (parallel, deterministic, resumable: an
interrupted preprocess keeps its finished samples and continues).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import ConfigOption, ForceOption, RunOption, SetOption, get_ui


class PreprocessStage:
    name = "preprocess"
    help = "Cache a dataset (R2N2, Pix3D or a folder of meshes) as normalised samples in RUN/data/."
    example = "pdm preprocess --run runs/chair --dataset r2n2 --root data/ShapeNet --categories chair"
    config_sections = ("data",)
    hash_exclude = ("data.workers", "data.on_error")  # how, not what: changing them still resumes
    reads = ("data.root (the dataset folder)",)
    writes = ("data/index.json", "data/objects/", "data/datacard.json", "data/datacard.md")

    @property
    def cli(self):
        def command(ctx: typer.Context, run: RunOption,
                    dataset: Annotated[Optional[str], typer.Option(
                        "--dataset", "-d", help="Layout of --root: r2n2, pix3d or meshes.")] = None,
                    root: Annotated[Optional[Path], typer.Option(
                        "--root", help="The dataset folder (e.g. the one holding ShapeNetRendering/).")] = None,
                    categories: Annotated[Optional[str], typer.Option(
                        "--categories", help="Comma-separated categories (default: all found).")] = None,
                    workers: Annotated[Optional[int], typer.Option(
                        "--workers", "-j", help="Worker processes.")] = None,
                    config: ConfigOption = None, set_: SetOption = None, force: ForceOption = False) -> None:
            from pdmcli.rundir import RunDir
            from pdmcli.runner import execute
            from pdmcli.stage import check_count

            check_count("--workers", workers, example="--workers 2")
            overrides = list(set_ or ())
            if dataset is not None:
                overrides.append(f"data.dataset={dataset}")
            if root is not None:
                overrides.append(f"data.root={Path(root).expanduser().resolve()}")
            if categories is not None:
                names = [c.strip() for c in categories.split(",") if c.strip()]
                overrides.append("data.categories=[" + ",".join(names) + "]")
            if workers is not None:
                overrides.append(f"data.workers={int(workers)}")
            execute(self, run=run, config_files=config, overrides=overrides, force=force, ui=get_ui(ctx),
                    clean=[RunDir(run).rel(RunDir(run).data.path)])

        return command

    def run(self, ctx) -> dict[str, Any]:
        from pdmcli.data.preprocess import preprocess
        from pdmcli.errors import ConfigError

        cfg = ctx.config.data
        if not cfg.root:
            raise ConfigError("data.root is not set; pass --root DIR (the dataset folder)")
        ui = ctx.ui
        bars: dict[str, Any] = {}
        with ui.progress("preprocess: ground truth", None) as geo_bar, \
                ui.progress("preprocess: samples", None) as sample_bar:
            bars["geometry"], bars["samples"] = geo_bar, sample_bar

            def progress(phase: str, done: int, total: int) -> None:
                bars[phase].set_completed(done)

            report = preprocess(cfg.dataset, cfg.root, ctx.run.data.path, cfg=cfg, progress=progress)
        for line in report.warnings:
            ui.warn(line)
        per_cat = ", ".join(f"{c} {n['train']}/{n['test']}" for c, n in report.counts.items())
        ui.info(f"{cfg.dataset}: {report.total} samples (train/test: {per_cat}); {report.written} written, "
                f"{report.reused} kept from an earlier run, {len(report.skipped)} skipped "
                f"(see {ctx.run.data.datacard_md})")
        return {"samples": report.total, "counts": report.counts, "written": report.written,
                "reused": report.reused, "skipped": len(report.skipped),
                "index": str(ctx.run.data.index_path)}


STAGE = PreprocessStage()
