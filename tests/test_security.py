"""Security: no code runs from a data file, and no dataset path leaves its root.

* A scan of the syntax trees of ``pdmcli/`` and ``stages/``: ``torch.load`` only with ``weights_only=True``,
  no ``pickle``/``marshal``/``dill`` loads, YAML only through the safe loader, ``np.load`` never with
  ``allow_pickle=True``, no ``shell=True``, ``os.system``/``os.popen``/``os.exec*``/``os.spawn*``, no
  builtin ``eval``/``exec``. The scanner is checked on a snippet holding each violation (so it can fail), and
  its ``torch.load`` count is cross-checked against a plain text grep (so an odd spelling cannot hide one).
* YAML with a ``!!python`` tag, in a ``--config`` file or in a run's own ``config.yaml``, is refused and its
  payload never runs.
* Dataset paths: pix3d.json entries with ``../``, absolute paths and a symlink leaving the root, an R2N2
  ``renderings.txt`` naming files outside its folder, an R2N2 split file with ``../`` ids, and a symlinked
  mesh in a ``--dataset meshes`` folder. Each points at a *valid* file outside the root, so without the check
  the entry would be accepted: the test asserts it is left out with "path leaves the dataset root" instead.
"""

from __future__ import annotations

import ast
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pdmcli.errors import ConfigError, DataError

REPO = Path(__file__).resolve().parent.parent
SCANNED = ("pdmcli", "stages")


