"""bench/release/gpu.py (``make gpu-check``) at its tiny CPU sizes: the JSON's structure and invariants, the table,
the caps and the budget, a failing part recorded without losing the others."""

from __future__ import annotations

import json
import re
import sys
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from bench.release import gpu

REPO = Path(__file__).resolve().parents[1]

STATUSES = {"ok", "skipped", "capped", "failed"}


@pytest.fixture(scope="module")
def cpu_run(tmp_path_factory):
    """One CPU run of the whole check (part 1 limited to tests/test_cuda.py: other files' collection is
    not this check's business); (exit code, JSON record, markdown)."""
    out = tmp_path_factory.mktemp("gpu-check")
    rc = gpu.main(["--device", "cpu", "--out", str(out), "--cuda-tests", "tests/test_cuda.py"])
    rec = json.loads((out / "gpu-check.json").read_text())
    return rc, rec, (out / "gpu-check.md").read_text()


def _parts(rec):
    return {p["name"]: p for p in rec["parts"]}


@pytest.mark.slow  # the whole GPU-check script at CPU sizes
def test_cpu_run_succeeds_in_order_and_within_its_budget(cpu_run):
    rc, rec, _ = cpu_run
    assert rc == 0
    assert [p["name"] for p in rec["parts"]] == list(gpu.PARTS) == ["cuda_tests", "timm", "scan", "train",
                                                                    "sampling", "pipeline"]
    assert rec["mode"] == "tiny" and rec["device"]["type"] == "cpu"
    assert rec["machine"].startswith("machine: ") and "device cpu" in rec["machine"]
    assert rec["fused_scan"].startswith("not used: ") and "CUDA" in rec["fused_scan"]
    assert 0 < rec["wall_s"] < 150
    for p in rec["parts"]:
        assert p["status"] in STATUSES
        assert p["status"] != "failed", p
        assert (p["reason"] is None) == (p["status"] == "ok"), p       # every part not ok says why
        assert 0 <= p["wall_s"] <= p["cap_s"] + 5                        # the caps hold (one call of slack)
        assert p["wall_s"] > 0 or p["status"] == "skipped"


@pytest.mark.slow  # the whole GPU-check script at CPU sizes
def test_cuda_tests_part_collects_the_marked_tests_and_skips_them_on_cpu(cpu_run):
    p = _parts(cpu_run[1])["cuda_tests"]
    n_tests = len(re.findall(r"^def test_", (REPO / "tests" / "test_cuda.py").read_text(), re.M))
    f = p["figures"]
    assert p["status"] == "skipped" and "no CUDA" in p["reason"]
    # every test has its cuda-marked variant (one more for the scan's two forms): only those are collected
    assert f["collected"] == f["skipped"] == n_tests + 1 >= 6
    assert f["passed"] == f["failed"] == f["errors"] == 0 and f["returncode"] == 0


@pytest.mark.slow  # the whole GPU-check script at CPU sizes
def test_scan_part_times_the_pure_scan_and_says_why_fused_is_missing(cpu_run):
    p = _parts(cpu_run[1])["scan"]
    f = p["figures"]
    assert p["status"] == "skipped" and "CUDA" in p["reason"]
    assert f["parallel_ms"] > 0 and f["parallel_calls"] >= 1
    assert f["fused_ms"] is None and f["speedup_fused_vs_parallel"] is None
    assert f["shape_BDLN"] == list(gpu.tiny_sizes().scan_shape)


