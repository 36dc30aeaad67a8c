"""The stage and command protocols and plug-in discovery.

A plug-in is a small object — not a base class with behaviour — that the CLI turns into a sub-command. Two
kinds share the entry-point group:

A :class:`Command` (one-shot: ``pdm synth``, ``pdm reconstruct``, ``pdm demo``) does its whole job in ``cli``:

    name             the command name (``pdm <name>``)
    help             one-line summary
    example          an example command line, shown in ``--help``
    cli              a function with Typer-annotated parameters that parses options and does the job
    reads / writes   (optional) what it reads and writes (documentation; ``pdm stages`` shows them)
    no_args_is_help  (optional, default True) False for a command that runs with no arguments (the demo)

A :class:`Stage` is a Command that works in a run directory under :func:`pdmcli.runner.execute` (skip /
resume / refuse / ``--force``, a manifest entry); it adds:

    config_sections  the config sections whose values enter the stage's hash (a change reruns it)
    reads / writes   run-directory paths it reads and writes (required)
    hash_exclude     (optional) dotted config keys left out of the hash: how, not what (e.g. data.workers)
    redo_message     (optional) what the runner says it does when only the stage's ``inputs`` changed
                     (e.g. "re-scoring what changed"; default "rerunning")
    run(ctx)         the work, given a :class:`pdmcli.runner.StageContext`; returns a dict of outputs
                     (its ``cli`` parses options and calls :func:`pdmcli.runner.execute`)

Both are found through the entry-point group ``pdmcli.stages``; the built-in ones are declared in this
project's ``pyproject.toml`` exactly like a third-party package would declare its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Callable, Optional, Protocol, Sequence, runtime_checkable

import typer

from .errors import UserError

if TYPE_CHECKING:
    from .runner import StageContext

ENTRY_POINT_GROUP = "pdmcli.stages"


@runtime_checkable
class Command(Protocol):
    """A one-shot sub-command: no run directory, no manifest entry (see the module docstring)."""

    name: str
    help: str
    example: str

    @property
    def cli(self) -> Callable[..., None]: ...


@runtime_checkable
class Stage(Protocol):
    """A run-directory stage, run by :func:`pdmcli.runner.execute` (see the module docstring)."""

    name: str
    help: str
    example: str
    config_sections: Sequence[str]
    reads: Sequence[str]
    writes: Sequence[str]

    @property
    def cli(self) -> Callable[..., None]: ...

    def run(self, ctx: "StageContext") -> dict[str, Any]: ...


@dataclass
class DiscoveredStage:
    """A loaded plug-in: ``stage`` is a :class:`Stage` or a :class:`Command`."""

    stage: Any
    distribution: str
    entry_point: str

    @property
    def kind(self) -> str:
        """``"stage"`` (runs in a run directory under the runner) or ``"command"`` (one-shot)."""
        return classify(self.stage)[0] or "?"


_COMMAND_MEMBERS = ("name", "help", "example", "cli")
_STAGE_MEMBERS = ("config_sections", "reads", "writes", "run")


def classify(obj: Any) -> tuple[str | None, str]:
    """(kind, problem) of a loaded plug-in object: ``("stage", "")`` for a :class:`Stage`, ``("command", "")``
    for a :class:`Command` without ``run``, else ``(None, what is wrong)``: a member of Command missing, a
    ``cli`` or ``run`` that is not callable, or a ``run`` without the rest of the Stage protocol (a stage that
    forgot e.g. ``config_sections`` is broken, not silently a one-shot command whose ``run`` nobody calls)."""
    missing = [m for m in _COMMAND_MEMBERS if not hasattr(obj, m)]
    if missing:
        return None, f"lacks {', '.join(missing)}"
    if not callable(obj.cli):
        return None, "has a cli that is not callable"
    if not hasattr(obj, "run"):
        return "command", ""
    missing = [m for m in _STAGE_MEMBERS if not hasattr(obj, m)]
    if missing:
        return None, f"has run() but lacks {', '.join(missing)} of the Stage protocol"
    if not callable(obj.run):
        return None, "has a run that is not callable"
    return "stage", ""


@dataclass
class BrokenStage:
    name: str
    distribution: str
    error: str


def discover_stages(group: str = ENTRY_POINT_GROUP) -> tuple[list[DiscoveredStage], list[BrokenStage], list[str]]:
    """Load every stage and command in the entry-point group.

    Returns (found, broken, conflicts): ``found`` holds both kinds (:attr:`DiscoveredStage.kind`); a plug-in
    whose import fails, or that provides neither protocol, is reported in ``broken`` (the rest still load); two
    plug-ins with the same name produce a conflict message naming both distributions.
    """

    found: list[DiscoveredStage] = []
    broken: list[BrokenStage] = []
    seen: dict[str, DiscoveredStage] = {}
    conflicts: list[str] = []
    eps = sorted(entry_points(group=group), key=lambda e: (e.name, e.value))
    done_values: set[tuple[str, str]] = set()
    for ep in eps:
        dist = ep.dist.name if getattr(ep, "dist", None) is not None else "?"
        if (ep.value, dist) in done_values:  # the same dist seen twice on sys.path (editable + source)
            continue
        done_values.add((ep.value, dist))
        try:
            obj = ep.load()
        except Exception as err:  # a broken plug-in must not break the CLI
            broken.append(BrokenStage(ep.name, dist, f"{type(err).__name__}: {err}"))
            continue
        kind, problem = classify(obj)
        if kind is None:
            broken.append(BrokenStage(ep.name, dist, f"{ep.value} {problem}: a plug-in provides the Command protocol "
                                      "(name, help, example, cli) or the Stage protocol (those + config_sections, "
                                      "reads, writes, run)"))
            continue
        if obj.name in seen:
            other = seen[obj.name]
            if other.entry_point == ep.value:
                continue
            conflicts.append(f"two stages are named '{obj.name}': {other.entry_point} from distribution "
                             f"'{other.distribution}' and {ep.value} from distribution '{dist}'; uninstall one")
            continue
        d = DiscoveredStage(obj, dist, ep.value)
        seen[obj.name] = d
        found.append(d)
    return found, broken, conflicts


# ---------------------------------------------------------------------------------------------------------------
# Shared CLI option types, so every stage spells them the same way.
RunOption = Annotated[Path, typer.Option("--run", "-r", help="Run directory (created if missing).")]
ConfigOption = Annotated[Optional[list[str]], typer.Option(
    "--config", "-c", help="YAML config file or preset name in configs/ (repeatable; later files win).")]
SetOption = Annotated[Optional[list[str]], typer.Option(
    "--set", "-s", help="Override one config value, e.g. --set train.lr=3e-4 (repeatable).")]
ForceOption = Annotated[bool, typer.Option(
    "--force", help="Start this stage afresh even if it finished or ran with another config.")]
SplitOption = Annotated[str, typer.Option("--split", help="Training fraction: 10pct, 50pct, 100pct or any Npct.")]


def get_ui(ctx: typer.Context):
    """The UI (verbosity, consoles) the CLI attached to the Typer context; a default one outside the CLI."""
    from .console import UI

    obj = ctx.find_root().obj if ctx is not None else None
    return obj if isinstance(obj, UI) else UI()


def check_count(option: str, value: int | float | None, *, minimum: int = 1, example: str = "") -> None:
    """Refuse a numeric CLI option below ``minimum`` with a one-line UserError (instead of letting a config
    default silently stand in for it: ``--steps 0`` would otherwise mean "the sampler's default")."""

    if value is not None and value < minimum:
        what = "a positive number" if minimum == 1 else f">= {minimum}"
        raise UserError(f"{option} {value:g} must be {what}" + (f", e.g. {example}" if example else ""))
