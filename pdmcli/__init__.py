"""pdm: Point Diffusion Mamba for single-image 3D point-cloud reconstruction.

Nothing is imported or computed at import time beyond this docstring and the version: heavy modules (torch,
the models) are imported by the stages that need them, so `pdm --help` stays fast.
"""

__version__ = "0.1.0"
