"""pdm: Point Diffusion Mamba for single-image 3D point-cloud reconstruction.

Nothing is imported or computed at import time beyond this docstring, the version and one environment default:
heavy modules (torch, the models) are imported by the stages that need them, so `pdm --help` stays fast.
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"

if "torch" not in _sys.modules:
    # OpenMP reads its wait policy once, when torch loads: let waiting threads sleep instead of spin (unless the
    # user chose otherwise). With spinning waiters two busy processes on a 2-core machine slowed a training step
    # twenty-fold (docs/benchmarks.md); set here, before any pdm module imports torch, it holds for the CLI and
    # for a Python user alike.
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
