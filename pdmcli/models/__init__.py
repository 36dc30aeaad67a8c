"""The PDM network: config, selective scan, Mamba/DDSM mixers, LGA, blocks, tokeniser, HFINet, encoders.

Import from the submodules (e.g. ``from pdmcli.models.pdm import PDM, build_model``); this package imports
nothing at import time.
"""
