"""The CLI: stage discovery through entry points (a fake third-party plug-in, a broken one, a duplicate),
one-line errors with exit code 2, and the runner's skip / refuse / --force / resume behaviour."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pdmcli.cli import run_cli

REPO = Path(__file__).resolve().parent.parent

PLUGIN = textwrap.dedent('''
    """A third-party stage: writes RUN/hello/greeting.txt; counts its runs in RUN/hello/count."""
    from pathlib import Path
    from typing import Annotated
    import typer
    from pdmcli.stage import ConfigOption, ForceOption, RunOption, SetOption, get_ui

    class Hello:
        name = "hello"
        help = "Say hello into the run directory."
        example = "pdm hello --run runs/x --who world"
        config_sections = ("seed", "train")
        hash_exclude = ("train.num_workers",)
        reads = ()
        writes = ("hello/",)

        @property
        def cli(self):
            def command(ctx: typer.Context, run: RunOption,
                        who: Annotated[str, typer.Option(help="whom to greet")] = "world",
                        config: ConfigOption = None, set_: SetOption = None, force: ForceOption = False):
                from pdmcli.runner import execute
                execute(self, run=run, config_files=config, overrides=set_, force=force, ui=get_ui(ctx),
                        params={"who": who}, clean=["hello"])
            return command

        def run(self, ctx):
            out = ctx.path("hello")
            out.mkdir(parents=True, exist_ok=True)
            count = out / "count"
            n = int(count.read_text()) + 1 if count.exists() else 1
            count.write_text(str(n))
            import os
            if os.environ.get("HELLO_FAIL"):
                raise RuntimeError("simulated crash")
            (out / "greeting.txt").write_text(f"hello {ctx.params['who']} seed={ctx.config.seed}")
            return {"greeting": str(out / "greeting.txt")}

    STAGE = Hello()
''')


def _dist(root: Path, name: str, entry_points: str, module: str | None = None, code: str = "") -> None:
    info = root / f"{name.replace('-', '_')}-1.0.dist-info"  # wheel-style (normalised) folder name
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(entry_points)
    if module:
        (root / f"{module}.py").write_text(code)


@pytest.fixture
def plugin_path(tmp_path, monkeypatch):
    root = tmp_path / "site"
    _dist(root, "pdm-hello", "[pdmcli.stages]\nhello = hello_stage:STAGE\n", "hello_stage", PLUGIN)
    monkeypatch.syspath_prepend(str(root))
    import importlib

    importlib.invalidate_caches()
    sys.modules.pop("hello_stage", None)
    return root


def _env(extra_path: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(extra_path), env.get("PYTHONPATH", "")])
    env["COLUMNS"] = "250"  # keep rich tables on one line per row
    return env


def test_installed_console_script_lists_builtin_and_plugin_stages(plugin_path, pdm_exe):
    out = subprocess.run([*pdm_exe, "stages"], capture_output=True, text=True, env=_env(plugin_path),
                         cwd=plugin_path)
    assert out.returncode == 0, out.stderr
    assert "hello" in out.stdout and "pdm-hello" in out.stdout
    assert "preprocess" in out.stdout and "pdm-recon" in out.stdout  # built-ins, from our distribution
    help_out = subprocess.run([*pdm_exe, "--help"], capture_output=True, text=True, env=_env(plugin_path))
    assert help_out.returncode == 0 and "hello" in help_out.stdout


def test_plugin_stage_runs_and_skips_when_unchanged(plugin_path, tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(["hello", "--run", str(run), "--who", "alice"]) == 0
    assert (run / "hello" / "greeting.txt").read_text() == "hello alice seed=42"
    man = json.loads((run / "manifest.json").read_text())
    assert man["stages"]["hello"]["status"] == "done"
    assert (run / "config.yaml").read_text().startswith("#")
    # Same config, same params: skipped (the stage body does not run again).
    assert run_cli(["hello", "--run", str(run), "--who", "alice"]) == 0
    assert (run / "hello" / "count").read_text() == "1"
    assert "skip" in capsys.readouterr().out


def test_changed_config_is_refused_then_force_restarts(plugin_path, tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(["hello", "--run", str(run)]) == 0
    before = (run / "hello" / "greeting.txt").read_text()
    capsys.readouterr()
    code = run_cli(["hello", "--run", str(run), "--set", "seed=7"])
    err = capsys.readouterr().err
    assert code == 2 and "changed: seed" in err and "--force" in err and "Traceback" not in err
    assert (run / "hello" / "greeting.txt").read_text() == before  # nothing already written is lost
    assert run_cli(["hello", "--run", str(run), "--set", "seed=7", "--force"]) == 0
    assert (run / "hello" / "greeting.txt").read_text() == "hello world seed=7"
    assert (run / "hello" / "count").read_text() == "1"  # --force cleaned the stage's outputs first


def test_hash_exclude_keys_do_not_block_a_skip(plugin_path, tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(["hello", "--run", str(run)]) == 0
    assert run_cli(["hello", "--run", str(run), "--set", "train.num_workers=3"]) == 0
    assert "skip" in capsys.readouterr().out
    assert run_cli(["hello", "--run", str(run), "--set", "train.lr=0.5"]) == 2
    assert "changed: train.lr" in capsys.readouterr().err


def test_failed_stage_resumes_with_the_same_command(plugin_path, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setenv("HELLO_FAIL", "1")
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_cli(["hello", "--run", str(run)])
    entry = json.loads((run / "manifest.json").read_text())["stages"]["hello"]
    assert entry["status"] == "failed" and "simulated crash" in entry["error"]
    monkeypatch.delenv("HELLO_FAIL")
    capsys.readouterr()
    assert run_cli(["hello", "--run", str(run)]) == 0
    assert "resume" in capsys.readouterr().out
    assert (run / "hello" / "count").read_text() == "2"  # resumed in place, not cleaned
    assert json.loads((run / "manifest.json").read_text())["stages"]["hello"]["status"] == "done"


def test_unknown_config_key_is_one_line_exit_2(plugin_path, tmp_path, capsys):
    code = run_cli(["hello", "--run", str(tmp_path / "r"), "--set", "train.lrr=3"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "train.lrr" in err and "did you mean 'train.lr'" in err
    assert not (tmp_path / "r" / "manifest.json").exists()


def test_debug_flag_shows_traceback(plugin_path, tmp_path, capsys):
    code = run_cli(["hello", "--run", str(tmp_path / "r"), "--set", "train.lrr=3", "--debug"])
    assert code == 2 and "Traceback" in capsys.readouterr().err


def test_broken_plugin_warns_and_cli_still_works(tmp_path, pdm_exe):
    root = tmp_path / "site"
    _dist(root, "pdm-broken", "[pdmcli.stages]\nbroken = broken_stage:STAGE\n", "broken_stage",
          "raise ImportError('needs libfoo')\n")
    out = subprocess.run([*pdm_exe, "status", "--run", str(tmp_path / "nowhere")], capture_output=True, text=True,
                         env=_env(root))
    assert out.returncode == 2 and "does not exist" in out.stderr
    assert "pdm-broken" in out.stderr and "needs libfoo" in out.stderr
    listing = subprocess.run([*pdm_exe, "stages"], capture_output=True, text=True, env=_env(root))
    assert listing.returncode == 0 and "preprocess" in listing.stdout and "needs libfoo" in listing.stderr


def test_two_stages_with_the_same_name_is_an_error_naming_both(plugin_path, tmp_path, pdm_exe):
    root2 = tmp_path / "site2"
    _dist(root2, "pdm-hello-fork", "[pdmcli.stages]\nhello = hello_fork:STAGE\n", "hello_fork", PLUGIN)
    env = _env(plugin_path)
    env["PYTHONPATH"] = os.pathsep.join([str(root2), env["PYTHONPATH"]])
    out = subprocess.run([*pdm_exe, "stages"], capture_output=True, text=True, env=env)
    assert out.returncode == 2
    assert "pdm-hello" in out.stderr and "pdm-hello-fork" in out.stderr and "'hello'" in out.stderr


def test_python_m_alias(tmp_path):
    out = subprocess.run([sys.executable, "-m", "pdmcli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("pdm ")


def test_status_table(plugin_path, tmp_path, capsys):
    run = tmp_path / "run"
    run_cli(["hello", "--run", str(run)])
    capsys.readouterr()
    assert run_cli(["status", "--run", str(run)]) == 0
    out = capsys.readouterr().out
    assert "hello" in out and "done" in out


def test_ctrl_c_in_a_stage_returns_130_and_marks_interrupted(plugin_path, tmp_path, capsys, monkeypatch):
    """A KeyboardInterrupt inside a stage must reach the caller as exit 130 (pdm demo stops on it)."""
    import hello_stage

    def interrupted(self, ctx):
        raise KeyboardInterrupt

    monkeypatch.setattr(hello_stage.Hello, "run", interrupted)
    run = tmp_path / "run"
    assert run_cli(["hello", "--run", str(run)]) == 130
    assert "rerun the same command to resume" in capsys.readouterr().err
    assert json.loads((run / "manifest.json").read_text())["stages"]["hello"]["status"] == "interrupted"


def test_threads_config_sets_torch_threads_and_stays_out_of_the_hash(tmp_path):
    import torch

    from pdmcli.console import UI
    from pdmcli.runner import execute

    class Probe:
        name = "probe"
        config_sections = ("seed",)
        seen: list[int] = []

        def run(self, ctx):
            self.seen.append(torch.get_num_threads())
            return {}

    before = torch.get_num_threads()
    try:
        stage = Probe()
        execute(stage, run=tmp_path / "r", overrides=["threads=1"], key="probe", ui=UI(quiet=True))
        assert stage.seen == [1]
        # Another thread count is not another config: the finished stage is skipped, not refused.
        res = execute(stage, run=tmp_path / "r", overrides=["threads=2"], key="probe", ui=UI(quiet=True))
        assert stage.seen == [1] and res.skipped
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("argv", [["--help"], ["sample", "--help"], ["reconstruct", "--help"]])
def test_help_loads_no_heavy_library(argv):
    """``pdm --help`` (every stage's module loaded) and a command's ``--help`` import none of the heavy libraries
    (docs/design.md section 8: they stay inside the functions that need them), in a fresh interpreter."""
    code = ("import contextlib, io, sys\nfrom pdmcli.cli import run_cli\n"
            f"with contextlib.redirect_stdout(io.StringIO()):\n    assert run_cli({argv!r}) == 0\n"
            "print(','.join(m for m in ('torch', 'numpy', 'PIL', 'scipy', 'trimesh', 'open3d', 'cv2') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == ""
