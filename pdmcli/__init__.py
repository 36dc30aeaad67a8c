"""pdm: Point Diffusion Mamba for single-image 3D point-cloud reconstruction.

The Python API, five names (imported on first use, PEP 562, so ``import pdmcli`` loads no torch):

    import pdmcli
    rec = pdmcli.Reconstructor.from_run("runs/demo")        # the models pdm demo leaves there
    res = rec.reconstruct("photo.png", seed=0)              # a Reconstruction
    res.points                                              # (N, 3) float32 tensor, the model's units
    pdmcli.write_ply("photo.ply", res.points)

``Reconstructor`` / ``Reconstruction`` (:mod:`pdmcli.inference.reconstructor`), ``read_cloud`` / ``write_ply``
(:mod:`pdmcli.geometry.pointcloud`: .ply / .npy / .npz / .xyz in, binary .ply out) and ``score_clouds``
(:mod:`pdmcli.eval.metrics`: CD x1000 and F1 of two (N, 3) arrays, the metric convention of ``pdm eval``).

Nothing else is imported or computed at import time beyond this docstring, the version and one environment
default: heavy modules (torch, the models) are imported by what needs them, so `pdm --help` stays fast.
"""

import importlib as _importlib
import os as _os
import sys as _sys

__version__ = "0.1.0"

#: The public API: name -> the module that defines it (imported on first access).
_API = {"Reconstructor": "pdmcli.inference.reconstructor", "Reconstruction": "pdmcli.inference.reconstructor",
        "read_cloud": "pdmcli.geometry.pointcloud", "write_ply": "pdmcli.geometry.pointcloud",
        "score_clouds": "pdmcli.eval.metrics"}
__all__ = ["__version__", *_API]

if "torch" not in _sys.modules:
    # OpenMP reads its wait policy once, when torch loads: let waiting threads sleep instead of spin (unless the
    # user chose otherwise). Spinning waiters take the cores other busy processes need, which on a small shared
    # machine slows every one of them (docs/benchmarks.md, "CPU threads for small models"); set here, before any
    # pdm module imports torch, it holds for the CLI and for a Python user alike.
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def __getattr__(name: str):
    """The public API's names, imported when first used (PEP 562)."""
    if name in _API:
        value = getattr(_importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'pdmcli' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
