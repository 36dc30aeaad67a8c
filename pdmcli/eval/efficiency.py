"""The efficiency report of the paper's Table 3: parameters, seconds per sample, NFE, peak memory, device.

The numbers come from where they are measured:

* seconds per sample and network evaluations (NFE) per sample: from ``samples/index.json``, written by the
  sampling stage, which times one whole sampling call per object at batch 1 (all reconstruction steps plus,
  with DWS, the prior's steps: the reference's convention, docs/design.md §6). The sampling stage measures them with
  :func:`timed` and :func:`track_peak_memory` below and stores ``peak_memory_bytes``, ``memory_kind`` and
  ``device`` at the top level of the index (read here when present);
* parameters: counted on the model (:func:`parameter_counts`), in total and without the image encoder
  (the frozen feature extractor is not part of the denoiser, so both are reported).

Peak memory is CUDA's ``max_memory_allocated`` on a GPU (reset before the measured call) and the process's
peak resident set size (``resource.getrusage``, never reset, so an upper bound) on the CPU.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterator, Mapping, NamedTuple, Sequence

import numpy as np

from ..samplesets.index import SampleIndex, parse_sample_index

#: The paper's Table 3 row of PDM (RTX 3090, batch 1), printed next to ours for context.
PAPER_PDM = {"parameters_m": 56.34, "seconds_per_sample": 20.73, "peak_memory_gb": 0.39, "device": "RTX 3090"}

CUDA_MAX_ALLOCATED = "cuda_max_allocated"
CPU_PEAK_RSS = "cpu_peak_rss"


class ParameterCounts(NamedTuple):
    """total: every parameter of the model (shared tensors once); encoder: those of the image encoder."""

    total: int
    encoder: int

    @property
    def without_encoder(self) -> int:
        return self.total - self.encoder


def _unique_numel(params: Iterator[Any]) -> int:
    seen: set[int] = set()
    n = 0
    for p in params:
        if id(p) not in seen:
            seen.add(id(p))
            n += int(p.numel())
    return n


def parameter_counts(model: Any, encoder: Any | None = None,
                     encoder_attrs: Sequence[str] = ("encoder", "image_encoder")) -> ParameterCounts:
    """Count ``model``'s parameters (an ``nn.Module``); the encoder is ``encoder`` or the first of
    ``encoder_attrs`` that the model has (0 when none: a pixels-only model)."""
    if encoder is None:
        for name in encoder_attrs:
            encoder = getattr(model, name, None)
            if encoder is not None and hasattr(encoder, "parameters"):
                break
            encoder = None
    total = _unique_numel(model.parameters())
    enc = _unique_numel(encoder.parameters()) if encoder is not None else 0
    return ParameterCounts(total, enc)


# ------------------------------------------------------------------------------------------ measuring
@dataclass
class PeakMemory:
    """Filled in when the :func:`track_peak_memory` block exits. bytes is None when unavailable."""

    kind: str
    bytes: int | None = None

    @property
    def gb(self) -> float | None:
        return None if self.bytes is None else self.bytes / 1024 ** 3


def cpu_peak_rss_bytes() -> int | None:
    """Peak resident set size of this process, bytes; None where it cannot be read.

    ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux, bytes on macOS), raised to ``/proc``'s
    ``VmHWM``/``VmRSS`` on Linux: the kernel updates the rusage high-water mark lazily, so it can trail the
    resident size by a few pages (per-thread RSS counters are folded in lazily).
    """
    peak = None
    try:
        import resource

        raw = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        peak = int(raw) if sys.platform == "darwin" else int(raw) * 1024
    except ImportError:  # Windows
        pass
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(("VmHWM:", "VmRSS:")):
                    peak = max(peak or 0, int(line.split()[1]) * 1024)
    except (OSError, ValueError):
        pass
    return peak


@contextlib.contextmanager
def track_peak_memory(device: Any = "cpu") -> Iterator[PeakMemory]:
    """``with track_peak_memory(dev) as mem: ...`` then ``mem.bytes``: CUDA max-allocated during the block on
    a GPU (the peak counter is reset on entry), the process's peak RSS on the CPU."""
    dev = str(device)
    if dev.startswith("cuda"):
        import torch

        torch.cuda.synchronize(dev)
        torch.cuda.reset_peak_memory_stats(dev)
        mem = PeakMemory(CUDA_MAX_ALLOCATED)
        try:
            yield mem
        finally:
            torch.cuda.synchronize(dev)
            mem.bytes = int(torch.cuda.max_memory_allocated(dev))
    else:
        mem = PeakMemory(CPU_PEAK_RSS)
        try:
            yield mem
        finally:
            mem.bytes = cpu_peak_rss_bytes()


def timed(fn: Callable[[], Any], device: Any = "cpu") -> tuple[Any, float]:
    """(fn(), wall seconds), synchronising CUDA before and after so queued kernels are counted."""
    dev = str(device)
    sync = None
    if dev.startswith("cuda"):
        import torch

        def sync() -> None:
            torch.cuda.synchronize(dev)

        sync()
    t0 = time.perf_counter()
    out = fn()
    if sync is not None:
        sync()
    return out, time.perf_counter() - t0


def device_name(device: Any = "cpu") -> str:
    """A readable name: the GPU's (``torch.cuda.get_device_name``) or the CPU model with its core count."""
    dev = str(device)
    if dev.startswith("cuda"):
        import torch

        return torch.cuda.get_device_name(dev)
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass

    return f"CPU {model} ({os.cpu_count()} cores)"