@pytest.mark.slow  # the whole GPU-check script at CPU sizes
def test_train_part_figures(cpu_run):
    p = _parts(cpu_run[1])["train"]
    f = p["figures"]
    assert p["status"] == "ok"
    assert f["seconds_per_step"] > 0 and f["steps_per_second"] == pytest.approx(1 / f["seconds_per_step"])
    assert 1 <= f["timed_steps"] <= gpu.tiny_sizes().train_iters and f["warmup_steps"] >= 1
    assert f["peak_memory_gib"] is None and f["resident_gib"] is None        # CUDA-only figures: null on CPU
    assert f["peak_above_resident_gib"] is None and f["tf32"] is None
    assert f["autocast"] == "bfloat16"                 # the check's train.precision bf16 autocasts on a CPU too
    assert 0 < f["parameters_m"] < 5 and f["losses_finite"] is True
    assert f["hours_per_100k_steps"] == pytest.approx(f["seconds_per_step"] * 1e5 / 3600)


@pytest.mark.slow  # the whole GPU-check script at CPU sizes
def test_sampling_part_figures(cpu_run):
    from pdmcli.diffusion.config import SampleConfig
    from pdmcli.diffusion.fusion import fusion_plan
    from pdmcli.diffusion.schedulers import DDPMScheduler

    p = _parts(cpu_run[1])["sampling"]
    f = p["figures"]
    sizes = gpu.tiny_sizes()
    assert p["status"] == "ok" and f["ddpm_complete"] and f["ddim_complete"]
    sched = DDPMScheduler()
    sched.set_timesteps(sizes.ddpm_steps)
    prior_steps = fusion_plan(SampleConfig()).prior_steps(sched.timesteps, 1000)
    assert prior_steps > 0
    assert f["ddpm_nfe"] == f["ddpm_nfe_evaluated"] == sizes.ddpm_steps + prior_steps
    assert f["ddim_nfe"] == sizes.ddim_steps and f["ddim_calls"] == sizes.ddim_repeats
    # 24 evaluations (half of them also through the prior at the windows) against 5: DDPM is the slower.
    assert f["ddpm_seconds_per_sample"] > f["ddim_seconds_per_sample"] > 0
    assert f["speedup_ddim_vs_ddpm"] == pytest.approx(f["ddpm_seconds_per_sample"] / f["ddim_seconds_per_sample"])
    assert f["ddpm_peak_memory_gib"] is None and f["ddim_peak_memory_gib"] is None
    assert f["ddpm_peak_above_weights_gib"] is None and f["weights_recon_gib"] is None
    assert f["cuda_graphs"] == "off (CPU)"
    assert f["paper_seconds_per_sample"] == 20.73 and f["paper_peak_memory_gb"] == 0.39
    assert f["ratio_to_paper_seconds"] is None                     # tiny sizes are not the paper's


@pytest.mark.slow  # the whole GPU-check script at CPU sizes
def test_markdown_lists_every_part_and_every_reason(cpu_run):
    _, rec, md = cpu_run
    assert md.startswith("# GPU check") and rec["machine"] in md
    for p in rec["parts"]:
        row = next(line for line in md.splitlines() if line.startswith(f"| {p['name']}: "))
        assert f"| {p['status']} |" in row
        if p["reason"]:
            assert p["reason"] in row and f"**{p['name']} {p['status']}**: {p['reason']}" in md
    figures = [line for line in md.splitlines() if re.match(rf"\| ({'|'.join(gpu.PARTS)}) \| ", line)]
    # every part but timm (not installed here) has figures
    assert {line.split(" | ")[0][2:] for line in figures} == set(gpu.PARTS) - {"timm"}
    assert "DDPM-20 + DWS" in md and "DDIM-5" in md and "not measured on the CPU" in md
    assert "GiB" in md and " GB " not in md.replace("paper 0.39 GB", "")   # binary units, named as such


