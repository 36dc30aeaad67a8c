"""``pdm export --run RUN [--split S] --out DIR``: a run's trained split as a model folder.

A one-shot :class:`~pdmcli.stage.Command`: the split's reconstruction model and prior (``RUN/<split>/recon``,
``RUN/<split>/prior``; ``RUN`` may be a ``pdm demo --out`` folder; without ``--split`` the largest trained
fraction), the run's sampler settings and its data's photo normalisation, written as ``DIR/model.safetensors``,
``DIR/prior.safetensors`` and ``DIR/config.json`` (:mod:`pdmcli.inference.model_folder`). The folder is what
``pdm reconstruct IMAGE --checkpoint DIR`` and ``Reconstructor.from_pretrained(DIR)`` load, to the same clouds
as the run gives for the same photo and seed. ``--out`` is refused (one line, nothing written) inside the run,
or when it is a file or a non-empty folder that is not a model folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from pdmcli.stage import get_ui


class ExportCommand:
    """The one-shot ``pdm export`` (a :class:`pdmcli.stage.Command`: no ``run`` of its own, no config hash)."""

    name = "export"
    help = "Write a run's trained split as a model folder (safetensors + config.json) for from_pretrained."
    example = ("pdm export --run runs/demo --split 100pct --out models/demo-100pct\n\n"
               "pdm reconstruct photo.jpg --checkpoint models/demo-100pct")
    reads = ("RUN/<split>/recon/, RUN/<split>/prior/, RUN/config.yaml, RUN/data/datacard.json",)
    writes = ("DIR/model.safetensors, DIR/prior.safetensors, DIR/config.json",)

    @property
    def cli(self):
        stage = self

        def export(ctx: typer.Context,
                   run: Annotated[Path, typer.Option("--run", "-r", help="Run directory, or the folder of pdm "
                                                                          "demo --out.")],
                   out: Annotated[Path, typer.Option("--out", "-o", help="The model folder to write.")],
                   split: Annotated[Optional[str], typer.Option(
                       "--split", help="Which trained split (default: the largest trained fraction).")] = None
                   ) -> None:
            ui = get_ui(ctx)
            folder = stage.export(run, out, split=split, ui=ui)
            files = sorted(p.name for p in folder.iterdir() if p.suffix in (".safetensors", ".json"))
            ui.line(f"exported {folder} ({', '.join(files)})")

        return export

    def export(self, run: Path, out: Path, *, split: str | None = None, ui=None) -> Path:
        """The work of ``pdm export`` (module docstring); returns the folder."""
        from pdmcli.atomic import check_writable
        from pdmcli.console import UI
        from pdmcli.errors import UserError
        from pdmcli.inference.model_folder import CONFIG, is_model_folder
        from pdmcli.inference.reconstructor import Reconstructor, locate_run
        from pdmcli.rundir import RunDir

        ui = ui or UI()
        out = Path(out)
        inner, _, _ = locate_run(run, split)
        if out.resolve() == inner.resolve() or inner.resolve() in out.resolve().parents:
            raise UserError(f"--out {out} is inside the run {inner}; export the model folder elsewhere, e.g. "
                            f"--out models/{inner.name}")
        if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not is_model_folder(out))):
            raise UserError(f"--out {out} is a file or a folder holding other files; pass a new folder (or an "
                            "earlier export, which is replaced)")
        check_writable(out / CONFIG, "--out")
        rec = Reconstructor.from_run(run, split, warn=ui.warn)
        for note in rec.notes:
            ui.line(note)
        entry = RunDir(inner).stage_entry("preprocess") or {}
        return rec.save_pretrained(out, preprocess_hash=entry.get("hash"))


STAGE = ExportCommand()
