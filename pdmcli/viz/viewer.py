"""The interactive WebGL viewer: clouds and meshes embedded in an HTML page, drawn by three.js in the browser.

The browser side is ``pdmcli/assets/viewer/viewer.js`` (pdm's own code; its header documents the data format)
over three.js 0.149.0's classic build ``three.min.js`` (shipped, pinned, with its licence: see that folder's
README). Both must load as classic ``<script>`` files: Chrome refuses ES-module imports and ``fetch()`` of local
files on ``file://`` pages, so the geometry travels inside the page as a JSON block of base64 arrays, never as a
file next to it.

Two ways to ship the scripts: the report links them (``<script src="viewer/three.min.js">``, the files copied
next to the page by :func:`copy_assets`, so many pages share one copy), while :func:`viewer_page` (``pdm view``)
inlines them for one self-contained file.

Size: a panel keeps at most ``MAX_POINTS`` points (an evenly strided subset beyond that), as float32: a 2048-point
cloud is 24 KiB of floats, 32 KiB of base64.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError
from ..atomic import write_bytes, write_text

#: the shipped browser files, in load order (three.js first: viewer.js reads ``window.THREE``).
ASSETS = ("three.min.js", "viewer.js")
THREE_VERSION = "0.149.0"
#: points per panel kept in the page; beyond it an evenly strided subset (the report stays a few MB at most).
MAX_POINTS = 8192

STYLE = """
.pdm-viewer { margin: 0.6em 0; max-width: 1000px; }
.pdm-viewer-bar { display: flex; flex-wrap: wrap; gap: 0.3em 1em; align-items: center; margin-bottom: 4px;
  font-size: 0.9em; }