# ------------------------------------------------------------------------------------------ the scanner
def _dotted(node: ast.AST) -> str:
    """``a.b.c`` for a Name/Attribute chain, else ''."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return ""


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


SAFE_YAML_LOADERS = {"SafeLoader", "CSafeLoader", "yaml.SafeLoader", "yaml.CSafeLoader"}
UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "marshal", "shelve", "cloudpickle", "joblib"}


def scan_source(text: str, name: str = "<string>") -> list[str]:
    """Every unsafe call or import in one Python source, as 'name:line: what'."""
    found: list[str] = []
    tree = ast.parse(text, filename=name)
    for node in ast.walk(tree):
        where = f"{name}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            for m in mods:
                if m.split(".")[0] in UNSAFE_MODULES:
                    found.append(f"{where}: imports {m}")
            if isinstance(node, ast.ImportFrom) and node.module in ("torch", "yaml", "os", "subprocess"):
                for a in node.names:
                    if a.name in ("load", "unsafe_load", "full_load", "system", "popen"):
                        found.append(f"{where}: from {node.module} import {a.name}")  # hides the call
            continue
        if not isinstance(node, ast.Call):
            continue
        fn = _dotted(node.func)
        if fn == "torch.load" and not _is_true(_kw(node, "weights_only")):
            found.append(f"{where}: torch.load without weights_only=True")
        elif fn.split(".")[0] in UNSAFE_MODULES and fn.rsplit(".", 1)[-1] in ("load", "loads", "Unpickler", "open"):
            found.append(f"{where}: {fn}")
        elif fn in ("yaml.load", "yaml.load_all"):
            loader = _kw(node, "Loader") or (node.args[1] if len(node.args) > 1 else None)
            if loader is None or _dotted(loader) not in SAFE_YAML_LOADERS:
                found.append(f"{where}: {fn} without SafeLoader")
        elif fn in ("yaml.unsafe_load", "yaml.full_load", "yaml.unsafe_load_all", "yaml.full_load_all"):
            found.append(f"{where}: {fn}")
        elif fn in ("np.load", "numpy.load") and _is_true(_kw(node, "allow_pickle")):
            found.append(f"{where}: {fn} with allow_pickle=True")
        elif fn in ("os.system", "os.popen") or re.fullmatch(r"os\.(exec|spawn)\w*", fn):
            found.append(f"{where}: {fn}")
        elif _is_true(_kw(node, "shell")):
            found.append(f"{where}: {fn or 'a call'} with shell=True")
        elif isinstance(node.func, ast.Name) and node.func.id in ("eval", "exec", "__import__"):
            found.append(f"{where}: builtin {node.func.id}()")
    return found


def _sources() -> list[Path]:
    files = sorted(p for d in SCANNED for p in (REPO / d).rglob("*.py"))
    assert len(files) > 30, "the scan found too few files: wrong repository layout?"
    return files


BAD_SNIPPET = '''
import pickle
import subprocess, os, yaml, torch, numpy as np
from torch import load
a = torch.load("f.pt")
b = torch.load("f.pt", weights_only=False)
c = pickle.loads(b"...")
d = yaml.load(open("c.yaml"))
e = yaml.load(open("c.yaml"), Loader=yaml.FullLoader)
f = yaml.unsafe_load("x: 1")
g = np.load("x.npy", allow_pickle=True)
subprocess.run("ls " + user_input, shell=True)
os.system("rm -rf " + path)
os.execvp("sh", ["sh"])
eval(text)
'''

GOOD_SNIPPET = '''
import yaml, torch, numpy as np, subprocess
a = torch.load("f.pt", map_location="cpu", weights_only=True)
d = yaml.safe_load(open("c.yaml"))
e = yaml.load(open("c.yaml"), Loader=yaml.SafeLoader)
g = np.load("x.npy", allow_pickle=False)
subprocess.run(["ls", path], check=True)
model.eval()
'''


def test_scanner_flags_each_violation_and_passes_safe_code():
    found = scan_source(BAD_SNIPPET)
    expected = ["imports pickle", "from torch import load", "torch.load without weights_only=True",
                "torch.load without weights_only=True", "pickle.loads", "yaml.load without SafeLoader",
                "yaml.load without SafeLoader", "yaml.unsafe_load", "np.load with allow_pickle=True",
                "subprocess.run with shell=True", "os.system", "os.execvp", "builtin eval()"]
    assert sorted(f.split(": ", 1)[1] for f in found) == sorted(expected), found
    assert scan_source(GOOD_SNIPPET) == []


def test_code_base_has_no_unsafe_loads_or_shell_strings():
    problems = [p for f in _sources() for p in scan_source(f.read_text(encoding="utf-8"), str(f.relative_to(REPO)))]
    assert problems == [], "\n".join(problems)


def test_every_textual_torch_load_is_one_the_scanner_saw():
    """A plain grep cross-check: each ``torch.load(`` in code (not in comments or docstrings) is a call the
    AST scan inspected, so no spelling slips past it."""
    for f in _sources():
        text = f.read_text(encoding="utf-8")
        calls = [n for n in ast.walk(ast.parse(text)) if isinstance(n, ast.Call) and _dotted(n.func) == "torch.load"]
        code_lines = {n.lineno for n in calls}
        for i, line in enumerate(text.splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"\btorch\s*\.\s*load\s*\(", code) and not _in_string(text, i):
                assert i in code_lines, f"{f}:{i}: torch.load( the scan did not see"
        for n in calls:
            assert _is_true(_kw(n, "weights_only")), f"{f}:{n.lineno}"


def _in_string(text: str, lineno: int) -> bool:
    """Whether line ``lineno`` lies inside a string literal (docstrings mention torch.load)."""
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.lineno <= lineno <= node.end_lineno:
            return True
    return False


# ------------------------------------------------------------------------------------------ YAML
def test_yaml_python_tag_is_refused_without_running(tmp_path):
    from pdmcli.config import resolve_config
    from pdmcli.configtools import load_yaml
    from pdmcli.rundir import RunDir

    marker = tmp_path / "PWNED"
    payload = f"seed: !!python/object/apply:os.mkdir ['{marker}']\n"
    (tmp_path / "evil.yaml").write_text(payload)
    with pytest.raises(ConfigError, match="is not valid YAML"):
        resolve_config([str(tmp_path / "evil.yaml")])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(payload)  # a tampered run directory
    with pytest.raises(ConfigError, match="is not valid YAML"):
        RunDir(run).saved_config()
    assert not marker.exists()
    (tmp_path / "ok.yaml").write_text("seed: 7\n")
    assert load_yaml(str(tmp_path / "ok.yaml")) == {"seed": 7}  # the same loader reads plain YAML


# ------------------------------------------------------------------------------------------ dataset paths
@pytest.fixture(scope="module")
def pix3d_clean(tmp_path_factory):
    from pdmcli.data.synth import synthesize

    root = tmp_path_factory.mktemp("sec") / "pix3d"
    synthesize(root, "pix3d", categories=("chair",), per_category=3, seed=1)
    return root


@pytest.fixture(scope="module")
def r2n2_clean(tmp_path_factory):
    from pdmcli.data.synth import synthesize

    root = tmp_path_factory.mktemp("sec") / "r2n2"
    synthesize(root, "r2n2", categories=("chair",), per_category=3, seed=1, views=1)
    return root


def _pix3d_escape(src: Path, tmp: Path, field: str, how: str) -> Path:
    """A copy of ``src`` whose first entry's ``field`` names a valid copy of its file outside the root."""
    root = tmp / "root"
    shutil.copytree(src, root)
    entries = json.loads((root / "pix3d.json").read_text())
    inside = root / entries[0][field]
    outside = tmp / "outside" / inside.name
    outside.parent.mkdir()
    shutil.copy(inside, outside)
    if how == "dotdot":
        entries[0][field] = f"../outside/{inside.name}"
    elif how == "absolute":
        entries[0][field] = str(outside)
    else:  # a symlink inside the root that points out of it
        link = root / Path(entries[0][field]).parent / f"link{inside.suffix}"
        link.symlink_to(outside)
        entries[0][field] = link.relative_to(root).as_posix()
    (root / "pix3d.json").write_text(json.dumps(entries))
    return root


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink"])
@pytest.mark.parametrize("field", ["img", "mask", "model"])
def test_pix3d_paths_stay_inside_the_root(pix3d_clean, tmp_path, field, how):
    from pdmcli.data.config import DataConfig
    from pdmcli.data.pix3d import build_index

    root = _pix3d_escape(pix3d_clean, tmp_path, field, how)
    index = build_index(root, DataConfig(dataset="pix3d"))
    assert len(index.entries) == 2  # the other two photos
    (skip,) = index.skipped
    assert skip.reason.endswith("path leaves the dataset root") and f"{field} " in skip.reason, skip


def test_resolve_inside_by_hand(tmp_path):
    from pdmcli.data.records import resolve_inside

    root = tmp_path / "root"
    (root / "a").mkdir(parents=True)
    (root / "a" / "f.txt").write_text("x")
    (tmp_path / "secret.txt").write_text("s")
    (root / "a" / "out").symlink_to(tmp_path)  # a directory symlink leaving the root
    (root / "a" / "in").symlink_to(root / "a")  # one that stays inside is fine
    assert resolve_inside(root, "a/f.txt", "img") == (root / "a" / "f.txt").resolve()
    assert resolve_inside(root, "a/in/f.txt", "img") == (root / "a" / "f.txt").resolve()
    assert resolve_inside(root, "a/../a/f.txt", "img") == (root / "a" / "f.txt").resolve()
    for bad in ("../secret.txt", "a/../../secret.txt", str(tmp_path / "secret.txt"), "a/out/secret.txt",
                "/etc/passwd"):
        with pytest.raises(DataError, match="path leaves the dataset root"):
            resolve_inside(root, bad, "img")
    with pytest.raises(DataError, match="missing path"):
        resolve_inside(root, "", "img")


@pytest.mark.parametrize("name", ["../../../../../outside.png", "/OUTSIDE/outside.png", "sub/../00.png"])
def test_r2n2_renderings_txt_cannot_leave_its_folder(r2n2_clean, tmp_path, name):
    from pdmcli.data.config import DataConfig
    from pdmcli.data.preprocess import preprocess

    root = tmp_path / "root"
    shutil.copytree(r2n2_clean, root)
    rdir = sorted((root / "ShapeNetRendering").rglob("rendering"))[0]
    outside = tmp_path / "OUTSIDE"
    outside.mkdir()
    shutil.copy(rdir / "00.png", outside / "outside.png")  # a valid render: only the check stops it
    name = name.replace("/OUTSIDE", str(outside))
    (rdir / "renderings.txt").write_text(name + "\n")
    rep = preprocess("r2n2", root, tmp_path / "data", cfg=DataConfig(num_points=64, image_size=32))
    assert rep.total == 2
    (skip,) = rep.skipped
    assert "is not a file name in this folder (path leaves the dataset root)" in skip.reason, skip


def test_r2n2_split_file_ids_cannot_leave_the_root(r2n2_clean, tmp_path):
    from pdmcli.data.config import DataConfig
    from pdmcli.data.r2n2 import build_index

    root = tmp_path / "root"
    shutil.copytree(r2n2_clean, root)
    syn = sorted(p.name for p in (root / "ShapeNetRendering").iterdir())[0]
    ids = sorted(p.name for p in (root / "ShapeNetRendering" / syn).iterdir())
    # An object folder outside the root, reachable by ../ from the category folder.
    shutil.copytree(root / "ShapeNetRendering" / syn / ids[0], tmp_path / "escaped")
    split = {"train": {syn: {i: 1 for i in ids[1:]}}, "test": {syn: {"../../../escaped": 1, ids[0]: 1}}}
    (root / "R2N2_split.json").write_text(json.dumps(split))
    shutil.rmtree(root / "splits", ignore_errors=True)
    index = build_index(root, DataConfig(dataset="r2n2"))
    assert sorted(e.object_key.split("_", 1)[1] for e in index.entries) == sorted(ids)
    assert [s.reason for s in index.skipped] == ["listed in the split file but has no rendering folder"]


def test_meshes_folder_skips_a_symlink_leaving_the_root(tmp_path):
    import trimesh

    from pdmcli.data.config import DataConfig
    from pdmcli.data.meshes import build_index

    root = tmp_path / "meshes"
    (root / "box").mkdir(parents=True)
    trimesh.creation.box().export(root / "box" / "a.obj")
    trimesh.creation.box(extents=(1, 2, 3)).export(tmp_path / "outside.obj")
    (root / "box" / "b.obj").symlink_to(tmp_path / "outside.obj")
    index = build_index(root, DataConfig(dataset="meshes"))
    assert [o.source for o in index.objects] == ["box/a.obj"]
    assert [(s.source, s.reason) for s in index.skipped] == [("box/b.obj", "path leaves the dataset root")]


def test_preprocessed_arrays_are_never_unpickled(tmp_path):
    """An npz holding an object array (a pickle inside) in RUN/data is refused, not executed."""
    from pdmcli.data.preprocess import read_npz

    marker = tmp_path / "PWNED"

    class Payload:
        def __reduce__(self):
            import os

            return (os.mkdir, (str(marker),))

    arr = np.empty(1, dtype=object)
    arr[0] = Payload()
    np.savez(tmp_path / "evil.npz", points=arr)
    assert read_npz(tmp_path / "evil.npz") is None  # treated as a damaged file
    assert not marker.exists()
