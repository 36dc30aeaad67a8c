"""``pdm demo``: the whole pipeline on built-in synthetic data, sized for a laptop CPU.

synth -> preprocess -> train (10pct, 100pct) -> train --prior (each split's own) -> sample (DDIM + DWS; and the
reference sets: each object from another object's photo, and the prior alone) -> eval -> visualize.

By default the four trainings are replaced by the weights shipped with the package (:mod:`pdmcli.inference.demo_weights`:
trained by ``bench/release/make_demo_weights.py`` with these same commands on exactly this data, for longer than a demo
can wait), so the demo shows in about a minute what the model does when trained; ``--train`` trains from
scratch within ``--minutes`` instead. The results table's model row says which of the two ran.

Each step is the same command a user would type (run in-process through :func:`pdmcli.cli.run_cli`), so the
demo exercises exactly the user's code path, and rerunning it skips what is finished and resumes what was
interrupted. ``--minutes`` scales the training steps from the preset's budget (``demo.minutes``: 10 for the
demo preset, 1 for tiny; the default is the preset's own; recorded in
``OUT/demo.json`` so that a rerun with the same budget resumes instead of being refused).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from pdmcli.stage import get_ui

class DemoCommand:
    """The one-shot ``pdm demo`` (a :class:`pdmcli.stage.Command`): it drives the stages through the CLI itself,
    so it has no ``run`` and no config hash of its own."""

    name = "demo"
    help = "Run the whole pipeline on built-in synthetic data and print the results table."
    example = ("pdm demo --out runs/demo   (with the shipped weights: about 4 minutes on 2 CPU cores; --train: "
               "about 10 minutes; a rerun skips what is finished)\n\n"
               "pdm reconstruct photo.jpg --run runs/demo --category chair   (then: your own photo)")
    reads: tuple[str, ...] = ()
    writes = ("OUT/data/", "OUT/run/")
    no_args_is_help = False

    @property
    def cli(self):
        stage = self

        def demo(ctx: typer.Context,
                 out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the data and the run.")]
                 = Path("runs/demo"),
                 minutes: Annotated[Optional[float], typer.Option(
                     "--minutes", "-m", help="Time budget; scales the training steps (default: the preset's, "
                     "10 for demo).")] = None,
                 preset: Annotated[str, typer.Option(
                     "--preset", help="Config preset for the run (demo; tiny for a one-minute smoke run).")] = "demo",
                 per_category: Annotated[Optional[int], typer.Option(
                     "--per-category", help="Synthetic objects per category (preset default).")] = None,
                 train: Annotated[bool, typer.Option(
                     "--train", help="Train the models from scratch (--minutes) instead of using the shipped "
                                     "demo weights.")] = False) -> None:
            stage.run_demo(out, minutes=minutes, preset=preset, per_category=per_category, train=train,
                           ui=get_ui(ctx))

        return demo

    # ----------------------------------------------------------------------------------------------------------
    def run_demo(self, out: Path, *, minutes: float | None, preset: str, per_category: int | None, ui: Any,
                 train: bool = False) -> dict:
        from pdmcli.inference import demo_weights
        from pdmcli.atomic import write_json
        from pdmcli.checkpoint import list_checkpoints
        from pdmcli.cli import run_cli
        from pdmcli.config import find_config_file, resolve_config
        from pdmcli.errors import UserError
        from pdmcli.rundir import DEMO_PLAN, DEMO_RUN, RunDir

        if minutes is not None and minutes <= 0:
            raise UserError(f"--minutes {minutes} must be > 0, e.g. --minutes 10")
        if per_category is not None and per_category < 1:
            # 0 would otherwise mean "the preset's default" (``per_category or d.per_category`` below)
            raise UserError(f"--per-category {per_category} must be a positive number, e.g. --per-category 6")
        preset_path = find_config_file(preset)
        cfg = resolve_config([preset_path])
        d = cfg.demo
        n_obj = int(per_category or d.per_category)
        minutes_given = minutes is not None
        minutes = d.minutes if minutes is None else minutes
        scale = minutes / d.minutes
        prior_steps = max(10, round(d.prior_steps * scale))
        steps = {**{split: max(10, round(n * scale)) for split, n in d.split_steps().items()},
                 **{demo_weights.model_name(split, True): prior_steps for split in d.splits}}
        splits, views = list(d.splits), d.views
        categories = ",".join(d.categories)
        out = Path(out)
        _check_out(out)
        data_dir, run_dir = out / "data", out / DEMO_RUN
        n_test = d.test_objects(n_obj)
        data_plan = {"categories": list(d.categories), "per_category": n_obj, "views": views, "seed": cfg.seed,
                     "test_per_category": n_test}
        shipped = not train and preset_path.stem == "demo" and demo_weights.available(data_plan)
        if not train and not shipped:
            ui.info("[yellow]no shipped weights for this preset/data[/yellow]: training from scratch "
                    "(as with --train)")
        if shipped and minutes_given:
            ui.warn("--minutes only sets the training budget of --train; the shipped weights are used as they are")
        plan = {"preset": str(preset_path), "per_category": n_obj, "views": views, "splits": splits,
                "categories": categories, "weights": "shipped" if shipped else "trained"}
        if n_test:
            plan["test_per_category"] = n_test
        if not shipped:
            plan.update(minutes=minutes, steps=steps)
        previous = out / DEMO_PLAN
        if previous.is_file():
            old = _read_plan(previous, out)
            if old.get("plan") != plan:
                raise UserError(f"{out} holds a demo made with other settings ({_plan_diff(old.get('plan', {}), plan)});"
                                " rerun with the same options, or choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        write_json(previous, {"plan": plan})
        t_start = time.time()
        timings: dict[str, float] = {}

        def step(label: str, argv: list[str], *, quiet: bool = False) -> None:
            ui.info(f"\n[bold magenta]demo[/bold magenta] [{label}] pdm {' '.join(argv)}")
            t0 = time.time()
            code = run_cli(argv + (["--quiet"] if ui.quiet or quiet else []))
            timings[label] = round(time.time() - t0, 1)
            if code != 0:
                raise UserError(f"demo step '{label}' failed (exit {code}); fix the message above and rerun "
                                f"pdm demo --out {out} to resume")

        common = ["--run", str(run_dir), "--config", str(preset_path)]
        # The renders do not depend on the worker count (tests/test_synth.py): one process per core, up to 4.
        workers = max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                             else os.cpu_count() or 1))
        step("synth", ["synth", str(data_dir), "--format", "r2n2", "--categories", categories,
                       "--per-category", str(n_obj), "--views", str(views), "--seed", str(cfg.seed),
                       "--workers", str(workers)]
             + (["--test-per-category", str(n_test)] if n_test else []))
        step("preprocess", ["preprocess", *common, "--dataset", "r2n2", "--root", str(data_dir)])
        if shipped:
            c = demo_weights.card() or {}
            t0 = time.time()
            installed = demo_weights.install(run_dir)
            timings["install weights"] = round(time.time() - t0, 1)
            trained = ", ".join(f"{k} {v.get('step')} steps" for k, v in c.get("models", {}).items())
            where = ", ".join(str(p.parent.parent.relative_to(out)) for p in installed.values())
            ui.info(f"\n[bold magenta]demo[/bold magenta] [weights] the shipped demo weights ({trained}; see "
                    f"pdmcli/assets/demo/MODEL_CARD.md) -> {where}")
            label = f"PDM (shipped demo weights, {c.get('cpu_minutes', '?')} CPU-min)"
        else:
            for split in splits:
                step(f"train {split}", ["train", *common, "--split", split,
                                        "--set", f"train.steps={steps[split]}"])
            for split in splits:
                prior = demo_weights.model_name(split, True)
                step(f"train {prior}", ["train", *common, "--prior", "--split", split,
                                        "--set", f"train.steps={steps[prior]}"])
            label = f"PDM (trained here, {minutes:g} min)"
        for split in splits:
            step(f"sample {split}", ["sample", *common, "--split", split])
            # The reference rows: each object from another test object's photo, and no photo at all (the
            # prior alone). A reconstruction that ignores its photo scores as well as these.
            step(f"sample {split} swapped", ["sample", *common, "--split", split, "--condition", "swapped"])
            if list_checkpoints(RunDir(run_dir).prior(split).checkpoints):
                step(f"sample {split} prior only", ["sample", *common, "--split", split, "--condition", "none"])
        # The eval's per-set and per-split tables (--verbose, and in the report); the two tables of the run
        # summary and one line per split below.
        step("eval", ["eval", "--run", str(run_dir), "--split", "all", "--label", label], quiet=not ui.verbose)
        step("visualize", ["visualize", "--run", str(run_dir), "--split", "all"])
        total = round(time.time() - t_start, 1)
        write_json(previous, {"plan": plan, "timings_s": timings, "total_s": total})
        if not ui.quiet:
            from pdmcli.eval.summary import print_run_summary

            print_run_summary(RunDir(run_dir), splits, label, ui)
            for text in _summary_lines(RunDir(run_dir).run_summary_json):
                ui.info(text)
        report = RunDir(run_dir).viz_report
        ui.info(f"\n[bold green]demo finished[/bold green] in {total:.0f} s "
                f"({', '.join(f'{k} {v:.0f}s' for k, v in timings.items())})")
        # The eval step printed the table; point at the files that keep it.
        ui.info(f"table: {RunDir(run_dir).run_summary_md.resolve()}")
        ui.info(f"report: {report.resolve()}")
        return {"report": str(report), "seconds": total}


def _summary_lines(path: Path) -> list[str]:
    """One line per split of the run summary ``path`` (summary.json): the model's class-mean CD beside the mean
    shape and the reference sets, and how often the photo identifies its object (beside chance)."""
    data = json.loads(path.read_text(encoding="utf-8"))
    out = []
    for split, m in data["metrics"].items():
        refs = {s.get("condition"): s["class_mean"]["cd"] for s in data["sets"].get(split, {}).values()}
        parts = [f"mean shape {(m.get('baseline') or {}).get('class_mean', {}).get('cd', float('nan')):.2f}"]
        parts += [f"{label} {refs[c]:.2f}" for c, label in (("none", "prior only"), ("swapped", "image swapped"))
                  if c in refs]
        inst = (m.get("instance") or {}).get("class_mean") or {}
        ident = (f"; identified {inst['identification']:.0%} of the test objects (chance {inst['chance']:.0%})"
                 if "identification" in inst else "")
        out.append(f"{split}: CD {m['class_mean']['cd']:.2f} ({', '.join(parts)}){ident}")
    return out


def _check_out(out: Path) -> None:
    """UserError (one line, nothing written) unless ``--out`` can hold the demo: a folder, or a path whose
    nearest existing ancestor is a writable folder."""
    from pdmcli.atomic import check_writable
    from pdmcli.errors import UserError

    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file, not a folder; pass a folder for the demo's data and run, e.g. "
                        "--out runs/demo")
    check_writable(out / "demo.json.check", "--out")


def _read_plan(path: Path, out: Path) -> dict:
    """The demo.json of an earlier demo in ``out``; UserError (one line) for a torn or foreign file."""
    from pdmcli.errors import UserError

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        data = None
    if not isinstance(data, dict) or not isinstance(data.get("plan", {}), dict):
        raise UserError(f"{path} is not a demo plan (torn or edited JSON); delete it to rerun the demo in {out} "
                        "(finished steps are kept), or choose another --out")
    return data


def _plan_diff(old: dict, new: dict) -> str:
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    return ", ".join(f"{k}: {old.get(k)} -> {new.get(k)}" for k in keys) or "unknown"


STAGE = DemoCommand()
