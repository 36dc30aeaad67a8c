"""Shared test fixtures. Tests are deterministic and sized for 2 CPU cores."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

# Before anything imports torch: OpenMP threads that spin while waiting make parallel test processes on two
# cores tens of times slower (see pdmcli/__init__.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True, scope="session")
def _threads():
    # Two cores, several test processes (pytest-xdist workers, `make test`): keep torch from oversubscribing:
    # the cores shared among the workers, at most 2 threads each.
    try:
        import torch

        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
        torch.set_num_threads(max(1, min(2, cores // max(1, workers))))
    except ImportError:
        pass
    yield


@pytest.fixture(autouse=True)
def _restore_threads():
    """A test that changes torch's thread count (a stage run with ``threads: 1``, as the demo preset has) must
    not hand it on: float results differ in the last bits with it, so a later test would pass or fail by order."""
    torch = sys.modules.get("torch")
    n = torch.get_num_threads() if torch else None
    yield
    if n is not None:
        torch.set_num_threads(n)


def pytest_addoption(parser):
    parser.addoption("--reverse-order", action="store_true", default=False,
                     help="run the collected tests in reverse order (`make test-reversed`): a test that passes only "
                          "after another has run fails here")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--reverse-order"):
        items.reverse()


@pytest.fixture(scope="session")
def trained_run_source() -> Iterator[Path]:
    """The tiny trained run shared by the whole session (``builders.trained_run``: built once, ~1 min), read
    only: a test that writes into it fails the session at teardown. Write into ``trained_run`` instead."""
    from builders.trained_run import build_trained_run, tree_state

    run = build_trained_run()
    before = tree_state(run.parent)
    yield run
    changed = sorted(set(before.items()) ^ set(tree_state(run.parent).items()))
    assert not changed, f"a test wrote into the shared trained run (use the trained_run fixture): {changed[:5]}"


@pytest.fixture
def trained_run(trained_run_source, tmp_path) -> Path:
    """This test's own copy of the shared trained run (``ROOT/run``, renders in ``ROOT/r2n2``)."""
    from builders.trained_run import copy_trained_run

    return copy_trained_run(tmp_path / "trained")


@pytest.fixture
def pdm_exe() -> list[str]:
    """The installed console script (falls back to ``python -m pdmcli``)."""
    exe = Path(sys.executable).parent / "pdm"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "pdmcli"]


@pytest.fixture
def needs_open3d() -> None:
    """Skip a test that meshes when open3d cannot load here (not installed, or installed without the system
    library it loads, Debian's libusb-1.0-0: .ci/run installs it), with the loader's reason."""
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError) as err:
        pytest.skip(f"open3d cannot load here: {err}")
