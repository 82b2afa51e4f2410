"""Self-checks for the course's exercises, written so that they cannot be passed by calling smlib.

Each ``check_*`` function runs the student's code on fixed inputs and compares it with values
computed here by an **independent route** (a closed form written out again in float64, or a
stored number), never with the library function the exercise re-implements. While the
student's code runs, that library function is **switched off** (``unavailable``): calling it
raises ``ExerciseError("write this one yourself ...")``, wherever it is reached from. A check
raises ``ExerciseError`` (an ``AssertionError``) whose message says what was expected and what
came back; it returns None when the answer is right.

The notebooks call these checks in cells tagged ``check``; ``tests/test_exercises.py`` runs,
for every check, the teachers' answer (it must pass), at least three plausible wrong answers
and an answer that just calls the library (each must fail). ``docs/teaching.md`` explains the
conventions.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
from typing import Any, Callable, Iterator

import numpy as np
import torch


class ExerciseError(AssertionError):
    """An answer that is not right yet; the message says what was expected."""


# ----------------------------------------------------------------------------------------------
# Switching library functions off while a student's answer runs
# ----------------------------------------------------------------------------------------------


def _resolve(dotted: str) -> tuple[Any, str, Any]:
    """``"smlib.diffusion.Diffusion.q_sample"`` -> (the owner object, the attribute name, the value)."""
    parts = dotted.split(".")
    for split in range(len(parts) - 1, 0, -1):
        try:
            owner: Any = importlib.import_module(".".join(parts[:split]))
        except ModuleNotFoundError:
            continue
        for name in parts[split:-1]:
            owner = getattr(owner, name)
        return owner, parts[-1], getattr(owner, parts[-1])
    raise ExerciseError(f"unavailable({dotted!r}): no such module attribute")


def _stub(dotted: str) -> Callable[..., Any]:
    def switched_off(*args: Any, **kwargs: Any) -> Any:
        raise ExerciseError(f"write this one yourself: {dotted} is switched off while this check runs")

    switched_off.__name__ = dotted.rsplit(".", 1)[-1]
    return switched_off


@contextlib.contextmanager
def unavailable(*names: str) -> Iterator[None]:
    """Switch the named library functions (dotted paths) off, everywhere they can be reached.

    The attribute is replaced where it is defined, and so is every other reference to the same
    object in an imported ``smlib`` module or in ``__main__`` (a notebook's namespace), so that
    ``from smlib.diffusion import q_sample`` or a re-export does not get around it. Everything
    is put back on exit, also when the check fails.
    """
    replaced: list[tuple[Any, str, Any]] = []
    targets = [(dotted, *_resolve(dotted)) for dotted in names]  # all resolved before any is replaced
    try:
        for dotted, owner, attribute, original in targets:
            stub = _stub(dotted)
            target = original.__func__ if isinstance(original, (classmethod, staticmethod)) else original
            holders = [owner] + [m for key, m in list(sys.modules.items())
                                 if m is not None and (key == "__main__" or key.startswith("smlib"))]
            for holder in holders:
                for key, value in list(vars(holder).items()):
                    if value is target or (holder is owner and key == attribute):
                        replaced.append((holder, key, value))
                        setattr(holder, key, stub)
                    elif isinstance(value, dict) and not key.startswith("__"):  # tables of functions
                        for entry, item in list(value.items()):
                            if item is target:
                                replaced.append((value, entry, item))
                                value[entry] = stub
        yield
    finally:
        for holder, key, value in reversed(replaced):
            if isinstance(holder, dict):
                holder[key] = value
            else:
                setattr(holder, key, value)


# ----------------------------------------------------------------------------------------------
# Comparing answers
# ----------------------------------------------------------------------------------------------


def _array(value: Any, what: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().double().numpy()
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ExerciseError(f"{what}: expected numbers (an array or tensor), got {type(value).__name__}") from None


def expect_close(got: Any, expected: Any, what: str, atol: float = 1e-6, rtol: float = 1e-5) -> None:
    """ExerciseError unless ``got`` has ``expected``'s shape and values (to the tolerances)."""
    got, expected = _array(got, what), _array(expected, what)
    if got.shape != expected.shape:
        raise ExerciseError(f"{what}: expected shape {expected.shape}, got {got.shape}")
    if not np.all(np.isfinite(got)):
        raise ExerciseError(f"{what}: got NaN or infinite values")
    if not np.allclose(got, expected, atol=atol, rtol=rtol):
        worst = np.unravel_index(np.argmax(np.abs(got - expected)), got.shape)
        raise ExerciseError(f"{what}: expected {expected[worst]:.6g} at index {tuple(int(i) for i in worst)}, "
                            f"got {got[worst]:.6g} (largest difference {np.abs(got - expected).max():.3g})")


def expect(condition: bool, message: str) -> None:
    """ExerciseError(message) unless ``condition``."""
    if not condition:
        raise ExerciseError(message)


def _run(student: Callable[..., Any], switched_off: tuple[str, ...], *args: Any, **kwargs: Any) -> Any:
    with unavailable(*switched_off):
        return student(*args, **kwargs)


# ----------------------------------------------------------------------------------------------
# notebooks/01: the forward process
# ----------------------------------------------------------------------------------------------

_SCHEDULES = ("smlib.diffusion.linear_beta_schedule", "smlib.diffusion.cosine_beta_schedule", "smlib.diffusion.Diffusion")


def check_schedules(schedule: Callable[[str, int], dict]) -> None:
    """``schedule(kind, T)`` -> ``{"betas", "alphas", "alphas_cumprod", "snr"}``, each ``[T]``: ``kind="linear"``
    is betas from 1e-4 to 0.02 (both ends scaled by 1000 / T), ``"cosine"`` Nichol and Dhariwal's with
    s = 0.008, clipped at 0.999; an unknown kind raises ValueError."""
    for T in (1000, 250):
        scale = 1000.0 / T
        u = np.arange(T + 1) / T
        f = np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2
        for kind, betas in (("linear", np.linspace(scale * 1e-4, scale * 0.02, T)),
                            ("cosine", np.minimum(1 - f[1:] / f[:-1], 0.999))):
            got = _run(schedule, _SCHEDULES, kind, T)
            expect(isinstance(got, dict), f"schedule({kind!r}, {T}) should return a dict, got {type(got).__name__}")
            alpha_bar = np.cumprod(1 - betas)
            for key, expected in (("betas", betas), ("alphas", 1 - betas), ("alphas_cumprod", alpha_bar),
                                  ("snr", alpha_bar / (1 - alpha_bar))):
                expect(key in got, f"schedule({kind!r}, {T}) has no {key!r}; keys: {sorted(got)}")
                expect_close(got[key], expected, f"schedule({kind!r}, {T})[{key!r}]", atol=1e-9, rtol=1e-6)
    try:
        _run(schedule, _SCHEDULES, "quadratic", 100)
    except ValueError:
        return
    raise ExerciseError("schedule('quadratic', 100) should raise ValueError for an unknown kind")


def check_q_sample(q_sample: Callable[..., Any]) -> None:
    """``q_sample(x0, t, noise, betas)`` -> ``sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise`` for a batch
    ``x0 [B, C, T]`` and one timestep per clip ``t [B]`` (Eq. 7)."""
    betas = np.linspace(1e-4, 0.02, 1000)
    alpha_bar = np.cumprod(1 - betas)
    rng = np.random.default_rng(7)
    x0, noise = rng.normal(size=(4, 3, 5)), rng.normal(size=(4, 3, 5))
    t = np.array([0, 10, 500, 999])
    expected = np.sqrt(alpha_bar[t])[:, None, None] * x0 + np.sqrt(1 - alpha_bar[t])[:, None, None] * noise
    got = _run(q_sample, (*_SCHEDULES, "smlib.diffusion.Diffusion.q_sample"), torch.tensor(x0), torch.tensor(t),
               torch.tensor(noise), torch.tensor(betas))
    expect_close(got, expected, "q_sample(x0, t, noise, betas)", atol=1e-6)


def check_snr_crossing(crossing: Callable[[Any], int]) -> None:
    """``crossing(betas)`` -> the first timestep at which the signal-to-noise ratio
    ``alpha_bar_t / (1 - alpha_bar_t)`` falls below 1."""
    for betas in (np.linspace(1e-4, 0.02, 1000), np.linspace(1e-3, 0.2, 100)):
        alpha_bar = np.cumprod(1 - betas)
        expected = int(np.argmax(alpha_bar / (1 - alpha_bar) < 1))
        got = _run(crossing, (*_SCHEDULES, "smlib.diffusion.Diffusion.snr"), torch.tensor(betas))
        expect(int(got) == expected, f"crossing(betas of {len(betas)} steps): expected {expected}, got {got}")


# ----------------------------------------------------------------------------------------------
# notebooks/00
# ----------------------------------------------------------------------------------------------

_WINDOWING = ("smlib.windows.make_windows", "smlib.windows.window_slices", "smlib.windows._mirror",
              "smlib.windows.count_windows", "smlib.windows.padded_windows", "smlib.windows.window_clips")


def _reference_windows(clip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference's windowing written as a plain loop, numpy's symmetric padding doing the mirror."""
    windows, padded, j = [], [], -8
    while True:
        piece = clip[max(j, 0):j + 32]
        missing = 32 - len(piece)
        windows.append(np.pad(piece, ((missing - missing // 2, missing // 2), (0, 0)), mode="symmetric"))
        padded.append(missing > 0)
        j += 8
        if len(clip) - j < 24:
            return np.stack(windows), np.array(padded)


def check_windows(windows: Callable[[np.ndarray], tuple[Any, Any]]) -> None:
    """``windows(clip [N, C])`` -> ``(windows [K, 32, C], padded [K] bool)``: the reference's 32-frame
    windows (start at j = -8, frames [max(j, 0), j + 32), step 8, stop once fewer than 24 frames
    remain after j; short slices mirror-padded like numpy's "symmetric", ceil of the missing frames
    on the left), checked on random clips of every length from 1 to 200 frames."""
    rng = np.random.default_rng(0)
    lengths = [40, 17, 30, 1, 2, 5, 23, 24, 25, 31, 32, 33, 82] + list(range(1, 201))
    for n in lengths:
        clip = rng.normal(size=(n, 3))
        expected, flags = _reference_windows(clip)
        got = _run(windows, _WINDOWING, clip.copy())
        expect(isinstance(got, tuple) and len(got) == 2,
               f"windows(clip) should return (windows, padded), got {type(got).__name__}")
        got_windows, got_padded = got
        expect(np.shape(got_windows) == expected.shape,
               f"a clip of {n} frames: expected windows of shape {expected.shape}, got {np.shape(got_windows)}")
        expect_close(got_windows, expected, f"the windows of a clip of {n} frames", atol=1e-12, rtol=0)
        got_padded = np.asarray(got_padded)
        expect(got_padded.shape == flags.shape and np.array_equal(got_padded.astype(bool), flags),
               f"a clip of {n} frames: expected padded = {flags.astype(int).tolist()}, "
               f"got {np.asarray(got_padded).astype(int).tolist()}")


def _clip_positions(names: tuple[str, ...]) -> list[np.ndarray]:
    """World joint positions ``[T, 31, 3]`` at 30 fps of some Xia clips (forward kinematics)."""
    from smlib.bvh import read_bvh
    from smlib.features import motion_to_features
    from smlib.xia import ensure_xia

    folder = ensure_xia(progress=False)
    return [motion_to_features(read_bvh(folder / f"{name}.bvh"), return_positions=True)[1] for name in names]


_CONTACT_CLIPS = ("neutral_01_000", "angry_13_000", "old_16_000", "sexy_22_000")


def check_contacts(contacts: Callable[[np.ndarray], Any]) -> None:
    """``contacts(positions [T, 31, 3])`` -> ``[T, 4]`` 0/1: joint 4, 5, 9, 10 in contact where its squared
    displacement since the previous 30-fps frame is below 0.05; frame 0 copies frame 1. Checked on
    the positions of four real clips (a walk, a run, a jump and a kick)."""
    for name, positions in zip(_CONTACT_CLIPS, _clip_positions(_CONTACT_CLIPS)):
        T = len(positions)
        expected = np.zeros((T, 4))
        for frame in range(1, T):
            for k, joint in enumerate((4, 5, 9, 10)):
                step = positions[frame, joint] - positions[frame - 1, joint]
                expected[frame, k] = float(step @ step < 0.05)
        expected[0] = expected[1]
        got = _run(contacts, ("smlib.features.foot_contacts", "smlib.features.motion_to_features"), positions.copy())
        expect_close(got, expected, f"contacts of {name} ({T} frames; columns L ankle, L toe, R ankle, R toe)",
                     atol=1e-9, rtol=0)


def check_quat_mul(quat_mul: Callable[[np.ndarray, np.ndarray], Any]) -> None:
    """``quat_mul(a, b)`` -> the Hamilton product ``a b`` of quaternions ``[..., 4]`` (w, x, y, z),
    broadcasting over the leading axes."""
    def left_matrix(q: np.ndarray) -> np.ndarray:  # a b = L(a) b
        w, x, y, z = np.moveaxis(q, -1, 0)
        return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, -z, y], -1),
                         np.stack([y, z, w, -x], -1), np.stack([z, -y, x, w], -1)], -2)

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(100, 4)), rng.normal(size=(100, 4))
    switched = ("smlib.rotations.quat_mul",)
    expect_close(_run(quat_mul, switched, a, b), np.einsum("nij,nj->ni", left_matrix(a), b), "quat_mul(a, b)")
    wide, narrow = rng.normal(size=(6, 1, 4)), rng.normal(size=(1, 5, 4))
    expected = np.einsum("...ij,...j->...i", left_matrix(np.broadcast_to(wide, (6, 5, 4))), np.broadcast_to(narrow, (6, 5, 4)))
    expect_close(_run(quat_mul, switched, wide, narrow), expected, "quat_mul of [6, 1, 4] and [1, 5, 4] (broadcast)")



# ----------------------------------------------------------------------------------------------
# notebooks/02
# ----------------------------------------------------------------------------------------------

_SAMPLERS = ("smlib.diffusion.Diffusion.q_posterior", "smlib.diffusion.Diffusion.ddpm_step",
             "smlib.diffusion.Diffusion.ddpm_sample", "smlib.diffusion.Diffusion._ddpm_loop",
             "smlib.diffusion.Diffusion.ddim_step", "smlib.diffusion.Diffusion.ddim_sample",
             "smlib.diffusion.Diffusion._ddim_loop", "smlib.diffusion.Diffusion.style_transfer",
             "smlib.diffusion.Diffusion.predict_x0", "smlib.diffusion.Diffusion.convert",
             "smlib.diffusion.to_x0_eps")


def _posterior_closed_form(betas: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    alpha_bar = np.cumprod(1 - betas)
    previous = np.concatenate([[1.0], alpha_bar[:-1]])
    return (betas * np.sqrt(previous) / (1 - alpha_bar), (1 - previous) * np.sqrt(1 - betas) / (1 - alpha_bar),
            betas * (1 - previous) / (1 - alpha_bar))


def check_posterior(posterior: Callable[[Any], tuple[Any, Any, Any]]) -> None:
    """``posterior(betas [T])`` -> ``(coef1, coef2, variance)``, each ``[T]``: the forward posterior
    ``q(x_{t-1} | x_t, x_0) = N(coef1_t x_0 + coef2_t x_t, variance_t)`` with ``alpha_bar_{-1} = 1``."""
    u = np.arange(1001) / 1000
    f = np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2
    schedules = {"linear, 1000 steps": np.linspace(1e-4, 0.02, 1000),
                 "cosine, 1000 steps": np.minimum(1 - f[1:] / f[:-1], 0.999),
                 "random, 50 steps": np.random.default_rng(1).uniform(1e-3, 0.3, 50)}
    for name, betas in schedules.items():
        got = _run(posterior, (*_SCHEDULES, *_SAMPLERS), torch.tensor(betas))
        expect(isinstance(got, (tuple, list)) and len(got) == 3,
               f"posterior(betas) should return (coef1, coef2, variance), got {type(got).__name__}")
        for label, value, expected in zip(("coef1", "coef2", "variance"), got, _posterior_closed_form(betas)):
            expect_close(value, expected, f"{label} of the {name} schedule", atol=1e-10, rtol=1e-7)


def _ddpm_moments(betas: np.ndarray, mean: float, std: float) -> tuple[float, float]:
    """Exact mean and variance of ancestral DDPM's output (sigma_t^2 = beta_t, exact denoiser) for a
    1-D Gaussian target N(mean, std^2): every step is linear in x_t, so the moments follow a recursion."""
    alpha_bar = np.cumprod(1 - betas)
    coef1, coef2, _ = _posterior_closed_form(betas)
    m, v = 0.0, 1.0  # x_T ~ N(0, 1)
    for t in range(len(betas) - 1, -1, -1):
        a, b2 = np.sqrt(alpha_bar[t]), 1 - alpha_bar[t]
        gain = a * std**2 / (a**2 * std**2 + b2)  # E[x0 | x_t] = mean + gain (x_t - a mean)
        if t == 0:
            return mean + gain * (m - a * mean), gain**2 * v
        slope, offset = coef1[t] * gain + coef2[t], coef1[t] * (mean - gain * a * mean)
        m, v = slope * m + offset, slope**2 * v + betas[t]
    raise AssertionError("unreachable")


class _EpsModel:
    """The exact toy denoiser, hiding everything but ``model(x_t, t) -> eps_hat``."""

    def __init__(self, toy: Any):
        self._call = toy.__call__

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self._call(x_t, t)


def check_ddpm_sample(ddpm_sample: Callable[..., Any]) -> None:
    """``ddpm_sample(model, shape, betas, generator)`` -> samples of ``shape`` from full ancestral DDPM
    (Eq. 3, ``sigma_t^2 = beta_t``, no noise after the last step, every draw from ``generator``) with
    ``model(x_t, t) -> eps_hat``. The sample mean and variance are compared with the exact moments of
    the sampler for 1-D Gaussian targets, on a 1000-step and a 25-step linear chain."""
    from smlib.diffusion import Diffusion
    from smlib.toy import GaussianMixtureDenoiser

    n = 20000
    for steps, mean, std in ((25, 0.7, 0.15), (1000, -0.5, 0.4)):
        diffusion = Diffusion("linear", steps)
        betas = diffusion.betas.clone()
        model = _EpsModel(GaussianMixtureDenoiser(diffusion, means=[[mean]], stds=std))
        switched = (*_SCHEDULES, *_SAMPLERS, "smlib.toy.GaussianMixtureDenoiser.sample")
        got = _run(ddpm_sample, switched, model, (n, 1), betas.clone(), torch.Generator().manual_seed(0))
        expect(isinstance(got, torch.Tensor) and tuple(got.shape) == (n, 1),
               f"ddpm_sample(model, ({n}, 1), ...) should return a tensor of shape ({n}, 1), got "
               f"{tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__}")
        x = got.detach().double().numpy()[:, 0]
        expect(bool(np.all(np.isfinite(x))), "the samples contain NaN or infinite values")
        m, v = _ddpm_moments(betas.numpy(), mean, std)
        where = f"{steps}-step chain, target N({mean}, {std}^2)"
        expect(abs(x.mean() - m) < 5 * np.sqrt(v / n),
               f"{where}: the sampler's exact mean is {m:.4f}, the samples have {x.mean():.4f} "
               f"(allowed: +-{5 * np.sqrt(v / n):.4f})")
        expect(abs(x.var() / v - 1) < 5 * np.sqrt(2 / n),
               f"{where}: the sampler's exact std is {np.sqrt(v):.4f}, the samples have {x.std():.4f}")
        if steps == 25:
            again = _run(ddpm_sample, switched, model, (n, 1), betas.clone(), torch.Generator().manual_seed(0))
            expect(torch.equal(torch.as_tensor(again), got),
                   "two runs with generators of the same seed gave different samples: draw every random "
                   "number from `generator`")


def check_guided(guided: Callable[..., Any]) -> None:
    """``guided(p_c, p_no_style, p_no_content, style_scale, content_scale)`` -> classifier-free guidance,
    ``p_c + style_scale (p_c - p_no_style) + content_scale (p_c - p_no_content)``."""
    rng = np.random.default_rng(5)
    p_c, p_s, p_n = (rng.normal(size=(4, 3, 5)) for _ in range(3))
    for ws, wc in ((0.0, 0.0), (1.5, 0.0), (0.0, 2.0), (1.0, 3.0), (-0.5, 0.25)):
        expected = p_c + ws * (p_c - p_s) + wc * (p_c - p_n)
        got = _run(guided, ("smlib.diffusion.ClassifierFreeGuidance", "smlib.diffusion.ClassifierFreeGuidance.forward"),
                   torch.tensor(p_c), torch.tensor(p_s), torch.tensor(p_n), ws, wc)
        expect_close(got, expected, f"guided(..., style_scale={ws}, content_scale={wc})", atol=1e-10)



# ----------------------------------------------------------------------------------------------
# notebooks/03
# ----------------------------------------------------------------------------------------------

_RESBLOCK = ("smlib.models.ResBlock", "smlib.models.ResBlock.__init__", "smlib.models.ResBlock.forward",
             "smlib.models.Stage")
_RESBLOCK_KEYS = ("norm1.weight", "norm1.bias", "conv1.weight", "conv1.bias", "film.weight", "film.bias",
                  "norm2.weight", "norm2.bias", "conv2.weight", "conv2.bias")


def _resblock_parameters(c_in: int, c_out: int, cond_dim: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    shapes = {"norm1.weight": (c_in,), "norm1.bias": (c_in,), "conv1.weight": (c_out, c_in, 3),
              "conv1.bias": (c_out,), "film.weight": (2 * c_out, cond_dim), "film.bias": (2 * c_out,),
              "norm2.weight": (c_out,), "norm2.bias": (c_out,), "conv2.weight": (c_out, c_out, 3),
              "conv2.bias": (c_out,)}
    if c_in != c_out:
        shapes.update({"skip.weight": (c_out, c_in, 1), "skip.bias": (c_out,)})
    return {key: 0.3 * torch.randn(shape, generator=generator) for key, shape in shapes.items()}


def _resblock_reference(p: dict[str, torch.Tensor], x: torch.Tensor, cond: torch.Tensor, groups: int) -> torch.Tensor:
    """norm -> SiLU -> conv3 -> norm -> FiLM -> SiLU -> conv3, plus the skip, in torch.nn.functional."""
    import torch.nn.functional as F

    h = F.conv1d(F.silu(F.group_norm(x, groups, p["norm1.weight"], p["norm1.bias"])), p["conv1.weight"],
                 p["conv1.bias"], padding=1)
    scale, shift = F.linear(cond, p["film.weight"], p["film.bias"])[:, :, None].chunk(2, dim=1)
    h = F.group_norm(h, groups, p["norm2.weight"], p["norm2.bias"]) * (1 + scale) + shift
    h = F.conv1d(F.silu(h), p["conv2.weight"], p["conv2.bias"], padding=1)
    skip = F.conv1d(x, p["skip.weight"], p["skip.bias"]) if "skip.weight" in p else x
    return skip + h


def check_resblock(block_class: Callable[..., Any]) -> None:
    """``block_class(c_in, c_out, cond_dim, groups)`` -> an ``nn.Module`` ``forward(x [B, c_in, T], cond [B, cond_dim])
    -> [B, c_out, T]`` with sub-modules ``norm1, conv1, film, norm2, conv2`` (and ``skip``, a 1x1 conv, when
    ``c_in != c_out``): ``norm1 -> SiLU -> conv1 -> norm2 -> FiLM(1 + scale, shift) -> SiLU -> conv2``, plus
    the skip. A fresh block must equal its skip path (``conv2`` zero-initialised); with the weights of a
    reference loaded it must give the reference's output."""
    generator = torch.Generator().manual_seed(0)
    for c_in, c_out, cond_dim, groups in ((16, 32, 24, 8), (32, 32, 24, 8), (24, 12, 10, 4)):
        shape = f"block_class({c_in}, {c_out}, cond_dim={cond_dim}, groups={groups})"
        x = torch.randn(3, c_in, 9, generator=generator)
        cond = torch.randn(3, cond_dim, generator=generator)
        with unavailable(*_RESBLOCK):
            block = block_class(c_in, c_out, cond_dim, groups)
            expect(isinstance(block, torch.nn.Module), f"{shape} should build an nn.Module, got {type(block).__name__}")
            with torch.no_grad():
                fresh = block(x, cond)
        expect(tuple(fresh.shape) == (3, c_out, 9), f"{shape} on x [3, {c_in}, 9]: expected an output "
               f"[3, {c_out}, 9], got {tuple(fresh.shape)}")
        state = block.state_dict()
        if c_in == c_out:
            expect_close(fresh, x, f"a fresh {shape} (it must start as its skip path, the identity)", atol=1e-6)
        else:
            expect("skip.weight" in state and tuple(state["skip.weight"].shape) == (c_out, c_in, 1),
                   f"{shape}: expected a 1x1 conv `skip` with weight [{c_out}, {c_in}, 1]; parameters: {sorted(state)}")
            skip = torch.nn.functional.conv1d(x, state["skip.weight"], state.get("skip.bias"))
            expect_close(fresh, skip, f"a fresh {shape} (it must start as its skip path, the 1x1 conv)", atol=1e-6)
        parameters = _resblock_parameters(c_in, c_out, cond_dim, generator)
        missing, extra = sorted(set(parameters) - set(state)), sorted(set(state) - set(parameters))
        expect(not missing and not extra, f"{shape}: the parameters should be named {sorted(parameters)}; "
               f"missing {missing}, unexpected {extra}")
        for key, value in parameters.items():
            expect(tuple(state[key].shape) == tuple(value.shape),
                   f"{shape}: {key} should have shape {tuple(value.shape)}, got {tuple(state[key].shape)}")
        block.load_state_dict(parameters)
        with unavailable(*_RESBLOCK), torch.no_grad():
            got = block(x, cond)
        expect_close(got, _resblock_reference(parameters, x, cond, groups),
                     f"{shape} with the reference's weights loaded", atol=1e-5)


def check_preconditioning(preconditioning: Callable[[Any, float], tuple[Any, Any, Any]]) -> None:
    """``preconditioning(alpha_bar [T], sigma_data)`` -> ``(c_skip, c_out, c_in)``, each ``[T]``: EDM's
    coefficients for ``x0_hat = c_skip x_t + c_out F(c_in x_t)`` on the VP chain, with ``a = sqrt(alpha_bar)``,
    ``b = sqrt(1 - alpha_bar)``, ``s = sigma_data``: ``c_in = 1 / sqrt(b^2 + a^2 s^2)``, ``c_skip = a s^2 c_in^2``,
    ``c_out = b s c_in``. With ``s = 1`` the estimate ``c_skip x_t - c_out v`` is exactly ``x0``."""
    alpha_bar = np.cumprod(1 - np.linspace(1e-4, 0.02, 1000))
    switched = ("smlib.models.Denoiser.preconditioning", "smlib.models.Denoiser.loss_weight")
    a, b = np.sqrt(alpha_bar), np.sqrt(1 - alpha_bar)
    for s in (1.0, 0.5, 2.0):
        got = _run(preconditioning, switched, torch.tensor(alpha_bar), s)
        expect(isinstance(got, (tuple, list)) and len(got) == 3,
               f"preconditioning(alpha_bar, {s}) should return (c_skip, c_out, c_in), got {type(got).__name__}")
        sigma = b / a  # EDM's noise level, on x_t / a
        expected = (s**2 / (sigma**2 + s**2) / a, sigma * s / np.sqrt(sigma**2 + s**2), 1 / (a * np.sqrt(sigma**2 + s**2)))
        for label, value, want in zip(("c_skip", "c_out", "c_in"), got, expected):
            expect_close(value, want, f"{label} at sigma_data = {s}", atol=1e-9, rtol=1e-7)
    c_skip, c_out, _ = (torch.as_tensor(v, dtype=torch.float64) for v in _run(preconditioning, switched, torch.tensor(alpha_bar), 1.0))
    rng = np.random.default_rng(2)
    x0, eps, t = rng.normal(size=(6, 4)), rng.normal(size=(6, 4)), np.array([0, 10, 100, 400, 800, 999])
    x_t = a[t, None] * x0 + b[t, None] * eps
    v = a[t, None] * eps - b[t, None] * x0
    expect_close(c_skip.numpy()[t, None] * x_t - c_out.numpy()[t, None] * v, x0,
                 "c_skip x_t - c_out v at sigma_data = 1 (it must be x0: F is -v)", atol=1e-9)


def check_timestep_embedding(embedding: Callable[[Any, int], Any]) -> None:
    """``embedding(t [B], dim)`` -> ``[B, dim]``: ``[sin(t f_k)..., cos(t f_k)...]`` with
    ``f_k = 10000^(-k / half)``, ``k = 0 .. half - 1``, ``half = dim // 2``."""
    for dim in (128, 16):
        t = np.array([0, 1, 17, 500, 999])
        half = dim // 2
        angles = t[:, None] * 10000.0 ** (-np.arange(half) / half)[None]
        got = _run(embedding, ("smlib.models.timestep_embedding",), torch.tensor(t), dim)
        expect_close(got, np.concatenate([np.sin(angles), np.cos(angles)], 1), f"embedding(t, {dim})", atol=2e-4)



# ----------------------------------------------------------------------------------------------
# notebooks/04
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/05
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/06
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/07
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/08
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/09
# ----------------------------------------------------------------------------------------------
