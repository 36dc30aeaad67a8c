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
    """Every module the architecture page must list: pdmcli/**/*.py and bench/**/*.py (its subfolders
    experiments/ and release/ too) except __init__.py, and stages/*.py, as paths relative to the repository root."""
    found = [p for folder in ("pdmcli", "bench") for p in (ROOT / folder).rglob("*.py") if p.name != "__init__.py"]
    found += list((ROOT / "stages").glob("*.py"))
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


#: The most lines a stage file may have (docs/architecture.md, "Writing a stage").
STAGE_LINES = 250


def test_stage_files_stay_within_their_line_budget():
    """A stage parses its options, builds the library's objects and calls them; the work lives in pdmcli/. A stage
    file past the budget is doing work of its own."""
    long = {p.name: n for p in sorted((ROOT / "stages").glob("*.py"))
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > STAGE_LINES}
    assert not long, f"stage files over {STAGE_LINES} lines (move the work into pdmcli/): {long}"
    text = ARCHITECTURE.read_text(encoding="utf-8")
    assert f"within {STAGE_LINES} lines" in text, "docs/architecture.md no longer states the stage-file budget"


def test_path_pattern():
    text = "see `pdmcli/ops/fps.py`, pdmcli/models/vit.py's ViT, bench/release/gpu.py; not fps.py or x.pyc"
    assert _named_paths(text) == {"pdmcli/ops/fps.py", "pdmcli/models/vit.py", "bench/release/gpu.py"}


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


# ------------------------------------------------------------------------------- the pages a newcomer reads
#: A bench script run by its file path (``python bench/x.py``, ``.venv/bin/python bench/experiments/x.py``):
#: bench/ is a package whose scripts run as modules (``python -m bench.x``), so a path form is a stale command.
_BENCH_BY_PATH = re.compile(r"\bpython3?(?:\s+-\S+)*\s+bench/[\w/]*\.py\b")
#: Lab jargon for a working session, once the headings of the results log.
_JARGON = re.compile(r"\bsittings?\b", re.I)
#: The length docs/results.md keeps to: the current figures, not their history (docs/log/ keeps that).
RESULTS_MAX_LINES = 400


def _user_pages() -> list[Path]:
    """README.md and docs/*.md: what a newcomer reads (docs/log/, the dated archive, is kept as it was written)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _offending_lines(text: str, pattern: re.Pattern) -> list[int]:
    return [n for n, line in enumerate(text.splitlines(), 1) if pattern.search(line)]


def test_the_page_checks_catch_a_path_command_and_the_jargon():
    text = ("run `python bench/ops.py --quick`\n.venv/bin/python -u bench/experiments/photos.py\n"
            "`python -m bench.ops` and bench/ops.py are fine\nthe ninth sitting\na session, babysitting")
    assert _offending_lines(text, _BENCH_BY_PATH) == [1, 2]
    assert _offending_lines(text, _JARGON) == [4]


def test_the_pages_run_bench_scripts_as_modules_and_name_sessions_plainly():
    bad = {}
    for page in _user_pages():
        text = page.read_text(encoding="utf-8")
        for what, pattern in (("bench script run by path (use python -m bench...)", _BENCH_BY_PATH),
                              ("'sitting' (say session, or the date)", _JARGON)):
            lines = _offending_lines(text, pattern)
            if lines:
                bad[f"{page.relative_to(ROOT).as_posix()}: {what}"] = lines
    assert not bad, f"lines to reword: {bad}"


def test_results_page_opens_with_a_table_and_stays_short():
    """docs/results.md holds the current figures: its first section is a table, and it stays within
    RESULTS_MAX_LINES (the dated history lives in docs/log/)."""
    text = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= RESULTS_MAX_LINES, "docs/results.md grew: move dated entries to docs/log/"
    first_section = text.split("\n## ", 2)[1]
    assert re.search(r"^\|.*\|$", first_section, re.M), "docs/results.md's first section has no table"


# ------------------------------------------------------------------------------------------ who may import whom
_LAYER_ROW = re.compile(r"^\| (\d+) \| (.+) \|$")
_EXCEPTION = re.compile(r"^- `(pdmcli/[\w/]+\.py)` -> `(pdmcli/[\w/]+\.py)`:")


def _import_rules(text: str) -> tuple[dict[str, int], set[tuple[str, str]]]:
    """({unit: layer}, {(importer path, imported path)} exceptions) of the page's "Who may import whom"."""
    section = text.split("## Who may import whom", 1)[1].split("\n## ", 1)[0]
    layers, exceptions = {}, set()
    for line in section.splitlines():
        row = _LAYER_ROW.match(line)
        if row:
            for unit in re.findall(r"`([^`]+)`", row.group(2)):
                layers[unit] = int(row.group(1))
        exc = _EXCEPTION.match(line)
        if exc:
            exceptions.add((exc.group(1), exc.group(2)))
    return layers, exceptions


def _unit(path: str) -> str:
    """The unit of a module path under pdmcli/: ``*/config.py`` (a subpackage's config section), ``name/`` (a
    subpackage) or the root module's name."""
    parts = path.split("/")[1:]
    if len(parts) == 1:
        return parts[0][: -len(".py")]
    return "*/config.py" if parts[1:] == ["config.py"] else parts[0] + "/"


