"""The docs describe the tree that exists: docs/architecture.md names every module (and only files that exist),
and the design conventions the code cites live in the repository (docs/design.md), not in an outside file."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ARCHITECTURE = ROOT / "docs" / "architecture.md"
DESIGN = ROOT / "docs" / "design.md"

#: A repository path to a Python file, as written in the docs: at least one folder, then ``name.py``.
_PY_PATH = re.compile(r"(?<![\w./-])((?:[\w.-]+/)+[\w.-]+\.py)(?![\w])")
#: Folders never searched for citations (virtual environments, build output, caches, VCS data).
_SKIP_DIRS = {".git", ".venv", "venv", "build", "dist", "__pycache__", ".pytest_cache", "node_modules", "runs"}


def _modules() -> list[str]:
    """Every module the architecture page must list: pdmcli/**/*.py except __init__.py, stages/*.py and
    bench/*.py, as paths relative to the repository root."""
    found = [p for p in (ROOT / "pdmcli").rglob("*.py") if p.name != "__init__.py"]
    found += list((ROOT / "stages").glob("*.py")) + list((ROOT / "bench").glob("*.py"))
    return sorted(p.relative_to(ROOT).as_posix() for p in found if "__pycache__" not in p.parts)


def _named_paths(text: str) -> set[str]:
    return set(_PY_PATH.findall(text))


def test_architecture_lists_every_module():
    named = _named_paths(ARCHITECTURE.read_text(encoding="utf-8"))
    missing = [m for m in _modules() if m not in named]
    assert not missing, ("docs/architecture.md does not mention these modules by path; add one line each under "
                         f"'Layout': {missing}")


def test_architecture_names_only_existing_files():
    named = _named_paths(ARCHITECTURE.read_text(encoding="utf-8"))
    gone = sorted(p for p in named if not (ROOT / p).is_file())
    assert not gone, f"docs/architecture.md names .py files that do not exist; remove or fix them: {gone}"


def test_path_pattern():
    text = "see `pdmcli/ops/fps.py`, pdmcli/models/vit.py's ViT, bench/gpu.py; not fps.py or x.pyc"
    assert _named_paths(text) == {"pdmcli/ops/fps.py", "pdmcli/models/vit.py", "bench/gpu.py"}


def _text_files():
    for path in ROOT.rglob("*"):
        rel = path.relative_to(ROOT)
        if any(part in _SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts[:-1]):
            continue
        if path.is_file() and path.suffix in (".py", ".md", ".txt", ".yaml", ".yml", ".toml", ".cfg"):
            yield path


def test_design_citations_point_inside_the_repository():
    """Design conventions are cited as "docs/design.md §N"; the former upper-case citation named a design file
    outside the repository. Only docs/design.md itself may contain that marker (it contains none today)."""
    marker = "DESIGN" + " §"  # split so that this file does not match itself
    offenders = []
    for path in _text_files():
        if path == DESIGN:
            continue
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if marker in line:
                offenders.append(f"{path.relative_to(ROOT).as_posix()}:{n}")
    assert not offenders, f"cite docs/design.md §N instead of the outside design file: {offenders}"


def test_design_sections_cited_exist():
    """Every "docs/design.md §N" (or §N.M) cited in the code and docs is a numbered heading of docs/design.md."""
    headings = set(re.findall(r"^#{2,4} (\d+(?:\.\d+)*)\.? ", DESIGN.read_text(encoding="utf-8"), re.M))
    cited = {}
    for path in _text_files():
        for sec in re.findall(r"docs/design\.md §(\d+(?:\.\d+)*)", path.read_text(encoding="utf-8",
                                                                               errors="replace")):
            cited.setdefault(sec, path.relative_to(ROOT).as_posix())
    unknown = {sec: where for sec, where in cited.items() if sec not in headings}
    assert not unknown, f"cited sections missing from docs/design.md (section: first file citing it): {unknown}"
