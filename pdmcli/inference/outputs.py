"""The files of one reconstructed photo (what ``pdm reconstruct`` writes, one photo or many): the cloud
``OUT.ply``, its preview ``OUT.preview.png`` (:mod:`pdmcli.viz.preview`), the automatic mask
``OUT.automask.png`` when the photo was segmented, and with a meshing method the mesh ``OUT.mesh<suffix>``; each
written atomically. ``ui``: the console the lines about them go to. The preview, the segmentation and the mesher
are imported where used: they pull in matplotlib, OpenCV and the optional open3d."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..atomic import check_not_input, check_writable, same_file, write_bytes
from ..console import UI
from ..errors import DataError, UserError, Worded, clip, option, shown
from ..geometry.meshing import DEFAULT_METHOD, MESH_SUFFIXES, METHODS, check_mesher
from ..geometry.pointcloud import write_ply
from ..rundir import check_not_run_file
from ..viz.preview import write_preview

#: The one output format of a point cloud (``--out``); meshes: ``--mesh --mesh-format``.
CLOUD_SUFFIX = ".ply"
#: Ending of the automatic mask saved beside a cloud whose photo was segmented (batch mode never reads it back).
AUTOMASK_SUFFIX = ".automask.png"


def cloud_path(ply: Path, given: bool) -> Path:
    """``--out``'s cloud path, refused (one line) unless it ends in ``.ply``: a point cloud is written as PLY,
    and a name that promises another format (``chair.obj``) would hold a PLY."""
    if ply.suffix.lower() == CLOUD_SUFFIX or ply.is_dir():   # a folder: check_writable names that
        return ply
    if not given:
        return ply.with_suffix(CLOUD_SUFFIX)
    hint = (f"; for an {ply.suffix.lstrip('.').upper()} mesh add {option('mesh')} {option('mesh_format')} "
            f"{ply.suffix.lower().lstrip('.')}"
            if ply.suffix.lower() in (".obj", ".glb") else "")
    given_suffix = ply.suffix or "no extension"
    raise UserError(f"{option('out')} {ply}: a point cloud is written as .ply, not {given_suffix}; pass "
                    f"{option('out')} {ply.with_suffix(CLOUD_SUFFIX)}{hint}")


def mesh_options(mesh: bool, method: str | None, fmt: str | None) -> tuple[str | None, str | None]:
    """``(method, ".suffix")`` for ``--mesh [--mesh-method M] [--mesh-format F]``, ``(None, None)`` without
    ``--mesh``; UserError for an unknown method or format, for either option without ``--mesh``, or when
    open3d (the mesher) is missing: all before any work."""

    if not mesh:
        for flag, value in ((option("mesh_method"), method), (option("mesh_format"), fmt)):
            if value is not None:
                raise UserError(f"{flag} {clip(value)} needs {option('mesh')}; e.g. {option('mesh')} {flag} "
                                f"{clip(value)}")
        return None, None
    method = method if method is not None else DEFAULT_METHOD
    if method not in METHODS:
        raise UserError(f"{option('mesh_method')} {shown(method)} is not one of {', '.join(METHODS)}; e.g. "
                        f"{option('mesh_method')} {DEFAULT_METHOD}")
    fmt = (fmt if fmt is not None else "ply").lower().lstrip(".")
    formats = [s.lstrip(".") for s in MESH_SUFFIXES]
    if fmt not in formats:
        raise UserError(f"{option('mesh_format')} {shown(fmt)} is not one of {', '.join(formats)}; e.g. "
                        f"{option('mesh_format')} glb")
    check_mesher()                   # open3d missing or broken: refused before any work
    return method, "." + fmt


def automask_path(ply: Path) -> Path:
    """``<stem>.automask.png`` beside the cloud ``ply`` (batch mode never reads it as a photo or a mask)."""
    return ply.with_suffix(AUTOMASK_SUFFIX)


def mesh_path(ply: Path, suffix: str) -> Path:
    """``<stem>.mesh<suffix>`` beside the cloud ``ply`` (``suffix``: ``".ply"``, ``".obj"`` or ``".glb"``)."""
    return ply.with_suffix(".mesh" + suffix)


def output_paths(ply: Path, *, automask: bool = False, mesh_suffix: str | None = None
                 ) -> list[tuple[Path, str]]:
    """Every file :func:`write_outputs` may write for the cloud ``ply``, with the option that named it
    (checked writable before any work): the cloud, its preview, with ``automask`` the automatic mask
    ``<stem>.automask.png``, with ``mesh_suffix`` (``".ply"``, ...) the mesh ``<stem>.mesh<suffix>``."""
    paths = [(ply, option("out")), (ply.with_suffix(".preview.png"), f"{option('out')} (its preview)")]
    if automask:
        paths.append((automask_path(ply), f"{option('out')} (its automatic mask)"))
    if mesh_suffix is not None:
        paths.append((mesh_path(ply, mesh_suffix), f"{option('out')} (its mesh)"))
    return paths

def write_outputs(res: Any, ply: Path, *, mesh_method: str | None = None, mesh_suffix: str | None = ".ply",
                  ui: Any = None, name: str | None = None, inputs: list[Path] = ()) -> dict[str, Any]:
    """The per-image "write outputs" step of both modes, each file atomically: the cloud ``ply``, its
    preview beside it; when the mask was segmented automatically (``res.framed.segmentation``) the mask
    as ``<stem>.automask.png``, one line saying so and, for a doubtful mask, one warning line naming
    ``--bbox`` / ``--mask``; with ``mesh_method`` the mesh ``<stem>.mesh<mesh_suffix>``. A cloud that
    cannot be meshed (a one-line DataError from the mesher) leaves the other files written and its reason
    is returned as ``mesh_error`` (the caller reports it: a warning line, or batch mode's failure line).
    An earlier ``<stem>.automask.png`` this run does not rewrite (and is not one of ``inputs``) is named in
    one line as stale. name: batch mode's image name (prefixes the lines; the override hint names the
    ``<stem>_mask.png`` batch mode reads). Returns ``{"ply", "preview", "automask", "mesh", "mesh_error",
    "replaced"}`` (None where not written or no error; ``replaced``: the files that existed before)."""

    ui = ui or UI()
    prefix = f"{name}: " if name else ""
    preview = ply.with_suffix(".preview.png")
    seg = getattr(res.framed, "segmentation", None)
    automask = automask_path(ply)
    planned = [ply, preview] + ([automask] if seg is not None else [])
    replaced = [p for p in planned if p.is_file()]
    write_ply(ply, res.points)
    write_preview(preview, res.crop_rgb, res.points.numpy())
    written: dict[str, Any] = {"ply": ply, "preview": preview, "automask": None, "mesh": None,
                               "mesh_error": None, "replaced": replaced}
    if seg is not None:
        from ..imaging.segmentation import mask_png_bytes

        written["automask"] = automask
        write_bytes(automask, mask_png_bytes(seg.mask))
        how = (f"rename it to {Path(name).stem}_mask.png beside the photo" if name
               else f"edit it and pass {option('mask')}")
        ui.line(f"{prefix}{seg.describe()}; mask saved to {automask} ({how} to override)")
        doubt = seg.doubt()
        if doubt:
            fix = (f"reconstruct it alone with {option('bbox')} X0,Y0,X1,Y1 around the object or {option('mask')} "
                   f"FILE, or put {Path(name).stem}_mask.png beside it" if name
                   else f"pass {option('bbox')} X0,Y0,X1,Y1 around the object or {option('mask')} FILE")
            ui.warn_line(f"{prefix}the automatic mask looks wrong ({doubt}): check {automask}; {fix}")
    elif automask.is_file() and not any(same_file(automask, p) for p in inputs):
        ui.line(f"{prefix}{automask} is from an earlier run and was not used (this photo's mask came from "
                f"its {option('mask')}, mask file or alpha); delete it if it is stale")
    if mesh_method is not None:
        from ..geometry.meshing import mesh_from_cloud, write_mesh

        try:
            result = mesh_from_cloud(res.points.numpy(), mesh_method)
        except DataError as err:
            written["mesh_error"] = Worded(err)
        else:
            written["mesh"] = mesh_path(ply, mesh_suffix)
            if written["mesh"].is_file():
                replaced.append(written["mesh"])
            write_mesh(written["mesh"], result)
    return written


def plan_outputs(image: Path, out: Path | None, *, mask: Path | None, camera: Path | None, segment: bool,
                 mesh_suffix: str | None) -> Path:
    """The cloud path of one photo (``--out``, else ``<image stem>.ply`` beside it), every file it may write
    checked before any work (:func:`output_paths`): writable, not one of the inputs (the photo, ``--mask``,
    ``--camera``), not a run's file. The automatic mask's path is checked whenever segmentation may happen (no
    ``mask``): whether it will is known only once the photo is read. UserError (one line) for a refusal."""
    ply = cloud_path(Path(out) if out is not None else Path(image).with_suffix(CLOUD_SUFFIX), out is not None)
    outputs = output_paths(ply, automask=segment and mask is None, mesh_suffix=mesh_suffix)
    check_not_input(outputs, [(image, "IMAGE"), (mask, option("mask")), (camera, option("camera"))])
    check_not_run_file(outputs)
    for path, named in outputs:
        check_writable(path, named)
    return ply


def write_reconstruction(res: Any, ply: Path, *, mesh_method: str | None, mesh_suffix: str | None,
                         inputs: list[Path], ui: Any) -> dict[str, Any]:
    """The files of one photo's Reconstruction ``res`` (:func:`write_outputs`; nothing is sampled here), the
    replaced files and a failed mesh said in one line each. Returns :func:`write_outputs`' paths with ``nfe``,
    ``seconds`` and ``dws``."""
    written = write_outputs(res, ply, mesh_method=mesh_method, mesh_suffix=mesh_suffix, ui=ui, inputs=inputs)
    if written["replaced"]:
        ui.line(f"replaced the earlier {', '.join(str(p) for p in written['replaced'])}")
    if written["mesh_error"]:
        ui.warn_line(f"no mesh for {ply} (the cloud and its preview are written): {written['mesh_error']}")
    return {**written, "nfe": res.nfe, "seconds": res.seconds, "dws": res.dws}
