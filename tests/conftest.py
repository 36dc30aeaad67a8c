"""Shared test fixtures. Tests are deterministic and sized for 2 CPU cores."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Before anything imports torch: OpenMP threads that spin while waiting make parallel test processes on two
# cores tens of times slower (see pdmcli.cli.configure_threads).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True, scope="session")
def _threads():
    # Two cores, several test processes: keep torch from oversubscribing.
    try:
        import torch

        torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    except ImportError:
        pass
    yield


@pytest.fixture
def pdm_exe() -> list[str]:
    """The installed console script (falls back to ``python -m pdmcli``)."""
    exe = Path(sys.executable).parent / "pdm"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "pdmcli"]
