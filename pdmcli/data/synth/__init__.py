"""Synthetic datasets in the real ShapeNet-R2N2 and Pix3D on-disk formats.

No dataset can be downloaded on the build machines, so the project makes its own: procedural objects
(:mod:`.shapes`), rendered by a numpy rasteriser (:mod:`.render`) with the datasets' own cameras, written in
the R2N2 / ShapeNetCore / PC15k layout (:mod:`.r2n2_writer`) or the Pix3D layout (:mod:`.pix3d_writer`). The
real loaders and preprocessing then run on them unchanged.

``synthesize(out_dir, fmt="r2n2" | "pix3d", categories=..., per_category=N, seed=S, views=24, workers=1,
progress=None) -> SynthReport`` is the entry point (the ``pdm synth`` stage is a thin wrapper around it):

* deterministic: every object is seeded from (seed, category, index), so the bytes do not depend on
  ``workers``;
* parallel: ``workers`` spawn-safe processes;
* resumable: objects already written (their marker exists) are skipped; all writes are atomic.

``per_category`` counts R2N2 objects (each with ``views`` renders) or Pix3D photos (several photos share a
model). Importing this package does no work; the heavy modules load on the first call.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Callable, Sequence

if TYPE_CHECKING:
    from .pipeline import SynthReport

__all__ = ["synthesize", "SynthReport"]


def synthesize(out_dir: str | os.PathLike, fmt: str = "r2n2", categories: Sequence[str] = ("chair",),
               per_category: int = 10, seed: int = 0, views: int = 24, workers: int = 1,
               progress: Callable[[int, int], None] | None = None,
               test_per_category: int | None = None, layout: str = "pdm") -> "SynthReport":
    """Write a synthetic dataset to ``out_dir``; see the package docstring.

    fmt: "r2n2" (ShapeNetRendering + ShapeNetCore.v1 + ShapeNetCore.v2.PC15k + splits) or "pix3d"
    (pix3d.json + img/ mask/ model/). categories: names among chair, table, sofa, airplane, car.
    progress: called as ``progress(done, total)`` in jobs (objects or Pix3D models). test_per_category (R2N2):
    the last that many sorted ids of each category are the test split instead of the 80/20 rule's 20 %.
    layout (R2N2): "pdm" (everything under ``out_dir``, a sorted split) or "reference": the real downloads'
    layout and quirks, ``out_dir/ShapeNetCore.R2N2/`` (renders, ``R2N2_split.json``, ``pc_dict_v2.json``, meshes)
    beside ``out_dir/ShapeNetCore.v2.PC15k/`` (:func:`.r2n2_writer.reference_plan`).
    Raises :class:`pdmcli.errors.UserError` for bad arguments or a directory made with other parameters.
    """
    from .pipeline import synthesize as _synthesize

    return _synthesize(out_dir, fmt=fmt, categories=categories, per_category=per_category, seed=seed,
                       views=views, workers=workers, progress=progress, test_per_category=test_per_category,
                       layout=layout)


def __getattr__(name: str):
    if name == "SynthReport":
        from .pipeline import SynthReport

        return SynthReport
    raise AttributeError(name)
