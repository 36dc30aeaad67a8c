"""Table 5 (right) on the demo: direct sampling, BDM's blending and DWS with the shipped demo weights on the
demo's own data, at several sampling seeds (the weights fixed, the noise and BDM's coin flips drawn anew).

    .venv/bin/python -m bench.experiments.fusion --out runs/fusion [--seeds 0,1,2] [--splits 10pct,100pct] [--quick]
    .venv/bin/python -m bench.experiments.fusion --demo runs/demo --out runs/fusion   # the data of `make demo`

Every step is the real CLI: ``pdm synth`` + ``pdm preprocess`` of exactly the demo's data, the shipped weights
installed as ``pdm demo`` installs them (each split's recon model and its own prior), then per split, fusion
and seed ``pdm sample --set sample.fusion=F --set sample.seed=S --name F-sS`` (the demo preset's sampler,
DDIM-100 eta 1) and one ``pdm eval`` scoring every set side by side. Prints, per split, each fusion's class-mean
F1 / CD as mean ± half-range over the seeds, the per-seed CDs, and in how many seeds BDM and DWS beat direct
sampling with the same seed (paired: same noise at the start). ``--demo DIR``: the data of a ``pdm demo --out DIR``
folder, linked instead of made again. ``--quick``: the first 2 test objects per set (tests/test_demo_weights.py
runs it on the shipped demo).
"""

from __future__ import annotations

import argparse
from pathlib import Path


FUSIONS = {"none": "Direct Sampling", "bdm": "BDM sampling", "dws": "Our Sampling (DWS)"}


def run(out: Path, seeds: list[int], splits: list[str], limit: int = 0, device: str = "cpu",
        demo: Path | None = None) -> dict:
    """Sample and score every (split, fusion, seed) in the run ``out/run``; returns {split: {fusion: {seed:
    class-mean metrics}}}. ``demo``: a ``pdm demo --out`` folder whose preprocessed data is linked (read only)."""
    from bench._pipeline import link, pdm, read_json

    from pdmcli.inference import demo_weights
    from pdmcli.config import resolve_config
    from pdmcli.rundir import RunDir

    cfg = resolve_config(["demo"])
    d = cfg.demo
    n_test = d.test_objects(d.per_category)                 # the data plan exactly as pdm demo makes it
    plan = {"categories": list(d.categories), "per_category": d.per_category, "views": d.views, "seed": cfg.seed,
            "test_per_category": n_test}
    if not demo_weights.available(plan):
        raise SystemExit("bench/experiments/fusion.py: this checkout ships no demo weights for the demo's data")
    data, run_dir = out / "data", out / "run"
    if demo is not None:
        link(RunDir(Path(demo) / "run").data.path, RunDir(run_dir).data.path)
    else:
        pdm(["synth", data, "--format", "r2n2", "--categories", ",".join(d.categories), "--per-category",
             d.per_category, "--views", d.views, "--seed", cfg.seed, *(["--test-per-category", n_test] if n_test
                                                                        else [])])
        pdm(["preprocess", "--run", run_dir, "--config", "demo", "--dataset", "r2n2", "--root", data])
    demo_weights.install(run_dir)
    rd = RunDir(run_dir)
    scores: dict = {}
    for split in splits:
        for fusion in FUSIONS:
            for seed in seeds:
                pdm(["sample", "--run", run_dir, "--config", "demo", "--split", split, "--name", f"{fusion}-s{seed}",
                     "--set", f"sample.fusion={fusion}", "--set", f"sample.seed={seed}", "--limit", limit,
                     "--set", f"device={device}"])
        pdm(["eval", "--run", run_dir, "--split", split])
        scores[split] = {f: {s: read_json(rd.eval_files(split, f"{f}-s{s}").metrics)["class_mean"] for s in seeds}
                         for f in FUSIONS}
    return scores


def report(scores: dict) -> str:
    """Markdown: per split the Table 5 layout (F1, CD; mean ± half-range of the seeds), per-seed CDs, wins."""
    lines = []
    for split, by_fusion in scores.items():
        lines += [f"**{split}**", "", "| strategy | F1↑ | CD↓ | CD per seed | seeds better than direct (CD / F1) |",
                  "|:--|--:|--:|:--|:--|"]
        direct = by_fusion["none"]
        for fusion, label in FUSIONS.items():
            per = by_fusion[fusion]
            cds, f1s = [per[s]["cd"] for s in per], [per[s]["f1"] for s in per]
            wins = "–" if fusion == "none" else (
                f"{sum(per[s]['cd'] < direct[s]['cd'] for s in per)} / "
                f"{sum(per[s]['f1'] > direct[s]['f1'] for s in per)} of {len(per)}")
            lines.append(f"| {label} | {sum(f1s) / len(f1s):.3f} ± {(max(f1s) - min(f1s)) / 2:.3f} | "
                         f"{sum(cds) / len(cds):.2f} ± {(max(cds) - min(cds)) / 2:.2f} | "
                         f"{', '.join(f'{c:.2f}' for c in cds)} | {wins} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    from bench._machine import add_common_args, describe

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--out", type=Path, default=Path("runs/fusion"))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--splits", default="10pct,100pct")
    ap.add_argument("--demo", type=Path, default=None, help="a pdm demo --out folder: link its data")
    args = ap.parse_args(argv)
    import torch

    from bench._machine import resolve

    resolve(args.device)
    torch.set_num_threads(1)
    print(describe(args.device), flush=True)
    scores = run(args.out.resolve(), [int(s) for s in args.seeds.split(",")], args.splits.split(","),
                 limit=2 if args.quick else 0, device=args.device, demo=args.demo)
    print(report(scores))
    return scores


if __name__ == "__main__":
    main()
