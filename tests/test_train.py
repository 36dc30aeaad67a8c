"""Trainer pieces (sampler, optimiser, schedule, EMA, noise) and the loop itself on a stub denoiser; the real
``python -m pdmcli train`` (loss falls, SIGKILL + resume = bit-identical weights) at the end."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch import nn

from pdmcli.atomic import read_jsonl
from pdmcli.checkpoint import list_checkpoints, load_checkpoint
from pdmcli.diffusion.schedulers import DDPMScheduler
from pdmcli.train.batches import draw_training_noise
from pdmcli.train.config import TrainConfig
from pdmcli.train.ema import EMA
from pdmcli.train.optim import WarmupCosine, build_optimizer, split_decay_parameters, warmup_cosine
from pdmcli.train.batch_order import ResumableBatchSampler
from pdmcli.train.trainer import Trainer, split_validation

from builders.stub_trainer import CloudSet, StubDenoiser, collate, make_trainer
from builders.trained_run import TINY


# ----------------------------------------------------------------------------------------------- stubs
def weights(trainer):
    return {k: v.clone() for k, v in trainer.model.state_dict().items()}


# ----------------------------------------------------------------------------------------------- pieces
def test_sampler_is_pure_function_of_step_and_splits_ranks():
    idx = list(range(10, 17))                          # 7 items, batch 4: epochs wrap inside batches
    s = ResumableBatchSampler(idx, 4, seed=3)
    stream = [s.global_batch(k) for k in range(7)]     # 28 items = 4 epochs
    flat = [i for b in stream for i in b]
    for e in range(4):
        assert sorted(flat[7 * e:7 * e + 7]) == idx    # each epoch is a permutation
    assert flat[:7] != flat[7:14]
    resumed = ResumableBatchSampler(idx, 4, seed=3, start_step=3)
    it = iter(resumed)
    assert next(it).items == stream[3]
    # Two ranks with two accumulation steps each partition the same global batch, positions included.
    parts = [ResumableBatchSampler(idx, 4, seed=3, rank=r, world_size=2, grad_accum=2) for r in (0, 1)]
    mbs = [p.micro_batch(5, a) for p in parts for a in (0, 1)]
    assert [i for m in mbs for i in m.items] == stream[5]
    assert [p for m in mbs for p in m.positions] == [0, 1, 2, 3]
    assert s.position(2) == (1, 1)
    with pytest.raises(ValueError):
        ResumableBatchSampler(idx, 4, seed=3, world_size=3)


def test_training_noise_keyed_by_position():
    pts = torch.randn(3, 20, 3)
    a = draw_training_noise(pts, [0, 1, 2], step=5, seed=1, num_train_steps=1000, num_points=8)
    b = draw_training_noise(pts[1:2], [1], step=5, seed=1, num_train_steps=1000, num_points=8)
    torch.testing.assert_close(a.noise[1:2], b.noise, rtol=0, atol=0)
    torch.testing.assert_close(a.x0[1:2], b.x0, rtol=0, atol=0)
    assert a.t[1] == b.t[0]
    # The subset is made of the cloud's own points, without repeats.
    rows = {tuple(p.tolist()) for p in pts[1]}
    assert all(tuple(p.tolist()) in rows for p in a.x0[1]) and len({tuple(p.tolist()) for p in a.x0[1]}) == 8
    c = draw_training_noise(pts, [0, 1, 2], step=6, seed=1, num_train_steps=1000, num_points=8)
    assert not torch.equal(a.noise, c.noise)


def test_fixed_timesteps_and_stratified_validation(tmp_path, monkeypatch):
    pts = torch.randn(3, 20, 3)
    a = draw_training_noise(pts, [0, 1, 2], step=5, seed=1, num_train_steps=1000, num_points=8)
    b = draw_training_noise(pts, [0, 1, 2], step=5, seed=1, num_train_steps=1000, num_points=8,
                            timesteps=[7, 500, 999])
    assert b.t.tolist() == [7, 500, 999]
    torch.testing.assert_close(a.noise, b.noise, rtol=0, atol=0)     # only t is replaced
    with pytest.raises(ValueError, match="timesteps"):
        draw_training_noise(pts, [0, 1, 2], step=5, seed=1, num_train_steps=1000, num_points=8,
                            timesteps=[0, 1000, 3])
    # validate() spreads t evenly over [0, T): one value in each of the len(val) equal bins.
    seen: list[int] = []
    real = draw_training_noise

    def spy(*args, **kwargs):
        out = real(*args, **kwargs)
        seen.extend(out.t.tolist())
        return out

    import pdmcli.train.trainer as trainer_module
    monkeypatch.setattr(trainer_module, "draw_training_noise", spy)
    tr = make_trainer(tmp_path, CloudSet(n=40), val_fraction=0.25, val_batches=10)
    tr.validate()
    assert len(seen) == 10
    assert sorted(t * 10 // 1000 for t in seen) == list(range(10))


def test_no_decay_groups():
    m = StubDenoiser()
    decay, no_decay = split_decay_parameters(m)
    names = {id(p): n for n, p in m.named_parameters()}
    assert sorted(names[id(p)] for p in decay) == ["inp.weight", "out.weight"]
    assert "t_embed.weight" in {names[id(p)] for p in no_decay} and "norm.weight" in {names[id(p)] for p in no_decay}
    opt = build_optimizer(m, 1e-3, (0.95, 0.999), 0.05)
    assert [g["weight_decay"] for g in opt.param_groups] == [0.05, 0.0]
    assert opt.param_groups[0]["betas"] == (0.95, 0.999)


def test_warmup_cosine_values_and_state_round_trip():
    assert warmup_cosine(0, 4, 20) == pytest.approx(0.25)
    assert warmup_cosine(3, 4, 20) == pytest.approx(1.0)
    assert warmup_cosine(12, 4, 20) == pytest.approx(0.5)          # half-way through the cosine
    assert warmup_cosine(20, 4, 20, min_ratio=0.1) == pytest.approx(0.1)
    p = nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([p], lr=1.0)
    sch = WarmupCosine(opt, 4, 20)
    for _ in range(7):
        opt.step()
        sch.step()
    opt2 = torch.optim.AdamW([p], lr=1.0)
    sch2 = WarmupCosine(opt2, 4, 20)
    sch2.load_state_dict(sch.state_dict())
    assert opt2.param_groups[0]["lr"] == pytest.approx(warmup_cosine(7, 4, 20))
    opt.step(), sch.step(), opt2.step(), sch2.step()
    assert opt2.param_groups[0]["lr"] == opt.param_groups[0]["lr"]


def test_ema_update_formula():
    m = nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema = EMA(m, decay=0.9)
    with torch.no_grad():
        m.weight.fill_(3.0)
    ema.update(m)                                     # d = min(0.9, 2/11)
    d = 2 / 11
    torch.testing.assert_close(ema.shadow["weight"], torch.full((1, 2), d * 1 + (1 - d) * 3))


def test_split_validation():
    train, val = split_validation(20, 0.1, seed=1)
    assert len(val) == 2 and sorted(train + val) == list(range(20))
    assert split_validation(20, 0.1, seed=1) == (train, val)
    assert split_validation(1, 0.5, seed=1) == ([0], [])
    assert split_validation(9, 0.1, seed=1) == (list(range(9)), [])      # 0.9 items: no validation at all
    assert len(split_validation(65, 0.1, seed=1)[1]) == 6


# ----------------------------------------------------------------------------------------------- loop
def test_loss_falls_and_metrics_are_written(tmp_path):
    tr = make_trainer(tmp_path, CloudSet(), total=120, checkpoint_every=1000, val_every=40)
    res = tr.fit()
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in recs] == list(range(1, 121))
    first = sum(r["loss"] for r in recs[:10]) / 10
    last = sum(r["loss"] for r in recs[-10:]) / 10
    assert last < 0.7 * first
    vals = [r["val_loss"] for r in recs if "val_loss" in r]
    assert len(vals) == 3 and max(vals) < 0.7 * first           # the held-out loss fell too
    assert res.step == 120 and res.weights.is_file() and res.checkpoint.name == "step-00000120.pt"
    assert {"step", "loss", "lr", "it_s", "grad_norm"} <= set(recs[0])
    assert recs[0]["lr"] == pytest.approx(1e-2 / 3)                # warm-up


def test_resume_after_crash_gives_identical_weights(tmp_path):
    ref = make_trainer(tmp_path / "a", CloudSet(), total=12)
    ref.fit()
    want = weights(ref)
    # Crash while reading the 27th item (during step 7; checkpoint 4 exists).
    crashed = make_trainer(tmp_path / "b", CloudSet(fail_at=27), total=12)
    with pytest.raises(RuntimeError):
        crashed.fit()
    assert [p.name for p in list_checkpoints(tmp_path / "b" / "checkpoints")] == ["step-00000004.pt"]
    again = make_trainer(tmp_path / "b", CloudSet(), total=12)
    again.fit()
    for k, v in weights(again).items():
        assert torch.equal(v, want[k]), k
    assert [r["step"] for r in read_jsonl(tmp_path / "b" / "metrics.jsonl")] == list(range(1, 13))
    assert read_jsonl(tmp_path / "b" / "metrics.jsonl")[-1]["loss"] == read_jsonl(
        tmp_path / "a" / "metrics.jsonl")[-1]["loss"]


def test_sigint_finishes_step_saves_and_resumes_identically(tmp_path):
    ref = make_trainer(tmp_path / "a", CloudSet(), total=10, ema_decay=0.9, grad_accum=2)
    ref.fit()
    want = weights(ref)
    tr = make_trainer(tmp_path / "b", CloudSet(signal_at=18), total=10, ema_decay=0.9, grad_accum=2)
    with pytest.raises(KeyboardInterrupt):
        tr.fit()
    names = [p.name for p in list_checkpoints(tmp_path / "b" / "checkpoints")]
    assert names[-1] == "step-00000005.pt"             # the step in flight was finished and saved
    ck = load_checkpoint(tmp_path / "b" / "checkpoints" / names[-1])
    assert ck["ema"] is not None and ck["extra"]["total_steps"] == 10
    again = make_trainer(tmp_path / "b", CloudSet(), total=10, ema_decay=0.9, grad_accum=2)
    res = again.fit()
    for k, v in weights(again).items():
        assert torch.equal(v, want[k]), k
    for k, v in again.ema.shadow.items():
        assert torch.equal(v, ref.ema.shadow[k]), k
    assert res.step == 10


def test_architecture_mismatch_is_refused(tmp_path):
    from pdmcli.errors import CheckpointError

    make_trainer(tmp_path, CloudSet(), total=4).fit()
    torch.manual_seed(0)
    other = Trainer(StubDenoiser(), CloudSet(), collate, cfg=TrainConfig(batch_size=4, log_every=1),
                    scheduler=DDPMScheduler(), total_steps=8, seed=7, out_dir=tmp_path, conditioning="none",
                    use_category=False, num_points=48, checkpoint_state={"arch": {"kind": "other"}})
    with pytest.raises(CheckpointError):
        other.fit()


def test_config_validation():
    with pytest.raises(ValueError):
        TrainConfig(batch_size=6, grad_accum=4)
    with pytest.raises(ValueError):
        TrainConfig(betas=[0.9])
    assert TrainConfig().resolved_steps(10) == 10_000 and TrainConfig().resolved_steps(100) == 100_000
    assert TrainConfig(steps=7).resolved_steps(10) == 7


# ----------------------------------------------------------------------------------------------- real CLI
_LAUNCH = ("import sys, typer; from pdmcli.stages.train import STAGE\n"
           "app = typer.Typer(); app.command('train')(STAGE.cli); app.command('x')(lambda: None)\n"
           "app(sys.argv[1:])\n")


def _train_cmd(run: Path, steps: int) -> list[str]:
    """``python -m pdmcli train ...`` when the stage is registered; else the same Typer command, launched
    directly (before the entry point exists)."""
    from importlib.metadata import entry_points

    args = ["train", "--run", str(run), "--split", "100pct", "--prior"]
    for s in TINY + [f"train.steps={steps}", "train.checkpoint_every=3", "train.val_every=100"]:
        args += ["--set", s]
    if any(e.name == "train" for e in entry_points(group="pdmcli.stages")):
        return [sys.executable, "-m", "pdmcli"] + args
    return [sys.executable, "-c", _LAUNCH] + args


@pytest.mark.slow  # three real training processes (quick lane: pytest -m "not slow")
def test_sigkill_then_rerun_gives_bit_identical_weights(tmp_path, trained_run_source):
    import shutil

    data = trained_run_source / "data"  # read only: copied into each run below
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    runs = {}
    for name in ("whole", "killed"):
        runs[name] = tmp_path / name
        shutil.copytree(data, runs[name] / "data")
    STEPS = 12
    subprocess.run(_train_cmd(runs["whole"], STEPS), check=True, env=env, capture_output=True, timeout=300)
    proc = subprocess.Popen(_train_cmd(runs["killed"], STEPS), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ckdir = runs["killed"] / "100pct" / "prior" / "checkpoints"
    deadline = time.time() + 240
    while time.time() < deadline and not (ckdir / "step-00000006.pt").exists() and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    done_before = [p.name for p in list_checkpoints(ckdir)]
    assert done_before and "step-00000012.pt" not in done_before, f"not killed mid-run: {done_before}"
    r = subprocess.run(_train_cmd(runs["killed"], STEPS), env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    a = load_checkpoint(runs["whole"] / "100pct" / "prior" / "checkpoints" / "step-00000012.pt")
    b = load_checkpoint(ckdir / "step-00000012.pt")
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    steps = [rec["step"] for rec in read_jsonl(runs["killed"] / "100pct" / "prior" / "metrics.jsonl")]
    assert steps == list(range(1, STEPS + 1))


# ----------------------------------------------------------------------------------------------- validation CD
def image_collate(items):
    """The stub batch plus the keys an image-conditioned objective reads (the stub ignores them)."""
    out = collate(items)
    out["image"] = torch.zeros(len(items), 3, 4, 4)
    out["camera"] = None
    return out


def make_image_trainer(out, total=8, **cfg):
    base = dict(lr=1e-2, warmup_steps=2, batch_size=4, val_fraction=0.25, val_every=100, log_every=1,
                checkpoint_every=100, val_cd_objects=2, val_cd_steps=5)
    base.update(cfg)
    torch.manual_seed(0)
    return Trainer(StubDenoiser(), CloudSet(), image_collate, cfg=TrainConfig(**base), scheduler=DDPMScheduler(),
                   total_steps=total, seed=7, out_dir=out, conditioning="image", use_category=False, num_points=48,
                   checkpoint_state={"arch": {"kind": "stub"}})


def test_validation_cd_is_logged_and_equals_a_direct_computation(tmp_path):
    from pdmcli.diffusion.sampling import sample
    from pdmcli.diffusion.schedulers import DDIMScheduler
    from pdmcli.diffusion.seeding import derive_seed
    from pdmcli.eval.metrics import score_clouds_naive
    from pdmcli.models.conditioning import Condition

    tr = make_image_trainer(tmp_path / "a", val_cd_every=4)
    tr.fit()
    recs = [r for r in read_jsonl(tmp_path / "a" / "metrics.jsonl") if "val_cd" in r]
    assert [r["step"] for r in recs] == [4, 8]
    # The step-8 value, recomputed by hand from the final weights: DDIM-5 with eta 1, generators seeded
    # per held-out position, brute-force Chamfer against the full clouds.
    sched = DDIMScheduler(eta=1.0)
    sched.set_timesteps(5)
    items = [tr.val_dataset[i] for i in tr.val_idx[:2]]
    cond = Condition(images=torch.zeros(2, 3, 4, 4))
    gens = [torch.Generator().manual_seed(derive_seed("val-cd", 7, k)) for k in range(2)]
    pts = sample(tr.model, sched, cond, 48, generator=gens).points.numpy()
    scores = [score_clouds_naive(p, it["points"].numpy()) for p, it in zip(pts, items)]
    assert recs[-1]["val_cd"] == pytest.approx(sum(s.cd for s in scores) / 2, rel=1e-6)
    assert recs[-1]["val_f1"] == pytest.approx(sum(s.f1 for s in scores) / 2, abs=1e-9)
    # Sampling for it draws from its own generators only: the trained weights are those of a run without it.
    plain = make_image_trainer(tmp_path / "b", val_cd_every=0)
    plain.fit()
    assert not any("val_cd" in r for r in read_jsonl(tmp_path / "b" / "metrics.jsonl"))
    for k, v in weights(plain).items():
        torch.testing.assert_close(tr.model.state_dict()[k], v, rtol=0, atol=0)


def test_validation_cd_is_off_for_the_prior(tmp_path):
    tr = make_trainer(tmp_path, CloudSet(), total=4, val_cd_every=2)
    tr.fit()
    assert not any("val_cd" in r for r in read_jsonl(tmp_path / "metrics.jsonl"))


def test_the_prior_of_a_split_trains_on_that_split_s_shapes_into_its_own_folder(trained_run):
    """``pdm train --prior --split 50pct`` trains RUN/50pct/prior on the 50pct subset's training shapes (the
    reconstruction model's of that split), not on every shape; the 100pct prior beside it is untouched."""
    from pdmcli.cli import run_cli
    from pdmcli.data.dataset import PointCloudDataset
    from pdmcli.rundir import RunDir

    from builders.trained_run import TINY

    rd = RunDir(trained_run)
    before = {p.name: p.read_bytes() for p in rd.prior("100pct").checkpoints.iterdir()}
    args = [a for s in TINY + ["train.steps=2", "train.val_fraction=0"] for a in ("--set", s)]
    assert run_cli(["train", "--run", str(trained_run), "--prior", "--split", "50pct", *args, "--quiet"]) == 0
    entry = rd.stage_entry("train:prior:50pct")
    subset = PointCloudDataset(rd.data.path, "train", "50pct")
    assert entry["outputs"]["items"] == len(subset) < len(PointCloudDataset(rd.data.path, "train", "100pct"))
    assert [p.name for p in rd.prior("50pct").checkpoints.iterdir()] == ["step-00000002.pt"]
    assert not rd.shared_prior.path.exists()
    assert {p.name: p.read_bytes() for p in rd.prior("100pct").checkpoints.iterdir()} == before


