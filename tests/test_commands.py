"""The two plug-in kinds: run-directory ``Stage`` objects and one-shot ``Command`` objects, found through one
entry-point group; discovery tells them apart and reports what a broken one lacks; ``pdm stages`` lists both."""

from __future__ import annotations

import importlib
import sys
import textwrap
from pathlib import Path

import pytest

from pdmcli.stage import Command, Stage, classify, discover_stages

GROUP = "pdmcli.test_plugins"   # a private group: the tests' fake plug-ins never meet the real CLI's

PLUGINS = textwrap.dedent('''
    import typer

    class Echo:                                   # a one-shot command: no run, no config_sections
        name = "echo"
        help = "Print a word."
        example = "pdm echo --word hi"

        @property
        def cli(self):
            def command(word: str = "hi") -> None:
                print(f"echo:{word}")
            return command

    class Counter:                                # a run-directory stage
        name = "counter"
        help = "Count."
        example = "pdm counter --run r"
        config_sections = ("seed",)
        reads = ()
        writes = ("counter/",)

        @property
        def cli(self):
            return lambda: None

        def run(self, ctx):
            return {}

    class NoCli:
        name = "nocli"
        help = "Has no cli."
        example = "pdm nocli"

    class CliNone(Echo):
        name = "clinone"
        cli = None

    class HalfStage(Echo):                        # run() but no config_sections / reads / writes
        name = "half"

        def run(self, ctx):
            return {}

    ECHO, COUNTER, NOCLI, CLINONE, HALF = Echo(), Counter(), NoCli(), CliNone(), HalfStage()
''')


def _dist(root: Path, name: str, entry_points: str) -> None:
    info = root / f"{name.replace('-', '_')}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(entry_points)


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    root = tmp_path / "site"
    root.mkdir()
    (root / "fake_plugins.py").write_text(PLUGINS)
    names = {"echo": "ECHO", "counter": "COUNTER", "nocli": "NOCLI", "clinone": "CLINONE", "half": "HALF"}
    _dist(root, "pdm-fakes", f"[{GROUP}]\n" + "".join(f"{k} = fake_plugins:{v}\n" for k, v in names.items()))
    _dist(root, "pdm-echo-only", "[pdmcli.stages]\necho = fake_plugins:ECHO\nnocli = fake_plugins:NOCLI\n")
    monkeypatch.syspath_prepend(str(root))
    importlib.invalidate_caches()
    sys.modules.pop("fake_plugins", None)
    yield root
    sys.modules.pop("fake_plugins", None)


def test_discovery_tells_commands_from_stages_and_names_what_a_broken_one_lacks(plugins):
    found, broken, conflicts = discover_stages(GROUP)
    assert conflicts == []
    assert {d.stage.name: d.kind for d in found} == {"echo": "command", "counter": "stage"}
    errors = {b.name: b.error for b in broken}
    assert set(errors) == {"nocli", "clinone", "half"}
    assert "fake_plugins:NOCLI lacks cli:" in errors["nocli"]
    assert "fake_plugins:CLINONE has a cli that is not callable:" in errors["clinone"]
    assert "fake_plugins:HALF has run() but lacks config_sections, reads, writes of the Stage protocol" in errors["half"]
    assert all("Command protocol (name, help, example, cli)" in e for e in errors.values())


def test_classify_follows_the_protocols():
    from types import SimpleNamespace as NS

    cli = lambda: None  # noqa: E731
    command = NS(name="c", help="h", example="e", cli=cli)
    stage = NS(name="s", help="h", example="e", cli=cli, config_sections=(), reads=(), writes=(), run=cli)
    assert classify(command) == ("command", "") and classify(stage) == ("stage", "")
    # classify is the protocols' membership test plus callability (isinstance on a Protocol checks names only).
    assert isinstance(command, Command) and not isinstance(command, Stage)
    assert isinstance(stage, Command) and isinstance(stage, Stage)
    assert classify(NS(name="x", help="h", cli=cli)) == (None, "lacks example")
    assert classify(NS(**{**vars(stage), "run": 3})) == (None, "has a run that is not callable")


def test_builtin_one_shot_commands_are_commands_and_the_rest_stages():
    """synth, reconstruct and demo never run under pdmcli.runner.execute (demo drives the other stages through
    the CLI): they are Commands, with no run() to call; every run-directory stage is a Stage."""
    found, broken, _ = discover_stages()
    kinds = {d.stage.name: d.kind for d in found if d.distribution == "pdm-recon"}
    if not kinds:
        pytest.skip("pdm is not installed (no entry points)")
    assert not [b for b in broken if b.distribution == "pdm-recon"]
    assert kinds == {"synth": "command", "reconstruct": "command", "demo": "command", "mesh": "command",
                     "view": "command", "export": "command", "preprocess": "stage",
                     "train": "stage", "sample": "stage", "eval": "stage", "visualize": "stage"}
    for d in found:
        if d.kind == "command" and d.distribution == "pdm-recon":
            assert not hasattr(d.stage, "run") and not hasattr(d.stage, "config_sections"), d.stage.name


def test_pdm_stages_lists_a_plugin_command_and_it_runs(plugins, capsys, monkeypatch):
    from pdmcli.cli import run_cli

    monkeypatch.setenv("COLUMNS", "250")  # one table row per line
    capsys.readouterr()
    assert run_cli(["stages"]) == 0
    out = capsys.readouterr()
    rows = {ln.split("│")[1].strip(): ln for ln in out.out.splitlines() if ln.count("│") > 2}
    assert "│ command " in rows["echo"] and "pdm-echo-only" in rows["echo"]
    assert "│ command " in rows["reconstruct"] and "│ stage " in rows["train"]
    assert "nocli" not in rows and "fake_plugins:NOCLI lacks cli" in out.err
    assert run_cli(["echo", "--word", "ok"]) == 0
    assert "echo:ok" in capsys.readouterr().out
