"""Bench scripts (not shipped): micro-benchmarks here, experiment drivers in :mod:`bench.experiments`, release
tools in :mod:`bench.release`; each is run from the repository root as ``python -m bench.NAME``."""
