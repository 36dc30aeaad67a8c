"""Train the weights that ``pdm demo`` ships, with the project's own commands, and write their model card.

    python -m bench.release.make_demo_weights --out runs/demo-weights             # train (resumes), curve, export
    python -m bench.release.make_demo_weights --out runs/demo-weights --jobs 2    # 100pct alone, the rest in another
    python -m bench.release.make_demo_weights --out runs/demo-weights --models prior-10pct   # only these
    python -m bench.release.make_demo_weights --out runs/demo-weights --rescore   # the weights kept, scored anew

Steps (each a ``pdm`` command, as a user would type it; the run directory resumes after a crash):

1. ``pdm synth`` + ``pdm preprocess``: exactly the demo's data (configs/demo.yaml's categories, objects per
   category, views and seed), so the demo's test objects are the ones the card scores; ``--train-views V``
   renders V views per object instead and preprocesses with ``data.views=train-all`` (every view of a training
   object, view 00 of a test object): the same objects and the same test photos as the demo's one-view data
   (``pdm synth`` draws an object's first views independently of how many it draws), V times the training
   photos;
2. ``pdm train`` for each split of the demo and ``pdm train --prior`` for each split (its own prior, on the
   split's shapes), with ``--steps-*`` of this script (checkpoints kept every ``--checkpoint-every`` steps, for
   the learning curve); a larger ``--steps-*`` than a finished training's continues it (``pdm train``'s
   ``train.steps`` grows), and the card names each such continuation;
3. the learning curve: for the kept 100pct checkpoints nearest to ``--curve-minutes`` CPU-minutes of training,
   ``pdm sample`` + ``pdm eval`` of the demo's test objects (the same sampler as the demo);
4. export: each final model into its split's model folder ``pdmcli/assets/demo/<split>/`` (safetensors +
   config.json, :func:`pdmcli.inference.demo_weights.export_folder`), ``card.json`` with what the test checks (the
   scores per split) and
   ``MODEL_CARD.md`` (command, config hash, data seed, code version, learning curve).

``--rescore`` trains and exports nothing: after a change of the demo's sampling recipe (configs/demo.yaml's
``sample:``) it runs ``pdm demo`` with the shipped weights and writes the card's scores and MODEL_CARD.md again
(``scored_with`` in card.json: the code version and the recipe), the training record kept.

``--models a,b`` trains and exports only those models (names: the splits, ``prior-<split>``); the others stay
as shipped, their card entries kept, and the learning curve is kept unless ``100pct`` is among them. The
scores are always those of ``pdm demo`` with the whole new set.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from bench._pipeline import link, pdm, read_json

from pdmcli.rundir import RunDir  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
ASSETS = ROOT / "pdmcli" / "assets" / "demo"


def train_commands(run: Path, steps: dict[str, int], checkpoint_every: int,
                   precision: str | None = None) -> dict[str, list[str]]:
    """{name: pdm argv} of the trainings (names: the splits and ``prior-<split>``, pdmcli.inference.demo_weights);
    ``precision``: ``train.precision`` of every one of them (None: the preset's)."""
    from pdmcli.inference.demo_weights import model_split

    common = ["--run", str(run), "--config", "demo", "--set", f"train.checkpoint_every={checkpoint_every}",
              "--set", "train.keep_last=0", *(["--set", f"train.precision={precision}"] if precision else [])]
    out = {}
    for name, n in steps.items():
        split, prior = model_split(name)
        out[name] = ["train", *common, *(["--prior"] if prior else []), "--split", split, "--set",
                     f"train.steps={n}"]
    return out


def run_trainings(commands: dict[str, list[str]], jobs: int, run: Path) -> None:
    """Run the trainings; with jobs == 2 the longest runs alone in ``run`` and the rest one after another
    beside it in their own run directory (a run directory is locked by the stage using it; the data is
    linked into it)."""
    if jobs == 1:
        for argv in commands.values():
            pdm(argv, quiet=False)
        return
    names = list(commands)
    first = next(n for n in names if commands[n][commands[n].index("--run") + 1] == str(run))
    rest = [n for n in names if n != first]
    for n in rest:
        link(run / "data", Path(commands[n][commands[n].index("--run") + 1]) / "data")
    exe = [sys.executable, "-m", "pdmcli"]
    procs = [subprocess.Popen(exe + commands[first] + ["--quiet"])]
    chain = " && ".join(" ".join([*exe, *commands[n], "--quiet"]) for n in rest)
    procs.append(subprocess.Popen(chain, shell=True))
    codes = [p.wait() for p in procs]
    if any(codes):
        raise SystemExit(f"a training failed (exit codes {codes}); rerun to resume")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/demo-weights"))
    # the shipped weights' final steps (they were reached by continuing shorter runs: the card lists the chain)
    ap.add_argument("--steps-10pct", type=int, default=6000)
    ap.add_argument("--steps-100pct", type=int, default=16000)
    ap.add_argument("--steps-prior", type=int, default=1500, help="each split's prior")
    ap.add_argument("--checkpoint-every", type=int, default=500)
    ap.add_argument("--jobs", type=int, choices=(1, 2), default=1)
    ap.add_argument("--train-only", action="store_true")
    ap.add_argument("--export-only", action="store_true", help="skip data and training (already done)")
    ap.add_argument("--models", default=None,
                    help="comma-separated models to train and export (default all: 10pct,100pct,prior-10pct,"
                         "prior-100pct); the others stay as shipped")
    ap.add_argument("--rescore", action="store_true",
                    help="keep the shipped weights; score them again with pdm demo's current sampling recipe")
    ap.add_argument("--curve-minutes", default="5,10,20,40", help="CPU-minutes of the learning curve's points")
    ap.add_argument("--precision", choices=("fp32", "bf16"), default=None,
                    help="train.precision of the trainings (default: the preset's; bf16 autocasts on CPUs with "
                         "AVX512-BF16 / AMX, 0.75x the step time here)")
    ap.add_argument("--train-views", type=int, default=0,
                    help="views rendered per object for training (default: the demo's); more than the demo's: "
                         "every view of a training object, view 00 of a test object (data.views=train-all)")
    args = ap.parse_args(argv)

    from pdmcli.inference import demo_weights
    from pdmcli.config import resolve_config

    cfg = resolve_config(["demo"])
    out = args.out.resolve()
    if args.rescore:
        rescore(out)
        return 0
    data, run = out / "data", out / "run"
    recon_steps = {"10pct": args.steps_10pct, "100pct": args.steps_100pct}
    steps = {**recon_steps, **{demo_weights.model_name(s, True): args.steps_prior for s in recon_steps}}
    if args.models:
        chosen = [m.strip() for m in args.models.split(",") if m.strip()]
        unknown = sorted(set(chosen) - set(steps))
        if unknown:
            raise SystemExit(f"--models: unknown {', '.join(unknown)}; choose from {', '.join(steps)}")
        steps = {k: v for k, v in steps.items() if k in chosen}
    commands = train_commands(run, steps, args.checkpoint_every, args.precision)
    if args.jobs == 2:
        side = out / "run-b"
        for name in [n for n in commands if n != max(commands, key=lambda n: steps[n])]:
            commands[name] = [str(side) if a == str(run) else a for a in commands[name]]
    views = train_views(args.train_views, cfg.demo.views)
    if not args.export_only:
        train_all(args, cfg, data, run, commands, views)
    runs = {name: Path(cmd[cmd.index("--run") + 1]) for name, cmd in commands.items()}
    curve = (learning_curve(out, runs["100pct"], [float(m) for m in args.curve_minutes.split(",")])
             if "100pct" in runs else None)
    export(out, runs, commands, steps, curve, views)
    return 0


def train_views(asked: int, demo_views: int) -> dict | None:
    """The training data's views when they are not the demo's: ``{"views": V, "data.views": "train-all"}``
    (the card records it per model); None for the demo's own data."""
    if not asked or asked == demo_views:
        return None
    if not demo_views < asked <= 24:
        raise SystemExit(f"--train-views {asked}: pick more than the demo's {demo_views} and at most 24 (R2N2)")
    return {"views": asked, "data.views": "train-all"}


def train_all(args, cfg, data: Path, run: Path, commands: dict[str, list[str]], views: dict | None) -> None:
    """Steps 1-2: the demo's data (or its objects with ``views``), then the trainings (resumable)."""
    d = cfg.demo
    t0 = time.time()
    pdm(["synth", data, "--format", "r2n2", "--categories", ",".join(d.categories), "--per-category",
         d.per_category, *(["--test-per-category", d.test_objects()] if d.test_objects() else []),
         "--views", views["views"] if views else d.views, "--seed", cfg.seed])
    pdm(["preprocess", "--run", run, "--config", "demo", "--dataset", "r2n2", "--root", data,
         *(["--set", f"data.views={views['data.views']}"] if views else [])])
    run_trainings(commands, args.jobs, run)
    print(f"trainings done in {time.time() - t0:.0f} s")
    if args.train_only:
        raise SystemExit(0)


# ---------------------------------------------------------------------------------------------- the curve
def cpu_seconds_by_step(metrics: list[dict]) -> dict[int, float]:
    """Training seconds (one thread on one core) elapsed at each logged step: the sum over the log records of
    (steps since the previous record) / it_s, so a crash and resume adds no idle time."""
    out, total, prev = {}, 0.0, 0
    for r in metrics:
        if "it_s" in r and r.get("it_s"):
            total += (int(r["step"]) - prev) / float(r["it_s"])
            prev = int(r["step"])
            out[prev] = total
    return out


def learning_curve(out: Path, run: Path, minutes: list[float]) -> list[dict]:
    """Test-set CD/F1 of the 100pct model's kept checkpoints nearest to each of ``minutes`` CPU-minutes (and
    of the last one), with the demo preset's sampler but without DWS (the model alone), and the mean-shape,
    retrieval and chance rows on the same objects."""
    from pdmcli.inference import demo_weights
    from pdmcli.atomic import read_jsonl
    from pdmcli.checkpoint import list_checkpoints
    from bench.experiments.replicate import retrieval_baseline

    recon = RunDir(run).recon("100pct")
    seconds = cpu_seconds_by_step(read_jsonl(recon.metrics))
    ckpts = {int(p.stem.split("-")[1]): p for p in list_checkpoints(recon.checkpoints)}
    logged = sorted(s for s in ckpts if s in seconds)
    picks = []
    for m in minutes:
        step = min(logged, key=lambda s: abs(seconds[s] - 60 * m))
        if step not in picks:
            picks.append(step)
    if logged[-1] not in picks:
        picks.append(logged[-1])
    rows = []
    for step in picks:
        r = out / "curve" / f"step-{step:08d}"
        dest = RunDir(r).recon("100pct").checkpoints / ckpts[step].name
        if not dest.is_file():
            # the weights-only copy (the same file format the demo ships), readable by today's code
            demo_weights.export(ckpts[step], dest, {"curve_point_of": str(ckpts[step])})
        link(run / "data", r / "data")
        pdm(["sample", "--run", r, "--config", "demo", "--split", "100pct", "--no-dws"])
        pdm(["eval", "--run", r, "--split", "100pct"])
        m = read_json(RunDir(r).eval_dir("100pct") / "metrics.json")  # the split's (only) sample set
        inst = (m.get("instance") or {}).get("class_mean") or {}
        rows.append({"step": step, "cpu_minutes": round(seconds[step] / 60, 1),
                     "cd": m["class_mean"]["cd"], "f1": m["class_mean"]["f1"],
                     "identification": inst.get("identification"), "own_other": inst.get("ratio"),
                     "mean_shape": m["baseline"]["class_mean"], "chance": m["chance"]["class_mean"]})
        print(f"curve: step {step} ({seconds[step] / 60:.1f} CPU-min) CD {m['class_mean']['cd']:.2f} "
              f"F1 {m['class_mean']['f1']:.3f} identified {100 * (inst.get('identification') or 0):.0f} %")
    from pdmcli.config import resolve_config

    retrieval, _ = retrieval_baseline(run / "data", "100pct", resolve_config(["demo"]).eval,
                                      num_points=resolve_config(["demo"]).model.num_points)
    for row in rows:
        row["retrieval"] = {"cd": retrieval["mean"]["cd"], "f1": retrieval["mean"]["f1"]}
    return rows


# ---------------------------------------------------------------------------------------------- export
def git_version() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        # the assets this script writes do not make the code dirty
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "pdmcli", "stages", "configs",
                                ":!pdmcli/assets"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
        return rev + ("+uncommitted changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def export(out: Path, runs: dict[str, Path], commands: dict[str, list[str]], steps: dict[str, int],
           curve: list[dict] | None, views: dict | None = None) -> None:
    """Weights-only checkpoints of the models in ``runs`` + card.json into the package's assets (the card's
    entries of the other shipped models kept, and its curve when ``curve`` is None), then ``pdm demo`` with
    them (its scores go into the card), then MODEL_CARD.md."""
    from pdmcli.inference import demo_weights
    from pdmcli.atomic import read_jsonl, write_json
    from pdmcli.checkpoint import list_checkpoints
    from pdmcli.config import resolve_config
    from pdmcli.configtools import to_dict
    from pdmcli.data.photo_normalization import photo_normalization

    cfg = resolve_config(["demo"])
    old = demo_weights.card() or {}
    kept = {n: m for n, m in (old.get("models") or {}).items() if n in demo_weights.MODELS and n not in runs}
    models = dict(kept)
    for name, run in runs.items():
        folder = RunDir(run).model(*demo_weights.model_split(name))
        last = list_checkpoints(folder.checkpoints)[-1]
        if int(last.stem.split("-")[1]) != steps[name]:     # the card's command must be the one that ran
            raise SystemExit(f"{name}: its last checkpoint is {last.name}, but --steps-* say {steps[name]}; pass "
                             "the --steps-* it was trained with")
        seconds = cpu_seconds_by_step(read_jsonl(folder.metrics))
        command = "pdm " + " ".join(commands[name]).replace(str(out), os.path.relpath(out, ROOT))
        origin = {"command": command, "trained_by": "bench/release/make_demo_weights.py",
                  "code_version": git_version()}
        demo_weights.export_folder(last, name, origin, assets=ASSETS, sample=to_dict(cfg.sample),
                                   normalization=photo_normalization(RunDir(run).data.path))
        models[name] = {"step": int(last.stem.split("-")[1]), "command": origin["command"],
                        "train_cpu_minutes": round((max(seconds.values()) if seconds else 0) / 60, 1)}
        if views:
            models[name]["train_data"] = dict(views)   # the demo's objects, more photos of each
        grown = RunDir(run).manifest()["stages"][RunDir(run).train_key(*demo_weights.model_split(name))]
        if grown.get("extended"):
            # what ran: a finished shorter training continued with a larger train.steps (the cosine stretched)
            chain = [grown["extended"][0]["from"], *(g["to"] for g in grown["extended"])]
            models[name]["note"] = (f"continued: train.steps {' -> '.join(map(str, chain))}, each a finished or "
                                    "interrupted run given more steps, resumed from its last checkpoint")
        if kept:
            models[name]["code_version"] = origin["code_version"]
    models = {n: models[n] for n in demo_weights.MODELS if n in models}
    config_hash = recipe_keys(dict(old.get("run_manifest") or {})) if kept else {}
    for run in dict.fromkeys(runs.values()):
        stages = RunDir(run).manifest().get("stages", {})
        config_hash.update(recipe_keys({k: v.get("hash") for k, v in stages.items() if isinstance(v, dict)},
                                       views))
    d = cfg.demo
    n_test = d.test_objects()
    card = {"data": {"categories": list(d.categories), "per_category": d.per_category, "views": d.views,
                     "seed": cfg.seed, "test_per_category": n_test},   # what pdm demo's data plan holds
            "models": models, "cpu_minutes": round(sum(m["train_cpu_minutes"] for m in models.values())),
            "code_version": git_version() if not kept else old.get("code_version", "unknown"),
            "config": "configs/demo.yaml", "run_manifest": config_hash,
            "curve": curve if curve is not None else old.get("curve", []),
            "sampler": f"{cfg.sample.sampler.upper()}-{cfg.sample.steps} (eta {cfg.sample.eta:g})"}
    write_json(ASSETS / "card.json", card)
    score_card(out, card)
    print(f"exported to {ASSETS}; {card['cpu_minutes']} CPU-minutes of training")


def recipe_keys(hashes: dict, views: dict | None = None) -> dict:
    """The data's and the trainings' entries of a run's manifest hashes (a run may also hold sample / eval
    entries of someone's experiments); with ``views`` (``--train-views``) the preprocess entry is named
    ``preprocess:<V>views``, so it sits beside the one-view data's instead of replacing it."""
    out = {}
    for k, v in hashes.items():
        if k == "preprocess" and views:
            k = f"preprocess:{views['views']}views"
        if k.startswith(("preprocess", "train:")):
            out[k] = v
    return out


def sampling_recipe(cfg) -> dict:
    """What the demo samples the card's scores with (configs/demo.yaml's sample section, the keys that change a
    cloud)."""
    sc = cfg.sample
    return {"sampler": sc.sampler, "steps": sc.steps, "timestep_spacing": sc.timestep_spacing, "eta": sc.eta,
            "guidance": sc.guidance, "guidance_every": sc.guidance_every, "silhouette": sc.silhouette,
            "candidates": sc.candidates, "draws": sc.draws, "fusion": sc.fusion, "seed": sc.seed}


def rescore(out: Path) -> None:
    """The shipped weights unchanged, their card's scores and MODEL_CARD.md made again with ``pdm demo`` as the
    code and configs/demo.yaml sample now (after a change of the sampling recipe); the training record kept."""
    from pdmcli.inference import demo_weights

    card = demo_weights.card()
    if card is None:
        raise SystemExit(f"--rescore: no card.json in {ASSETS}; export weights first")
    score_card(out, card)
    print(f"rescored {ASSETS / 'card.json'} with the sampling recipe {card['scored_with']['sample']}")


def score_card(out: Path, card: dict) -> None:
    """``pdm demo`` with the card's weights into ``out/demo-check`` (made anew); its scores go into card.json
    and its tables into MODEL_CARD.md."""
    from pdmcli.atomic import write_json, write_text
    from pdmcli.config import resolve_config

    cfg = resolve_config(["demo"])
    # card["sampler"] names what the training curve was scored with (the trainer's validation sampler); the
    # recipe of the scores is scored_with.
    card.setdefault("sampler", f"{cfg.sample.sampler.upper()}-{cfg.sample.steps} (eta {cfg.sample.eta:g})")
    card["scored_with"] = {"code_version": git_version(), "sample": sampling_recipe(cfg)}
    check = out / "demo-check"
    if check.exists():
        import shutil

        shutil.rmtree(check)
    pdm(["demo", "--out", check])
    summary = read_json(RunDir(check / "run").eval_summary_dir / "summary.json")

    def instance(m: dict) -> dict | None:
        return (m.get("instance") or {}).get("class_mean")

    # Per split: the photo's set (the demo's main row) with its instance scores, and the reference sets beside
    # it (image swapped, prior only: what a reconstruction that ignores its photo scores).
    card["scores"] = {s: {"class_mean": m["class_mean"], "per_category": m["per_category"],
                          "mean_shape": m["baseline"]["class_mean"], "chance": m["chance"]["class_mean"],
                          "instance": instance(m),
                          "sets": {n: {"condition": r.get("condition"), "class_mean": r["class_mean"],
                                       "instance": instance(r)} for n, r in summary["sets"][s].items()}}
                      for s, m in summary["metrics"].items()}
    write_json(ASSETS / "card.json", card)
    write_text(ASSETS / "MODEL_CARD.md", model_card_md(card, (RunDir(check / "run").eval_summary_dir
                                                             / "summary.md").read_text()))


def model_card_md(card: dict, summary_md: str) -> str:
    lines = ["# The demo weights", "",
             "Trained by `python -m bench.release.make_demo_weights --jobs 2` with the project's own commands on "
             "exactly the data `pdm demo` makes; `pdm demo` uses them unless `--train` is given.", "",
             f"- code version: `{card['code_version']}`; config: `{card['config']}` (the demo preset)",
             f"- data: `pdm synth --format r2n2 --categories {','.join(card['data']['categories'])} --per-category "
             f"{card['data']['per_category']}"
             + (f" --test-per-category {card['data']['test_per_category']}" if card['data'].get('test_per_category')
                else "")
             + f" --views {card['data']['views']} --seed {card['data']['seed']}`, "
             "then `pdm preprocess --config demo`",
             f"- training: {card['cpu_minutes']} CPU-minutes in all (one torch thread per process, this 2-core CPU)"]
    for name, m in card["models"].items():
        later = (f" (added later by `python -m bench.release.make_demo_weights --models {name}`, "
                 f"code `{m['code_version']}`)" if m.get("code_version") else "")
        note = f" ({m['note']})" if m.get("note") else ""
        if m.get("train_data"):
            note += (f"; trained on {m['train_data']['views']} views of each training object (the same synth "
                     f"command with `--views {m['train_data']['views']}`, preprocessed with `--set "
                     f"data.views={m['train_data']['data.views']}`)")
        lines.append(f"  - `{name}`: {m['step']} steps, {m['train_cpu_minutes']} CPU-min{later}: `{m['command']}`"
                     f"{note}")
    hashes = card.get("run_manifest", {})
    if hashes:
        lines.append("- config hashes (RUN/manifest.json): " + ", ".join(f"`{k}` {v}" for k, v in hashes.items()))
    lines += ["", "## What `pdm demo` scores with them (test objects, CD x1000 / F1)", ""]
    scored = card.get("scored_with")
    if scored:
        recipe = ", ".join(f"{k} {v}" for k, v in scored["sample"].items())
        lines += [f"Sampled with configs/demo.yaml's recipe ({recipe}), code `{scored['code_version']}`.", ""]
    lines += [summary_md, "",
              f"## Learning curve of the 100pct model (test objects, {card['sampler']} without DWS, class means)",
              "",
              "| step | CPU-min | CD↓ | F1↑ | identified↑ | own/other↓ | mean shape CD / F1 | retrieval CD / F1 | "
              "chance CD / F1 |",
              "|--:|--:|--:|--:|--:|--:|--:|--:|--:|"]

    def pct(v):
        return "" if v is None else f"{100 * v:.0f} %"

    for r in card["curve"]:
        ratio = "" if r.get("own_other") is None else f"{r['own_other']:.2f}"
        lines.append(f"| {r['step']} | {r['cpu_minutes']} | {r['cd']:.2f} | {r['f1']:.3f} | "
                     f"{pct(r.get('identification'))} | {ratio} | "
                     f"{r['mean_shape']['cd']:.2f} / {r['mean_shape']['f1']:.3f} | "
                     f"{r['retrieval']['cd']:.2f} / {r['retrieval']['f1']:.3f} | "
                     f"{r['chance']['cd']:.2f} / {r['chance']['f1']:.3f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
