"""The suite's own rules: no test module imports another (shared builders live in ``tests/builders/``), the
``--reverse-order`` option of ``conftest.py`` reverses the run, and the shared trained run's write check sees a
write."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

from builders.trained_run import tree_state

TESTS = Path(__file__).resolve().parent


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_no_test_module_imports_another():
    tests = {p.stem for p in TESTS.glob("test_*.py")}
    offenders = {}
    for p in sorted(TESTS.rglob("*.py")):
        bad = {m for m in _imported_modules(p) if m.split(".")[0] in tests or m.split(".")[0] == "tests"}
        if bad:
            offenders[p.relative_to(TESTS).as_posix()] = sorted(bad)
    assert not offenders, f"import shared code from tests/builders/, not from a test module: {offenders}"


def test_the_checker_sees_an_import(tmp_path):
    """The twin of the rule above on a hand-written module: both spellings of an import are found."""
    p = tmp_path / "x.py"
    p.write_text("import os\nfrom test_train import CloudSet\ndef f():\n    import test_cuda\nfrom . import y\n")
    assert _imported_modules(p) == {"os", "test_train", "test_cuda"}


def _collected(*args: str) -> list[str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    # (pyproject's addopts already holds one -q: with it, --collect-only prints one node id a line.)
    r = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-p", "no:randomly",
                        "-p", "no:cacheprovider", *args], cwd=TESTS.parent, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return [line for line in r.stdout.splitlines() if "::" in line]


def test_reverse_order_option_reverses_the_collected_tests():
    files = ["tests/test_suite.py", "tests/test_docs.py"]  # two modules that import no torch: fast to collect
    forward = _collected(*files)
    assert len(forward) > 5 and forward[0].startswith(files[0])
    assert _collected("--reverse-order", *files) == forward[::-1]


def test_tree_state_sees_a_rewrite_and_a_new_file(tmp_path):
    (tmp_path / "d").mkdir()
    f = tmp_path / "d" / "a.bin"
    f.write_bytes(b"abc")
    before = tree_state(tmp_path)
    assert tree_state(tmp_path) == before                      # reading changes nothing
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 1))  # a same-bytes rewrite moves the mtime
    assert tree_state(tmp_path) != before
    before = tree_state(tmp_path)
    (tmp_path / "d" / "b.bin").write_bytes(b"")
    assert set(tree_state(tmp_path)) - set(before) == {"d/b.bin"}
