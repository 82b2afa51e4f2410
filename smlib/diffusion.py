"""Denoising diffusion: noise schedules, the forward process, DDPM/DDIM sampling, guidance and
style transfer.

Notation (paper Eqs. 2, 3, 7, 8; Ho et al. 2020): ``t`` runs over ``0 .. steps-1``;
``alpha_t = 1 - beta_t``; ``alpha_bar_t = prod_{s<=t} alpha_s``. The forward jump (Eq. 7) is
``x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps`` and its inverse (Eq. 8) recovers
``x_0`` from a noise estimate. Below, ``a = sqrt(alpha_bar_t)`` and ``b = sqrt(1 - alpha_bar_t)``.

A *model* is any callable ``model(x_t, t, **cond)`` with ``t`` a LongTensor ``[B]``. It returns
its prediction as a tensor, as the first element of a tuple, or in a dict under the key
``model.prediction``; the other dict entries (e.g. ``root``, ``contacts``) ride along and are
returned from the last sampling step. ``model.prediction`` is ``"eps"`` (default), ``"x0"`` or
``"v"`` (``v = a eps - b x_0``, Salimans & Ho 2022).

Samplers work on any tensor shape, draw only from the ``generator`` they are given, never change
the model's train/eval mode, and run under ``torch.no_grad()``. Each step is a fixed handful of
tensor operations whatever the batch size: all coefficients are Python floats looked up per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from smlib.errors import SmlibError

PREDICTIONS = ("eps", "x0", "v")

#: Null labels of classifier-free guidance: one past the last real label (8 Xia styles,
#: 6 contents), as in ``smlib.data.STYLES`` / ``CONTENTS``.
NULL_STYLE, NULL_CONTENT = 8, 6

#: Default clamp of the predicted x_0 while sampling. The reference clamps to [-1, 1] on z-scored
#: data, which truncates about 20% of real rotation values (bug B3), so it is not the default.
#: Measured on the first pretrained cpu model (x0 prediction, before the input filter; 84
#: held-out-matched samples, DDIM-50):
#: content FID 2.66 without a clamp, 2.66 at +-5, 2.67 at +-3, 2.73 at the per-channel training
#: range, 16.5 at the reference's +-1. A 500-step eps model gave 24.7 unclamped and 20.5 at
#: +-5: clamping at +-5 sigma costs nothing measurable and guards eps models against blow-ups.
DEFAULT_CLIP_X0: float | tuple[Tensor, Tensor] | None = 5.0

ClipX0 = float | tuple[Tensor, Tensor] | None


# --------------------------------------------------------------------------- noise schedules


def linear_beta_schedule(steps: int = 1000, start: float = 1e-4, end: float = 0.02) -> Tensor:
    """The paper's (and Ho et al.'s) linear betas ``[steps]`` in float64.

    For ``steps != 1000`` both ends are scaled by ``1000 / steps`` (Nichol & Dhariwal 2021), so
    a shorter chain still ends in (almost) pure noise; ``steps=1000`` is exactly 1e-4 -> 0.02.
    """
    scale = 1000.0 / steps
    if scale * end >= 1.0:
        raise SmlibError(f"linear schedule with steps={steps} gives beta_T={scale * end:.3f} >= 1; "
                         f"use steps > {int(1000 * end)}")
    return torch.linspace(scale * start, scale * end, steps, dtype=torch.float64)


def cosine_beta_schedule(steps: int = 1000, s: float = 0.008, max_beta: float = 0.999) -> Tensor:
    """Nichol & Dhariwal's cosine betas ``[steps]`` in float64: ``alpha_bar(u) ~ cos^2((u+s)/(1+s) pi/2)``."""
    u = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
    return (1 - f[1:] / f[:-1]).clamp(max=max_beta)


SCHEDULES: dict[str, Callable[[int], Tensor]] = {"linear": linear_beta_schedule, "cosine": cosine_beta_schedule}


# --------------------------------------------------------------------------- parameterisations


def lincomb(a: Any, x: Tensor, b: Any, y: Tensor) -> Tensor:
    """``a x + b y`` for float or broadcastable tensor coefficients (two tensor ops when ``b`` is a float)."""
    ax = a * x
    if isinstance(b, Tensor) or ax.shape != y.shape or ax.dtype != y.dtype:
        return ax + b * y
    return ax.add_(y, alpha=b)  # in place on the fresh product: one allocation fewer


