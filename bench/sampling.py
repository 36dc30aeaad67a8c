"""The samplers' speed/quality curve: per-sample wall time, network evaluations (NFE) and the CD/F1 each
sampler reaches on the same test objects, for ddpm-1000, ddim-{25,50,100}, ddim-25 with silhouette guidance
(``ddim-25-sil1``), DPM-Solver++(2M) at 12 steps (``dpm-12``, ``dpm-sde-12``) and the demo's fast sampler
(``dpm-sde-14-quad-every2``: SDE, the quadratic grid, the image-withheld call every other step), each without and
with DWS.

    .venv/bin/python -m bench.sampling --run RUN [--split 10pct] [--device cpu|cuda] [--quick]
    .venv/bin/python -m bench.sampling --run RUN --split 100pct --side-by-side --configs ddim-25,ddim-25-sil1

``RUN`` is a trained run (``RUN/data``, ``RUN/<split>/recon``, ``RUN/<split>/prior``); without ``--run`` the script
trains a demo-preset model and prior for a few steps in its own temporary run first (stated in the output).
Each configuration is the real CLI (``pdm sample --limit K --set sample.batch_size=1`` then ``pdm eval``) in
a scratch run that links the trained run's data, checkpoints and prior, so the wall time per sample is the
sampling stage's own measurement (one whole sampling call per object at batch 1, prior steps included). The
DDIM configurations score the first ``--limit`` test objects, ddpm-1000 only the first ``--ddpm-limit``
(1000 NFE each); the last two columns compare every configuration on that common subset. Ratios are against
ddpm-1000 without DWS, measured in this run. A configuration is
``KIND-STEPS[-quad][-everyK][-silS][-bestK][-drawsD]`` (KIND: ddpm, ddim, dpm or dpm-sde): ``-quad`` lays the
steps on the quadratic grid (``sample.timestep_spacing``), ``-everyK`` runs guidance's image-withheld call every
K-th step (``sample.guidance_every``; guidance itself is the run's), ``-silS`` samples with silhouette guidance
S (``--silhouette``), ``-bestK`` keeps the best of K draws by their silhouette (``--candidates``), ``-drawsD``
joins D draws into each cloud (``--draws``).
"""

from __future__ import annotations

import argparse
import csv
import tempfile
from pathlib import Path
from typing import NamedTuple, Sequence


#: The configurations of the curve (``--configs``).
DEFAULT_CONFIGS = ("ddpm-1000", "ddim-25", "ddim-50", "ddim-100", "ddim-25-sil1", "dpm-12", "dpm-sde-12",
                   "dpm-sde-14-quad-every2")


class SamplerRow(NamedTuple):
    """One configuration of the curve; cd/f1 over ``n`` objects, cd_common/f1_common over the ddpm subset."""

    name: str
    nfe: float
    seconds: float
    n: int
    cd: float
    f1: float
    cd_common: float
    f1_common: float


def _subset_means(per_object_csv: Path, uids: Sequence[str]) -> tuple[float, float]:
    rows = {r["uid"]: r for r in csv.DictReader(per_object_csv.open(encoding="utf-8"))}
    got = [rows[u] for u in uids if u in rows and rows[u]["status"] == "ok"]
    if not got:
        return float("nan"), float("nan")
    return (sum(float(r["cd"]) for r in got) / len(got), sum(float(r["f1"]) for r in got) / len(got))


def parse_config(spec: str) -> tuple[str, str, dict[str, str]]:
    """``KIND-STEPS[-quad][-everyK][-silS][-bestK][-drawsD]`` -> (kind, steps, the ``sample.*`` settings it
    picks). All settings are always given (trailing, 1, 0, 1 and 1 when absent): a run's config may hold other
    values, and a sample call keeps what it is given."""
    kind, steps, *rest = spec.split("-")
    if kind == "dpm" and steps == "sde" and rest:           # the one sampler whose name has a dash
        kind, steps, *rest = "dpm-sde", *rest
    settings = {"timestep_spacing": "trailing", "guidance_every": "1", "silhouette": "0", "candidates": "1",
                "draws": "1"}
    for part in rest:
        if part == "quad":
            settings["timestep_spacing"] = "quadratic"
        elif part.startswith("every"):
            settings["guidance_every"] = part[5:]
        elif part.startswith("sil"):
            settings["silhouette"] = part[3:]
        elif part.startswith("best"):
            settings["candidates"] = part[4:]
        elif part.startswith("draws"):
            settings["draws"] = part[5:]
        else:
            raise SystemExit(f"--configs: {spec!r}: {part!r} is none of quad, everyK, silS, bestK, drawsD (e.g. "
                             "ddim-25-sil1-best4, dpm-sde-14-quad-every2-sil1)")
    return kind, steps, settings


