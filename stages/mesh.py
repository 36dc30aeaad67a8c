"""``pdm mesh CLOUD --out MESH``: a point cloud in, a triangle mesh (``.ply``, ``.obj`` or ``.glb``) out.

A one-shot :class:`~pdmcli.stage.Command` (no run directory): it reads CLOUD (``.ply`` / ``.npy`` / ``.npz`` /
``.xyz``, :func:`pdmcli.geometry.pointcloud.read_cloud`), reduces a cloud larger than ``--points`` to that many
points by farthest point sampling (the defaults are tuned for 512-4096 points), meshes it with
:func:`pdmcli.geometry.meshing.mesh_from_cloud` (``--method poisson``, ``ball-pivoting`` or ``alpha``) and writes
the mesh atomically (:func:`pdmcli.geometry.meshing.write_mesh`). Every check (output suffix and folder, the
cloud, its degeneracy) runs before the first write; each failure is one UserError line, exit 2, nothing
written. docs/meshing.md lists the defaults and what they cost.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.errors import UserError
from pdmcli.stage import get_ui

DEFAULT_POINTS = 4096
#: pdmcli.geometry.meshing.DEFAULT_METHOD, spelt out so that the CLI starts without numpy (tests check they agree).
DEFAULT_METHOD = "alpha"


class MeshCommand:
    """The one-shot ``pdm mesh`` (a :class:`pdmcli.stage.Command`: no ``run``, no config hash)."""

    name = "mesh"
    help = ("Mesh a point cloud (.ply/.npy/.npz/.xyz) into a .ply/.obj/.glb surface. Methods: alpha (the default: "
            "alpha shape at 2 point spacings, keeps thin parts such as chair legs; --alpha watertight for a closed "
            "shape), ball-pivoting (only the cloud's points as vertices, holes where it is sparse), poisson (a "
            "smooth closed surface; melts thin parts of hazy clouds). All defaults scale with the point spacing.")
    example = ("pdm mesh chair.ply --out chair.mesh.glb\n\n"
               "pdm mesh scan.ply --out scan.obj --method poisson   (a smooth, closed, evenly sampled surface)")
    reads = ("CLOUD (.ply, .npy, .npz, .xyz)",)
    writes = ("MESH (.ply, .obj, .glb)",)

    @property
    def cli(self):
        stage = self

        def mesh(ctx: typer.Context,
                 cloud: Annotated[Path, typer.Argument(help="Point cloud: .ply, .npy, .npz or .xyz.")],
                 out: Annotated[Optional[Path], typer.Option(
                     "--out", "-o", help="Output mesh .ply, .obj or .glb (default: <cloud stem>.mesh.ply).")] = None,
                 method: Annotated[str, typer.Option(
                     "--method", "-m", help="alpha (default), ball-pivoting or poisson.")] = DEFAULT_METHOD,
                 points: Annotated[int, typer.Option(
                     "--points", "-n", help="Mesh at most this many points (farthest point sampling); 0 = all.")
                 ] = DEFAULT_POINTS,
                 depth: Annotated[Optional[int], typer.Option(
                     "--depth", help="Poisson octree depth (default: from the point spacing, 5-9).")] = None,
                 trim: Annotated[Optional[float], typer.Option(
                     "--trim", help="Poisson: drop vertices farther than this many point spacings from the cloud "
                     "(default 6; 0 = off).")] = None,
                 density_quantile: Annotated[float, typer.Option(
                     "--density-quantile", help="Poisson: also drop the vertices below this density quantile "
                     "(e.g. 0.02; opens closed surfaces).")] = 0.0,
                 radius: Annotated[Optional[str], typer.Option(
                     "--radius", help="Ball pivoting: ball radii, comma-separated (default 1.5,3,6 spacings).")
                 ] = None,
                 alpha: Annotated[Optional[str], typer.Option(
                     "--alpha", help="Alpha shape: alpha in the cloud's units (default: 2 point spacings), or "
                     "'watertight': the smallest closed one from 3 spacings.")] = None) -> None:
            ui = get_ui(ctx)
            res = stage.mesh(cloud, out=out, method=method, points=points, depth=depth, trim=trim,
                             density_quantile=density_quantile, radius=radius, alpha=alpha)
            r = res["result"]
            ui.info(f"[green]meshed[/green] {cloud} ({r.n_points} points, {r.method}) -> {res['out']}: "
                    f"{len(r.vertices)} vertices, {len(r.faces)} faces, "
                    f"{'watertight' if r.watertight else 'not watertight'}, {r.seconds:.1f} s")

        return mesh

    def mesh(self, cloud: Path, *, out: Path | None = None, method: str = "poisson", points: int = DEFAULT_POINTS,
             depth: int | None = None, trim: float | None = None, density_quantile: float = 0.0,
             radius: str | None = None, alpha: float | str | None = None) -> dict[str, Any]:
        """The work of ``pdm mesh`` (see the module docstring); returns {"out": path, "result": MeshResult}."""
        import numpy as np

        from pdmcli.rundir import check_output
        from pdmcli.geometry.meshing import MESH_SUFFIXES, METHODS, TRIM_SPACINGS, mesh_from_cloud, write_mesh
        from pdmcli.geometry.pointcloud import read_cloud

        # Options first (cheap, no file touched), then the output path, then the cloud.
        if method not in METHODS:
            raise UserError(f"--method {method!r} is not one of {', '.join(METHODS)}; e.g. --method poisson")
        if points < 0:
            raise UserError(f"--points {points} must be >= 0 (0 meshes every point), e.g. --points 4096")
        if depth is not None and not 1 <= depth <= 12:
            raise UserError(f"--depth {depth} must be in 1..12, e.g. --depth 7")
        if trim is not None and trim < 0:
            raise UserError(f"--trim {trim:g} must be >= 0 (0 keeps every Poisson vertex), e.g. --trim 6")
        if not 0.0 <= density_quantile < 1.0:
            raise UserError(f"--density-quantile {density_quantile:g} must be in [0, 1), e.g. --density-quantile 0.02")
        alpha = _alpha_value(alpha)
        radii = None
        if radius is not None:
            try:
                radii = [float(v) for v in radius.split(",")]
            except ValueError:
                radii = []
            if not radii or not all(r > 0 and np.isfinite(r) for r in radii):
                raise UserError(f"--radius {radius!r} must be positive numbers, comma-separated, e.g. --radius "
                                "0.02,0.04")
        dest = Path(out) if out is not None else Path(cloud).with_suffix(".mesh.ply")
        if dest.suffix.lower() not in MESH_SUFFIXES:
            raise UserError(f"--out {dest}: unsupported extension {dest.suffix!r}; use one of "
                            f"{', '.join(MESH_SUFFIXES)}")
        check_output(dest, "--out", [(cloud, "CLOUD")])
        pts = read_cloud(cloud)
        if points and len(pts) > points:
            import torch

            from pdmcli.ops.fps import farthest_point_sample

            idx = farthest_point_sample(torch.from_numpy(np.asarray(pts, dtype=np.float32))[None], int(points))[0]
            pts = pts[idx.numpy()]
        result = mesh_from_cloud(pts, method, depth=depth, trim=TRIM_SPACINGS if trim is None else trim,
                                 density_quantile=density_quantile, radii=radii, alpha=alpha)
        write_mesh(dest, result)
        return {"out": dest, "result": result}


def _alpha_value(text: float | str | None) -> float | str | None:
    """``--alpha``: None, ``watertight``, or a positive finite number; UserError (one line) otherwise."""
    import math

    from pdmcli.errors import clip
    from pdmcli.geometry.meshing import WATERTIGHT

    if text is None or text == WATERTIGHT:
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"--alpha {clip(text)} must be a positive number (in the cloud's units) or {WATERTIGHT}, "
                        "e.g. --alpha 0.05")
    return value


STAGE = MeshCommand()
