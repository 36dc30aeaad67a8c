"""The ``pdm`` command line: a Typer app whose sub-commands are the discovered stages.

Built-in commands: ``pdm stages`` (every stage and one-shot command, and the distribution it came from) and
``pdm status --run DIR`` (the run's manifest). Everything else comes from the entry-point group ``pdmcli.stages``:
run-directory :class:`~pdmcli.stage.Stage` objects and one-shot :class:`~pdmcli.stage.Command` objects alike.

Errors: a :class:`~pdmcli.errors.UserError` prints one line and exits with code 2 (``--debug`` shows the
traceback); usage errors exit 2 as usual; ``--quiet``/``--verbose``/``--debug`` are accepted anywhere.
"""

from __future__ import annotations

import sys
import traceback
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Annotated, Optional

import typer

try:  # recent Typer versions vendor click as typer._click; older ones use the click package
    from typer import _click as click  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover
    import click
from rich.table import Table

from . import __version__
from .console import UI, fit_table
from .errors import UserError
from .stage import discover_stages, get_ui as _ui

_GLOBAL_FLAGS = {"--debug": "debug", "--quiet": "quiet", "-q": "quiet", "--verbose": "verbose", "-v": "verbose"}




def build_app() -> tuple[typer.Typer, list[str], list]:
    """The Typer app with every discovered stage. Returns (app, conflicts, broken)."""
    app = typer.Typer(name="pdm", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                      help="Point Diffusion Mamba: one photo of an object in, a 3D point cloud out.\n\n"
                           "Pipeline: synth -> preprocess -> train (+ --prior) -> sample -> eval -> visualize; "
                           "or `pdm demo` for all of it on synthetic data. Global flags: --quiet, --verbose, "
                           "--debug (show tracebacks).",
                      context_settings={"help_option_names": ["-h", "--help"]})
    stages, broken, conflicts = discover_stages()

    @app.callback(invoke_without_command=True)
    def _root(ctx: typer.Context,
              version: Annotated[bool, typer.Option("--version", help="Print the version and exit.")] = False,
              quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only warnings and errors.")] = False,
              verbose: Annotated[bool, typer.Option("--verbose", "-v", help="More detail.")] = False,
              debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks of errors.")] = False) -> None:
        if version:
            typer.echo(f"pdm {__version__}")
            raise typer.Exit(0)
        if ctx.invoked_subcommand is None:
            typer.echo(ctx.get_help())
            raise typer.Exit(0)

    @app.command("stages", help="List every stage and one-shot command with the distribution it came from."
                                "\n\nExample: pdm stages")
    def _stages(ctx: typer.Context) -> None:
        ui = _ui(ctx)
        table = Table(title="pdm stages (stage: runs in a run directory, resumable; command: one-shot)")
        for col in ("command", "kind", "distribution", "entry point", "reads", "writes", "summary"):
            table.add_column(col)
        # Run-directory stages first, then the one-shot commands; by name within each kind.
        for d in sorted(stages, key=lambda d: (d.kind != "stage", d.stage.name)):
            s = d.stage
            table.add_row(s.name, d.kind, d.distribution, d.entry_point,
                          ", ".join(getattr(s, "reads", ())) or "-", ", ".join(getattr(s, "writes", ())) or "-",
                          s.help)
        ui.console.print(fit_table(table, ui.console))
        for b in broken:
            ui.warn(f"stage '{b.name}' from distribution '{b.distribution}' failed to load: {b.error}")

    @app.command("status", no_args_is_help=True, help="Show a run directory's stages (status, config hash, times, outputs).\n\n"
                                "Example: pdm status --run runs/demo")
    def _status(ctx: typer.Context,
                run: Annotated[Path, typer.Option("--run", "-r", help="Run directory.")]) -> None:
        from .rundir import RunDir, demo_run

        ui = _ui(ctx)
        rd = RunDir(run)
        inner = demo_run(run)
        if inner is not None:
            ui.line(f"{run} is the folder of pdm demo: showing its run, {inner}")
            rd = RunDir(inner)
        if not rd.path.is_dir():
            raise UserError(f"run directory {run} does not exist; pass the --run of an earlier pdm command")
        man = rd.manifest()
        table = Table(title=f"run {rd.path}")
        for col in ("stage key", "status", "config hash", "started", "ended", "seconds", "outputs"):
            table.add_column(col)
        colors = {"done": "green", "running": "cyan", "failed": "red", "interrupted": "yellow"}
        for key, e in man["stages"].items():
            st = e.get("status", "?")
            outs = e.get("outputs") or {}
            # a training continued to more steps: "train.steps 4000 -> 16000" (each growth on record)
            grown = {}
            for g in e.get("extended") or []:
                grown.setdefault(g["key"], [g["from"]]).append(g["to"])
            st_text = f"[{colors.get(st, 'white')}]{st}[/]" + "".join(
                f", extended {k} {' -> '.join(map(str, v))}" for k, v in grown.items())
            table.add_row(key, st_text, str(e.get("hash", "")),
                          str(e.get("started") or ""), str(e.get("ended") or ""), str(e.get("seconds", "")),
                          ", ".join(f"{k}={v}" for k, v in list(outs.items())[:3]) if isinstance(outs, dict) else "")
        ui.console.print(fit_table(table, ui.console))
        if not man["stages"]:
            ui.info("no stage has run in this directory yet")

    builtin = {"stages", "status"}
    for d in stages:
        s = d.stage
        if s.name in builtin:
            conflicts.append(f"stage '{s.name}' from distribution '{d.distribution}' shadows a built-in command")
            continue
        app.command(s.name, help=f"{s.help}\n\nExample: {s.example}",
                    no_args_is_help=getattr(s, "no_args_is_help", True))(s.cli)
    return app, conflicts, broken


def _flags_as_flags(cmd) -> None:
    """Show on/off options as bare flags in ``--help`` (``--train``, ``--dws/--no-dws``), not with a value type
    (``--train <bool>``): Typer's rich help prints a type for every option unless it has a metavar."""

    params = list(getattr(cmd, "params", []))
    try:  # Typer builds the help option on first use and keeps it; build it now to show it as a flag too
        helper = cmd.get_help_option(SimpleNamespace(help_option_names=["-h", "--help"]))
    except (AttributeError, TypeError):
        helper = None
    for param in params + ([helper] if helper is not None else []):
        if getattr(param, "is_flag", False) and getattr(param, "metavar", None) is None:
            param.metavar = ""
    for sub in getattr(cmd, "commands", {}).values():
        _flags_as_flags(sub)


def _split_global_flags(argv: list[str]) -> tuple[list[str], dict[str, bool]]:
    flags = {"debug": False, "quiet": False, "verbose": False}
    rest: list[str] = []
    for i, arg in enumerate(argv):
        if arg == "--":
            rest += argv[i:]
            break
        if arg in _GLOBAL_FLAGS:
            flags[_GLOBAL_FLAGS[arg]] = True
        else:
            rest.append(arg)
    return rest, flags


def main(argv: Optional[list[str]] = None) -> int:
    """Entry point of the ``pdm`` console script; returns the exit code (and exits with it). OpenMP's wait
    policy is set when the package is imported (``pdmcli/__init__.py``), before torch loads."""
    code = run_cli(sys.argv[1:] if argv is None else argv)
    sys.exit(code)


def _os_error_line(err: OSError) -> str:
    """The one line of an OS error: the path(s) it names, what the system said, and the fix."""
    where = " -> ".join(str(p) for p in (err.filename, err.filename2) if p is not None)
    what = err.strerror or type(err).__name__
    if where:
        return (f"{where}: {what}; check that its folder exists, is a folder and is writable (or choose another "
                "path), then rerun")
    return f"{what} ({type(err).__name__}); check the paths given and rerun"


#: numpy's floating-point overflow warnings ("overflow encountered in cast / multiply / dot"): a number beyond
#: what the computation can hold reached it, and its result (a camera, a cloud, a picture) would be inf / NaN.
#: Inside a command they stop it with one line instead (every input is checked where it enters; this is the net
#: under those checks).
_NUMERIC_OVERFLOW = r"overflow encountered in "


def run_cli(argv: list[str]) -> int:
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=_NUMERIC_OVERFLOW, category=RuntimeWarning)
        return _run_cli(argv)