def sample_sets(settings: dict[str, str]) -> list[str]:
    """The ``sample.KEY=VALUE`` overrides of :func:`parse_config`'s settings."""
    return [f"sample.{k}={v}" for k, v in settings.items()]


def speed_quality(run: Path, split: str, scratch: Path, *, configs: Sequence[str] = DEFAULT_CONFIGS, limit: int = 0,
                  ddpm_limit: int = 3, device: str = "cpu",
                  overrides: Sequence[str] = (), log: list | None = None) -> list[SamplerRow]:
    """Sample and score every configuration (each plain and with DWS) of ``run``'s ``split`` model.

    Scratch runs go under ``scratch/<config>[-dws]``; ``overrides`` are extra ``--set`` values."""
    from bench._pipeline import link, pdm, read_json, set_args

    from pdmcli.rundir import RunDir
    from pdmcli.samplesets.index import read_sample_index

    run, scratch = Path(run).resolve(), Path(scratch)
    src = RunDir(run)
    has_prior = src.prior(split).checkpoints.is_dir()
    rows: list[SamplerRow] = []
    common_uids: list[str] | None = None
    pending = []
    for spec in configs:
        kind, steps, settings = parse_config(spec)
        for dws in ((False, True) if has_prior else (False,)):
            name = f"{spec}{' + DWS' if dws else ''}"
            d = scratch / f"{spec}{'-dws' if dws else ''}"
            rd = RunDir(d)
            link(src.data.path, rd.data.path)
            link(src.recon(split).path, rd.recon(split).path)
            if dws:
                link(src.prior(split).path, rd.prior(split).path)
            k = ddpm_limit if kind == "ddpm" else limit
            cfg = ["--config", src.config_path, *set_args([f"device={device}", "sample.batch_size=1",
                                                               *overrides])]
            pdm(["sample", "--run", d, "--split", split, "--sampler", kind, "--steps", steps,
                 "--dws" if dws else "--no-dws", "--limit", k, *set_args(sample_sets(settings)), *cfg], log=log)
            pdm(["eval", "--run", d, "--split", split, *cfg], log=log)
            sample_set = rd.newest_sample_set(split)  # each scratch run holds this one set
            m = read_json(rd.eval_files(split, sample_set).metrics)
            # The common subset: ddpm-1000's objects, or the first configuration's when no ddpm one runs.
            if common_uids is None and (kind == "ddpm" or not any(c.startswith("ddpm") for c in configs)):
                index = read_sample_index(rd.sample_index_path(split, sample_set), fix="rerun the benchmark")
                common_uids = [r.uid for r in index.rows]
            pending.append((name, rd.eval_files(split, sample_set), m))
    for name, eval_files, m in pending:
        eff = m["efficiency"]
        cdc, f1c = _subset_means(eval_files.per_object, common_uids or [])
        rows.append(SamplerRow(name, eff["nfe_per_sample"], eff["seconds_per_sample_median"], m["n_scored"],
                               m["mean"]["cd"], m["mean"]["f1"], cdc, f1c))
    return rows


def side_by_side(run: Path, split: str, configs: Sequence[str], *, batch: int = 16, repeats: int = 3,
                 device: str = "cpu") -> list[tuple[str, float]]:
    """[(config, median seconds per object)] of one batch of ``batch`` test objects sampled in this process
    with each configuration in turn, ``repeats`` rounds (the configurations alternate, so a busy machine slows
    them alike); the run's own sample settings otherwise, DWS when the split has a prior."""
    import statistics
    import time

    from pdmcli.config import resolve_config
    from pdmcli.data.dataset import PointCloudDataset, batch_to, collate
    from pdmcli.diffusion.seeding import generator_for
    from pdmcli.inference.loading import load_for_sampling, split_prior
    from pdmcli.inference.pipeline import SamplingPipeline
    from pdmcli.rundir import RunDir

    rd = RunDir(run)
    recon, prior = load_for_sampling(rd.recon(split).path, split_prior(rd, split), device=device)
    data = PointCloudDataset(rd.data.path, "test")
    b = batch_to(collate([data[i] for i in range(min(batch, len(data)))]), device)
    pipes = {}
    for spec in configs:
        kind, steps, settings = parse_config(spec)
        sets = [f"sample.sampler={kind}", f"sample.steps={steps}", *sample_sets(settings), f"device={device}"]
        pipes[spec] = SamplingPipeline.from_models(recon, prior, resolve_config([str(rd.config_path)], sets).sample)
    times: dict[str, list[float]] = {spec: [] for spec in configs}
    for _ in range(repeats):
        for spec, pipe in pipes.items():
            cond, pcond = pipe.conditions(b)
            t0 = time.perf_counter()
            pipe.sample(cond, [generator_for(42, u) for u in b["uid"]], prior_cond=pcond)
            times[spec].append((time.perf_counter() - t0) / len(b["uid"]))
    return [(spec, statistics.median(ts)) for spec, ts in times.items()]