# ----------------------------------------------------------------------------------------------- the machinery
class FakeClock:
    """A clock that advances only when a fake call 'runs'."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_time_calls_warms_up_then_stops_at_the_cap():
    clock = FakeClock()
    calls, hooks = [], []

    def fn():
        calls.append(clock.now)
        clock.now += 2.0 if len(calls) == 1 else 1.0        # the first call is the slow one

    t = gpu.time_calls(fn, "cpu", warmup=1, iters=100, cap_s=6.5, before_timed=lambda: hooks.append(len(calls)),
                       clock=clock)
    assert t.warmup_seconds == [2.0] and hooks == [1]
    # The next call is predicted by the slowest timed call (the warm-up's until there is one): timed calls
    # end at 3, 4, 5 and 6 s; a fifth would end at 7 > 6.5.
    assert t.seconds == [1.0] * 4 and t.capped and t.median == 1.0
    t = gpu.time_calls(fn, "cpu", warmup=0, iters=3, cap_s=100.0, clock=clock)
    assert len(t.warmup_seconds) == 1 and t.seconds == [1.0] * 3 and not t.capped
    t = gpu.time_calls(fn, "cpu", warmup=2, iters=3, cap_s=0.5, clock=clock)
    assert len(t.warmup_seconds) == 1 and t.seconds == [] and t.capped and t.median is None


def test_nfe_done_counts_both_models_inside_the_windows():
    from pdmcli.diffusion.dws import FusionWindow

    windows = [FusionWindow(2, 3), FusionWindow(8, 2)]
    assert [gpu.nfe_done(k, windows) for k in (0, 2, 3, 5, 8, 9, 10, 12)] == [0, 2, 4, 8, 11, 13, 15, 17]
    assert gpu.nfe_done(7, []) == 7


def test_junit_counts(tmp_path):
    xml = tmp_path / "r.xml"
    xml.write_text('<testsuites><testsuite><testcase classname="t" name="a"/>'
                   '<testcase classname="t" name="b"><failure message="x"/></testcase>'
                   '<testcase classname="t" name="c"><skipped/></testcase>'
                   '<testcase classname="t" name="d"><error/></testcase></testsuite></testsuites>')
    ET.parse(xml)
    assert gpu.junit_counts(xml) == {"collected": 4, "passed": 1, "failed": 1, "errors": 1, "skipped": 1,
                                     "failing": ["t::b", "t::d"]}


def test_a_raising_part_is_recorded_failed_and_the_others_still_run(monkeypatch, tmp_path):
    import torch

    def boom(*args, **kwargs):
        raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB\nmore detail")

    monkeypatch.setattr(gpu, "part_scan", boom)
    rec = gpu.run_check(torch.device("cpu"), gpu.tiny_sizes(), budget_s=60, caps=gpu.TINY_CAPS,
                        only=["scan", "sampling"])
    p = _parts(rec)
    assert p["scan"]["status"] == "failed"
    assert p["scan"]["reason"] == "RuntimeError: CUDA out of memory. Tried to allocate 2.00 GiB"
    assert p["sampling"]["status"] == "ok"
    assert p["cuda_tests"]["status"] == p["train"]["status"] == "skipped"
    assert "not selected" in p["train"]["reason"]
    gpu.write_report(rec, tmp_path)
    assert "**scan failed**: RuntimeError" in (tmp_path / "gpu-check.md").read_text()


def test_an_exhausted_budget_skips_the_remaining_parts():
    import torch

    rec = gpu.run_check(torch.device("cpu"), gpu.tiny_sizes(), budget_s=0, caps=gpu.TINY_CAPS)
    assert [p["status"] for p in rec["parts"]] == ["skipped"] * len(gpu.PARTS)
    assert all("--budget" in p["reason"] for p in rec["parts"])


def test_full_sizes_are_the_papers_and_fit_the_budget():
    from pdmcli.models.config import ModelConfig

    s, cfg = gpu.full_sizes(), gpu.full_sizes().model_config()
    assert (cfg.dim, cfg.depth, cfg.num_points) == (384, 12, 4096) and cfg == ModelConfig(preset="B", encoder_weights="random")
    assert s.train_batch == 16 and s.ddpm_steps == 1000 and s.ddim_steps == 50 and s.image_size == 224
    assert s.scan_shape == (16, 768, 128, 16)
    assert sum(gpu.FULL_CAPS.values()) <= 480 - 45                  # start-up and building fit in the rest
    assert set(gpu.FULL_CAPS) == set(gpu.TINY_CAPS) == set(gpu.PARTS)


def test_cuda_marker_is_registered_and_carried_by_the_cuda_tests():
    markers = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]["markers"]
    assert any(m.startswith("cuda:") for m in markers)
    # Read from the source, not imported: a test module imported by another couples them (tests/builders/).
    # The device fixture's CUDA variant carries the marker and the skip; its CPU dry run neither.
    import ast

    tree = ast.parse((REPO / "tests" / "test_cuda.py").read_text())
    [fixture] = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "device"]
    source = ast.unparse(fixture.decorator_list[0])
    assert "pytest.mark.cuda" in source and "pytest.mark.skipif" in source and "cpu-dry-run" in source
    for name in ("test_selective_scan.py", "test_sync_free.py"):
        assert "@pytest.mark.cuda" in (REPO / "tests" / name).read_text()


def test_the_pipeline_part_reports_a_failing_command(monkeypatch, tmp_path):
    """A pdm command that fails stops the part as failed, with the command and its last line."""
    import subprocess

    import torch

    def failing(args, cwd, timeout):
        return subprocess.CompletedProcess(args, 2, "", "pdm synth: OUT is not writable; choose another folder\n")

    monkeypatch.setattr(gpu, "_pdm", failing)
    p = gpu.part_pipeline(torch.device("cpu"), gpu.tiny_sizes(), 30.0, tmp_path / "w")
    assert p["status"] == "failed" and p["reason"].startswith("pdm synth exited 2: pdm synth: OUT is not writable")
    assert p["figures"]["steps"] == [{"step": "synth", "seconds": p["figures"]["steps"][0]["seconds"], "exit": 2}]


def test_require_cuda_refuses_with_one_line(capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert gpu.main(["--require-cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gpu check: no CUDA device")


def test_the_device_script_refuses_without_cuda_and_installs_nothing(tmp_path):
    """``bash bench/release/gpu_machine.sh`` (make gpu-check) on a machine without CUDA: exit 2, one line on stderr,
    nothing on stdout, nothing written (it stops before pip)."""
    import subprocess

    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    before = sorted(p.name for p in REPO.iterdir())
    proc = subprocess.run(["bash", str(REPO / "bench" / "release" / "gpu_machine.sh")], capture_output=True, text=True,
                          env={"PATH": "/usr/bin:/bin", "PYTHON": sys.executable}, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("gpu check: no CUDA device visible to torch")
    assert sorted(p.name for p in REPO.iterdir()) == before


@pytest.mark.parametrize("scale,status", [(1.0, "ok"), (1.01, "failed")])
def test_scan_part_compares_a_fused_kernel_when_there_is_one(monkeypatch, scale, status):
    """The fused branch (CUDA + mamba_ssm) with the sequential reference standing in for the kernel: an
    agreeing kernel is timed and compared; one that is 1 % off fails the part with the differences."""
    import torch

    from pdmcli.models import selective_scan as ss

    def stand_in(*args, **kwargs):
        return ss.selective_scan_ref(*args, **kwargs) * scale

    monkeypatch.setattr(gpu, "fused_unavailable_reason", lambda device: None)
    monkeypatch.setattr(ss, "selective_scan_fused", stand_in)
    p = gpu.part_scan(torch.device("cpu"), gpu.tiny_sizes(), 10.0)
    f = p["figures"]
    assert p["status"] == status
    assert f["fused_ms"] > 0 and f["parallel_ms"] > 0
    assert f["speedup_fused_vs_parallel"] == pytest.approx(f["parallel_ms"] / f["fused_ms"])
    if status == "ok":
        assert f["rel_diff_y"] < 1e-5 and f["rel_diff_grads_max"] < 1e-4 and p["reason"] is None
    else:
        assert f["rel_diff_y"] == pytest.approx(0.01, rel=1e-3) and "disagree" in p["reason"]
