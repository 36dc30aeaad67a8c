"""One sampling step's network call, replayed from a CUDA graph at fixed shapes.

A sampler calls the same network with the same shapes hundreds of times (DDPM-1000 + DWS: 1,080 calls), and on
a GPU a PDM-B call at batch 1 is bound by the host dispatching its kernels, not by the kernels. A CUDA graph
records the kernels of one call once and replays them with one launch. :class:`GraphedCall` wraps a network:

* the inputs (any nesting of tuples, NamedTuples such as the ``Condition``, dataclasses such as the ``Camera``,
  tensors and plain values) are flattened; their structure, plain values and tensor shapes / dtypes / devices
  form the key of one recording;
* per key, static input buffers are cloned from the first call's inputs, the call is warmed up and recorded
  reading those buffers; each later call copies its inputs into the buffers -- skipping an input that is the
  very tensor copied last time, unmodified since (the condition, the same at every step: only x_t and t are
  copied) -- replays, and returns a copy of the recorded output;
* ``mode="eager"`` runs the same static-buffer logic with a plain call instead of the replay (what the tests
  check on a CPU), ``"off"`` is a plain call, ``"auto"`` is ``"cuda"`` for a network on a CUDA device.

A recording that fails (e.g. an op that synchronises with the host, which CUDA refuses while recording) or
more keys than ``max_graphs`` fall back to plain calls; :attr:`GraphedCall.fallback_reason` says why. The
network must not change its weights or its mode while wrapped (the sampler holds it in eval mode under
no_grad, :func:`pdmcli.diffusion.sampling.sample`); a wrapper lives for one sampling call.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Callable, Literal

import torch

__all__ = ["GraphedCall", "resolve_mode"]

GraphMode = Literal["auto", "cuda", "eager", "off"]


def resolve_mode(mode: str, device: torch.device) -> str:
    """``auto`` -> ``cuda`` on a CUDA device (where ``torch.cuda.CUDAGraph`` exists), else ``off``."""
    if mode not in ("auto", "cuda", "eager", "off"):
        raise ValueError(f"GraphedCall: mode must be auto, cuda, eager or off, got {mode!r}")
    if mode == "auto":
        return "cuda" if device.type == "cuda" and hasattr(torch.cuda, "CUDAGraph") else "off"
    return mode


# ------------------------------------------------------------------------------------------ flattening
def _flatten(obj: Any, leaves: list[torch.Tensor]) -> Any:
    """The structure of ``obj`` with every tensor replaced by its index into ``leaves`` (appended)."""
    if isinstance(obj, torch.Tensor):
        leaves.append(obj)
        return ("T", len(leaves) - 1)
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):                       # NamedTuple
        return ("N", type(obj), tuple(_flatten(v, leaves) for v in obj))
    if isinstance(obj, (tuple, list)):
        return ("S", type(obj), tuple(_flatten(v, leaves) for v in obj))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        names = tuple(f.name for f in dataclasses.fields(obj))
        return ("D", type(obj), names, tuple(_flatten(getattr(obj, n), leaves) for n in names))
    hash(obj)                                                                     # plain values are key parts
    return ("V", obj)


def _unflatten(spec: Any, leaves: list[torch.Tensor]) -> Any:
    kind = spec[0]
    if kind == "T":
        return leaves[spec[1]]
    if kind == "N":
        return spec[1](*(_unflatten(s, leaves) for s in spec[2]))
    if kind == "S":
        return spec[1](_unflatten(s, leaves) for s in spec[2])
    if kind == "D":
        return spec[1](**{n: _unflatten(s, leaves) for n, s in zip(spec[2], spec[3])})
    return spec[1]


class _Recording:
    """One key's static inputs, its recorded call (or, eager, the call itself) and its output."""

    def __init__(self, spec: Any, leaves: list[torch.Tensor]):
        self.spec = spec
        self.static = [t.detach().clone() for t in leaves]
        self.sources: list[torch.Tensor | None] = list(leaves)     # the tensor each buffer was last copied from
        self.versions = [t._version for t in leaves]
        self.graph: Any = None
        self.output: Any = None
        self.copies = 0                                               # buffer refills (a test hook)

    def load(self, leaves: list[torch.Tensor]) -> None:
        for i, src in enumerate(leaves):
            if src is self.sources[i] and src._version == self.versions[i]:
                continue                                              # the same tensor, unchanged: no copy
            self.static[i].copy_(src)
            self.sources[i], self.versions[i] = src, src._version
            self.copies += 1

    def inputs(self) -> Any:
        return _unflatten(self.spec, self.static)


