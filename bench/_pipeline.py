"""Driving the real ``pdm`` CLI from the bench scripts: one in-process command, linked run directories, and
a small trained run for the scripts that need one.

Every command goes through :func:`pdmcli.cli.run_cli` (the user's code path, minus the interpreter start-up).
Runs that share preprocessed data or a prior link them (symlinks) instead of copying: ``data/`` and
``<split>/prior/`` are only read by ``train`` / ``sample`` / ``eval``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Sequence


class CommandFailed(RuntimeError):
    """A ``pdm`` command run by a bench script exited non-zero."""


def pdm(argv: Sequence[str], *, quiet: bool = True, log: list | None = None) -> float:
    """Run ``pdm ARGV`` in-process; return its wall seconds. Raises CommandFailed on a non-zero exit.
    ``log`` (when given) collects ``(command line, seconds)`` for the report."""
    from pdmcli.cli import run_cli

    argv = [str(a) for a in argv]
    t0 = time.perf_counter()
    code = run_cli(argv + (["--quiet"] if quiet else []))
    seconds = time.perf_counter() - t0
    if log is not None:
        log.append(("pdm " + " ".join(argv), round(seconds, 1)))
    if code != 0:
        raise CommandFailed(f"pdm {' '.join(argv)} exited {code}")
    return seconds


def link(target: Path, link_path: Path) -> None:
    """Make ``link_path`` a symlink to ``target`` (absolute), replacing a previous link; parents created."""
    link_path = Path(link_path)
    link_path.parent.mkdir(parents=True, exist_ok=True)
    if link_path.is_symlink():
        link_path.unlink()
    if link_path.exists():
        raise FileExistsError(f"{link_path} exists and is not a link; choose another output folder")
    os.symlink(Path(target).resolve(), link_path)


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


def set_args(overrides: Sequence[str]) -> list[str]:
    """``["a=1", "b=2"]`` -> ``["--set", "a=1", "--set", "b=2"]``."""
    out: list[str] = []
    for o in overrides:
        out += ["--set", o]
    return out


def build_small_run(out: Path, *, preset: str = "demo", per_category: int = 10, recon_steps: int = 60,
                    prior_steps: int = 60, split: str = "100pct", device: str = "cpu",
                    log: list | None = None) -> Path:
    """Synthesize chair/airplane/car (``per_category`` each, 1 view), preprocess, train a recon model on
    ``split`` and the split's prior, with ``preset``; returns the run directory (``out/run``)."""
    out = Path(out)
    data, run = out / "synth", out / "run"
    common = ["--run", run, "--config", preset, "--set", f"device={device}"]
    pdm(["synth", data, "--format", "r2n2", "--categories", "chair,airplane,car", "--per-category",
         per_category, "--views", 1, "--seed", 0], log=log)
    pdm(["preprocess", *common, "--dataset", "r2n2", "--root", data], log=log)
    pdm(["train", *common, "--split", split, "--set", f"train.steps={recon_steps}"], log=log)
    pdm(["train", *common, "--prior", "--split", split, "--set", f"train.steps={prior_steps}"], log=log)
    return run
