"""Denoising diffusion: noise schedules, the forward process, one DDPM or DDIM step, the samplers,
classifier-free guidance and inpainting (style transfer on top of them: ``smlib.editing``).

Notation (paper Eqs. 2, 3, 7, 8; Ho et al. 2020): the chain has ``num_timesteps`` steps,
``t = 0 .. num_timesteps - 1``; ``alpha_t = 1 - beta_t``; ``alpha_bar_t = prod_{s<=t} alpha_s``.
The forward jump (Eq. 7) is ``x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps`` and
its inverse (Eq. 8) recovers ``x_0`` from a noise estimate. Below, ``a = sqrt(alpha_bar_t)`` and
``b = sqrt(1 - alpha_bar_t)``.

Three kinds of "steps", named apart as in diffusers: the chain's **timesteps**
(``num_timesteps``, 1000), a sampler's **sampling steps** (network calls, e.g. DDIM with
``sampling_steps=50``), and the trainer's optimiser **steps** (``TrainConfig.max_steps``).

A *model* is any callable ``model(x_t, t, **cond)`` with ``t`` a LongTensor ``[B]``. It returns
its prediction as a tensor, as the first element of a tuple, or in a dict under the key
``model.prediction``; the other dict entries (e.g. ``root``, ``contacts``) ride along and are
returned from the last sampling step. ``model.prediction`` is ``"eps"`` (default), ``"x0"`` or
``"v"`` (``v = a eps - b x_0``, Salimans & Ho 2022).

Samplers work on any tensor shape, draw only from the ``generator`` they are given, never change
the model's train/eval mode, and run under ``torch.no_grad()``. A sampler loop is the model
call plus ``ddpm_step`` or ``ddim_step``, whose lines follow the published formulas; the
coefficients are Python floats looked up once per step, so the sampler's own arithmetic is a
fixed handful of tensor operations whatever the batch (0.66% of a network call, measured).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from smlib.errors import SmlibError

__all__ = [
    "PREDICTIONS", "SAMPLERS", "DEFAULT_CLIP_X0", "ClipX0", "linear_beta_schedule", "cosine_beta_schedule",
    "SCHEDULES", "to_x0_eps", "from_x0", "prediction_kind", "split_output", "check_clip_x0", "clamp_x0",
    "SampleResult", "Callback", "Inpainting", "Diffusion", "drop_labels", "null_labels", "ClassifierFreeGuidance",
]

#: What a denoiser can predict.
PREDICTIONS = ("eps", "x0", "v")

#: The samplers, by the name the CLI and ``sampling.generate`` take.
SAMPLERS = ("ddim", "ddpm")

#: Default clamp of the predicted x_0 while sampling (decision D3 in docs/decisions.md). The
#: reference clamps to [-1, 1] on z-scored data, which truncates about 20% of real rotation values
#: (bug B3), so it is not the default.
DEFAULT_CLIP_X0: float | tuple[Tensor, Tensor] | None = 5.0

ClipX0 = float | tuple[Tensor, Tensor] | None


def _host_checks(t: Tensor) -> bool:
    """Whether value checks on ``t`` are free: a CPU tensor outside ``torch.compile`` tracing.

    On a GPU a value check (``int(t.max())``) makes the host wait for the device, and under
    ``torch.compile`` it breaks the graph; there the public entry points have validated already.
    """
    return t.device.type == "cpu" and not torch.compiler.is_compiling()


# --------------------------------------------------------------------------- noise schedules


def linear_beta_schedule(num_timesteps: int = 1000, start: float = 1e-4, end: float = 0.02) -> Tensor:
    """The paper's (and Ho et al.'s) linear betas ``[num_timesteps]`` in float64.

    For ``num_timesteps != 1000`` both ends are scaled by ``1000 / num_timesteps`` (Nichol &
    Dhariwal 2021), so a shorter chain still ends in (almost) pure noise; 1000 steps give exactly
    1e-4 -> 0.02. Taught in notebooks/01, section 1.
    """
    scale = 1000.0 / num_timesteps
    if scale * end >= 1.0:
        raise SmlibError(f"linear schedule with {num_timesteps} timesteps gives beta_T={scale * end:.3f} >= 1; "
                         f"use more than {int(1000 * end)} timesteps")
    return torch.linspace(scale * start, scale * end, num_timesteps, dtype=torch.float64)


def cosine_beta_schedule(num_timesteps: int = 1000, s: float = 0.008, max_beta: float = 0.999) -> Tensor:
    """Nichol & Dhariwal's cosine betas ``[num_timesteps]`` in float64: ``alpha_bar(u) ~ cos^2((u+s)/(1+s) pi/2)``.

    Taught in notebooks/01, section 1.
    """
    u = torch.arange(num_timesteps + 1, dtype=torch.float64) / num_timesteps
    f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
    return (1 - f[1:] / f[:-1]).clamp(max=max_beta)


SCHEDULES: dict[str, Callable[[int], Tensor]] = {"linear": linear_beta_schedule, "cosine": cosine_beta_schedule}


# --------------------------------------------------------------------------- parameterisations


def to_x0_eps(kind: str, prediction: Tensor, x_t: Tensor, a: Any, b: Any) -> tuple[Tensor, Tensor]:
    """``(x0_hat, eps_hat)`` from a model's prediction of ``kind`` at noise level ``a, b``.

    ``a, b`` are floats or tensors broadcastable to ``x_t``. Eq. 8 is the ``"eps"`` case:
    ``x0_hat = (x_t - b eps) / a``. Taught in notebooks/03, section 4.
    """
    if kind == "eps":
        return (x_t - b * prediction) / a, prediction
    if kind == "x0":
        return prediction, (x_t - a * prediction) / b
    if kind == "v":
        return a * x_t - b * prediction, a * prediction + b * x_t
    raise SmlibError(f"prediction must be one of {PREDICTIONS}, got {kind!r}")


def from_x0(kind: str, x0: Tensor, x_t: Tensor, a: Any, b: Any) -> Tensor:
    """The prediction of ``kind`` that corresponds to a clean estimate ``x0`` (inverse of ``to_x0_eps``)."""
    if kind == "x0":
        return x0
    eps = (x_t - a * x0) / b
    if kind == "eps":
        return eps
    if kind == "v":
        return a * eps - b * x0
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


def check_clip_x0(clip_x0: ClipX0) -> ClipX0:
    """``clip_x0`` if it is a valid clamp (None, a positive number, or a ``(low, high)`` pair)."""
    if clip_x0 is None:
        return None
    if isinstance(clip_x0, (int, float)) and not isinstance(clip_x0, bool):
        if clip_x0 <= 0:
            raise SmlibError(f"clip_x0 must be positive, got {clip_x0}")
        return clip_x0
    if isinstance(clip_x0, (tuple, list)) and len(clip_x0) == 2:
        return clip_x0
    raise SmlibError(f"clip_x0 must be None, a positive float or a (low, high) pair, got {clip_x0!r}")


def clamp_x0(x0: Tensor, clip_x0: ClipX0) -> Tensor:
    """Clamp a clean estimate: ``None`` (no clamp), ``k`` (to +-k) or ``(low, high)`` broadcastable tensors."""
    clip_x0 = check_clip_x0(clip_x0)
    if clip_x0 is None:
        return x0
    if isinstance(clip_x0, (int, float)):
        return x0.clamp(-clip_x0, clip_x0)
    low, high = (torch.as_tensor(v, dtype=x0.dtype, device=x0.device) for v in clip_x0)
    return torch.maximum(torch.minimum(x0, high), low)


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


@dataclass
class Inpainting:
    """What to hold fixed while sampling: ``known [B, D, T]`` values where ``mask`` is 1.

    ``mask`` broadcasts against the sample (``[B, D, T]``, ``[B, 1, T]`` for whole frames,
    ``[1, D, 1]`` for whole channels). After every step the known part of ``x_s`` is replaced
    by the known values noised to level ``s`` with Eq. 7 (fresh noise), so the model always sees
    a consistent ``x_s`` and fills in the rest (the replacement method of Song et al. 2021 and
    Lugmayr et al. 2022). ``resample > 0`` is RePaint's resampling: each step is redone that many
    more times after noising its result back up to the previous level, which lets the unknown
    part harmonise with the known part (one network call per repeat). The returned sample
    equals ``known`` exactly where the mask is 1. Taught in notebooks/06, section 4.
    """

    known: Tensor
    mask: Tensor
    resample: int = 0

    def __post_init__(self) -> None:
        self.mask = torch.as_tensor(self.mask, dtype=self.known.dtype, device=self.known.device)
        if self.resample < 0:
            raise SmlibError(f"Inpainting.resample={self.resample}; expected a count >= 0")
        try:
            torch.broadcast_shapes(self.mask.shape, self.known.shape)
        except RuntimeError:
            raise SmlibError(f"inpainting mask of shape {tuple(self.mask.shape)} does not broadcast against "
                             f"the known values {tuple(self.known.shape)}") from None

    def check(self, x: Tensor) -> None:
        if self.known.shape != x.shape:
            raise SmlibError(f"inpainting known values have shape {tuple(self.known.shape)}, the sample "
                             f"{tuple(x.shape)}")


# --------------------------------------------------------------------------- the diffusion


class Diffusion:
    """A noise schedule with its derived buffers, the forward process, one step of each sampler,
    and the sampling loops.

    All buffers are float64 tensors ``[num_timesteps]`` (attributes listed in ``BUFFERS``) for
    inspection and plotting; methods cast what they use to the input's dtype and device.
    """

    BUFFERS = (
        "betas", "alphas", "alphas_cumprod", "alphas_cumprod_prev", "sqrt_alphas_cumprod",
        "sqrt_one_minus_alphas_cumprod", "posterior_mean_coef1", "posterior_mean_coef2", "posterior_variance",
    )

    def __init__(self, schedule: str = "linear", num_timesteps: int = 1000):
        if schedule not in SCHEDULES:
            raise SmlibError(f"unknown schedule {schedule!r}; choose from {sorted(SCHEDULES)}")
        if not isinstance(num_timesteps, int) or num_timesteps < 2:
            raise SmlibError(f"num_timesteps must be an int >= 2, got {num_timesteps!r}")
        self.schedule, self.num_timesteps = schedule, num_timesteps
        self.betas = SCHEDULES[schedule](num_timesteps)
        self.alphas = 1 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, 0)
        self.alphas_cumprod_prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alphas_cumprod[:-1]])
        self.sqrt_alphas_cumprod = self.alphas_cumprod.sqrt()
        self.sqrt_one_minus_alphas_cumprod = (1 - self.alphas_cumprod).sqrt()
        # q(x_{t-1} | x_t, x_0) = N(coef1 x_0 + coef2 x_t, posterior_variance), notebooks/02 section 2
        one_minus = 1 - self.alphas_cumprod
        self.posterior_mean_coef1 = self.betas * self.alphas_cumprod_prev.sqrt() / one_minus
        self.posterior_mean_coef2 = (1 - self.alphas_cumprod_prev) * self.alphas.sqrt() / one_minus
        self.posterior_variance = self.betas * (1 - self.alphas_cumprod_prev) / one_minus
        self._cast: dict[tuple[str, torch.dtype, torch.device], Tensor] = {}
        # Python floats for the samplers: one scalar per step, nothing proportional to the batch
        self._alpha_bar = self.alphas_cumprod.tolist()
        self._sigma = {"beta": self.betas.sqrt().tolist(), "posterior": self.posterior_variance.sqrt().tolist()}

    def __repr__(self) -> str:
        return f"Diffusion(schedule={self.schedule!r}, num_timesteps={self.num_timesteps})"

    # ----------------------------------------------------------------- gathering coefficients

    def check_timesteps(self, t: Tensor | int) -> Tensor | int:
        """``t`` if it is an int or integer tensor of timesteps in ``[0, num_timesteps - 1]``."""
        last = self.num_timesteps - 1
        if isinstance(t, Tensor):
            if t.dtype.is_floating_point or t.dtype == torch.bool:
                raise SmlibError(f"t must be an integer tensor, got dtype {t.dtype}")
            if t.numel() and _host_checks(t) and (int(t.min()) < 0 or int(t.max()) > last):
                raise SmlibError(f"t must lie in [0, {last}], got values in [{int(t.min())}, {int(t.max())}]")
            return t
        if isinstance(t, (int, np.integer)) and not isinstance(t, bool) and 0 <= t <= last:
            return int(t)
        raise SmlibError(f"t must be an int in [0, {last}] or a LongTensor [B], got {t!r}")

    def gather(self, name: str, t: Tensor | int, like: Tensor) -> Tensor:
        """Buffer ``name`` at ``t`` shaped to broadcast against ``like`` (``[B, 1, ..., 1]``)."""
        t = self.check_timesteps(t)
        key = (name, like.dtype, like.device)
        if key not in self._cast:
            self._cast[key] = getattr(self, name).to(dtype=like.dtype, device=like.device)
        table = self._cast[key]
        if isinstance(t, int):
            return table[t]
        return table[t.to(like.device)].reshape(-1, *([1] * (like.dim() - 1)))

    def signal_noise_scales(self, t: Tensor | int, like: Tensor) -> tuple[Tensor, Tensor]:
        """``(sqrt(alpha_bar_t), sqrt(1 - alpha_bar_t))``, Eq. 7's scales of ``x0`` and of the noise,
        shaped to broadcast against ``like`` (``[B, 1, ..., 1]`` for ``t [B]``)."""
        return self.gather("sqrt_alphas_cumprod", t, like), self.gather("sqrt_one_minus_alphas_cumprod", t, like)

    # ----------------------------------------------------------------- forward process

    def q_sample(self, x0: Tensor, t: Tensor | int, noise: Tensor | None = None,
                 generator: torch.Generator | None = None) -> Tensor:
        """Eq. 7: ``x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise`` for ``x0 [B, ...]``, ``t [B]``.

        Taught in notebooks/01, section 3.
        """
        if noise is None:
            noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=x0.device)
        elif noise.shape != x0.shape:
            raise SmlibError(f"noise has shape {tuple(noise.shape)}, expected {tuple(x0.shape)} like x0")
        a, b = self.signal_noise_scales(t, x0)
        return a * x0 + b * noise

    def predict_x0(self, x_t: Tensor, t: Tensor | int, eps: Tensor) -> Tensor:
        """Eq. 8: ``x0 = (x_t - sqrt(1 - alpha_bar_t) eps) / sqrt(alpha_bar_t)``."""
        return to_x0_eps("eps", eps, x_t, *self.signal_noise_scales(t, x_t))[0]

    def predict_eps(self, x_t: Tensor, t: Tensor | int, x0: Tensor) -> Tensor:
        """The noise that takes ``x0`` to ``x_t``: ``(x_t - sqrt(alpha_bar_t) x0) / sqrt(1 - alpha_bar_t)``."""
        return from_x0("eps", x0, x_t, *self.signal_noise_scales(t, x_t))

    def v_target(self, x0: Tensor, t: Tensor | int, eps: Tensor) -> Tensor:
        """The velocity ``v = sqrt(alpha_bar_t) eps - sqrt(1 - alpha_bar_t) x0`` (training target)."""
        a, b = self.signal_noise_scales(t, x0)
        return a * eps - b * x0

    def convert(self, prediction: Tensor, x_t: Tensor, t: Tensor | int, source: str, target: str) -> Tensor:
        """Re-express a prediction of kind ``source`` as kind ``target`` (each of ``"eps" | "x0" | "v"``)."""
        a, b = self.signal_noise_scales(t, x_t)
        x0, eps = to_x0_eps(source, prediction, x_t, a, b)
        if target == "eps":
            return eps
        return from_x0(target, x0, x_t, a, b)

    def q_posterior(self, x0: Tensor, x_t: Tensor, t: Tensor | int) -> tuple[Tensor, Tensor]:
        """``(mean, variance)`` of ``q(x_{t-1} | x_t, x_0)``; the variance is ``[B, 1, ..]`` (or a scalar).

        ``mean = coef1_t x_0 + coef2_t x_t``, ``variance = beta_t (1 - alpha_bar_{t-1}) / (1 - alpha_bar_t)``
        (derived by completing the square in notebooks/02, section 3).
        """
        mean = self.gather("posterior_mean_coef1", t, x_t) * x0 + self.gather("posterior_mean_coef2", t, x_t) * x_t
        return mean, self.gather("posterior_variance", t, x_t)

    def snr(self, t: Tensor | int | None = None) -> Tensor:
        """Signal-to-noise ratio ``alpha_bar_t / (1 - alpha_bar_t)`` (float64), for all steps when ``t`` is None."""
        ratio = self.alphas_cumprod / (1 - self.alphas_cumprod)
        if t is None:
            return ratio
        t = self.check_timesteps(t)
        return ratio[t.cpu()] if isinstance(t, Tensor) else ratio[t]

    def sample_timesteps(self, batch: int, generator: torch.Generator | None = None, antithetic: bool = False,
                         device: torch.device | str | None = None) -> Tensor:
        """Training timesteps ``[batch]`` (long): uniform, or antithetic pairs ``t`` and ``T-1-t``."""
        if not antithetic:
            return torch.randint(0, self.num_timesteps, (batch,), generator=generator, device=device)
        half = torch.randint(0, self.num_timesteps, ((batch + 1) // 2,), generator=generator, device=device)
        return torch.cat([half, self.num_timesteps - 1 - half])[:batch]

    # ----------------------------------------------------------------- timestep grids

    def timestep_grid(self, sampling_steps: int, start: int | None = None, end: int = 0) -> list[int]:
        """A descending grid of ``sampling_steps`` evenly spaced timesteps from ``start`` (default: the
        last) down to ``end``; a sampler on it returns the clean estimate of its last step."""
        start = self.num_timesteps - 1 if start is None else self.check_timesteps(int(start))
        if not isinstance(sampling_steps, (int, np.integer)) or sampling_steps < 1:
            raise SmlibError(f"sampling_steps must be a positive int, got {sampling_steps!r}")
        end = min(self.check_timesteps(int(end)), start)
        grid = np.round(np.linspace(start, end, min(int(sampling_steps), start - end + 1))).astype(int)
        return [int(t) for t in grid]

    def _check_grid(self, timesteps: Sequence[int]) -> list[int]:
        grid = [int(t) for t in timesteps]
        if (not grid or any(b >= a for a, b in zip(grid, grid[1:])) or grid[0] >= self.num_timesteps
                or grid[-1] < 0):
            raise SmlibError(f"timesteps must be a strictly descending list in [0, {self.num_timesteps - 1}], "
                             f"got {list(timesteps)[:8]}{'...' if len(grid) > 8 else ''}")
        return grid

    def start_step(self, t0: float | int) -> int:
        """An SDEdit start level: a float in [0, 1] is a fraction of the chain, an int is a timestep."""
        if isinstance(t0, (float, np.floating)) and 0.0 <= t0 <= 1.0:
            return int(round(float(t0) * (self.num_timesteps - 1)))
        if isinstance(t0, (int, np.integer)) and not isinstance(t0, bool) and 0 <= t0 < self.num_timesteps:
            return int(t0)
        raise SmlibError(f"t0 must be a float in [0, 1] or an int timestep in [0, {self.num_timesteps - 1}], "
                         f"got {t0!r}")

    # ----------------------------------------------------------------- one step of each sampler

    def ddpm_step(self, x_t: Tensor, t: int, x0_hat: Tensor, noise: Tensor | None = None,
                  variance: str = "beta") -> Tensor:
        """One ancestral step (Eq. 3) from ``x_t`` to ``x_{t-1}`` given the model's clean estimate.

        ``x_{t-1} = mean + sigma_t z`` with ``mean`` the posterior mean of
        ``q(x_{t-1} | x_t, x0_hat)`` and ``sigma_t^2 = beta_t`` (``variance="beta"``, the paper's) or
        the posterior variance (``"posterior"``); at ``t = 0`` there is no noise and the result is
        ``x0_hat``. With ``x0_hat`` from Eq. 8 the mean is Eq. 3's
        ``(x_t - beta_t / sqrt(1 - alpha_bar_t) eps) / sqrt(alpha_t)``. Taught in notebooks/02, section 4.
        """
        if t == 0:
            return x0_hat
        mean, _ = self.q_posterior(x0_hat, x_t, t)
        sigma = self._sigma[variance][t]
        return mean if noise is None else mean + sigma * noise

    def ddim_step(self, x_t: Tensor, t: int, t_next: int | None, x0_hat: Tensor, eta: float = 0.0,
                  noise: Tensor | None = None) -> Tensor:
        """One DDIM step (Song et al. 2020, Eq. 12) from ``x_t`` to ``x_s``, ``s = t_next`` (None: the clean end).

        ``eps_hat = (x_t - sqrt(alpha_bar_t) x0_hat) / sqrt(1 - alpha_bar_t)`` is the noise that
        ``x0_hat`` implies, ``sigma = eta sqrt((1 - alpha_bar_s) / (1 - alpha_bar_t)) sqrt(1 - alpha_bar_t / alpha_bar_s)``,
        ``x_s = sqrt(alpha_bar_s) x0_hat + sqrt(1 - alpha_bar_s - sigma^2) eps_hat + sigma z``.
        ``eta = 0`` is deterministic. Taught in notebooks/02, section 5.
        """
        alpha_bar = self._alpha_bar[t]
        alpha_bar_next = self._alpha_bar[t_next] if t_next is not None else 1.0
        eps_hat = (x_t - math.sqrt(alpha_bar) * x0_hat) / math.sqrt(1 - alpha_bar)
        sigma = eta * math.sqrt((1 - alpha_bar_next) / (1 - alpha_bar) * (1 - alpha_bar / alpha_bar_next))
        direction = math.sqrt(max(1 - alpha_bar_next - sigma**2, 0.0)) * eps_hat
        x_next = math.sqrt(alpha_bar_next) * x0_hat + direction
        return x_next + sigma * noise if sigma > 0 and noise is not None else x_next

    def _renoise(self, x_s: Tensor, s: int | None, t: int, generator: torch.Generator | None) -> Tensor:
        """Forward from level ``s`` (None: clean) up to level ``t``: ``q(x_t | x_s)`` (RePaint's jump back)."""
        ratio = self._alpha_bar[t] / (self._alpha_bar[s] if s is not None else 1.0)
        return math.sqrt(ratio) * x_s + math.sqrt(1 - ratio) * self._noise_like(x_s, generator)

    def _hold_known(self, x: Tensor, s: int | None, inpaint: Inpainting | None,
                    generator: torch.Generator | None) -> Tensor:
        """Replace the known part of ``x`` (at level ``s``; None = clean) by the known values at that level."""
        if inpaint is None:
            return x
        known = inpaint.known if s is None else self.q_sample(inpaint.known, s, generator=generator)
        return torch.lerp(x, known, inpaint.mask)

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

    def _predict(self, model: Any, kind: str, x: Tensor, t: int, cond: dict) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """One network call at ``(x, t)``: the clean estimate and the noise it implies (``to_x0_eps``,
        unclamped) and the model's ride-along heads."""
        t_batch = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
        prediction, heads = split_output(model(x, t_batch, **cond), kind, x)
        a, b = math.sqrt(self._alpha_bar[t]), math.sqrt(1 - self._alpha_bar[t])
        x0_hat, eps_hat = to_x0_eps(kind, prediction, x, a, b)
        return x0_hat, eps_hat, heads

    def _x0_hat(self, model: Any, kind: str, x: Tensor, t: int, clip_x0: ClipX0,
                cond: dict) -> tuple[Tensor, dict[str, Any]]:
        """The model's clean estimate at ``(x, t)`` (clamped) and its ride-along heads."""
        x0_hat, _, heads = self._predict(model, kind, x, t, cond)
        return clamp_x0(x0_hat, clip_x0), heads

    @torch.no_grad()
    def ddpm_sample(self, model: Any, shape: Sequence[int] | None = None, *, x_T: Tensor | None = None,
                    generator: torch.Generator | None = None, variance: str = "beta",
                    clip_x0: ClipX0 = DEFAULT_CLIP_X0, inpaint: Inpainting | None = None, progress: bool = False,
                    callback: Callback | None = None, device: torch.device | str | None = None,
                    dtype: torch.dtype = torch.float32, **cond: Any) -> SampleResult:
        """Ancestral DDPM sampling (Eq. 3) over the whole chain, one network call per timestep.

        Each step is ``ddpm_step`` on the model's ``x0_hat`` (clamped by ``clip_x0``);
        ``callback(t, x_{t-1}, x0_hat)`` runs after every step; ``inpaint`` holds part of the
        sample fixed (``Inpainting``).
        """
        x = self._start_noise(model, shape, x_T, generator, device, dtype)
        return self._ddpm_loop(model, x, self.num_timesteps - 1, variance, clip_x0, generator, progress, callback,
                               cond, inpaint)

    def _ddpm_loop(self, model, x: Tensor, start: int, variance: str, clip_x0: ClipX0, generator, progress: bool,
                   callback: Callback | None, cond: dict, inpaint: Inpainting | None = None) -> SampleResult:
        if variance not in ("beta", "posterior"):
            raise SmlibError(f"variance must be 'beta' or 'posterior', got {variance!r}")

        def step(x_t: Tensor, t: int, s: int | None, x0_hat: Tensor, noise: Tensor | None) -> Tensor:
            return self.ddpm_step(x_t, t, x0_hat, noise, variance)

        return self._sample_loop(model, x, list(range(start, -1, -1)), step, True, clip_x0, generator, progress,
                                 callback, cond, inpaint, "DDPM")

    def _sample_loop(self, model, x: Tensor, grid: list[int], step: Callable[..., Tensor], noisy: bool,
                     clip_x0: ClipX0, generator, progress: bool, callback: Callback | None, cond: dict,
                     inpaint: Inpainting | None, desc: str) -> SampleResult:
        """The loop of every sampler: at each grid point ``t`` (then ``s``, the next one; None at the
        clean end) the model's ``x0_hat`` at ``x_t``, then ``step(x_t, t, s, x0_hat, noise)`` gives
        ``x_s`` (fresh noise when ``noisy`` and ``s`` is not None), then the known part is held.
        With ``inpaint.resample`` each step is redone after noising its result back up to ``t``."""
        kind, clip_x0 = prediction_kind(model), check_clip_x0(clip_x0)
        if inpaint is not None:
            inpaint.check(x)
        heads: dict[str, Any] = {}
        for i in tqdm(range(len(grid)), desc=desc, disable=not progress, leave=False):
            t, s = grid[i], (grid[i + 1] if i + 1 < len(grid) else None)
            x_t = x
            for repeat in range(1 + (inpaint.resample if inpaint is not None and s is not None else 0)):
                if repeat:  # RePaint: noise the result back up to level t and redo the step
                    x_t = self._renoise(x, s, t, generator)
                x0_hat, heads = self._x0_hat(model, kind, x_t, t, clip_x0, cond)
                noise = self._noise_like(x_t, generator) if noisy and s is not None else None
                x = self._hold_known(step(x_t, t, s, x0_hat, noise), s, inpaint, generator)
            if callback is not None:
                callback(t, x, x0_hat)
        return SampleResult(x, heads, grid)

    @torch.no_grad()
    def ddim_sample(self, model: Any, shape: Sequence[int] | None = None, *, sampling_steps: int = 50,
                    timesteps: Sequence[int] | None = None, final_timestep: int = 0, eta: float = 0.0,
                    x_T: Tensor | None = None,
                    generator: torch.Generator | None = None, clip_x0: ClipX0 = DEFAULT_CLIP_X0,
                    inpaint: Inpainting | None = None, progress: bool = False, callback: Callback | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                    **cond: Any) -> SampleResult:
        """DDIM sampling (Song et al. 2020) on ``sampling_steps`` evenly spaced timesteps, or on the
        given descending ``timesteps``; ``eta=0`` is deterministic, ``eta=1`` is DDPM-like.

        Each step is ``ddim_step`` on the model's ``x0_hat`` at the current ``x_t`` (the reference
        fed the model the initial noise at every step, bug B4). A clamped ``x0_hat`` also
        re-derives ``eps_hat``, so the step stays consistent with ``x_t``. ``inpaint`` holds part
        of the sample fixed (``Inpainting``). ``final_timestep`` ends the grid early: the sample is the
        model's clean estimate at that timestep (decision D15).
        """
        grid = (self._check_grid(timesteps) if timesteps is not None
                else self.timestep_grid(sampling_steps, end=final_timestep))
        x = self._start_noise(model, shape, x_T, generator, device, dtype)
        return self._ddim_loop(model, x, grid, eta, clip_x0, generator, progress, callback, cond, inpaint)

    def _ddim_loop(self, model, x: Tensor, grid: list[int], eta: float, clip_x0: ClipX0, generator,
                   progress: bool, callback: Callback | None, cond: dict,
                   inpaint: Inpainting | None = None) -> SampleResult:
        if eta < 0:
            raise SmlibError(f"eta must be >= 0, got {eta}")

        def step(x_t: Tensor, t: int, s: int | None, x0_hat: Tensor, noise: Tensor | None) -> Tensor:
            return self.ddim_step(x_t, t, s, x0_hat, eta, noise)

        return self._sample_loop(model, x, list(grid), step, eta > 0, clip_x0, generator, progress, callback, cond,
                                 inpaint, "DDIM")

    @torch.no_grad()
    def ddim_invert(self, model: Any, x0: Tensor, sampling_steps: int = 50, *,
                    timesteps: Sequence[int] | None = None, refine: int = 0, progress: bool = False,
                    **cond: Any) -> Tensor:
        """Deterministic DDIM inversion: run the eta=0 steps of ``ddim_sample`` backwards, clean -> noise.

        Give the same ``sampling_steps`` / ``timesteps`` to ``ddim_sample(x_T=...)`` to reconstruct
        ``x0``. The step from ``x_s`` up to grid point ``t`` needs ``eps(x_t, t)``, which depends on
        the unknown ``x_t``; it starts from the usual approximation ``eps(x_s, t)`` (exact in the
        limit of many steps) and ``refine`` fixed-point iterations re-evaluate it at the latest
        ``x_t``, making the inversion match the sampler more closely (one network call each).
        Returns the noise ``x_T`` at the largest timestep of the grid, shaped like ``x0``.
        """
        grid = self._check_grid(timesteps) if timesteps is not None else self.timestep_grid(sampling_steps)
        kind = prediction_kind(model)
        x_s, alpha_bar_s = x0, 1.0
        for t in tqdm(grid[::-1], desc="DDIM inversion", disable=not progress, leave=False):
            a, b = math.sqrt(self._alpha_bar[t]), math.sqrt(1 - self._alpha_bar[t])
            x_t = x_s
            for _ in range(1 + refine):
                eps_hat = self._predict(model, kind, x_t, t, cond)[1]
                x0_hat = (x_s - math.sqrt(1 - alpha_bar_s) * eps_hat) / math.sqrt(alpha_bar_s)  # Eq. 8 at x_s
                x_t = a * x0_hat + b * eps_hat
            x_s, alpha_bar_s = x_t, self._alpha_bar[t]
        return x_s


# --------------------------------------------------------------------------- guidance


def drop_labels(style: Tensor, content: Tensor, p_style: float, p_content: float,
                generator: torch.Generator | None, null_style: int, null_content: int) -> tuple[Tensor, Tensor]:
    """Training-time conditioning dropout: each label becomes its null label with probability ``p``.

    Taught in notebooks/02, section 7.
    """
    for name, p in (("p_style", p_style), ("p_content", p_content)):
        if not 0.0 <= p <= 1.0:
            raise SmlibError(f"{name} must be a probability in [0, 1], got {p}")
    drop_style = torch.rand(style.shape, generator=generator, device=style.device) < p_style
    drop_content = torch.rand(content.shape, generator=generator, device=content.device) < p_content
    return (torch.where(drop_style, torch.full_like(style, null_style), style),
            torch.where(drop_content, torch.full_like(content, null_content), content))


def null_labels(model: Any) -> tuple[int, int]:
    """The ``(null_style, null_content)`` labels a model was trained with (its attributes)."""
    try:
        return int(model.null_style), int(model.null_content)
    except AttributeError:
        raise SmlibError(f"{type(model).__name__} does not say its null labels (null_style, null_content); "
                         "pass them explicitly") from None


class ClassifierFreeGuidance(nn.Module):
    """Classifier-free guidance (Ho & Salimans 2022) with separate style and content scales.

    ``p = p_c + style_scale (p_c - p_no_style) + content_scale (p_c - p_no_content)``, where
    ``p_c`` is the prediction under both labels and a "no" branch swaps in the null label. The
    branches with a nonzero scale go through the model as one batch; with both scales 0 this is
    exactly the conditional model. Guidance is linear, so it is the same in eps, x0 or v form;
    ride-along heads come from the conditional branch. The null labels default to the model's
    own (``null_labels``). Taught in notebooks/02, section 7.
    """

    def __init__(self, model: Any, style_scale: float = 0.0, content_scale: float = 0.0,
                 null_style: int | None = None, null_content: int | None = None):
        super().__init__()
        self.model = model
        self.style_scale, self.content_scale = float(style_scale), float(content_scale)
        if null_style is None or null_content is None:
            own_style, own_content = null_labels(model)
            null_style = own_style if null_style is None else null_style
            null_content = own_content if null_content is None else null_content
        self.null_style, self.null_content = int(null_style), int(null_content)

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
