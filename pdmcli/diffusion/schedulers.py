"""Noise schedulers for diffusion: DDPM (ancestral), DDIM (deterministic at η = 0) and DPM-Solver++(2M) (its
ODE and SDE variants, multistep).

Diffusers-style plain classes (not ``nn.Module``): they hold the β schedule as float64 CPU tensors and are
cheap to build. Conventions:

* Training timesteps are ``0 .. T-1`` (``T = num_train_steps``); ``alphas_cumprod[t] = ᾱ_t = prod_{s<=t}
  (1 - β_s)``. The forward process is ``x_t = sqrt(ᾱ_t) x_0 + sqrt(1 - ᾱ_t) ε`` (:meth:`add_noise`).
* :meth:`set_timesteps` picks the sampler's grid, a descending ``LongTensor`` ``timesteps``; one
  :meth:`step` maps ``x_t`` at ``timesteps[i]`` to ``x`` at ``timesteps[i + 1]`` (the "previous" timestep;
  after the last grid point the previous ᾱ is 1, i.e. the clean sample).
* ``t`` passed to :meth:`step` is an ``int`` or a ``(B,)`` tensor of grid timesteps; coefficients are gathered
  per element, so a batch may mix timesteps.
* ``prediction_type`` says what the network outputs: ``epsilon`` (the paper's and the default), ``sample``
  (x0) or ``v``. :meth:`training_target` is what it is trained on, :meth:`epsilon` turns its output back into
  the ε that :meth:`step` takes (the sampling loop calls it).
* Noise is drawn by :func:`randn`, which accepts one ``torch.Generator`` or a list with one generator per batch
  row, so that a sample's trajectory does not depend on which other samples share its batch.
* A multistep solver (:class:`DPMSolverScheduler`) keeps the previous step's x̂_0 between calls of
  :meth:`step`: one trajectory, one instance. :meth:`chain` gives the instance a new trajectory steps with (a
  copy without history for a stateful scheduler, the scheduler itself for the stateless DDPM / DDIM); the
  sampling loop takes one per chain (DWS and BDM run two) and a new one where a fusion changes the cloud.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Sequence

import torch

from .config import SPACINGS

GeneratorLike = torch.Generator | Sequence[torch.Generator] | None

SCHEDULES = ("linear", "scaled_linear", "cosine")
PREDICTIONS = ("epsilon", "sample", "v")
VARIANCES = ("fixed_small", "fixed_large")


def randn(shape: Sequence[int], generator: GeneratorLike = None, *, device: torch.device | str | None = None,
          dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Standard normal noise of ``shape``.

    ``generator`` may be ``None`` (the global RNG), one generator, or a list of ``shape[0]`` generators (row
    ``b`` drawn from ``generator[b]``). Noise is drawn on the generator's device (CPU generators are the norm)
    and then moved to ``device``, so a seed gives the same numbers on CPU and CUDA.
    """
    shape = tuple(int(s) for s in shape)
    if generator is None or isinstance(generator, torch.Generator):
        gen_device = generator.device if generator is not None else device
        return torch.randn(shape, generator=generator, device=gen_device, dtype=dtype).to(device)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"randn: got {len(gens)} generators for a batch of {shape[0]}")
    rows = [torch.randn(shape[1:], generator=g, device=g.device, dtype=dtype) for g in gens]
    return torch.stack(rows).to(device)


