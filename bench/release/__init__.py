"""Release tools: the shipped demo weights' builder and the GPU check (``make gpu-check``); run as
``python -m bench.release.NAME``."""