.pdm-viewer-bar select { max-width: 100%; }
.pdm-viewer-hint { color: #777; white-space: nowrap; }
.pdm-viewer-stage { position: relative; width: 100%; }
.pdm-viewer-stage canvas { display: block; cursor: grab; outline: none; }
.pdm-viewer-title { position: absolute; top: 4px; text-align: center; font-size: 0.85em; color: #444;
  pointer-events: none; }
.pdm-viewer-fallback { color: #777; font-style: italic; }
"""


@dataclass
class Panel:
    """One view of an item: a cloud ``points`` (N, 3), or a mesh (``points`` = vertices (V, 3) and ``faces``
    (F, 3) integer indices), drawn in ``color`` (RGB 0-255). ``points`` None: an empty panel that says
    ``missing`` (why nothing is drawn)."""

    title: str
    points: np.ndarray | None
    color: tuple[int, int, int] = (31, 94, 180)
    faces: np.ndarray | None = None
    missing: str = "missing"


@dataclass
class ViewerItem:
    """One entry of the viewer's object list: its panels sit side by side and turn together."""

    label: str
    panels: list[Panel] = field(default_factory=list)


@dataclass
class Viewer:
    """A viewer on the page: its items (one shown at a time) and the first viewpoint (degrees; the camera at
    ``(cos el cos az, sin el, cos el sin az)``, y up, as the grid's views)."""

    items: list[ViewerItem]
    azimuth: float = 30.0
    elevation: float = 20.0


def _b64(a: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def thin(points: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """``points`` (N, 3) without non-finite rows, cut to at most ``max_points`` by an even stride (the same
    subset every time: no randomness in a report)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).round().astype(np.int64)]
    return pts


def encode_panel(panel: Panel, max_points: int = MAX_POINTS) -> dict[str, Any]:
    """The JSON form of a panel (see viewer.js): base64 float32 xyz for a cloud, + uint32 faces for a mesh."""
    out: dict[str, Any] = {"title": panel.title, "color": [int(c) for c in panel.color]}
    if panel.points is None:
        out["missing"] = panel.missing
        return out
    if panel.faces is not None:
        verts = np.asarray(panel.points, dtype=np.float32).reshape(-1, 3)
        faces = np.asarray(panel.faces).reshape(-1, 3)
        if not np.isfinite(verts).all() or (faces.size and (faces.min() < 0 or faces.max() >= len(verts))):
            raise ValueError("viewer mesh: non-finite vertices or face indices out of range")
        out["mesh"] = {"positions": _b64(verts, "<f4"), "faces": _b64(faces, "<u4"),
                       "n_vertices": int(len(verts)), "n_faces": int(len(faces))}
        return out
    pts = thin(panel.points, max_points)
    if len(pts) == 0:
        out["missing"] = "no finite points"
        return out
    out["points"] = _b64(pts, "<f4")
    out["n"] = int(len(pts))
    return out


def payload(viewer: Viewer, max_points: int = MAX_POINTS) -> dict[str, Any]:
    """The JSON object one ``.pdm-viewer`` element carries."""
    return {"view": {"azimuth": float(viewer.azimuth), "elevation": float(viewer.elevation)},
            "items": [{"label": it.label, "panels": [encode_panel(p, max_points) for p in it.panels]}
                      for it in viewer.items]}


def _script_json(obj: Any) -> str:
    """JSON safe inside a ``<script>`` element: no ``<``, ``>`` or ``&`` (so no ``</script>``), ASCII only."""
    text = json.dumps(obj, ensure_ascii=True, allow_nan=False, separators=(",", ":"))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def viewer_html(viewer: Viewer, max_points: int = MAX_POINTS) -> str:
    """The viewer's element: a div that viewer.js fills, with its data; ``<noscript>`` says where to look
    when scripts are off (the static pictures of the page)."""
    return ('<div class="pdm-viewer">'
            f'<script type="application/json" class="pdm-viewer-data">{_script_json(payload(viewer, max_points))}'
            "</script><noscript><p class=\"pdm-viewer-fallback\">The interactive view needs JavaScript; the "
            "static pictures show the same objects.</p></noscript></div>")


def asset(name: str) -> bytes:
    """The bytes of a shipped browser file (``ASSETS``), read from the installed package."""
    if name not in ASSETS:
        raise ValueError(f"unknown viewer asset {name!r}; one of {ASSETS}")
    return resources.files("pdmcli.assets").joinpath("viewer", name).read_bytes()


def script_tags(prefix: str = "viewer") -> str:
    """``<script src>`` tags loading the assets from ``prefix/`` relative to the page (see :func:`copy_assets`)."""
    from urllib.parse import quote

    return "".join(f'<script src="{html.escape(quote(f"{prefix}/{n}"))}"></script>' for n in ASSETS)


def inline_scripts() -> str:
    """The assets as inline ``<script>`` elements (a self-contained page)."""
    parts = []
    for name in ASSETS:
        # "</script" would end the element early; "<\/script" means the same inside JS strings and regexes.
        text = asset(name).decode("utf-8").replace("</script", "<\\/script")
        parts.append(f"<script>/* {name} */\n{text}\n</script>")
    return "\n".join(parts)


def copy_assets(folder: str | Path) -> list[Path]:
    """Write the assets into ``folder`` (atomically, created if missing); returns their paths."""

    folder = Path(folder)
    out = []
    for name in ASSETS:
        write_bytes(folder / name, asset(name))
        out.append(folder / name)
    return out


def viewer_page(title: str, viewer: Viewer, *, note: str = "", max_points: int = MAX_POINTS) -> str:
    """A self-contained HTML page holding one viewer (scripts inlined): what ``pdm view`` writes."""
    e = html.escape
    return "\n".join([
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{e(title)}</title>",
        "<style>body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; } h1 { font-size: 1.2em; }"
        f"{STYLE}</style></head><body>", f"<h1>{e(title)}</h1>", f"<p>{e(note)}</p>" if note else "",
        viewer_html(viewer, max_points), inline_scripts(), "</body></html>"]) + "\n"


def write_viewer_page(path: str | Path, title: str, viewer: Viewer, *, note: str = "") -> Path:
    """Write :func:`viewer_page` atomically."""

    path = Path(path)
    write_text(path, viewer_page(title, viewer, note=note))
    return path


# ---------------------------------------------------------------------------------------------- one file
#: what ``pdm view`` reads: the cloud formats of :func:`pdmcli.geometry.pointcloud.read_cloud` and the mesh
#: formats of :func:`pdmcli.data.meshes.load_mesh` (a .ply is a mesh when its header declares faces).
VIEW_SUFFIXES = (".ply", ".npy", ".npz", ".xyz", ".obj", ".glb", ".gltf", ".off", ".stl")


def _ply_face_count(path: Path) -> int:
    """The face count a PLY header declares (0 without a face element); DataError for a file that is not PLY."""

    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise DataError(f"{path}: not a PLY file (no 'ply' magic or no end_header in its first 64 KiB)")
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        tok = line.split()
        if len(tok) == 3 and tok[:2] == ["element", "face"] and tok[2].isascii() and tok[2].isdigit():
            return int(tok[2])
    return 0


#: Beyond this magnitude the page's float32 GPU arithmetic overflows (squared distances, projections).
DISPLAY_LIMIT = 1e12


def _display_frame(points: Any) -> np.ndarray:
    """(N, 3) float32 ``points`` as the page embeds them: as they are, unless some coordinate exceeds
    DISPLAY_LIMIT; then centred on their bounding box and scaled to a largest extent of 1, in float64 first
    (the page looks the same: the viewer frames the object's bounding sphere; a cloud in units of 1e30 would
    otherwise draw nothing)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(pts) or float(np.abs(pts).max()) <= DISPLAY_LIMIT:
        return pts.astype(np.float32)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float((hi - lo).max())
    return ((pts - (lo + hi) / 2.0) / (extent if extent > 0 else 1.0)).astype(np.float32)


def file_viewer(path: str | Path, *, azimuth: float = 30.0, elevation: float = 20.0) -> tuple[Viewer, str]:
    """A one-item viewer of a cloud or mesh file and a one-line description ("2048 points", "V vertices, F
    faces"). DataError (one line) for a missing, unsupported or malformed file."""
    from .splat import BLUE

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIEW_SUFFIXES:
        raise DataError(f"{path}: unsupported extension {suffix!r}; pdm view reads {', '.join(VIEW_SUFFIXES)}")
    if not path.is_file():
        raise DataError(f"{path}: file not found; check the path")
    is_mesh = suffix != ".ply" and suffix not in (".npy", ".npz", ".xyz")
    if suffix == ".ply":
        is_mesh = _ply_face_count(path) > 0
    if is_mesh:
        from ..data.meshes import load_mesh

        mesh = load_mesh(path, str(path))
        verts, faces = _display_frame(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)
        panel = Panel(path.name, verts, (150, 160, 175), faces=faces)
        what = f"{len(verts)} vertices, {len(faces)} faces"
    else:
        from ..geometry.pointcloud import read_cloud

        points = read_cloud(path)
        panel = Panel(path.name, _display_frame(points), BLUE)
        what = f"{len(points)} points" + (f" (the view shows {MAX_POINTS})" if len(points) > MAX_POINTS else "")
    return Viewer([ViewerItem(path.name, [panel])], azimuth=azimuth, elevation=elevation), what