class GraphedCall:
    """``fn(*args)`` through per-signature recordings (module docstring). ``fn`` returns a tensor (or any
    nesting of tensors); the result is a fresh copy, never the recording's buffer.

    mode: ``auto`` | ``cuda`` | ``eager`` | ``off`` (:func:`resolve_mode`, decided from ``device``);
    max_graphs: recordings kept (further signatures run plain); warmup: calls before recording (lazy
    initialisation, cuDNN's algorithm choice, caches such as :func:`pdmcli.models.frozen.derived`).
    """

    def __init__(self, fn: Callable[..., Any], device: torch.device, *, mode: GraphMode = "auto",
                 max_graphs: int = 4, warmup: int = 2) -> None:
        self.fn = fn
        self.mode = resolve_mode(mode, torch.device(device))
        self.max_graphs, self.warmup = int(max_graphs), max(1, int(warmup))
        self.fallback_reason: str | None = None
        self._recordings: dict[Any, _Recording] = {}
        self._pool: Any = None
        self.replays = 0

    @property
    def recordings(self) -> int:
        return len(self._recordings)

    def __call__(self, *args: Any) -> Any:
        if self.mode == "off" or self.fallback_reason is not None:
            return self.fn(*args)
        leaves: list[torch.Tensor] = []
        spec = _flatten(args, leaves)
        key = (spec, tuple((t.shape, t.dtype, t.device, t.requires_grad) for t in leaves))
        rec = self._recordings.get(key)
        if rec is None:
            if len(self._recordings) >= self.max_graphs:
                return self.fn(*args)
            rec = self._record(spec, leaves)
            if rec is None:
                return self.fn(*args)
            self._recordings[key] = rec
        else:
            rec.load(leaves)
        self.replays += 1
        if self.mode == "cuda":
            rec.graph.replay()
            return _clone(rec.output)
        return _clone(self.fn(*rec.inputs()))

    def _record(self, spec: Any, leaves: list[torch.Tensor]) -> _Recording | None:
        rec = _Recording(spec, leaves)
        if self.mode == "eager":
            return rec
        try:
            stream = torch.cuda.Stream()
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream):                      # warm-up off the capture stream, as CUDA asks
                for _ in range(self.warmup):
                    self.fn(*rec.inputs())
            torch.cuda.current_stream().wait_stream(stream)
            if self._pool is None:
                self._pool = torch.cuda.graph_pool_handle()      # one memory pool for every recording
            graph = torch.cuda.CUDAGraph()
            # thread_local: CUDA calls of other threads (a DataLoader's pinning thread during a training run's
            # validation samples) do not invalidate the recording.
            with torch.cuda.graph(graph, pool=self._pool, capture_error_mode="thread_local"):
                rec.output = self.fn(*rec.inputs())
            rec.graph = graph
        except Exception as err:  # noqa: BLE001 -- any recording failure: plain calls from now on
            first = str(err).splitlines()[0] if str(err) else ""
            self.fallback_reason = f"CUDA graph recording failed ({type(err).__name__}: {first[:160]})"
            warnings.warn(f"{self.fallback_reason}; the network runs without a graph", RuntimeWarning,
                          stacklevel=3)
            return None
        return rec


def _clone(out: Any) -> Any:
    if isinstance(out, torch.Tensor):
        return out.clone()
    if isinstance(out, tuple) and hasattr(out, "_fields"):
        return type(out)(*(_clone(v) for v in out))
    if isinstance(out, (tuple, list)):
        return type(out)(_clone(v) for v in out)
    return out