# ------------------------------------------------------------------------------------------ the report
@dataclass
class EfficiencyReport:
    """One row of Table 3 (None where not measured). parameters_m: the reconstruction model;
    prior_parameters_m: the DWS prior's, when the samples used one. seconds are per sample: the batch's wall
    time divided by ``batch_size`` (the paper's figure is at batch 1; a larger batch gives a lower figure)."""

    parameters_m: float | None
    parameters_m_without_encoder: float | None
    prior_parameters_m: float | None
    sampler: str | None
    batch_size: int | None
    steps: int | None
    nfe_per_sample: float | None
    seconds_per_sample: float | None
    seconds_per_sample_median: float | None
    seconds_per_sample_std: float | None
    n_timed: int
    peak_memory_gb: float | None
    memory_kind: str | None
    device: str | None

    def to_record(self) -> dict:
        rec = asdict(self)
        rec["paper_pdm"] = dict(PAPER_PDM)
        return rec


def _numbers(entries: Sequence[Any], key: str) -> np.ndarray:
    vals = [getattr(e, key) for e in entries]
    arr = np.array([float(v) for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)],
                   dtype=np.float64)
    return arr[np.isfinite(arr)]


def efficiency_report(sample_index: Any, params: ParameterCounts | None = None,
                      prior_params: ParameterCounts | None = None) -> EfficiencyReport:
    """Table 3 from a sample index (a :class:`~pdmcli.samplesets.index.SampleIndex`, or its parsed JSON: see the
    module doc) and the models' parameter counts.

    Read from the index: per object ``seconds``, ``nfe``, ``steps``, ``sampler``; at the top level (when the
    sampling stage records them) ``fusion`` (or the older ``dws``), ``batch_size``, ``peak_memory_bytes``,
    ``memory_kind``, ``device``.

    The first timed sample is dropped when there are several, since it includes one-time warm-up (kernel
    selection, allocator growth) that a per-sample figure should not carry.
    """

    if not isinstance(sample_index, SampleIndex):
        sample_index = parse_sample_index(sample_index)
    entries = sample_index.rows
    top = sample_index.header
    secs = _numbers(entries, "seconds")
    if secs.size > 1:
        secs = secs[1:]
    nfe = _numbers(entries, "nfe")
    steps = _numbers(entries, "steps")
    samplers = sorted({str(e.sampler) for e in entries if e.sampler is not None})
    fusion = sample_index.fusion
    if samplers and fusion != "none":
        samplers = [f"{s} + {fusion.upper()}" for s in samplers]
    peak = top.get("peak_memory_bytes")
    batch = top.get("batch_size")
    return EfficiencyReport(
        parameters_m=round(params.total / 1e6, 3) if params is not None else None,
        parameters_m_without_encoder=round(params.without_encoder / 1e6, 3) if params is not None else None,
        prior_parameters_m=round(prior_params.total / 1e6, 3) if prior_params is not None else None,
        sampler=", ".join(samplers) or None,
        batch_size=int(batch) if isinstance(batch, int) and not isinstance(batch, bool) else None,
        steps=int(np.median(steps)) if steps.size else None,
        nfe_per_sample=float(nfe.mean()) if nfe.size else None,
        seconds_per_sample=float(secs.mean()) if secs.size else None,
        seconds_per_sample_median=float(np.median(secs)) if secs.size else None,
        seconds_per_sample_std=float(secs.std()) if secs.size else None,
        n_timed=int(secs.size),
        peak_memory_gb=round(float(peak) / 1024 ** 3, 4) if isinstance(peak, (int, float)) else None,
        memory_kind=str(top["memory_kind"]) if top.get("memory_kind") else None,
        device=str(top["device"]) if top.get("device") else None)


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _rows(rec: Mapping[str, Any]) -> list[tuple[str, str, str]]:
    paper = rec.get("paper_pdm", PAPER_PDM)
    mem_label = {CUDA_MAX_ALLOCATED: "GPU memory, max allocated (GB)",
                 CPU_PEAK_RSS: "CPU memory, peak RSS (GB)"}.get(rec.get("memory_kind"), "peak memory (GB)")
    batch = rec.get("batch_size")
    rows = [("parameters (M)", _fmt(rec.get("parameters_m")), _fmt(paper.get("parameters_m"))),
            ("parameters without encoder (M)", _fmt(rec.get("parameters_m_without_encoder")), "–")]
    if rec.get("prior_parameters_m") is not None:
        rows.append(("prior parameters (M)", _fmt(rec.get("prior_parameters_m")), "–"))
    return rows + [
            ("sampler", _fmt(rec.get("sampler")), "DDPM 1000 + DWS"),
            ("network evaluations per sample", _fmt(rec.get("nfe_per_sample"), 1), "–"),
            (f"runtime per sample, batch {batch if batch else '?'} (s)", _fmt(rec.get("seconds_per_sample"), 3),
             _fmt(paper.get("seconds_per_sample"))),
            (mem_label, _fmt(rec.get("peak_memory_gb"), 3), _fmt(paper.get("peak_memory_gb"))),
            ("device", _fmt(rec.get("device")), str(paper.get("device", "–")))]


def efficiency_table_md(rec: Mapping[str, Any]) -> str:
    """Markdown of an :meth:`EfficiencyReport.to_record` dict, with the paper's PDM row beside it."""
    lines = ["| | this run | paper (PDM) |", "|:--|--:|--:|"]
    lines += [f"| {a} | {b.replace('|', '/')} | {c} |" for a, b, c in _rows(rec)]
    return "\n".join(lines) + "\n"


def efficiency_table_rich(rec: Mapping[str, Any], title: str = "efficiency (Table 3)"):
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=escape(title), header_style="bold")
    t.add_column("")
    t.add_column("this run", justify="right")
    t.add_column("paper (PDM)", justify="right", style="dim")
    for row in _rows(rec):
        t.add_row(*row)
    return t
