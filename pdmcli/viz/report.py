"""``RUN/viz/index.html``: one page linking every picture, with the eval tables and, per section that has one, an
interactive WebGL view of the reconstructions next to their ground truth (:mod:`pdmcli.viz.viewer`).

All text that reaches the page (titles, captions, uids, categories, paths) goes through ``html.escape``;
links are relative to the page and percent-encoded, so the folder can be moved or served as is. The viewer's
scripts are copied into ``viewer/`` next to the page (``VIEWER_DIR``) and its clouds are embedded in the page,
so it works offline and from a ``file://`` URL; the static pictures stay on the page as the fallback (no
WebGL, scripts off).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence
from urllib.parse import quote

from ..atomic import write_text

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em; color: #222; max-width: 1400px; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
tr.mean td { font-weight: bold; } tr.baseline td { color: #777; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; }
figcaption { font-size: 0.85em; color: #555; }
img { max-width: 100%; border: 1px solid #eee; }
"""


@dataclass
class Figure:
    """An image on the page: ``path`` relative to the page's folder, a caption."""

    path: str
    caption: str = ""


@dataclass
class Section:
    """A titled block: optional metrics (a metrics.json dict, rendered as a table), optional sample sets
    ({set name: metrics.json}, rendered side by side, one row per set), then figures."""

    title: str
    figures: list[Figure] = field(default_factory=list)
    metrics: Mapping[str, Any] | None = None
    note: str = ""
    sets: Mapping[str, Mapping[str, Any]] | None = None
    viewer: Any = None  # a pdmcli.viz.viewer.Viewer: the section's interactive view, above its figures


def _num(v: Any, digits: int) -> str:
    return f"{v:.{digits}f}" if isinstance(v, (int, float)) and math.isfinite(v) else "–"


def metrics_table_html(metrics: Mapping[str, Any]) -> str:
    """Per-category table of a split's metrics.json (CD↓, F1↑, and those of the mean-shape baseline and of
    chance, when present)."""
    e = html.escape
    from ..eval.tables import fmt_pct, fmt_ratio

    base = metrics.get("baseline") or {}
    chance = metrics.get("chance") or {}
    inst = metrics.get("instance") or {}
    head = (["category", "scored", "failed", "CD↓", "F1↑"] + (["mean shape CD↓", "mean shape F1↑"] if base else [])
            + (["chance CD↓", "chance F1↑"] if chance else [])
            + (["identified↑ (chance)", "own/other CD↓", "between instances CD", "nearest instance CD"]
               if inst else []))
    out = ["<table>", "<tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>"]

    def row(label: str, g: Mapping | None, b: Mapping | None, c: Mapping | None, i: Mapping | None,
            cls: str = "") -> str:
        g = g or {}
        cells = [e(label), e(str(g.get("n", 0))), e(str(g.get("n_failed", 0))), _num(g.get("cd"), 2),
                 _num(g.get("f1"), 3)]
        for section, values in ((base, b), (chance, c)):
            if section:
                cells += [_num((values or {}).get("cd"), 2), _num((values or {}).get("f1"), 3)]
        if inst:
            i = i or {}
            cells += [e(f"{fmt_pct(i.get('identification'))} ({fmt_pct(i.get('chance'))})"),
                      e(fmt_ratio(i.get("ratio"))), _num(i.get("between_cd"), 2), _num(i.get("nearest_cd"), 2)]
        attr = f' class="{cls}"' if cls else ""
        return f"<tr{attr}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"

    for cat, g in metrics.get("per_category", {}).items():
        out.append(row(str(cat), g, base.get("per_category", {}).get(cat), chance.get("per_category", {}).get(cat),
                       (inst.get("per_category") or {}).get(cat)))
    out.append(row("mean (of categories)", metrics.get("class_mean"), base.get("class_mean"),
                   chance.get("class_mean"), inst.get("class_mean"), "mean"))
    out.append("</table>")
    return "\n".join(out)