def make_betas(num_train_steps: int, beta_start: float, beta_end: float, schedule: str) -> torch.Tensor:
    """β_t, t = 0..T-1, float64 (T,).

    ``linear``: evenly spaced in [beta_start, beta_end] (the reference). ``scaled_linear``: evenly spaced in
    √β, then squared. ``cosine``: Nichol & Dhariwal's ᾱ(t) = cos²((t/T + s)/(1 + s)·π/2), s = 0.008, with β
    clipped to 0.999 (beta_start/beta_end unused).
    """
    T = int(num_train_steps)
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, T, dtype=torch.float64)
    if schedule == "scaled_linear":
        return torch.linspace(beta_start ** 0.5, beta_end ** 0.5, T, dtype=torch.float64) ** 2
    if schedule == "cosine":
        s = 0.008
        steps = torch.arange(T + 1, dtype=torch.float64) / T
        f = torch.cos((steps + s) / (1 + s) * math.pi / 2) ** 2
        abar = f / f[0]
        return (1 - abar[1:] / abar[:-1]).clamp(max=0.999)
    raise ValueError(f"unknown beta schedule {schedule!r}; expected one of {SCHEDULES}")


def make_timesteps(num_train_steps: int, num_steps: int, spacing: str) -> torch.Tensor:
    """A descending grid of ``num_steps`` distinct training timesteps (LongTensor).

    ``trailing`` (default): ``round(T - k·T/n) - 1`` for k = 0..n-1, so the grid always starts at T-1 (the
    step the Gaussian prior x_T belongs to) and ends near ``T/n - 1``. ``leading``: ``k·(T // n)`` reversed
    (diffusers' DDIM default; starts below T-1 for small n). ``linspace``: ``round(linspace(T-1, 0, n))``.
    ``quadratic``: trailing in √t, ``round(T·((n-k)/n)²) - 1`` (DPM-Solver's ``time_quadratic`` grid laid like
    ``trailing``): from T-1 down to about ``T/n² - 1``, its steps shorter where t is small, the low-noise end
    where a cloud's fine shape forms; where rounding would repeat a timestep at that end, each is raised to one
    above the next. With ``n == T`` all four give ``T-1, ..., 0``.
    """
    T, n = int(num_train_steps), int(num_steps)
    if not 1 <= n <= T:
        raise ValueError(f"num_steps must be in [1, {T}], got {n}")
    if spacing == "trailing":
        ts = torch.round(torch.arange(T, 0, -T / n, dtype=torch.float64)[:n]).long() - 1
    elif spacing == "leading":
        ts = (torch.arange(n, dtype=torch.long) * (T // n)).flip(0)
    elif spacing == "linspace":
        ts = torch.round(torch.linspace(T - 1, 0, n, dtype=torch.float64)).long()
    elif spacing == "quadratic":
        k = torch.arange(n, dtype=torch.float64)
        raw = (torch.round(T * ((n - k) / n) ** 2).long() - 1).tolist()
        ts_list = [max(raw[-1], 0)]
        for t in reversed(raw[:-1]):                 # from the clean end up: strictly descending, distinct
            ts_list.append(max(t, ts_list[-1] + 1))
        ts = torch.tensor(ts_list[::-1], dtype=torch.long)
    else:
        raise ValueError(f"unknown timestep spacing {spacing!r}; expected one of {SPACINGS}")
    return ts


class _Scheduler:
    """Shared β schedule, forward process and grid bookkeeping of :class:`DDPMScheduler` and
    :class:`DDIMScheduler`."""

    _extra_keys: tuple[str, ...] = ()

    def __init__(self, num_train_steps: int = 1000, beta_start: float = 1e-5, beta_end: float = 8e-3,
                 schedule: str = "linear", timestep_spacing: str = "trailing", clip_sample: float = 0.0,
                 prediction_type: str = "epsilon"):
        if prediction_type not in PREDICTIONS:
            raise ValueError(f"unknown prediction type {prediction_type!r}; expected one of {PREDICTIONS}")
        self.prediction_type = prediction_type
        if num_train_steps < 1:
            raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}")
        if schedule != "cosine" and not 0 < beta_start <= beta_end < 1:
            raise ValueError(f"need 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
        if timestep_spacing not in SPACINGS:
            raise ValueError(f"unknown timestep spacing {timestep_spacing!r}; expected one of {SPACINGS}")
        if clip_sample < 0:
            raise ValueError(f"clip_sample must be >= 0 (0 = no clipping), got {clip_sample}")
        self.num_train_steps = int(num_train_steps)
        self.beta_start = float(beta_start)
        self.beta_end = float(beta_end)
        self.schedule = schedule
        self.timestep_spacing = timestep_spacing
        self.clip_sample = float(clip_sample)
        self.betas = make_betas(self.num_train_steps, beta_start, beta_end, schedule)       # (T,) float64
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)                              # ᾱ_t, (T,)
        self.set_timesteps(self.num_train_steps)

    # ------------------------------------------------------------------ its settings
    def to_config(self) -> dict[str, Any]:
        """The constructor arguments as a plain dict, with the class name under ``type`` (its repr; two
        schedulers with equal configs step alike)."""
        keys = ("num_train_steps", "beta_start", "beta_end", "schedule", "timestep_spacing", "clip_sample",
                "prediction_type")
        return {"type": type(self).__name__, **{k: getattr(self, k) for k in keys + self._extra_keys}}

    def chain(self) -> "_Scheduler":
        """The scheduler a new trajectory steps with: this one (DDPM and DDIM keep no state between steps)."""
        return self

    # ------------------------------------------------------------------ forward process
    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(ᾱ_t) x0 + sqrt(1 - ᾱ_t) noise``. x0, noise: (B, ...); t: (B,) int64 in [0, T)."""
        if x0.shape != noise.shape:
            raise ValueError(f"add_noise: x0 {tuple(x0.shape)} and noise {tuple(noise.shape)} differ")
        abar = self._gather(self.alphas_cumprod, t, x0)
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def training_target(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """What the network learns to output for ``x_t = add_noise(x0, noise, t)``: ``epsilon`` the noise,
        ``sample`` x0 itself, ``v`` = sqrt(ᾱ_t) ε - sqrt(1 - ᾱ_t) x0 (Salimans & Ho). x0, noise: (B, ...)."""
        if self.prediction_type == "epsilon":
            return noise
        if self.prediction_type == "sample":
            return x0
        abar = self._gather(self.alphas_cumprod, t, x0)
        return abar.sqrt() * noise - (1 - abar).sqrt() * x0

    def epsilon(self, model_output: torch.Tensor, t: int | torch.Tensor, x_t: torch.Tensor) -> torch.Tensor:
        """The ε that ``model_output`` (a :meth:`training_target`-type prediction at x_t, t) implies; the
        sampler steps take ε. Identity for ``epsilon``."""
        if self.prediction_type == "epsilon":
            return model_output
        abar = self._gather(self.alphas_cumprod, t, x_t)
        if self.prediction_type == "sample":
            return (x_t - abar.sqrt() * model_output) / (1 - abar).sqrt()
        return abar.sqrt() * model_output + (1 - abar).sqrt() * x_t

    # ------------------------------------------------------------------ grid
    def set_timesteps(self, num_steps: int) -> None:
        """Choose the sampling grid: ``self.timesteps`` (n,) descending int64, ``self.num_inference_steps``."""
        self.timesteps = make_timesteps(self.num_train_steps, num_steps, self.timestep_spacing)
        self.num_inference_steps = int(num_steps)
        # prev[t] = the grid timestep after t (-1 after the last one); -2 marks "t is not on the grid".
        prev = torch.full((self.num_train_steps,), -2, dtype=torch.long)
        prev[self.timesteps] = torch.cat([self.timesteps[1:], torch.tensor([-1])])
        self._prev = prev

    def previous_timestep(self, t: int | torch.Tensor) -> torch.Tensor:
        """The grid timestep following ``t`` (-1 after the last one). t: int or (B,) -> LongTensor like t."""
        t = torch.as_tensor(t, dtype=torch.long).cpu()
        if ((t < 0) | (t >= self.num_train_steps)).any() or (self._prev[t] == -2).any():
            raise ValueError(f"timestep(s) {t.tolist()} are not on the sampling grid; call set_timesteps first")
        return self._prev[t]

    def _alpha_pair(self, t: int | torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(ᾱ_t, ᾱ_prev) broadcastable against ``like`` (B, ...), ᾱ_prev = 1 after the last grid step."""
        t = torch.as_tensor(t, dtype=torch.long).cpu()
        prev = self.previous_timestep(t)
        abar_prev_all = torch.cat([self.alphas_cumprod, torch.ones(1, dtype=torch.float64)])  # index -1 -> 1
        abar_t = self._gather(self.alphas_cumprod, t, like)
        abar_prev = self._gather(abar_prev_all, prev, like)
        return abar_t, abar_prev

    def _gather(self, table: torch.Tensor, t: int | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """table[t] computed in float64, cast to like's dtype/device and shaped (B, 1, ..., 1) (or scalar).

        t on the host (an int, or a CPU tensor as the samplers pass) indexes the host table; a device tensor
        (the training step's timesteps) indexes a copy of the table on that device, made once: moving t to
        the host would make every training step wait for the GPU."""
        t = torch.as_tensor(t, dtype=torch.long)
        if t.device.type != "cpu":
            table = self._table_on(table, t.device)
        vals = table[t]
        if vals.ndim == 1:
            if vals.shape[0] != like.shape[0]:
                raise ValueError(f"t has {vals.shape[0]} entries for a batch of {like.shape[0]}")
            vals = vals.reshape(-1, *([1] * (like.ndim - 1)))
        return vals.to(device=like.device, dtype=like.dtype)

    def _table_on(self, table: torch.Tensor, device: torch.device) -> torch.Tensor:
        """A cached copy of ``table`` (T,) on ``device`` (float64, float32 where the device has no float64)."""
        cache = self.__dict__.setdefault("_device_tables", {})
        key = (id(table), str(device))
        hit = cache.get(key)
        if hit is None or hit[0] is not table:  # the table object itself is kept, so its id is never reused
            dtype = torch.float32 if device.type == "mps" else table.dtype
            hit = cache[key] = (table, table.to(device=device, dtype=dtype))
        return hit[1]

    def predict_x0(self, eps: torch.Tensor, t: int | torch.Tensor, x_t: torch.Tensor) -> torch.Tensor:
        """``x̂_0 = (x_t - sqrt(1 - ᾱ_t) ε) / sqrt(ᾱ_t)``, clipped to ±clip_sample when clip_sample > 0."""
        abar_t = self._gather(self.alphas_cumprod, t, x_t)
        x0 = (x_t - (1 - abar_t).sqrt() * eps) / abar_t.sqrt()
        if self.clip_sample > 0:
            x0 = x0.clamp(-self.clip_sample, self.clip_sample)
        return x0

    def epsilon_from_x0(self, x0: torch.Tensor, t: int | torch.Tensor, x_t: torch.Tensor) -> torch.Tensor:
        """The ε for which :meth:`predict_x0` at (x_t, t) gives ``x0`` (unclipped):
        ``ε = (x_t - sqrt(ᾱ_t) x0) / sqrt(1 - ᾱ_t)``. A guidance that corrects x̂_0 steps with this ε."""
        abar_t = self._gather(self.alphas_cumprod, t, x_t)
        return (x_t - abar_t.sqrt() * x0) / (1 - abar_t).sqrt()

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.to_config().items() if k != "type")
        return f"{type(self).__name__}({args})"


class DDPMScheduler(_Scheduler):
    """Ancestral DDPM sampling (Ho et al. 2020) with ε-prediction.

    For a grid step t -> s (s = previous timestep; s = t - 1 with the full grid), with β'_t = 1 - ᾱ_t / ᾱ_s:
    posterior mean ``μ = sqrt(ᾱ_s) β'_t / (1 - ᾱ_t) · x̂_0 + sqrt(1 - β'_t) (1 - ᾱ_s) / (1 - ᾱ_t) · x_t`` and
    variance ``fixed_small``: β̃ = (1 - ᾱ_s) / (1 - ᾱ_t) · β'_t (the reference's) or ``fixed_large``: β'_t. No
    noise is added on the final step.
    """

    _extra_keys = ("variance",)

    def __init__(self, num_train_steps: int = 1000, beta_start: float = 1e-5, beta_end: float = 8e-3,
                 schedule: str = "linear", timestep_spacing: str = "trailing", clip_sample: float = 0.0,
                 variance: str = "fixed_small", prediction_type: str = "epsilon"):
        if variance not in VARIANCES:
            raise ValueError(f"unknown variance type {variance!r}; expected one of {VARIANCES}")
        self.variance = variance
        super().__init__(num_train_steps, beta_start, beta_end, schedule, timestep_spacing, clip_sample,
                         prediction_type)

    def posterior(self, x0: torch.Tensor, t: int | torch.Tensor, x_t: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean (B, ...) and variance (broadcastable) of q(x_s | x_t, x_0) for the grid step t -> s."""
        abar_t, abar_s = self._alpha_pair(t, x_t)
        beta = 1 - abar_t / abar_s
        mean = (abar_s.sqrt() * beta / (1 - abar_t)) * x0 + ((1 - beta).sqrt() * (1 - abar_s) / (1 - abar_t)) * x_t
        var = beta if self.variance == "fixed_large" else (1 - abar_s) / (1 - abar_t) * beta
        return mean, var.clamp(min=1e-20)

    def step(self, eps: torch.Tensor, t: int | torch.Tensor, x_t: torch.Tensor,
             generator: GeneratorLike = None) -> torch.Tensor:
        """One ancestral step: x_t (B, ...) at grid timestep t -> x_s. eps: (B, ...) predicted noise."""
        x0 = self.predict_x0(eps, t, x_t)
        mean, var = self.posterior(x0, t, x_t)
        prev = self.previous_timestep(t)
        if bool((prev < 0).all()):
            return mean
        noise = randn(x_t.shape, generator, device=x_t.device, dtype=x_t.dtype)
        last = (prev < 0).to(x_t.dtype).to(x_t.device)
        if last.ndim == 1:
            last = last.reshape(-1, *([1] * (x_t.ndim - 1)))
        return mean + (1 - last) * var.sqrt() * noise


class DDIMScheduler(_Scheduler):
    """DDIM (Song et al. 2021) with ε-prediction and stochasticity η.

    For a grid step t -> s: ``σ = η sqrt((1 - ᾱ_s) / (1 - ᾱ_t)) sqrt(1 - ᾱ_t / ᾱ_s)`` and
    ``x_s = sqrt(ᾱ_s) x̂_0 + sqrt(1 - ᾱ_s - σ²) ε + σ z``. η = 0 is deterministic (a given x_T gives one
    result); η = 1 on the full grid is exactly DDPM with ``fixed_small`` variance.
    """

    _extra_keys = ("eta",)

    def __init__(self, num_train_steps: int = 1000, beta_start: float = 1e-5, beta_end: float = 8e-3,
                 schedule: str = "linear", timestep_spacing: str = "trailing", clip_sample: float = 0.0,
                 eta: float = 0.0, prediction_type: str = "epsilon"):
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        self.eta = float(eta)
        super().__init__(num_train_steps, beta_start, beta_end, schedule, timestep_spacing, clip_sample,
                         prediction_type)

    def step(self, eps: torch.Tensor, t: int | torch.Tensor, x_t: torch.Tensor,
             generator: GeneratorLike = None) -> torch.Tensor:
        """One DDIM step: x_t (B, ...) at grid timestep t -> x_s. eps: (B, ...) predicted noise."""
        abar_t, abar_s = self._alpha_pair(t, x_t)
        x0 = self.predict_x0(eps, t, x_t)
        if self.clip_sample > 0:
            # Re-derive ε from the clipped x̂_0 so the direction term stays consistent with it.
            eps = (x_t - abar_t.sqrt() * x0) / (1 - abar_t).sqrt()
        sigma = self.eta * ((1 - abar_s) / (1 - abar_t) * (1 - abar_t / abar_s)).clamp(min=0).sqrt()
        x_s = abar_s.sqrt() * x0 + (1 - abar_s - sigma ** 2).clamp(min=0).sqrt() * eps
        if self.eta > 0:
            x_s = x_s + sigma * randn(x_t.shape, generator, device=x_t.device, dtype=x_t.dtype)
        return x_s


class DPMSolverScheduler(_Scheduler):
    """DPM-Solver++(2M) (Lu et al. 2022), data prediction, multistep; ``stochastic`` for its SDE variant
    (diffusers' ``sde-dpmsolver++``, midpoint), which draws fresh noise each step.

    With α = sqrt(ᾱ), σ = sqrt(1 - ᾱ), λ = log(α / σ), a grid step t -> s (s the previous timestep) has
    h = λ_s - λ_t and, D0 = x̂_0(x_t) and D1 = (D0 - x̂_0 of the step before) · h / (λ_t - λ_before):

    * ODE: ``x_s = σ_s/σ_t x_t + α_s (1 - e^{-h}) (D0 + D1 / 2)``;
    * SDE: ``x_s = σ_s/σ_t e^{-h} x_t + α_s (1 - e^{-2h}) (D0 + D1 / 2) + σ_s sqrt(1 - e^{-2h}) z``.

    The first step of a trajectory (no x̂_0 before it) and the last one (to ᾱ = 1, where h is infinite) are
    first order (D1 = 0), as diffusers' ``DPMSolverMultistepScheduler`` with ``final_sigmas_type="zero"``
    does; the first-order ODE step is DDIM with η = 0, the first-order SDE step DDIM with η = 1. The previous
    x̂_0 and its timestep are the instance's state: take one :meth:`chain` per trajectory.
    """

    _extra_keys = ("stochastic",)

    def __init__(self, num_train_steps: int = 1000, beta_start: float = 1e-5, beta_end: float = 8e-3,
                 schedule: str = "linear", timestep_spacing: str = "trailing", clip_sample: float = 0.0,
                 stochastic: bool = False, prediction_type: str = "epsilon"):
        self.stochastic = bool(stochastic)
        super().__init__(num_train_steps, beta_start, beta_end, schedule, timestep_spacing, clip_sample,
                         prediction_type)                         # (set_timesteps resets the history)

    def reset(self) -> None:
        """Forget the trajectory: the next :meth:`step` is first order."""
        self._last_x0: torch.Tensor | None = None
        self._last_t: torch.Tensor | None = None

    def set_timesteps(self, num_steps: int) -> None:
        super().set_timesteps(num_steps)
        self.reset()

    def chain(self) -> "DPMSolverScheduler":
        """A copy of this scheduler (its grid) without history, for one new trajectory."""
        fresh = copy.copy(self)
        fresh.reset()
        return fresh

    def _coefficients(self, t: torch.Tensor, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """α, σ at t and at the previous timestep s, e^{-h} and h, float64, shaped (B, 1, ..., 1) or scalar."""
        like64 = torch.empty((like.shape[0],) + (1,) * (like.ndim - 1), dtype=torch.float64)
        abar_t, abar_s = self._alpha_pair(t, like64)
        a_t, s_t, a_s, s_s = abar_t.sqrt(), (1 - abar_t).sqrt(), abar_s.sqrt(), (1 - abar_s).sqrt()
        ratio = (a_t * s_s) / (s_t * a_s)                        # e^{-h}, 0 at the clean end (σ_s = 0)
        return {"a_s": a_s, "s_s": s_s, "s_t": s_t, "exp_neg_h": ratio, "h": -torch.log(ratio)}

    def _lambda(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        like64 = torch.empty((like.shape[0],) + (1,) * (like.ndim - 1), dtype=torch.float64)
        abar = self._gather(self.alphas_cumprod, t, like64)
        return 0.5 * torch.log(abar / (1 - abar))

    def step(self, eps: torch.Tensor, t: int | torch.Tensor, x_t: torch.Tensor,
             generator: GeneratorLike = None) -> torch.Tensor:
        """One solver step: x_t (B, ...) at grid timestep t -> x_s; eps (B, ...) the predicted noise. Stores
        this step's x̂_0 for the next one."""
        t = torch.as_tensor(t, dtype=torch.long).cpu()
        c = self._coefficients(t, x_t)
        x0 = self.predict_x0(eps, t, x_t)
        final = bool((self.previous_timestep(t) < 0).any())
        d = x0
        if self._last_x0 is not None and not final:
            lam_t, lam_before = self._lambda(t, x_t), self._lambda(self._last_t, x_t)
            r = (c["h"] / (lam_t - lam_before)).to(device=x_t.device, dtype=x_t.dtype)
            d = x0 + 0.5 * r * (x0 - self._last_x0)
        self._last_x0, self._last_t = x0, t
        e = c["exp_neg_h"]
        if not self.stochastic:
            return (c["s_s"] / c["s_t"]).to(x_t) * x_t + (c["a_s"] * (1 - e)).to(x_t) * d
        x_s = (c["s_s"] / c["s_t"] * e).to(x_t) * x_t + (c["a_s"] * (1 - e ** 2)).to(x_t) * d
        noise_scale = (c["s_s"] * (1 - e ** 2).clamp(min=0).sqrt())
        if bool((noise_scale == 0).all()):
            return x_s
        return x_s + noise_scale.to(x_t) * randn(x_t.shape, generator, device=x_t.device, dtype=x_t.dtype)


SCHEDULERS = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler, "dpm": DPMSolverScheduler,
              "dpm-sde": DPMSolverScheduler}


def make_scheduler(diffusion: Any, kind: str = "ddpm", *, eta: float = 0.0, timestep_spacing: str = "trailing",
                   steps: int | None = None) -> _Scheduler:
    """The one way the project builds a scheduler from its configuration: a ``kind`` (``"ddpm"``, ``"ddim"``,
    ``"dpm"`` or ``"dpm-sde"``: DPM-Solver++(2M), ODE or SDE) sampler over the forward process ``diffusion``.

    diffusion: the ``diffusion:`` section (:class:`~pdmcli.diffusion.config.DiffusionConfig`: num_train_steps,
    beta_start, beta_end, schedule, clip_sample, prediction, and for DDPM variance), or a scheduler whose forward
    process to reuse (the trainer's validation sampler is the DDIM twin of its training scheduler).
    eta: DDIM's noise scale (DDPM and DPM-Solver ignore it: dpm-sde's noise is its own). timestep_spacing and
    steps: the sampling grid
    (``steps`` None: the full grid T-1, ..., 0, as the constructor sets it).
    """
    if kind not in SCHEDULERS:
        raise ValueError(f"unknown scheduler kind {kind!r}; expected one of {tuple(SCHEDULERS)}")
    if isinstance(diffusion, _Scheduler):
        prediction, variance = diffusion.prediction_type, getattr(diffusion, "variance", "fixed_small")
    else:
        prediction, variance = diffusion.prediction, diffusion.variance
    common = dict(num_train_steps=diffusion.num_train_steps, beta_start=diffusion.beta_start,
                  beta_end=diffusion.beta_end, schedule=diffusion.schedule, timestep_spacing=timestep_spacing,
                  clip_sample=diffusion.clip_sample, prediction_type=prediction)
    if kind == "ddim":
        sched: _Scheduler = DDIMScheduler(**common, eta=eta)
    elif kind in ("dpm", "dpm-sde"):
        sched = DPMSolverScheduler(**common, stochastic=kind == "dpm-sde")
    else:
        sched = DDPMScheduler(**common, variance=variance)
    if steps is not None:
        sched.set_timesteps(steps)
    return sched

