"""``pdm view FILE``: one point cloud or mesh in the report's interactive WebGL viewer, in the browser.

A one-shot :class:`~pdmcli.stage.Command` (no run directory): it reads FILE (a ``.ply`` / ``.npy`` / ``.npz`` /
``.xyz`` cloud, or a ``.ply`` / ``.obj`` / ``.glb`` / ``.gltf`` / ``.off`` / ``.stl`` mesh; a ``.ply`` with faces is
a mesh), writes one self-contained HTML page (three.js and the viewer inlined, the geometry embedded: it opens
offline, from a ``file://`` URL, and can be mailed as one file) and opens it with :mod:`webbrowser` unless
``--no-open``. All the work is :func:`pdmcli.viz.viewer.file_viewer` and :func:`pdmcli.viz.viewer.write_viewer_page`.
A missing, unsupported or malformed FILE, an unwritable ``--out`` or one not ending in ``.html``, is one line,
exit 2, nothing written. A cloud with coordinates beyond 1e12 is shown centred and scaled to unit size (it
looks the same; no coordinate overflows the GPU's float32).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from pdmcli.stage import get_ui


class ViewCommand:
    """The one-shot ``pdm view`` (a :class:`pdmcli.stage.Command`: no ``run``, no config hash)."""

    name = "view"
    help = "Open a point cloud or mesh file in the interactive WebGL viewer (a standalone HTML page)."
    example = "pdm view chair.ply --out chair.html --no-open"
    reads = ("FILE (.ply/.npy/.npz/.xyz cloud, .ply/.obj/.glb/.gltf/.off/.stl mesh)",)
    writes = ("OUT (default: FILE.html beside FILE)",)

    @property
    def cli(self):
        def command(ctx: typer.Context,
                    file: Annotated[Path, typer.Argument(help="Point cloud or mesh file.")],
                    out: Annotated[Optional[Path], typer.Option(
                        "--out", "-o", help="HTML page to write (default: FILE.html beside FILE).")] = None,
                    no_open: Annotated[bool, typer.Option(
                        "--no-open", help="Write the page but do not open a browser.")] = False) -> None:
            import webbrowser

            from pdmcli.rundir import check_output
            from pdmcli.errors import UserError
            from pdmcli.viz.viewer import file_viewer, write_viewer_page

            ui = get_ui(ctx)
            out = Path(out) if out is not None else file.with_name(file.name + ".html")
            if out.suffix.lower() not in (".html", ".htm") and not out.is_dir():   # a folder: check_writable
                raise UserError(f"--out {out}: pdm view writes an HTML page; pass a name ending in .html, e.g. "
                                f"--out {out.with_suffix('.html')}")
            check_output(out, "--out", [(file, "FILE")])
            viewer, what = file_viewer(file)  # every input check before the first write
            page = write_viewer_page(out, f"pdm view {file.name}", viewer, note=f"{file}: {what}")
            ui.info(f"wrote {page} ({what})")
            if not no_open:
                # webbrowser.open returns False when it finds no browser (a headless machine): say so, do not fail.
                if not webbrowser.open(page.resolve().as_uri()):
                    ui.info(f"no browser found; open {page.resolve().as_uri()} yourself")

        return command


STAGE = ViewCommand()
