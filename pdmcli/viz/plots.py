"""Training curves and per-category CD histograms as PNGs (matplotlib, Agg, no pyplot).

A ``matplotlib.figure.Figure`` with an explicit ``FigureCanvasAgg`` is used instead of ``pyplot``: it needs
no display, and leaves matplotlib's global backend and figure registry untouched.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..atomic import write_bytes


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", facecolor="white")
    return buf.getvalue()


def _series(records: Sequence[Mapping], key: str) -> tuple[np.ndarray, np.ndarray]:
    pts = [(float(r["step"]), float(r[key])) for r in records
           if isinstance(r.get(key), (int, float)) and isinstance(r.get("step"), (int, float))
           and math.isfinite(float(r[key]))]
    if not pts:
        return np.zeros(0), np.zeros(0)
    arr = np.array(sorted(pts))
    return arr[:, 0], arr[:, 1]


def _smooth(y: np.ndarray, frac: float = 0.05) -> np.ndarray:
    """Trailing moving average over ``frac`` of the points (at least 1)."""
    w = max(1, int(len(y) * frac))
    if w == 1:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = np.empty_like(y)
    out[w - 1:] = (c[w:] - c[:-w]) / w
    out[:w - 1] = c[1:w] / np.arange(1, w)
    return out


def training_curves_png(records: Sequence[Mapping], *, title: str = "training") -> bytes:
    """PNG bytes of the panels: training loss (raw and smoothed) with validation loss, the validation CD / F1
    of sampled held-out objects (when the records have ``val_cd``), and the learning rate.

    records: rows of a ``metrics.jsonl`` (``step`` and any of ``loss``, ``val_loss``, ``val_cd``, ``val_f1``,
    ``lr``). Raises ValueError when there is nothing to plot.
    """
    sx, loss = _series(records, "loss")
    vx, val = _series(records, "val_loss")
    lx, lr = _series(records, "lr")
    cx, cd = _series(records, "val_cd")
    fx, f1 = _series(records, "val_f1")
    if not (loss.size or val.size or lr.size or cd.size):
        raise ValueError("training_curves_png: no loss, val_loss, val_cd or lr values in the records")
    if cd.size:
        fig = _figure(12.0, 3.2)
        ax_loss, ax_cd, ax_lr = fig.subplots(1, 3, width_ratios=[2, 1.5, 1])
        ax_cd.plot(cx, cd, "o-", color="#1f5eb4", ms=3.5, lw=1.4, label="val CD x1000")
        ax_cd.set_xlabel("step")
        ax_cd.set_ylabel("CD x1000 (lower is better)")
        ax_cd.set_title("validation samples")
        ax_cd.grid(alpha=0.3)
        if f1.size:
            ax_f1 = ax_cd.twinx()
            ax_f1.plot(fx, f1, "s--", color="#d66014", ms=3, lw=1.2, label="val F1")
            ax_f1.set_ylabel("F1 (higher is better)")
            ax_f1.legend(fontsize=8, loc="upper right")
        ax_cd.legend(fontsize=8, loc="upper left")
    else:
        fig = _figure(9.0, 3.2)
        ax_loss, ax_lr = fig.subplots(1, 2, width_ratios=[2, 1])
    if loss.size:
        ax_loss.plot(sx, loss, color="#9db7d9", lw=0.8, label="train loss")
        ax_loss.plot(sx, _smooth(loss), color="#1f5eb4", lw=1.6, label="train loss (smoothed)")
    if val.size:
        ax_loss.plot(vx, val, "o-", color="#d66014", ms=3.5, lw=1.4, label="val loss")
    both = np.concatenate([loss, val])
    if both.size and (both > 0).all() and both.max() / both.min() > 20:
        ax_loss.set_yscale("log")
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("MSE (noise prediction)")
    ax_loss.set_title(f"{title}: loss")
    ax_loss.grid(alpha=0.3)
    if loss.size or val.size:
        ax_loss.legend(fontsize=8)
    if lr.size:
        ax_lr.plot(lx, lr, color="#333333", lw=1.4)
        ax_lr.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    ax_lr.set_xlabel("step")
    ax_lr.set_title("learning rate")
    ax_lr.grid(alpha=0.3)
    return _png(fig)


def cd_histogram_png(cd_by_category: Mapping[str, Sequence[float]],
                     baseline_mean: Mapping[str, float] | None = None, *, title: str = "") -> bytes:
    """PNG bytes: one histogram of per-object CD (x1000) per category, a solid line at the category's mean and
    a dashed one at the baseline's mean (when given). NaN values (failed objects) are left out."""
    from matplotlib.ticker import MaxNLocator

    cats = [c for c in sorted(cd_by_category) if np.isfinite(np.asarray(cd_by_category[c], float)).any()]
    if not cats:
        raise ValueError("cd_histogram_png: no finite CD values")
    fig = _figure(3.2 * len(cats), 2.8)
    axes = np.atleast_1d(fig.subplots(1, len(cats), squeeze=False)[0])
    for ax, cat in zip(axes, cats):
        v = np.asarray(cd_by_category[cat], dtype=float)
        v = v[np.isfinite(v)]
        ax.hist(v, bins=max(5, min(30, int(np.sqrt(v.size)) * 2)), color="#1f5eb4", alpha=0.75)
        ax.axvline(v.mean(), color="#1f5eb4", lw=1.5, label=f"mean {v.mean():.1f}")
        if baseline_mean and isinstance(baseline_mean.get(cat), (int, float)) and math.isfinite(baseline_mean[cat]):
            ax.axvline(baseline_mean[cat], color="#d66014", ls="--", lw=1.5,
                       label=f"mean shape {baseline_mean[cat]:.1f}")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(f"{cat} (n={v.size})")
        ax.set_xlabel("CD x1000")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("objects")
    if title:
        fig.suptitle(title)
    return _png(fig)


def save(path: str | Path, png: bytes) -> Path:
    """Write PNG bytes atomically."""

    write_bytes(path, png)
    return Path(path)