def sets_table_html(sets: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per sample set (then the mean-shape and chance rows of the first set that has them): CD↓ and
    F1↑ per category and of the class mean, so sampler variants (direct vs DWS, DDPM vs DDIM) compare at a
    glance."""
    e = html.escape
    cats = sorted({c for m in sets.values() for c in m.get("per_category", {})})
    head = ["sample set"] + [f"{c} {k}" for c in cats + ["mean"] for k in ("CD↓", "F1↑")]
    out = ["<table>", "<tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>"]

    def row(label: str, m: Mapping[str, Any], cls: str = "") -> str:
        groups = [m.get("per_category", {}).get(c) or {} for c in cats] + [m.get("class_mean") or {}]
        cells = [e(label)] + [v for g in groups for v in (_num(g.get("cd"), 2), _num(g.get("f1"), 3))]
        attr = f' class="{cls}"' if cls else ""
        return f"<tr{attr}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"

    from ..eval.tables import BASELINE_NAME, CHANCE_LEVEL_NAME, fmt_pct, fmt_ratio, instance_table, set_label

    out += [row(set_label(str(n), m), m) for n, m in sets.items()]
    for key, label in (("baseline", "mean shape"), ("chance", "chance")):
        ref = next((m[key] for m in sets.values() if m.get(key)), None)
        if ref:
            out.append(row(label, ref, "baseline"))
    out.append("</table>")
    inst = instance_table([(set_label(str(n), m), {str(m.get("split", "")): m}) for n, m in sets.items()
                           if not m.get("mesh")])
    if inst is not None:
        # Does each reconstruction follow its photo: identification and own/other CD per set.
        out += ["<table>", "<tr>" + "".join(f"<th>{e(h)}</th>" for h in
                                              ["identified↑ / own/other CD↓"] + [c for c, _ in inst.columns])
                + "</tr>"]
        for name, cells in inst.rows:
            vals = [e(f"{fmt_pct(cells.get(col, (None, None))[0])} / {fmt_ratio(cells.get(col, (None, None))[1])}")
                    for col in inst.columns]
            cls = ' class="baseline"' if name in (BASELINE_NAME, CHANCE_LEVEL_NAME) else ""
            out.append(f"<tr{cls}>" + "".join(f"<td>{c}</td>" for c in [e(name)] + vals) + "</tr>")
        out.append("</table>")
    return "\n".join(out)


#: the folder next to the page that holds the viewer's scripts.
VIEWER_DIR = "viewer"


def render_report(title: str, sections: Sequence[Section]) -> str:
    """The page's HTML text (with the viewer's script tags when a section has a viewer)."""
    from .viewer import STYLE as VIEWER_STYLE, script_tags, viewer_html

    e = html.escape
    has_viewer = any(sec.viewer is not None for sec in sections)
    style = _STYLE + (VIEWER_STYLE if has_viewer else "")
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{e(title)}</title>",
             f"<style>{style}</style></head><body>", f"<h1>{e(title)}</h1>"]
    for sec in sections:
        parts.append(f"<h2>{e(sec.title)}</h2>")
        if sec.note:
            parts.append(f"<p>{e(sec.note)}</p>")
        if sec.sets:
            parts.append(sets_table_html(sec.sets))
        if sec.metrics:
            parts.append(metrics_table_html(sec.metrics))
        if sec.viewer is not None:
            parts.append(viewer_html(sec.viewer))
        for fig in sec.figures:
            href = quote(fig.path)
            parts.append(f'<figure><a href="{e(href)}"><img src="{e(href)}" alt="{e(fig.caption or fig.path)}">'
                         f"</a><figcaption>{e(fig.caption)}</figcaption></figure>")
    if has_viewer:  # at the end: the viewers' elements exist when the scripts run
        parts.append(script_tags(VIEWER_DIR))
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_report(path: str | Path, title: str, sections: Sequence[Section]) -> Path:
    """Write the page atomically (and the viewer's scripts into ``VIEWER_DIR`` next to it when a section has a
    viewer). Figures must exist relative to the page's folder (ValueError otherwise, so a broken link is caught
    when it is made)."""
    from .viewer import copy_assets

    path = Path(path)
    for sec in sections:
        for fig in sec.figures:
            if not (path.parent / fig.path).is_file():
                raise ValueError(f"report figure {fig.path} does not exist under {path.parent}")
    if any(sec.viewer is not None for sec in sections):
        copy_assets(path.parent / VIEWER_DIR)
    write_text(path, render_report(title, sections))
    return path