def _package_imports(root: Path) -> set[tuple[str, str]]:
    """Every (importer, imported) pair of module paths under ``root/pdmcli`` (imports inside functions too; an
    ``from X import name`` names the submodule ``X.name`` when there is one, else ``X``)."""
    import ast

    files = {p.relative_to(root).as_posix(): p for p in (root / "pdmcli").rglob("*.py") if "__pycache__" not in p.parts}

    def path_of(dotted: str) -> str | None:
        parts = dotted.split(".")
        while parts and parts[0] == "pdmcli":
            for cand in ("/".join(parts) + ".py", "/".join(parts) + "/__init__.py"):
                if cand in files:
                    return cand
            parts = parts[:-1]
        return None

    pairs = set()
    for path, file in files.items():
        here = path[: -len(".py")].split("/")
        package = here[:-1]
        for node in ast.walk(ast.parse(file.read_text(encoding="utf-8"))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package[: len(package) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                names = [f"{base}.{a.name}" for a in node.names]
            for dotted in names:
                target = path_of(dotted)
                if target is not None and target != path:
                    pairs.add((path, target))
    return pairs


def _violations(pairs: set[tuple[str, str]], layers: dict[str, int], exceptions: set[tuple[str, str]]) -> list[str]:
    """Each import that does not go down the table (and is no listed exception), and each module of no unit."""
    out = []
    for a, b in sorted(pairs):
        ua, ub = _unit(a), _unit(b)
        for path, unit in ((a, ua), (b, ub)):
            if unit not in layers:
                out.append(f"{path}: unit {unit} is in no layer")
        if ua == ub or ua not in layers or ub not in layers or (a, b) in exceptions:
            continue
        if layers[ub] >= layers[ua]:
            out.append(f"{a} ({ua}, layer {layers[ua]}) imports {b} ({ub}, layer {layers[ub]})")
    return sorted(set(out))


def test_imports_follow_the_layer_table():
    layers, exceptions = _import_rules(ARCHITECTURE.read_text(encoding="utf-8"))
    assert len(layers) > 20, "docs/architecture.md lost its 'Who may import whom' table"
    pairs = _package_imports(ROOT)
    bad = _violations(pairs, layers, exceptions)
    assert not bad, ("imports against docs/architecture.md's 'Who may import whom' (import downwards, or move "
                     f"the code): {bad}")
    stale = sorted(exceptions - pairs)
    assert not stale, f"exceptions in 'Who may import whom' that no longer occur; delete their lines: {stale}"


def test_the_layer_check_catches_an_upward_a_sideways_and_an_unplaced_import():
    layers = {"errors": 0, "*/config.py": 1, "geometry/": 2, "data/": 2}
    pairs = {("pdmcli/geometry/cameras.py", "pdmcli/errors.py"),          # down: fine
             ("pdmcli/errors.py", "pdmcli/geometry/cameras.py"),          # up
             ("pdmcli/data/meshes.py", "pdmcli/geometry/pointcloud.py"),  # sideways
             ("pdmcli/data/config.py", "pdmcli/errors.py"),               # a config section: fine
             ("pdmcli/viz/grid.py", "pdmcli/errors.py")}                  # viz/ is in no layer
    bad = _violations(pairs, layers, set())
    assert bad == ["pdmcli/data/meshes.py (data/, layer 2) imports pdmcli/geometry/pointcloud.py (geometry/, layer 2)",
                   "pdmcli/errors.py (errors, layer 0) imports pdmcli/geometry/cameras.py (geometry/, layer 2)",
                   "pdmcli/viz/grid.py: unit viz/ is in no layer"]
    assert _violations(pairs - {("pdmcli/viz/grid.py", "pdmcli/errors.py")}, layers,
                       {("pdmcli/errors.py", "pdmcli/geometry/cameras.py"),
                        ("pdmcli/data/meshes.py", "pdmcli/geometry/pointcloud.py")}) == []


def _circles(pairs: set[tuple[str, str]]) -> list[list[str]]:
    """The import circles among modules: the strongly connected components of more than one module."""
    graph: dict[str, set[str]] = {}
    for a, b in pairs:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    reach = {}
    for start in graph:                       # a few hundred modules: a plain search from each is enough
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        reach[start] = seen
    comps = {frozenset([a] + [b for b in reach[a] if a in reach[b]]) for a in graph if a in reach[a]}
    return sorted(sorted(c) for c in comps if len(c) > 1)


def test_no_import_circle_between_modules():
    assert _circles({("a.py", "b.py"), ("b.py", "c.py"), ("c.py", "a.py"), ("c.py", "d.py")}) == [
        ["a.py", "b.py", "c.py"]]
    circles = _circles(_package_imports(ROOT))
    assert not circles, f"modules that import each other (directly or around a circle): {circles}"

#: A bench module as the docs run it: ``python -m bench.experiments.photo_path``.
_BENCH_MODULE = re.compile(r"\bpython3? -m (bench(?:\.\w+)+)")


def test_the_pages_name_only_existing_files():
    """README.md and docs/*.md name .py files and bench modules that exist (docs/log/, the archive, is exempt:
    it keeps the paths of its day)."""
    gone = {}
    for page in _user_pages():
        text = page.read_text(encoding="utf-8")
        named = _named_paths(text) | {m.replace(".", "/") + ".py" for m in _BENCH_MODULE.findall(text)}
        missing = sorted(p for p in named
                         if not (ROOT / p).is_file() and not (page.parent / p).is_file() and "NAME" not in p)
        if missing:
            gone[page.relative_to(ROOT).as_posix()] = missing
    assert not gone, f"pages naming files that do not exist: {gone}"