def to_x0_eps(kind: str, prediction: Tensor, x_t: Tensor, a: Any, b: Any) -> tuple[Tensor, Tensor]:
    """``(x0_hat, eps_hat)`` from a model's prediction of ``kind`` at noise level ``a, b``.

    ``a, b`` are floats or tensors broadcastable to ``x_t``. Eq. 8 is the ``"eps"`` case:
    ``x0_hat = (x_t - b eps) / a``.
    """
    if kind == "eps":
        return lincomb(1 / a, x_t, -b / a, prediction), prediction
    if kind == "x0":
        return prediction, lincomb(1 / b, x_t, -a / b, prediction)
    if kind == "v":
        return lincomb(a, x_t, -b, prediction), lincomb(a, prediction, b, x_t)
    raise SmlibError(f"prediction must be one of {PREDICTIONS}, got {kind!r}")


def from_x0(kind: str, x0: Tensor, x_t: Tensor, a: Any, b: Any) -> Tensor:
    """The prediction of ``kind`` that corresponds to a clean estimate ``x0`` (inverse of ``to_x0_eps``)."""
    if kind == "x0":
        return x0
    eps = lincomb(1 / b, x_t, -a / b, x0)
    if kind == "eps":
        return eps
    if kind == "v":
        return lincomb(a, eps, -b, x0)
    raise SmlibError(f"prediction must be one of {PREDICTIONS}, got {kind!r}")


def prediction_kind(model: Any) -> str:
    """What ``model`` predicts: its ``prediction`` attribute, ``"eps"`` when it has none."""
    kind = getattr(model, "prediction", "eps")
    if kind not in PREDICTIONS:
        raise SmlibError(f"{type(model).__name__}.prediction must be one of {PREDICTIONS}, got {kind!r}")
    return kind


def split_output(output: Any, kind: str, like: Tensor | None = None) -> tuple[Tensor, dict[str, Any]]:
    """``(prediction, ride_along_heads)`` from a model's output (tensor, tuple or dict)."""
    if isinstance(output, dict):
        if kind not in output:
            raise SmlibError(f"model returned a dict with keys {sorted(output)} but no {kind!r} (its `prediction`)")
        prediction, heads = output[kind], {k: v for k, v in output.items() if k != kind}
    elif isinstance(output, (tuple, list)):
        prediction, heads = output[0], {}
    else:
        prediction, heads = output, {}
    if not isinstance(prediction, Tensor):
        raise SmlibError(f"model prediction must be a tensor, got {type(prediction).__name__}")
    if like is not None and prediction.shape != like.shape:
        raise SmlibError(f"model prediction has shape {tuple(prediction.shape)}, expected {tuple(like.shape)} like x_t")
    return prediction, heads


def clamp_x0(x0: Tensor, clip_x0: ClipX0) -> Tensor:
    """Clamp a clean estimate: ``None`` (no clamp), ``k`` (to +-k) or ``(low, high)`` broadcastable tensors."""
    if clip_x0 is None:
        return x0
    if isinstance(clip_x0, (int, float)) and not isinstance(clip_x0, bool):
        if clip_x0 <= 0:
            raise SmlibError(f"clip_x0 must be positive, got {clip_x0}")
        return x0.clamp(-clip_x0, clip_x0)
    if isinstance(clip_x0, (tuple, list)) and len(clip_x0) == 2:
        low, high = (torch.as_tensor(v, dtype=x0.dtype, device=x0.device) for v in clip_x0)
        return torch.maximum(torch.minimum(x0, high), low)
    raise SmlibError(f"clip_x0 must be None, a positive float or a (low, high) pair, got {clip_x0!r}")


@dataclass
class SampleResult:
    """A sampler's output: the sample ``x0``, the ride-along heads of the last step and the
    timesteps at which the model was called (``len(timesteps)`` network calls)."""

    x0: Tensor
    heads: dict[str, Any] = field(default_factory=dict)
    timesteps: list[int] = field(default_factory=list)

    def __getitem__(self, key: str) -> Any:
        return self.x0 if key == "x0" else self.heads[key]

    def keys(self) -> list[str]:
        return ["x0", *self.heads]


Callback = Callable[[int, Tensor, Tensor], None]


# --------------------------------------------------------------------------- the diffusion


