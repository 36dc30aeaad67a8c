"""Cameras (``cameras``), visible-point feature projection (``projection``) and point-cloud utilities
(``pointcloud``). Import the submodules directly; this package imports nothing at import time."""