def test_more_steps_continue_a_finished_training_and_fewer_are_refused(trained_run, capsys):
    """``pdm train ... --set train.steps=9`` on a finished 6-step run continues from its step-6 checkpoint: the
    first six records stay as they were, steps 7-9 follow the cosine stretched to 9 (the multiplier of
    ``warmup_cosine(step, 2, 9)`` on the same base rate), the manifest records the growth; fewer steps or
    another changed key still need --force, and leave the run as it was."""
    from pdmcli.cli import run_cli
    from pdmcli.rundir import RunDir

    rd = RunDir(trained_run)
    model = rd.model("100pct", False)
    before = read_jsonl(model.path / "metrics.jsonl")
    assert [r["step"] for r in before] == list(range(1, 7))
    args = [a for s in TINY for a in ("--set", s)]

    def train(*extra):
        return run_cli(["train", "--run", str(trained_run), "--split", "100pct", *args,
                        *[a for s in extra for a in ("--set", s)], "--quiet"])

    assert train("train.steps=4") == 2 and train("train.steps=9", "train.lr=0.5") == 2
    assert read_jsonl(model.path / "metrics.jsonl") == before
    assert train("train.steps=9") == 0
    after = read_jsonl(model.path / "metrics.jsonl")
    assert [r["step"] for r in after] == list(range(1, 10)) and after[:6] == before
    base = before[0]["lr"] / warmup_cosine(0, 2, 6)
    for r in after[6:]:
        assert r["lr"] == pytest.approx(base * warmup_cosine(r["step"] - 1, 2, 9), rel=1e-6)
    assert after[6]["lr"] > before[5]["lr"]                          # the stretched cosine rose again
    entry = rd.stage_entry("train:100pct:recon")
    assert entry["status"] == "done" and entry["outputs"]["step"] == 9
    assert [(g["key"], g["from"], g["to"]) for g in entry["extended"]] == [("train.steps", 6, 9)]
    assert [p.name for p in list_checkpoints(model.checkpoints)][-1] == "step-00000009.pt"
    assert train("train.steps=9") == 0                               # now the same config: a skip
    from pdmcli.runner import _growth            # 0 = the split's default steps: not comparable, not a growth
    assert _growth({"train": {"steps": 0}}, {"train": {"steps": 9}}, ["train.steps"], ("train.steps",)) == []
    assert _growth({"train": {"steps": 6}}, {"train": {"steps": 9}}, ["train.steps"], ("train.steps",))
    assert read_jsonl(model.path / "metrics.jsonl") == after
    capsys.readouterr()
    assert run_cli(["status", "--run", str(trained_run)]) == 0
    assert "extended train.steps 6 -> 9" in " ".join(capsys.readouterr().out.split())


def test_bf16_on_the_cpu_autocasts_and_learns_like_fp32(tmp_path):
    """``train.precision: bf16`` on a CPU runs the step under bfloat16 autocast (its losses differ from fp32's
    in the low bits, so it did not silently stay fp32) and learns as fp32 does; ``auto`` and ``fp16`` stay fp32
    on the CPU."""
    from pdmcli.train.trainer import resolve_precision

    cpu = torch.device("cpu")
    assert resolve_precision("bf16", cpu) == torch.bfloat16
    assert resolve_precision("auto", cpu) is None and resolve_precision("fp16", cpu) is None
    runs = {}
    for p in ("fp32", "bf16"):
        make_trainer(tmp_path / p, CloudSet(), total=80, checkpoint_every=1000, val_every=1000, precision=p).fit()
        runs[p] = [r["loss"] for r in read_jsonl(tmp_path / p / "metrics.jsonl")]
    assert runs["fp32"] != runs["bf16"]
    first, last = (sum(runs["bf16"][:10]) / 10), (sum(runs["bf16"][-10:]) / 10)
    assert last < 0.7 * first
    assert last == pytest.approx(sum(runs["fp32"][-10:]) / 10, rel=0.15)