class Diffusion:
    """A noise schedule with its derived buffers, the forward process and the samplers.

    All buffers are float64 tensors ``[steps]`` (attributes listed in ``BUFFERS``) for
    inspection and plotting; methods cast what they use to the input's dtype and device.
    """

    BUFFERS = (
        "betas", "alphas", "alphas_cumprod", "alphas_cumprod_prev", "sqrt_alphas_cumprod",
        "sqrt_one_minus_alphas_cumprod", "sqrt_recip_alphas_cumprod", "sqrt_recipm1_alphas_cumprod",
        "posterior_mean_coef1", "posterior_mean_coef2", "posterior_variance",
        "posterior_log_variance_clipped",
    )

    def __init__(self, schedule: str = "linear", steps: int = 1000):
        if schedule not in SCHEDULES:
            raise SmlibError(f"unknown schedule {schedule!r}; choose from {sorted(SCHEDULES)}")
        if not isinstance(steps, int) or steps < 2:
            raise SmlibError(f"steps must be an int >= 2, got {steps!r}")
        self.schedule, self.steps = schedule, steps
        self.betas = SCHEDULES[schedule](steps)
        self.alphas = 1 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, 0)
        self.alphas_cumprod_prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alphas_cumprod[:-1]])
        self.sqrt_alphas_cumprod = self.alphas_cumprod.sqrt()
        self.sqrt_one_minus_alphas_cumprod = (1 - self.alphas_cumprod).sqrt()
        self.sqrt_recip_alphas_cumprod = (1 / self.alphas_cumprod).sqrt()
        self.sqrt_recipm1_alphas_cumprod = (1 / self.alphas_cumprod - 1).sqrt()
        # q(x_{t-1} | x_t, x_0) = N(coef1 x_0 + coef2 x_t, posterior_variance)
        one_minus = 1 - self.alphas_cumprod
        self.posterior_mean_coef1 = self.betas * self.alphas_cumprod_prev.sqrt() / one_minus
        self.posterior_mean_coef2 = (1 - self.alphas_cumprod_prev) * self.alphas.sqrt() / one_minus
        self.posterior_variance = self.betas * (1 - self.alphas_cumprod_prev) / one_minus
        # the variance is 0 at t=0; its log is clipped to the t=1 value (Ho et al.'s convention)
        self.posterior_log_variance_clipped = torch.log(
            torch.cat([self.posterior_variance[1:2], self.posterior_variance[1:]])
        )
        self._cast: dict[tuple[str, torch.dtype, torch.device], Tensor] = {}
        # Python-float copies for the samplers (one scalar per step, nothing proportional to B)
        self._a = self.sqrt_alphas_cumprod.tolist()
        self._b = self.sqrt_one_minus_alphas_cumprod.tolist()
        self._alpha_bar = self.alphas_cumprod.tolist()

    def __repr__(self) -> str:
        return f"Diffusion(schedule={self.schedule!r}, steps={self.steps})"

    # ----------------------------------------------------------------- gathering coefficients

    def _check_t(self, t: Tensor | int) -> Tensor | int:
        if isinstance(t, Tensor):
            if t.dtype.is_floating_point or t.dtype == torch.bool:
                raise SmlibError(f"t must be an integer tensor, got dtype {t.dtype}")
            if t.numel() and (int(t.min()) < 0 or int(t.max()) >= self.steps):
                raise SmlibError(f"t must lie in [0, {self.steps - 1}], got values in [{int(t.min())}, {int(t.max())}]")
            return t
        if isinstance(t, (int, np.integer)) and not isinstance(t, bool) and 0 <= t < self.steps:
            return int(t)
        raise SmlibError(f"t must be an int in [0, {self.steps - 1}] or a LongTensor [B], got {t!r}")

    def gather(self, name: str, t: Tensor | int, like: Tensor) -> Tensor:
        """Buffer ``name`` at ``t`` shaped to broadcast against ``like`` (``[B, 1, ..., 1]``)."""
        t = self._check_t(t)
        key = (name, like.dtype, like.device)
        if key not in self._cast:
            self._cast[key] = getattr(self, name).to(dtype=like.dtype, device=like.device)
        table = self._cast[key]
        if isinstance(t, int):
            return table[t]
        return table[t.to(like.device)].reshape(-1, *([1] * (like.dim() - 1)))

    def _ab(self, t: Tensor | int, like: Tensor) -> tuple[Tensor, Tensor]:
        return self.gather("sqrt_alphas_cumprod", t, like), self.gather("sqrt_one_minus_alphas_cumprod", t, like)

    # ----------------------------------------------------------------- forward process

    def q_sample(self, x0: Tensor, t: Tensor | int, noise: Tensor | None = None,
                 generator: torch.Generator | None = None) -> Tensor:
        """Eq. 7: ``x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise`` for ``x0 [B, ...]``, ``t [B]``."""
        if noise is None:
            noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=x0.device)
        elif noise.shape != x0.shape:
            raise SmlibError(f"noise has shape {tuple(noise.shape)}, expected {tuple(x0.shape)} like x0")
        a, b = self._ab(t, x0)
        return a * x0 + b * noise

    def predict_x0(self, x_t: Tensor, t: Tensor | int, eps: Tensor) -> Tensor:
        """Eq. 8: ``x0 = (x_t - sqrt(1 - alpha_bar_t) eps) / sqrt(alpha_bar_t)``."""
        return to_x0_eps("eps", eps, x_t, *self._ab(t, x_t))[0]

    def predict_eps(self, x_t: Tensor, t: Tensor | int, x0: Tensor) -> Tensor:
        """The noise that takes ``x0`` to ``x_t``: ``(x_t - sqrt(alpha_bar_t) x0) / sqrt(1 - alpha_bar_t)``."""
        return from_x0("eps", x0, x_t, *self._ab(t, x_t))

    def v_target(self, x0: Tensor, t: Tensor | int, eps: Tensor) -> Tensor:
        """The velocity ``v = sqrt(alpha_bar_t) eps - sqrt(1 - alpha_bar_t) x0`` (training target)."""
        a, b = self._ab(t, x0)
        return a * eps - b * x0

    def convert(self, prediction: Tensor, x_t: Tensor, t: Tensor | int, source: str, target: str) -> Tensor:
        """Re-express a prediction of kind ``source`` as kind ``target`` (each of ``"eps" | "x0" | "v"``)."""
        a, b = self._ab(t, x_t)
        x0, eps = to_x0_eps(source, prediction, x_t, a, b)
        if target == "eps":
            return eps
        return from_x0(target, x0, x_t, a, b)

    def q_posterior(self, x0: Tensor, x_t: Tensor, t: Tensor | int) -> tuple[Tensor, Tensor, Tensor]:
        """``(mean, variance, clipped log variance)`` of ``q(x_{t-1} | x_t, x_0)``; the last two are ``[B, 1, ..]``."""
        mean = self.gather("posterior_mean_coef1", t, x_t) * x0 + self.gather("posterior_mean_coef2", t, x_t) * x_t
        return mean, self.gather("posterior_variance", t, x_t), self.gather("posterior_log_variance_clipped", t, x_t)

    def snr(self, t: Tensor | int | None = None) -> Tensor:
        """Signal-to-noise ratio ``alpha_bar_t / (1 - alpha_bar_t)`` (float64), for all steps when ``t`` is None."""
        ratio = self.alphas_cumprod / (1 - self.alphas_cumprod)
        if t is None:
            return ratio
        t = self._check_t(t)
        return ratio[t.cpu()] if isinstance(t, Tensor) else ratio[t]

    def sample_timesteps(self, batch: int, generator: torch.Generator | None = None, antithetic: bool = False,
                         device: torch.device | str | None = None) -> Tensor:
        """Training timesteps ``[batch]`` (long): uniform, or antithetic pairs ``t`` and ``steps-1-t``."""
        if not antithetic:
            return torch.randint(0, self.steps, (batch,), generator=generator, device=device)
        half = torch.randint(0, self.steps, ((batch + 1) // 2,), generator=generator, device=device)
        return torch.cat([half, self.steps - 1 - half])[:batch]

    # ----------------------------------------------------------------- timestep grids

    def timesteps(self, steps: int, start: int | None = None) -> list[int]:
        """A descending grid of ``steps`` evenly spaced timesteps from ``start`` (default: the last) down to 0."""
        start = self.steps - 1 if start is None else self._check_t(int(start))
        if not isinstance(steps, (int, np.integer)) or steps < 1:
            raise SmlibError(f"steps must be a positive int, got {steps!r}")
        grid = np.round(np.linspace(start, 0, min(int(steps), start + 1))).astype(int)
        return [int(t) for t in grid]

    def _check_grid(self, timesteps: Sequence[int]) -> list[int]:
        grid = [int(t) for t in timesteps]
        if not grid or any(b >= a for a, b in zip(grid, grid[1:])) or grid[0] >= self.steps or grid[-1] < 0:
            raise SmlibError(f"timesteps must be a strictly descending list in [0, {self.steps - 1}], "
                             f"got {list(timesteps)[:8]}{'...' if len(grid) > 8 else ''}")
        return grid

    def start_step(self, t0: float | int) -> int:
        """An SDEdit start level: a float in [0, 1] is a fraction of the chain, an int is a step."""
        if isinstance(t0, (float, np.floating)) and 0.0 <= t0 <= 1.0:
            return int(round(float(t0) * (self.steps - 1)))
        if isinstance(t0, (int, np.integer)) and not isinstance(t0, bool) and 0 <= t0 < self.steps:
            return int(t0)
        raise SmlibError(f"t0 must be a float in [0, 1] or an int step in [0, {self.steps - 1}], got {t0!r}")

    # ----------------------------------------------------------------- samplers

    def _start_noise(self, model: Any, shape: Sequence[int] | None, x_T: Tensor | None, generator,
                     device, dtype) -> Tensor:
        if x_T is not None:
            if shape is not None and tuple(shape) != tuple(x_T.shape):
                raise SmlibError(f"shape {tuple(shape)} does not match x_T of shape {tuple(x_T.shape)}")
            return x_T
        if shape is None:
            raise SmlibError("give the sample `shape` or a starting noise `x_T`")
        if device is None:
            parameter = next(model.parameters(), None) if isinstance(model, nn.Module) else None
            device = parameter.device if parameter is not None else "cpu"
        return torch.randn(tuple(shape), generator=generator, device=device, dtype=dtype)

    def _noise_like(self, x: Tensor, generator: torch.Generator | None) -> Tensor:
        return torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)

    @torch.no_grad()
    def ddpm_sample(self, model: Any, shape: Sequence[int] | None = None, *, x_T: Tensor | None = None,
                    generator: torch.Generator | None = None, variance: str = "beta",
                    clip_x0: ClipX0 = DEFAULT_CLIP_X0, progress: bool = False, callback: Callback | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                    **cond: Any) -> SampleResult:
        """Ancestral DDPM sampling (Eq. 3) over the whole chain, one network call per step.

        ``x_{t-1} = coef1_t x0_hat + coef2_t x_t + sigma_t z`` with ``x0_hat`` from the model
        (clamped by ``clip_x0``) and ``sigma_t^2 = beta_t`` (``variance="beta"``, the paper's) or
        the posterior variance (``"posterior"``); no noise at ``t = 0``. Without a clamp the mean
        equals Eq. 3's ``(x_t - beta_t / sqrt(1 - alpha_bar_t) eps) / sqrt(alpha_t)``.
        ``callback(t, x_{t-1}, x0_hat)`` runs after every step.
        """
        x = self._start_noise(model, shape, x_T, generator, device, dtype)
        return self._ddpm_loop(model, x, self.steps - 1, variance, clip_x0, generator, progress, callback, cond)

    def _ddpm_loop(self, model, x: Tensor, start: int, variance: str, clip_x0: ClipX0, generator, progress: bool,
                   callback: Callback | None, cond: dict) -> SampleResult:
        if variance not in ("beta", "posterior"):
            raise SmlibError(f"variance must be 'beta' or 'posterior', got {variance!r}")
        kind = prediction_kind(model)
        sigma = (self.betas if variance == "beta" else self.posterior_variance).sqrt().tolist()
        coef1, coef2 = self.posterior_mean_coef1.tolist(), self.posterior_mean_coef2.tolist()
        grid = list(range(start, -1, -1))
        heads: dict[str, Any] = {}
        for t in tqdm(grid, desc="DDPM", disable=not progress, leave=False):
            t_batch = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
            prediction, heads = split_output(model(x, t_batch, **cond), kind, x)
            x0_hat = clamp_x0(to_x0_eps(kind, prediction, x, self._a[t], self._b[t])[0], clip_x0)
            if t > 0:
                x = lincomb(coef1[t], x0_hat, coef2[t], x).add_(self._noise_like(x, generator), alpha=sigma[t])
            else:  # coef1 = 1, coef2 = 0 and no noise: the sample is the last x0_hat
                x = x0_hat
            if callback is not None:
                callback(t, x, x0_hat)
        return SampleResult(x, heads, grid)

    @torch.no_grad()
    def ddim_sample(self, model: Any, shape: Sequence[int] | None = None, *, steps: int = 50,
                    timesteps: Sequence[int] | None = None, eta: float = 0.0, x_T: Tensor | None = None,
                    generator: torch.Generator | None = None, clip_x0: ClipX0 = DEFAULT_CLIP_X0,
                    progress: bool = False, callback: Callback | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                    **cond: Any) -> SampleResult:
        """DDIM sampling (Song et al. 2020) on ``steps`` evenly spaced timesteps, or on the given
        descending ``timesteps``; ``eta=0`` is deterministic, ``eta=1`` is DDPM-like.

        The current ``x_t`` is what the model sees at every step (the reference fed it the
        initial noise, bug B4). From ``t`` to the next grid point ``s`` (``alpha_bar = 1`` after the last):
        ``x_s = sqrt(alpha_bar_s) x0_hat + sqrt(1 - alpha_bar_s - sigma^2) eps_hat + sigma z``.
        A clamped ``x0_hat`` also re-derives ``eps_hat``, so the step stays consistent with ``x_t``.
        """
        grid = self._check_grid(timesteps) if timesteps is not None else self.timesteps(steps)
        x = self._start_noise(model, shape, x_T, generator, device, dtype)
        return self._ddim_loop(model, x, grid, eta, clip_x0, generator, progress, callback, cond)

    def _ddim_loop(self, model, x: Tensor, grid: list[int], eta: float, clip_x0: ClipX0, generator,
                   progress: bool, callback: Callback | None, cond: dict) -> SampleResult:
        if eta < 0:
            raise SmlibError(f"eta must be >= 0, got {eta}")
        kind = prediction_kind(model)
        heads: dict[str, Any] = {}
        for i in tqdm(range(len(grid)), desc="DDIM", disable=not progress, leave=False):
            t = grid[i]
            a, b, alpha_bar = self._a[t], self._b[t], self._alpha_bar[t]
            alpha_bar_next = self._alpha_bar[grid[i + 1]] if i + 1 < len(grid) else 1.0  # 1 = clean
            t_batch = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
            prediction, heads = split_output(model(x, t_batch, **cond), kind, x)
            x0_hat = prediction if kind == "x0" else to_x0_eps(kind, prediction, x, a, b)[0]
            if clip_x0 is not None:
                x0_hat = clamp_x0(x0_hat, clip_x0)
            sigma = eta * math.sqrt((1 - alpha_bar_next) / (1 - alpha_bar) * (1 - alpha_bar / alpha_bar_next))
            eps_weight = math.sqrt(max(1 - alpha_bar_next - sigma**2, 0.0))
            # sqrt(abar') x0 + w eps with eps = (x_t - a x0) / b, folded into one combination of x0 and x_t
            x_next = lincomb(math.sqrt(alpha_bar_next) - eps_weight * a / b, x0_hat, eps_weight / b, x)
            x = x_next.add_(self._noise_like(x, generator), alpha=sigma) if sigma > 0 else x_next
            if callback is not None:
                callback(t, x, x0_hat)
        return SampleResult(x, heads, list(grid))

    @torch.no_grad()
    def ddim_invert(self, model: Any, x0: Tensor, steps: int = 50, *, timesteps: Sequence[int] | None = None,
                    refine: int = 0, progress: bool = False, **cond: Any) -> Tensor:
        """Deterministic DDIM inversion: run the eta=0 steps of ``ddim_sample`` backwards, clean -> noise.

        Give the same ``steps`` / ``timesteps`` to ``ddim_sample(x_T=...)`` to reconstruct ``x0``.
        The step from ``x_s`` up to grid point ``t`` needs ``eps(x_t, t)``, which depends on the
        unknown ``x_t``; it starts from the usual approximation ``eps(x_s, t)`` (exact in the
        limit of many steps) and ``refine`` fixed-point iterations re-evaluate it at the latest
        ``x_t``, making the inversion match the sampler more closely (one network call each).
        Returns the noise ``x_T`` at the largest timestep of the grid, shaped like ``x0``.
        """
        grid = self._check_grid(timesteps) if timesteps is not None else self.timesteps(steps)
        kind = prediction_kind(model)
        x_s, alpha_bar_s = x0, 1.0
        for t in tqdm(grid[::-1], desc="DDIM inversion", disable=not progress, leave=False):
            t_batch = torch.full((x_s.shape[0],), t, dtype=torch.long, device=x_s.device)
            x_t = x_s
            for _ in range(1 + refine):
                prediction, _ = split_output(model(x_t, t_batch, **cond), kind, x_t)
                eps_hat = to_x0_eps(kind, prediction, x_t, self._a[t], self._b[t])[1]
                a_s, b_s = math.sqrt(alpha_bar_s), math.sqrt(1 - alpha_bar_s)
                x0_hat = lincomb(1 / a_s, x_s, -b_s / a_s, eps_hat)  # Eq. 8 at the level of x_s
                x_t = lincomb(self._a[t], x0_hat, self._b[t], eps_hat)
            x_s, alpha_bar_s = x_t, self._alpha_bar[t]
        return x_s

    @torch.no_grad()
    def style_transfer(self, model: Any, x0: Tensor, t0: float | int = 0.5, *, sampler: str = "ddim",
                       steps: int = 50, eta: float = 0.0, source: dict[str, Any] | None = None,
                       refine: int = 0, noise: Tensor | None = None, generator: torch.Generator | None = None,
                       clip_x0: ClipX0 = DEFAULT_CLIP_X0, progress: bool = False,
                       callback: Callback | None = None, **cond: Any) -> SampleResult:
        """Re-style real clips ``x0`` by denoising them under new labels ``cond`` (e.g. ``style=``, ``content=``).

        SDEdit (Meng et al. 2021): noise ``x0`` to the level ``t0`` (a fraction of the chain in
        [0, 1], or an int step) with Eq. 7, then denoise from there with ``sampler``. Larger
        ``t0`` keeps less of the source. ``steps`` counts DDIM steps over the *whole* chain, so a
        partial chain takes proportionally fewer; DDPM always walks every step from ``t0``.

        With ``source`` (the source clip's labels, e.g. ``dict(style=s, content=c)``) the clip is
        instead DDIM-inverted under the source labels up to ``t0`` (deterministic, ``sampler="ddim"``)
        and regenerated under the target labels: with ``t0=1.0`` and the same labels it reconstructs
        (``refine`` as in ``ddim_invert``).
        """
        start = self.start_step(t0)
        if sampler == "ddpm":
            if source is not None:
                raise SmlibError("inversion-based transfer (source=...) needs sampler='ddim'")
            x_t = self.q_sample(x0, start, noise, generator)
            return self._ddpm_loop(model, x_t, start, "beta", clip_x0, generator, progress, callback, cond)
        if sampler != "ddim":
            raise SmlibError(f"sampler must be 'ddim' or 'ddpm', got {sampler!r}")
        grid = self.timesteps(max(1, round(steps * (start + 1) / self.steps)), start)
        if source is not None:
            x_t = self.ddim_invert(model, x0, timesteps=grid, refine=refine, progress=progress, **source)
        else:
            x_t = self.q_sample(x0, start, noise, generator)
        return self._ddim_loop(model, x_t, grid, eta, clip_x0, generator, progress, callback, cond)


# --------------------------------------------------------------------------- guidance


def drop_labels(style: Tensor, content: Tensor, p_style: float, p_content: float,
                generator: torch.Generator | None = None, null_style: int = NULL_STYLE,
                null_content: int = NULL_CONTENT) -> tuple[Tensor, Tensor]:
    """Training-time conditioning dropout: each label becomes its null label with probability ``p``."""
    for name, p in (("p_style", p_style), ("p_content", p_content)):
        if not 0.0 <= p <= 1.0:
            raise SmlibError(f"{name} must be a probability in [0, 1], got {p}")
    drop_style = torch.rand(style.shape, generator=generator, device=style.device) < p_style
    drop_content = torch.rand(content.shape, generator=generator, device=content.device) < p_content
    return (torch.where(drop_style, torch.full_like(style, null_style), style),
            torch.where(drop_content, torch.full_like(content, null_content), content))


class ClassifierFreeGuidance(nn.Module):
    """Classifier-free guidance (Ho & Salimans 2022) with separate style and content scales.

    ``p = p_c + style_scale (p_c - p_no_style) + content_scale (p_c - p_no_content)``, where
    ``p_c`` is the prediction under both labels and a "no" branch swaps in the null label. The
    branches with a nonzero scale go through the model as one batch; with both scales 0 this is
    exactly the conditional model. Guidance is linear, so it is the same in eps, x0 or v form;
    ride-along heads come from the conditional branch.
    """

    def __init__(self, model: Any, style_scale: float = 0.0, content_scale: float = 0.0,
                 null_style: int = NULL_STYLE, null_content: int = NULL_CONTENT):
        super().__init__()
        self.model = model
        self.style_scale, self.content_scale = float(style_scale), float(content_scale)
        self.null_style, self.null_content = null_style, null_content

    @property
    def prediction(self) -> str:
        return prediction_kind(self.model)

    def forward(self, x_t: Tensor, t: Tensor, style: Tensor | None = None, content: Tensor | None = None,
                **cond: Any) -> Any:
        """The guided prediction, in the model's own output structure (tensor, tuple or dict); None = null label."""
        batch = x_t.shape[0]
        if style is None:
            style = torch.full((batch,), self.null_style, dtype=torch.long, device=x_t.device)
        if content is None:
            content = torch.full((batch,), self.null_content, dtype=torch.long, device=x_t.device)
        styles, contents, scales = [style], [content], []
        if self.style_scale != 0:
            styles.append(torch.full_like(style, self.null_style)); contents.append(content)
            scales.append(self.style_scale)
        if self.content_scale != 0:
            styles.append(style); contents.append(torch.full_like(content, self.null_content))
            scales.append(self.content_scale)
        if not scales:
            return self.model(x_t, t, style=style, content=content, **cond)
        n = len(styles)

        def repeat(value: Any) -> Any:  # batch-shaped tensors once per branch; anything else as it is
            if isinstance(value, Tensor) and value.dim() and value.shape[0] == batch:
                return torch.cat([value] * n)
            return value

        output = self.model(repeat(x_t), repeat(t), style=torch.cat(styles), content=torch.cat(contents),
                            **{k: repeat(v) for k, v in cond.items()})
        kind = self.prediction
        prediction, heads = split_output(output, kind)
        branches = prediction.reshape(n, batch, *prediction.shape[1:])
        guided = branches[0]
        for scale, branch in zip(scales, branches[1:]):
            guided = guided + scale * (branches[0] - branch)
        if isinstance(output, dict):
            return {**{k: v[:batch] if isinstance(v, Tensor) else v for k, v in heads.items()}, kind: guided}
        if isinstance(output, (tuple, list)):
            return (guided, *(v[:batch] if isinstance(v, Tensor) else v for v in output[1:]))
        return guided


# --------------------------------------------------------------------------- teaching helper


class GaussianMixtureDenoiser:
    """The exact denoiser for data from a Gaussian mixture with diagonal covariances.

    ``p(x0) = sum_k w_k N(mu_k, diag(std_k^2))`` on vectors ``[D]``, with ``means [K, D]`` and
    ``stds`` broadcastable to ``[K, D]``. Under Eq. 7,
    ``x_t | k ~ N(a mu_k, a^2 std_k^2 + b^2)``, so ``E[x0 | x_t]`` is the responsibility-weighted
    sum of per-component Gaussian posteriors: a perfectly trained network, for checking samplers.

    Optional ``labels [K, 2]`` give each component a ``(style, content)``; then calls with
    ``style=`` / ``content=`` (LongTensor ``[B]``) condition on them, and a null label marginalises
    that label out, as a classifier-free-guidance model would.
    """

    def __init__(self, diffusion: Diffusion, means: Any, stds: Any = 1.0, weights: Any = None,
                 labels: Any = None, prediction: str = "eps", null_style: int = NULL_STYLE,
                 null_content: int = NULL_CONTENT):
        self.diffusion = diffusion
        self.means = torch.atleast_2d(torch.as_tensor(means, dtype=torch.float64))
        k, d = self.means.shape
        self.stds = torch.as_tensor(stds, dtype=torch.float64).broadcast_to(k, d).clone()
        w = torch.ones(k, dtype=torch.float64) if weights is None else torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (k,) or (w < 0).any() or (self.stds <= 0).any():
            raise SmlibError(f"need {k} non-negative weights and positive stds for {k} components")
        self.weights = w / w.sum()
        self.labels = None if labels is None else torch.as_tensor(labels, dtype=torch.long).reshape(k, 2)
        if prediction not in PREDICTIONS:
            raise SmlibError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        self.prediction = prediction
        self.null_style, self.null_content = null_style, null_content

    def _log_weights(self, batch: int, style: Tensor | None, content: Tensor | None) -> Tensor:
        """Per-sample log mixture weights ``[B, K]`` after conditioning on the labels."""
        log_w = self.weights.log().expand(batch, -1)
        if self.labels is None or (style is None and content is None):
            return log_w
        keep = torch.ones(batch, len(self.weights), dtype=torch.bool)
        for column, value, null in ((0, style, self.null_style), (1, content, self.null_content)):
            if value is not None:
                value = value.cpu().reshape(-1, 1)
                keep &= (value == null) | (self.labels[:, column] == value)
        if not keep.any(1).all():
            bad = int((~keep.any(1)).nonzero()[0])
            raise SmlibError(f"no mixture component has style={None if style is None else int(style[bad])}, "
                             f"content={None if content is None else int(content[bad])}")
        return log_w.masked_fill(~keep, -math.inf)

    def posterior_mean(self, x_t: Tensor, t: Tensor, style: Tensor | None = None,
                       content: Tensor | None = None) -> Tensor:
        """``E[x0 | x_t]`` ``[B, D]`` for ``x_t [B, D]``, ``t [B]``."""
        if x_t.dim() != 2 or x_t.shape[1] != self.means.shape[1]:
            raise SmlibError(f"x_t must be [B, {self.means.shape[1]}], got {tuple(x_t.shape)}")
        x = x_t.detach().to(torch.float64).cpu()
        a, b = (c.reshape(-1, 1, 1) for c in self.diffusion._ab(t, x[:, :1]))
        var = a**2 * self.stds**2 + b**2                                  # [B, K, D]
        diff = x[:, None, :] - a * self.means                             # [B, K, D]
        log_like = -0.5 * (diff**2 / var + torch.log(2 * math.pi * var)).sum(-1)
        resp = torch.softmax(self._log_weights(len(x), style, content) + log_like, dim=1)  # [B, K]
        component_means = self.means + a * self.stds**2 / var * diff      # E[x0 | x_t, k]
        return (resp[..., None] * component_means).sum(1).to(dtype=x_t.dtype, device=x_t.device)

    def __call__(self, x_t: Tensor, t: Tensor, style: Tensor | None = None, content: Tensor | None = None) -> Tensor:
        x0 = self.posterior_mean(x_t, t, style, content)
        return from_x0(self.prediction, x0, x_t, *self.diffusion._ab(t, x_t))

    def sample(self, n: int, generator: torch.Generator | None = None, style: Tensor | None = None,
               content: Tensor | None = None) -> Tensor:
        """``n`` exact draws ``[n, D]`` (float64) from the (conditioned) mixture."""
        probs = self._log_weights(n, style, content).exp()
        k = torch.multinomial(probs, 1, generator=generator).squeeze(1)
        noise = torch.randn(n, self.means.shape[1], generator=generator, dtype=torch.float64)
        return self.means[k] + self.stds[k] * noise
