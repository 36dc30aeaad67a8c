"""Packaging: the built-in stages install as ``pdmcli.stages`` and the presets as the package data of
``pdmcli.presets`` (the top-level folders ``stages/`` and ``configs/`` mapped by ``package-dir``), so a wheel
works from any folder and puts nothing but ``pdmcli`` into site-packages.

The slow test builds the wheel from a copy of the sources, installs it into a fresh virtual environment (no
access to the development install) next to the local CPU torch, as the Makefile installs it, and runs
``pdm stages`` and ``pdm demo --preset tiny`` from a folder outside the repository (about 90 s on 2 shared
cores, most of it unpacking torch).
"""

from __future__ import annotations

import importlib.util
import os
import shlex
import shutil
import subprocess
import sys
import zipfile
from importlib.metadata import distribution
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

REPO = Path(__file__).resolve().parents[1]
DIST = "pdm-recon"


def pyproject() -> dict:
    """The parsed pyproject.toml of the checkout."""
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


def builtin_stage_modules() -> set[str]:
    """The stage modules in the checkout's stages/ folder (one per built-in stage)."""
    return {p.stem for p in (REPO / "stages").glob("*.py") if not p.name.startswith("_")}


# ---------------------------------------------------------------------------------------------- fast checks
def test_pyproject_lists_every_package_and_maps_the_top_level_folders():
    st = pyproject()["tool"]["setuptools"]
    tree = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "pdmcli").rglob("__init__.py")
            if "__pycache__" not in p.parts}
    assert set(st["packages"]) == tree | {"pdmcli.stages", "pdmcli.presets"}, \
        "add the new pdmcli sub-package to [tool.setuptools] packages in pyproject.toml"
    assert st["package-dir"] == {"pdmcli.stages": "stages", "pdmcli.presets": "configs"}
    assert "*.yaml" in st["package-data"]["pdmcli.presets"]


def test_every_builtin_stage_has_an_entry_point_in_the_pdmcli_namespace():
    eps = pyproject()["project"]["entry-points"]["pdmcli.stages"]
    assert {v.split(":")[0] for v in eps.values()} == {f"pdmcli.stages.{m}" for m in builtin_stage_modules()}


def test_the_development_install_maps_stages_and_presets_to_the_checkout():
    from pdmcli.config import find_config_file, presets_dir

    hint = "the install is stale: rerun `make setup`"
    spec = importlib.util.find_spec("pdmcli.stages")
    assert spec is not None and Path(spec.origin) == REPO / "stages" / "__init__.py", hint
    assert presets_dir() == REPO / "configs", hint
    assert find_config_file("tiny") == REPO / "configs" / "tiny.yaml"
    installed = {ep.value for ep in distribution(DIST).entry_points if ep.group == "pdmcli.stages"}
    assert installed and all(v.startswith("pdmcli.stages.") for v in installed), (hint, installed)


# ---------------------------------------------------------------------------------------------- the wheel
def copy_sources(dest: Path) -> Path:
    """What the wheel is built from: pyproject.toml, the README and the package folders (``pdmcli`` and every
    folder ``package-dir`` maps), copied so the build leaves no build/ or egg-info in the checkout."""
    dest.mkdir(parents=True)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dest / name)
    folders = {"pdmcli", *pyproject()["tool"]["setuptools"]["package-dir"].values()}
    for folder in folders:
        shutil.copytree(REPO / folder, dest / folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dest


def build_wheel(src: Path, out: Path) -> Path:
    """``pip wheel`` without build isolation (offline: the running interpreter's setuptools)."""
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(out)], check=True, capture_output=True, text=True, timeout=300)
    wheels = sorted(out.glob("*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def clean_env(**extra: str) -> dict[str, str]:
    """The environment without anything that would lead the fresh venv to the checkout or the dev venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env.update(OMP_NUM_THREADS="1", COLUMNS="300", **extra)
    return env


def run(argv: list, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run a command of the fresh venv from ``cwd``; fail with its output when it fails."""
    out = subprocess.run([str(a) for a in argv], cwd=cwd, env=clean_env(), capture_output=True, text=True,
                         timeout=timeout)
    assert out.returncode == 0, f"{argv} exited {out.returncode}:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


@pytest.mark.slow
def test_the_wheel_installs_in_a_fresh_venv_and_runs_the_demo_from_any_folder(tmp_path):
    wheel = build_wheel(copy_sources(tmp_path / "src"), tmp_path / "dist")
    names = zipfile.ZipFile(wheel).namelist()
    assert {"pdmcli/stages/train.py", "pdmcli/presets/tiny.yaml", "pdmcli/presets/default.yaml"} <= set(names)
    viewer = {f"pdmcli/assets/viewer/{n}" for n in ("three.min.js", "viewer.js", "three-LICENSE.txt", "README.md")}
    assert viewer <= set(names), viewer - set(names)  # the report's WebGL viewer, with three.js's licence
    assert {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")} == {"pdmcli"}

    venv, elsewhere = tmp_path / "venv", tmp_path / "elsewhere"
    elsewhere.mkdir()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py, pdm = venv / "bin" / "python", venv / "bin" / "pdm"
    # The Makefile's way: the local CPU torch wheel (TORCH_SPEC overrides it elsewhere), then the package.
    torch_spec = shlex.split(os.environ.get("TORCH_SPEC", "torch==2.13.0"))
    run([py, "-m", "pip", "install", "-q", *torch_spec], elsewhere)
    run([py, "-m", "pip", "install", "-q", wheel], elsewhere)

    where = run([py, "-c", "import importlib.util as u, pdmcli, pdmcli.stages, pdmcli.config as c; "
                           "print(pdmcli.__file__, pdmcli.stages.__file__, c.presets_dir(), u.find_spec('stages'))"],
                elsewhere).stdout.split()
    assert all(Path(p).is_relative_to(venv) for p in where[:3]), where
    assert where[3] == "None", f"a top-level 'stages' package is importable: {where[3]}"

    listing = run([pdm, "stages"], elsewhere).stdout
    for module in builtin_stage_modules():
        assert f"pdmcli.stages.{module}:STAGE" in listing, listing
    assert "failed to load" not in listing

    missing = subprocess.run([pdm, "preprocess", "--run", "r", "--config", "no-such", "--dataset", "r2n2",
                              "--root", "x"], cwd=elsewhere, env=clean_env(), capture_output=True, text=True)
    presets = "presets: default, demo, paper, reference, tiny"        # configs/experiments/ is not listed
    assert missing.returncode == 2 and presets in missing.stderr, missing.stderr

    demo = run([pdm, "demo", "--preset", "tiny", "--out", "out"], elsewhere)
    run_dir = elsewhere.resolve() / "out" / "run"
    table, report = run_dir / "eval" / "summary.md", run_dir / "viz" / "index.html"
    assert f"table: {table}" in demo.stdout and f"report: {report}" in demo.stdout, demo.stdout[-2000:]
    rows = [line for line in table.read_text().splitlines() if line.startswith("| ")]
    assert rows[0].startswith("| method |") and any(r.startswith("| PDM") for r in rows[1:]), rows
    assert "<html" in report.read_text().lower()
    assert (report.parent / "viewer" / "three.min.js").is_file()  # the viewer's scripts, from the installed package


def test_the_cli_has_a_second_name_beside_the_package_managers():
    """``pdm`` clashes with the PDM package manager: ``pdm-recon`` is the same entry point."""
    scripts = {ep.name: ep.value for ep in distribution(DIST).entry_points if ep.group == "console_scripts"}
    assert scripts.get("pdm") == scripts.get("pdm-recon") == "pdmcli.cli:main"