def format_rows(rows: Sequence[SamplerRow], n_common: int) -> str:
    """A markdown table, speed-up against the first row (ddpm-1000 without DWS)."""
    base = rows[0].seconds
    out = [f"| sampler | NFE / sample | s / sample (median, batch 1) | speed-up vs {rows[0].name} | objects | CD↓ | "
           f"F1↑ | CD↓ on the {n_common} common | F1↑ on the {n_common} common |",
           "|:--|--:|--:|--:|--:|--:|--:|--:|--:|"]
    for r in rows:
        out.append(f"| {r.name} | {r.nfe:.0f} | {r.seconds:.3f} | {base / r.seconds:.1f}x | {r.n} | {r.cd:.2f} | "
                   f"{r.f1:.3f} | {r.cd_common:.2f} | {r.f1_common:.3f} |")
    return "\n".join(out)


def main() -> None:
    from bench._machine import add_common_args, describe, resolve

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--run", type=Path, default=None, help="trained run (default: train a small one first)")
    ap.add_argument("--split", default=None, help="the run's split to sample (default 10pct, or the one trained)")
    ap.add_argument("--configs", default=",".join(DEFAULT_CONFIGS),
                    help="comma-separated KIND-STEPS[-quad][-everyK][-silS][-bestK][-drawsD] (module docstring)")
    ap.add_argument("--limit", type=int, default=None, help="test objects of the DDIM configs (default all; quick 6)")
    ap.add_argument("--ddpm-limit", type=int, default=None, help="test objects of ddpm-1000 (default 3; quick 1)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on the shared 2-core machine 2 threads oversubscribe)")
    ap.add_argument("--side-by-side", action="store_true",
                    help="with --run: time the configurations on one batch in this process, alternating "
                         "(--repeats rounds), instead of the CLI curve")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    resolve(args.device)
    print(describe(args.device))
    if args.side_by_side:
        if args.run is None:
            ap.error("--side-by-side needs --run")
        split = args.split or "10pct"
        rows = side_by_side(args.run, split, args.configs.split(","), batch=args.limit or 16,
                            repeats=args.repeats, device=args.device)
        base = rows[0][1]
        print(f"model: {args.run}/{split}; one batch of {args.limit or 16} test objects, {args.repeats} alternating "
              "rounds, median s per object")
        print("| configuration | s / object | vs " + rows[0][0] + " |\n|:--|--:|--:|")
        for spec, sec in rows:
            print(f"| {spec} | {sec:.3f} | {sec / base:.2f}x |")
        return
    limit = args.limit if args.limit is not None else (6 if args.quick else 0)
    ddpm_limit = args.ddpm_limit if args.ddpm_limit is not None else (1 if args.quick else 3)
    with tempfile.TemporaryDirectory(prefix="pdm-bench-sampling-") as tmp:
        log: list = []
        if args.run is None:
            from bench._pipeline import build_small_run

            steps = 40 if args.quick else 300
            run = build_small_run(Path(tmp) / "train", preset="demo", per_category=8 if args.quick else 30,
                                  recon_steps=steps, prior_steps=steps, split="100pct", device=args.device, log=log)
            split = "100pct"
            print(f"model: demo preset trained here for {steps} steps (recon 100pct + prior) on "
                  f"{8 if args.quick else 30} synthetic objects per category (chair/airplane/car): an undertrained "
                  "model; the wall times do not depend on the weights, the CD/F1 do")
        else:
            run, split = args.run, args.split or "10pct"
            print(f"model: {run}/{split}/recon, prior {run}/{split}/prior")
        rows = speed_quality(run, split, Path(tmp) / "scratch", configs=args.configs.split(","), limit=limit,
                             ddpm_limit=ddpm_limit, device=args.device, log=log)
    configs = args.configs.split(",")
    print(format_rows(rows, ddpm_limit if any(c.startswith("ddpm") for c in configs) else rows[0].n))


if __name__ == "__main__":
    main()
