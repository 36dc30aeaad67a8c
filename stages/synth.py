"""``pdm synth OUT``: write a synthetic dataset in the real ShapeNet-R2N2 or Pix3D on-disk format.

A one-shot :class:`~pdmcli.stage.Command` outside any run directory (like ``pdm reconstruct``): OUT becomes a dataset root that
``pdm preprocess`` reads exactly like a downloaded R2N2 or Pix3D. It is deterministic for a seed, runs
``--workers`` processes and resumes an interrupted run (objects already written are skipped); rerunning
with other parameters into the same OUT is refused. All the work is :func:`pdmcli.data.synth.synthesize`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import get_ui

DEFAULT_CATEGORIES = "chair,table,sofa,airplane,car"


class SynthCommand:
    """The one-shot ``pdm synth`` (a :class:`pdmcli.stage.Command`: no ``run``, no config hash)."""

    name = "synth"
    help = "Generate a synthetic dataset in the ShapeNet-R2N2 or Pix3D layout (no download needed)."
    example = "pdm synth data/synth-r2n2 --format r2n2 --categories chair,airplane,car --per-category 50 --seed 0"
    reads: tuple[str, ...] = ()
    writes = ("OUT/ShapeNetRendering/, OUT/ShapeNetCore.v1/, OUT/ShapeNetCore.v2.PC15k/, OUT/splits/ (r2n2)",
              "OUT/ShapeNetCore.R2N2/, OUT/ShapeNetCore.v2.PC15k/ (r2n2 --layout reference)",
              "OUT/pix3d.json, OUT/img/, OUT/mask/, OUT/model/ (pix3d)")

    @property
    def cli(self):
        def command(ctx: typer.Context,
                    out: Annotated[Path, typer.Argument(help="Dataset root to write (created if missing).")],
                    fmt: Annotated[str, typer.Option("--format", "-f", help="r2n2 or pix3d.")] = "r2n2",
                    categories: Annotated[str, typer.Option(
                        "--categories", help="Comma-separated: chair, table, sofa, airplane, car.")] = DEFAULT_CATEGORIES,
                    per_category: Annotated[int, typer.Option(
                        "--per-category", "-n", help="R2N2 objects or Pix3D photos per category.")] = 20,
                    seed: Annotated[int, typer.Option("--seed", help="Random seed (same seed, same bytes).")] = 0,
                    views: Annotated[int, typer.Option("--views", help="R2N2 renders per object (1-24).")] = 24,
                    workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes.")] = 1,
                    test_per_category: Annotated[Optional[int], typer.Option(
                        "--test-per-category", help="R2N2: this many test objects per category (default: the "
                                                    "80/20 rule's 20 %).")] = None,
                    layout: Annotated[str, typer.Option(
                        "--layout", help="R2N2: pdm (all under OUT, a sorted split) or reference (the real "
                                         "downloads' layout and quirks: OUT/ShapeNetCore.R2N2/ with "
                                         "R2N2_split.json and pc_dict_v2.json, OUT/ShapeNetCore.v2.PC15k/ "
                                         "beside it).")] = "pdm") -> None:
            ui = get_ui(ctx)
            from pdmcli.stage import check_count

            check_count("--per-category", per_category, example="--per-category 20")
            check_count("--views", views, example="--views 24")
            check_count("--workers", workers, example="--workers 2")
            if test_per_category is not None:
                check_count("--test-per-category", test_per_category, example="--test-per-category 20")
            self._synthesize({"out": str(out), "format": fmt, "categories": categories.split(","),
                              "per_category": per_category, "seed": seed, "views": views, "workers": workers,
                              "test_per_category": test_per_category, "layout": layout}, ui)

        return command

    @staticmethod
    def _synthesize(params: dict[str, Any], ui) -> dict[str, Any]:
        from pdmcli.data.synth import synthesize

        unit = "objects" if params["format"] == "r2n2" else "models"
        with ui.progress(f"synth {params['format']} ({unit})", None) as bar:
            def progress(done: int, total: int) -> None:
                bar.set_completed(done)

            report = synthesize(params["out"], fmt=params["format"], categories=params["categories"],
                                per_category=int(params["per_category"]), seed=int(params["seed"]),
                                views=int(params.get("views", 24)), workers=int(params.get("workers", 1)),
                                progress=progress, test_per_category=params.get("test_per_category"),
                                layout=params.get("layout", "pdm"))
        ui.info(f"{report.fmt}: {report.objects} {'objects' if report.fmt == 'r2n2' else 'photos'} in "
                f"{report.out_dir} ({report.written} {unit} written, {report.skipped} already there, "
                f"{report.seconds:.1f} s); index {report.index}")
        return {"out": str(report.out_dir), "objects": report.objects, "written": report.written,
                "skipped": report.skipped, "index": str(report.index)}


STAGE = SynthCommand()
