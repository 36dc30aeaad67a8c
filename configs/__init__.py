"""The YAML presets (``--config NAME``), installed as the package data of ``pdmcli.presets``."""