def _run_cli(argv: list[str]) -> int:
    args, flags = _split_global_flags(list(argv))
    ui = UI(quiet=flags["quiet"], verbose=flags["verbose"])
    try:
        app, conflicts, broken = build_app()
        for b in broken:
            if args[:1] != ["stages"]:
                ui.warn(f"stage '{b.name}' from distribution '{b.distribution}' failed to load: {b.error}")
        if conflicts:
            raise UserError(conflicts[0])
        cmd = typer.main.get_command(app)
        _flags_as_flags(cmd)
        # Non-standalone Typer returns the exit code of a typer.Exit (and turns Ctrl-C into Exit(130)) instead
        # of raising it; a command's own return value (None) means success.
        code = cmd.main(args=args, prog_name="pdm", obj=ui, standalone_mode=False)
        code = code if isinstance(code, int) and not isinstance(code, bool) else 0
        if code == 130:
            ui.err_console.print("[yellow]interrupted[/yellow]: rerun the same command to resume")
        return code
    except UserError as err:
        if flags["debug"]:
            traceback.print_exc()
        ui.err_console.print("[red]error:[/red] ", end="")
        ui.err_console.print(err.cli_message, markup=False, highlight=False, soft_wrap=True)
        return err.exit_code
    except RuntimeWarning as err:
        if flags["debug"]:
            traceback.print_exc()
        ui.err_console.print("[red]error:[/red] ", end="")
        ui.err_console.print(f"a number too large for the computation reached it ({err}); an input holds a value "
                             "far out of range (a camera, a box, a mesh or a cloud): check the numbers given",
                             markup=False, highlight=False, soft_wrap=True)
        return 2
    except OSError as err:
        # An OS error no library code turned into a UserError (a folder that cannot be made, permissions, a
        # file where a folder should be): one line naming the path, never a traceback.
        if flags["debug"]:
            traceback.print_exc()
        ui.err_console.print("[red]error:[/red] ", end="")
        ui.err_console.print(_os_error_line(err), markup=False, highlight=False, soft_wrap=True)
        return 2
    except typer.Exit as err:
        return err.exit_code
    except click.exceptions.NoArgsIsHelpError as err:
        err.show(file=sys.stdout)
        return 0
    except click.ClickException as err:
        err.show()
        return err.exit_code
    except typer.Abort:
        ui.err_console.print("aborted")
        return 1
    except KeyboardInterrupt:
        ui.err_console.print("[yellow]interrupted[/yellow]: rerun the same command to resume")
        return 130
