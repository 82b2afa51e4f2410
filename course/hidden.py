"""The hidden tests of the course's exercises: the exact comparisons, kept from the students.

``course.checks`` holds the visible checks (what any correct answer must satisfy: shapes,
invariants, a limit, a tiny case worked by hand); this module holds, under the same names,
the tests that pin the answer down: every value compared with an independent route (a closed
form written out again in float64, a brute-force loop, a replay of the random draws). A
notebook's check cell runs the visible check, then this module's test between
``### BEGIN HIDDEN TESTS`` and ``### END HIDDEN TESTS``; nbgrader and ``python -m course
student`` remove that block from what students receive, and the student release does not
contain this file. The library functions an exercise re-implements are switched off here as
in the visible checks (``course.checks.unavailable``).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from course.checks import (
    _ACCELERATION, _array, _BOOTSTRAP_LIBRARY, _clip_positions, _CONTACT_CLIPS, _CONTACTS, _DDIM, _EMA,
    _EMBEDDING, _EpsModel, ExerciseError, expect, expect_close, _FID_LIBRARY, _FLOOR, _FOOT_SKATE,
    _grouped_set, _GUIDANCE, _HOLD_KNOWN, _LEAVE_OUT, _pair, _PRECONDITIONING, _PREDICTIONS, _QUAT_MUL,
    _random_classifiers, _Recorder, _RESBLOCK, _resblock_parameters, _run, _SAMPLERS, _SCHEDULES,
    _SDEDIT, _study_inputs, _tiny_denoiser, _TOTAL_LOSS, _toy_styles, _TRAIN_STEP, unavailable,
    _VARIANT, VARIANT_RUNS, _WINDOWING)
from course.checks import (
    _CHOOSE_T0, _DESIGN, DESIGN_TARGETS, _FK_LIBRARY, _ground_feet, _ground_value, _jump_pair, _quat_matrix,
    _reference_fk, _run_test, _train_step, _transfer_records)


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
        got = _run(contacts, _CONTACTS, positions.copy())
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
    switched = _QUAT_MUL
    expect_close(_run(quat_mul, switched, a, b), np.einsum("nij,nj->ni", left_matrix(a), b), "quat_mul(a, b)")
    wide, narrow = rng.normal(size=(6, 1, 4)), rng.normal(size=(1, 5, 4))
    expected = np.einsum("...ij,...j->...i", left_matrix(np.broadcast_to(wide, (6, 5, 4))), np.broadcast_to(narrow, (6, 5, 4)))
    expect_close(_run(quat_mul, switched, wide, narrow), expected, "quat_mul of [6, 1, 4] and [1, 5, 4] (broadcast)")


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
        got = _run(guided, _GUIDANCE,
                   torch.tensor(p_c), torch.tensor(p_s), torch.tensor(p_n), ws, wc)
        expect_close(got, expected, f"guided(..., style_scale={ws}, content_scale={wc})", atol=1e-10)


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
    switched = _PRECONDITIONING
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
        got = _run(embedding, _EMBEDDING, torch.tensor(t), dim)
        expect_close(got, np.concatenate([np.sin(angles), np.cos(angles)], 1), f"embedding(t, {dim})", atol=2e-4)


#: Which switch of ``LossWeights`` turns each term of Eq. 12 on (None: always on), written out again.
_TERM_SWITCHES = {"noise": None, "root": "use_root", "foot": "use_foot", "velocity": "use_physical",
                  "acceleration": "use_physical", "foot_skate": "use_physical", "adversarial": "use_discriminator"}


def check_total_loss(total_loss: Callable[..., Any]) -> None:
    """``total_loss(terms, weights)`` -> Eq. 12's scalar ``sum_i lambda_i L_i`` over the terms present in
    ``terms`` (a dict of scalar tensors) that ``weights`` (a ``LossWeights``) switches on: noise always,
    root by ``use_root``, foot by ``use_foot``, velocity, acceleration and foot_skate by ``use_physical``,
    adversarial by ``use_discriminator``. Checked on random term values and lambdas under every ablation,
    value and gradient."""
    from smlib.losses import ABLATIONS, LossWeights

    rng = np.random.default_rng(12)
    names = list(_TERM_SWITCHES)
    for ablation in ABLATIONS:
        for trial in range(12):
            lambdas = {name: float(rng.uniform(0.01, 40.0)) if rng.random() > 0.1 else 0.0 for name in names}
            weights = LossWeights.ablation(ablation, **lambdas)
            present = ["noise"] + [name for name in names[1:] if trial < 2 or rng.random() < 0.7]
            values = {name: float(rng.uniform(0.05, 5.0)) for name in present}
            terms = {name: torch.tensor(values[name], dtype=torch.float64, requires_grad=True) for name in present}
            on = {name: _TERM_SWITCHES[name] is None or bool(getattr(weights, _TERM_SWITCHES[name])) for name in present}
            expected = sum(lambdas[name] * values[name] for name in present if on[name])
            what = f"total_loss under {ablation!r} with terms {present}"
            got = _run(total_loss, _TOTAL_LOSS, terms, weights)
            expect(isinstance(got, torch.Tensor), f"{what}: expected a scalar tensor, got {type(got).__name__}")
            expect_close(got, np.float64(expected), what, atol=1e-9, rtol=1e-9)
            if got.requires_grad:
                got.backward()
            elif any(on[name] and lambdas[name] > 0 for name in present):
                raise ExerciseError(f"{what}: the total carries no gradient; keep it a tensor built from the terms")
            for name in present:
                grad = 0.0 if terms[name].grad is None else float(terms[name].grad)
                wanted = lambdas[name] if on[name] else 0.0
                expect(abs(grad - wanted) < 1e-9, f"{what}: d total / d {name} should be {wanted:.6g} "
                                                  f"({'switched on' if on[name] else 'switched off'}), got {grad:.6g}")


def _second_difference(x: np.ndarray) -> np.ndarray:
    return x[..., 2:] - 2 * x[..., 1:-1] + x[..., :-2]


def check_acceleration_loss(acceleration_loss: Callable[..., Any]) -> None:
    """``acceleration_loss(x0_hat, target)`` -> Eq. 10 against the clip: the mean over every element of the
    squared difference of the second differences over time of ``x0_hat`` and ``target`` (``[B, C, T]``);
    ``target=None`` is Eq. 10 as printed (zero target). It must carry the gradient to ``x0_hat``."""
    switched = _ACCELERATION
    rng = np.random.default_rng(10)
    for shape in ((2, 3, 10), (4, 5, 32), (1, 1, 3)):
        x, y = rng.normal(size=shape), rng.normal(size=shape)
        residual = _second_difference(x) - _second_difference(y)
        gradient = np.zeros(shape)
        for offset, coefficient in ((2, 1.0), (1, -2.0), (0, 1.0)):
            gradient[..., offset:offset + shape[-1] - 2] += coefficient * residual
        gradient *= 2 / residual.size
        probe = torch.tensor(x, requires_grad=True)
        got = _run(acceleration_loss, switched, probe, torch.tensor(y))
        expect_close(got, np.mean(residual**2), f"acceleration_loss(x0_hat {shape}, target)", atol=1e-10, rtol=1e-9)
        expect(isinstance(got, torch.Tensor) and got.requires_grad,
               "acceleration_loss must return a tensor that keeps the gradient to x0_hat")
        (grad,) = torch.autograd.grad(got, probe)
        expect_close(grad, gradient, f"the gradient of acceleration_loss(x0_hat {shape}, target) to x0_hat", atol=1e-10)
        zero = _run(acceleration_loss, switched, torch.tensor(x), None)
        expect_close(zero, np.mean(_second_difference(x) ** 2), f"acceleration_loss(x0_hat {shape}, None)", atol=1e-10)
    ramp = torch.arange(12.0, dtype=torch.float64).expand(2, 3, 12) * 0.7 + 3
    steady = _run(acceleration_loss, switched, ramp, torch.zeros_like(ramp))
    expect_close(steady, np.float64(0.0), "acceleration_loss of motion at constant velocity against a still clip",
                 atol=1e-10)


def check_foot_skate(foot_skate: Callable[..., Any]) -> None:
    """``foot_skate(feet, contacts)`` -> the mean, over the steps (frame t-1 to t) where the clip has the
    foot down at both frames, of the squared horizontal (x, z) step of that contact joint.
    ``feet [B, T, 4, 3]`` world positions, ``contacts [B, 4, T]`` 0/1; no planted step: 0."""
    switched = _FOOT_SKATE
    rng = np.random.default_rng(4)
    for B, T in ((2, 9), (3, 32), (1, 2)):
        feet = rng.normal(size=(B, T, 4, 3)) * np.array([1.0, 3.0, 0.5])  # the height moves most
        contacts = (rng.random((B, 4, T)) < 0.6).astype(np.float64)
        total, count = 0.0, 0
        for b in range(B):
            for j in range(4):
                for t in range(1, T):
                    if contacts[b, j, t] == 1 and contacts[b, j, t - 1] == 1:
                        dx = feet[b, t, j, 0] - feet[b, t - 1, j, 0]
                        dz = feet[b, t, j, 2] - feet[b, t - 1, j, 2]
                        total, count = total + dx * dx + dz * dz, count + 1
        expected = total / count if count else 0.0
        got = _run(foot_skate, switched, torch.tensor(feet), torch.tensor(contacts))
        expect_close(got, np.float64(expected), f"foot_skate(feet [{B}, {T}, 4, 3], contacts)", atol=1e-10, rtol=1e-9)
    lifted = _run(foot_skate, switched, torch.tensor(rng.normal(size=(1, 5, 4, 3))), torch.zeros(1, 4, 5, dtype=torch.float64))
    expect_close(lifted, np.float64(0.0), "foot_skate with every foot in the air (no planted step)", atol=1e-12)


def check_ema_decay(ema_decay: Callable[[int, float], float]) -> None:
    """``ema_decay(n, decay)`` -> the EMA's decay at update ``n`` (0 for the first) with the reference's
    warm-up: ``min(decay, (1 + n) / (10 + n))``."""
    for decay in (0.5, 0.99, 0.999, 0.9999):
        for n in (0, 1, 2, 9, 10, 100, 1000, 8990, 8991, 89_990, 89_991, 10**6):
            expected = min(decay, (1.0 + n) / (10.0 + n))
            got = _run(ema_decay, _EMA, n, decay)
            expect_close(got, expected, f"ema_decay(n={n}, decay={decay})", atol=1e-12, rtol=1e-12)


def check_train_steps(train_steps: Callable[..., Any]) -> None:
    """``train_steps(model, ema, batches, optimizer, diffusion, decay, generator)`` runs one training step per
    batch (a dict of ``x0 [B, C, T]``, ``style``, ``content [B]``) and returns the loss of each step.

    Each step draws ``t = torch.randint(0, num_timesteps, (B,), generator=generator)``, then
    ``noise = torch.randn(x0.shape, generator=generator)``, diffuses (Eq. 7), runs the model, takes the
    loss ``mean(w_t (x0_hat - x0)^2)`` with ``w_t = 1 / c_out^2 = 1 / (1 - alpha_bar_t)`` (EDM with
    sigma_data = 1), steps the optimiser on a fresh gradient, then updates ``ema`` (a list of tensors, one per
    parameter, in place) with the warm-up decay ``min(decay, (1 + n) / (10 + n))``, ``n`` = 0, 1, ...

    Verified by an independent route: the check records the parameters and gradients around every optimiser
    step (optimizer hooks), recomputes each step's loss and gradient from the recorded parameters and the
    replayed draws, rebuilds the EMA as the closed-form weighted average of the recorded trajectory, and
    checks that the loss on a fixed probe fell.
    """
    import copy

    model, diffusion = _tiny_denoiser(0)
    rng = torch.Generator().manual_seed(1)
    phase = torch.rand(8, 6, 1, generator=rng) * 2 * torch.pi
    x0 = 1.0 + 1.5 * torch.sin(2 * torch.pi * torch.arange(16.0) / 16 + phase)  # smooth, learnable clips
    style, content = torch.randint(0, 2, (8,), generator=rng), torch.randint(0, 2, (8,), generator=rng)
    n_steps = 24
    batches = [{"x0": x0, "style": style, "content": content} for _ in range(n_steps)]
    initial = [p.detach().clone() for p in model.parameters()]
    ema = [p.clone() for p in initial]
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    before, after, grads = [], [], []

    def pre_hook(opt: Any, args: Any, kwargs: Any) -> None:
        before.append([p.detach().clone() for p in model.parameters()])
        grads.append([None if p.grad is None else p.grad.detach().clone() for p in model.parameters()])

    def post_hook(opt: Any, args: Any, kwargs: Any) -> None:
        after.append([p.detach().clone() for p in model.parameters()])

    handles = [optimizer.register_step_pre_hook(pre_hook), optimizer.register_step_post_hook(post_hook)]
    probe = copy.deepcopy(model)
    try:
        got = _run(train_steps, _TRAIN_STEP, model, ema, batches, optimizer, diffusion, 0.9999,
                   torch.Generator().manual_seed(5))
    finally:
        for handle in handles:
            handle.remove()
    expect(len(before) == n_steps, f"{n_steps} batches should make {n_steps} optimiser steps, got {len(before)}")
    got = [float(v) for v in got] if isinstance(got, (list, tuple)) else None
    expect(got is not None and len(got) == n_steps, f"expected a list of {n_steps} losses, one per step")

    # each step again, from the recorded parameters and the replayed draws
    alpha_bar = diffusion.alphas_cumprod  # float64
    draws = torch.Generator().manual_seed(5)
    expected_losses = []
    for step, batch in enumerate(batches):
        t = torch.randint(0, diffusion.num_timesteps, (len(batch["x0"]),), generator=draws)
        noise = torch.randn(batch["x0"].shape, generator=draws)
        a = alpha_bar[t].sqrt().float()[:, None, None]
        b = (1 - alpha_bar[t]).sqrt().float()[:, None, None]
        with torch.no_grad():
            for p, value in zip(probe.parameters(), before[step]):
                p.copy_(value)
        probe.zero_grad(set_to_none=True)
        x0_hat = probe(a * batch["x0"] + b * noise, t, batch["style"], batch["content"])["x0"]
        loss = ((x0_hat - batch["x0"]).square() / b.square()).mean()
        loss.backward()
        expected_losses.append(loss.item())
        where = f"step {step}"
        expect_close(got[step], loss.item(), f"the loss returned for {where} (draw t first, then the noise)",
                     rtol=1e-4, atol=1e-6)
        for i, (p, recorded) in enumerate(zip(probe.parameters(), grads[step])):
            wanted = p.grad if p.grad is not None else torch.zeros_like(p)
            if recorded is None:
                expect(not wanted.any(), f"{where}: parameter {i} had no gradient when the optimiser stepped "
                                         "(call loss.backward() before optimizer.step())")
                continue
            expect_close(recorded, wanted, f"{where}: the gradient of parameter {i} when the optimiser stepped "
                                           "(a fresh gradient of this step's loss)", rtol=1e-3, atol=1e-6)
    # the EMA: sum_k w_k theta_k over the trajectory, w_k = (1 - d_k) prod_{j > k} d_j, plus the start
    decays = np.array([min(0.9999, (1.0 + n) / (10.0 + n)) for n in range(n_steps)])
    keep = np.array([np.prod(decays[k + 1:]) for k in range(n_steps)])
    for i, averaged in enumerate(ema):
        expected = np.prod(decays) * initial[i].double().numpy()
        for k in range(n_steps):
            expected = expected + (1 - decays[k]) * keep[k] * after[k][i].double().numpy()
        expect_close(averaged, expected, f"the EMA of parameter {i} after {n_steps} updates", rtol=1e-4, atol=1e-6)
    # the loss on a fixed probe (8 noise levels, one noise draw), before and after training
    t = torch.linspace(0, diffusion.num_timesteps - 1, len(x0)).long()
    a, b = (v.float()[:, None, None] for v in (alpha_bar[t].sqrt(), (1 - alpha_bar[t]).sqrt()))
    x_t = a * x0 + b * torch.randn(x0.shape, generator=torch.Generator().manual_seed(11))
    probe_losses = []
    for parameters in (initial, after[-1]):
        with torch.no_grad():
            for p, value in zip(probe.parameters(), parameters):
                p.copy_(value)
            probe_losses.append(float(((probe(x_t, t, style, content)["x0"] - x0) / b).square().mean()))
    expect(probe_losses[1] < 0.9 * probe_losses[0], f"the loss on a fixed probe batch should fall with training: "
                                                    f"{probe_losses[0]:.4f} before, {probe_losses[1]:.4f} after")


def _ddim_step_float64(x_t: np.ndarray, x0_hat: np.ndarray, alpha_bar: np.ndarray, t: int, t_next: int | None) -> np.ndarray:
    """One deterministic DDIM step, written out again in float64."""
    if t_next is None:
        return x0_hat
    eps_hat = (x_t - np.sqrt(alpha_bar[t]) * x0_hat) / np.sqrt(1 - alpha_bar[t])
    return np.sqrt(alpha_bar[t_next]) * x0_hat + np.sqrt(1 - alpha_bar[t_next]) * eps_hat


def check_ddim_step(ddim_step: Callable[..., Any]) -> None:
    """``ddim_step(x_t, t, t_next, x0_hat, alpha_bar)`` -> the deterministic DDIM step (eta = 0) from level
    ``t`` to ``t_next``: ``sqrt(alpha_bar_s) x0_hat + sqrt(1 - alpha_bar_s) eps_hat`` with
    ``eps_hat = (x_t - sqrt(alpha_bar_t) x0_hat) / sqrt(1 - alpha_bar_t)``; ``t_next=None`` is the clean end."""
    alpha_bar = np.cumprod(1 - np.linspace(1e-4, 0.02, 1000))
    rng = np.random.default_rng(6)
    for t, t_next in ((999, 979), (500, 480), (40, 20), (20, 0), (40, None)):
        x_t, x0_hat = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
        got = _run(ddim_step, _DDIM, torch.tensor(x_t), t, t_next, torch.tensor(x0_hat), torch.tensor(alpha_bar))
        expect_close(got, _ddim_step_float64(x_t, x0_hat, alpha_bar, t, t_next),
                     f"ddim_step(x_t, t={t}, t_next={t_next}, x0_hat, alpha_bar)", atol=1e-9, rtol=1e-7)


def check_sdedit(sdedit: Callable[..., Any]) -> None:
    """``sdedit(model, x0, t0, sampling_steps, alpha_bar, noise, **cond)`` -> SDEdit with deterministic DDIM:
    ``start = round(t0 * (T - 1))``, ``x = sqrt(alpha_bar_start) x0 + sqrt(1 - alpha_bar_start) noise``, then DDIM
    on the ``max(1, round(sampling_steps * (start + 1) / T))`` timesteps evenly spaced from ``start`` down to 0
    (rounded), the model predicting eps; the last step returns the clean estimate. Checked on a 2-D toy with
    the exact denoiser, against the same computation in float64."""
    model, diffusion = _toy_styles()
    alpha_bar = diffusion.alphas_cumprod.numpy()
    T = len(alpha_bar)
    rng = np.random.default_rng(8)
    for t0, steps in ((0.3, 50), (0.62, 20), (1.0, 10), (0.05, 50)):
        x0 = np.array([-2.0, 0.0]) + rng.normal(size=(6, 2)) * np.array([0.4, 1.0])
        noise = rng.normal(size=(6, 2))
        style = torch.ones(6, dtype=torch.long)
        start = int(round(t0 * (T - 1)))
        n = max(1, int(round(steps * (start + 1) / T)))
        grid = [int(v) for v in np.round(np.linspace(start, 0, min(n, start + 1)))]
        x = np.sqrt(alpha_bar[start]) * x0 + np.sqrt(1 - alpha_bar[start]) * noise
        for i, t in enumerate(grid):
            eps = model(torch.tensor(x), torch.full((len(x),), t), style=style).numpy()
            x0_hat = (x - np.sqrt(1 - alpha_bar[t]) * eps) / np.sqrt(alpha_bar[t])
            x = _ddim_step_float64(x, x0_hat, alpha_bar, t, grid[i + 1] if i + 1 < len(grid) else None)
        got = _run(sdedit, _SDEDIT, model, torch.tensor(x0), t0, steps, torch.tensor(alpha_bar), torch.tensor(noise),
                   style=style)
        expect_close(got, x, f"sdedit(model, x0, t0={t0}, sampling_steps={steps}, ...) ({len(grid)} DDIM steps "
                             f"from t = {start})", atol=1e-6, rtol=1e-6)


def check_hold_known(hold_known: Callable[..., Any]) -> None:
    """``hold_known(x, known, mask, alpha_bar_s, noise)`` -> ``x`` with its known part (``mask`` 1,
    broadcasting) replaced by ``known`` noised to level s with Eq. 7 and the given ``noise``;
    ``alpha_bar_s=None`` means the clean end (``known`` itself)."""
    switched = _HOLD_KNOWN
    rng = np.random.default_rng(9)
    cases = (((7, 2), np.array([[1.0, 0.0]])), ((3, 5, 8), (np.arange(8) < 3).astype(float)[None, None]),
             ((2, 4, 6), rng.integers(0, 2, size=(2, 4, 6)).astype(float)))
    for shape, mask in cases:
        for alpha_bar_s in (0.9, 0.2, 0.003, None):
            x, known, noise = rng.normal(size=shape), rng.normal(size=shape), rng.normal(size=shape)
            level = known if alpha_bar_s is None else np.sqrt(alpha_bar_s) * known + np.sqrt(1 - alpha_bar_s) * noise
            expected = mask * level + (1 - mask) * x
            got = _run(hold_known, switched, torch.tensor(x), torch.tensor(known), torch.tensor(mask), alpha_bar_s,
                       torch.tensor(noise))
            expect_close(got, expected, f"hold_known(x {shape}, known, mask {np.shape(mask)}, alpha_bar_s={alpha_bar_s})",
                         atol=1e-10, rtol=1e-9)


def _fid_by_eigen(a: np.ndarray, b: np.ndarray) -> float:
    """FID of two feature sets by symmetric eigendecompositions, written out again in float64:
    ``tr sqrt(S_a S_b) = tr sqrt(S_a^(1/2) S_b S_a^(1/2))`` (the two matrices are similar)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    s_a, s_b = np.atleast_2d(np.cov(a, rowvar=False, ddof=1)), np.atleast_2d(np.cov(b, rowvar=False, ddof=1))
    w, v = np.linalg.eigh(s_a)
    root = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
    middle = root @ s_b @ root
    trace_root = np.sqrt(np.clip(np.linalg.eigvalsh((middle + middle.T) / 2), 0.0, None)).sum()
    return float(((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(s_a) + np.trace(s_b) - 2.0 * trace_root)


def _exact_moments(rng: np.random.Generator, n: int, mean: np.ndarray, cov_root: np.ndarray) -> np.ndarray:
    """``n`` samples whose sample mean is ``mean`` and whose sample covariance (ddof=1) is exactly
    ``cov_root @ cov_root.T``: standard normals, centred and whitened, then mapped."""
    z = rng.normal(size=(n, len(mean)))
    z -= z.mean(0)
    z = z @ np.linalg.inv(np.linalg.cholesky(np.atleast_2d(np.cov(z, rowvar=False)))).T
    return z @ cov_root.T + mean


def check_fid(fid: Callable[[np.ndarray, np.ndarray], float]) -> None:
    """``fid(a, b)`` for features ``a [N_a, D]``, ``b [N_b, D]``: Eq. 13 with the sample means and the
    sample covariances (ddof=1), ``|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^(1/2))``."""
    rng = np.random.default_rng(13)
    mu1, mu2 = np.array([0.0, 1.0, 2.0, -1.0]), np.array([1.0, 1.0, -1.0, 0.5])
    sd1, sd2 = np.array([1.0, 2.0, 0.5, 1.5]), np.array([3.0, 1.0, 1.0, 0.2])
    closed = float(((mu1 - mu2) ** 2).sum() + ((sd1 - sd2) ** 2).sum())  # commuting covariances
    rotation, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    cases = [
        ("1-D: (m1 - m2)^2 + (s1 - s2)^2", _exact_moments(rng, 40, np.array([1.0]), np.array([[2.0]])),
         _exact_moments(rng, 60, np.array([-2.0]), np.array([[3.0]])), 10.0),
        ("diagonal covariances", _exact_moments(rng, 50, mu1, np.diag(sd1)), _exact_moments(rng, 70, mu2, np.diag(sd2)),
         closed),
        ("both Gaussians rotated alike", _exact_moments(rng, 50, rotation @ mu1, rotation @ np.diag(sd1)),
         _exact_moments(rng, 35, rotation @ mu2, rotation @ np.diag(sd2)), closed),
    ]
    general_a, general_b = rng.normal(size=(80, 7)) @ rng.normal(size=(7, 7)), rng.normal(0.3, 1.0, size=(45, 7))
    cases.append(("general covariances (they do not commute)", general_a, general_b, _fid_by_eigen(general_a, general_b)))
    cases.append(("a set against itself", general_a, general_a, 0.0))
    for what, a, b, expected in cases:
        got = _run(fid, _FID_LIBRARY, a.copy(), b.copy())
        expect_close(np.asarray(got).reshape(()), expected, f"fid(a, b), {what}", atol=1e-6, rtol=1e-6)


def _is_whole(ids: np.ndarray, id_to_row: dict[int, int], groups: np.ndarray, what: str,
              replicate: int) -> dict[Any, int]:
    """How often each clip was drawn in one replicate, from the row ids it used; ExerciseError
    unless every drawn clip came with all its rows, equally often."""
    counts = np.zeros(len(groups), np.int64)
    for i in ids:
        if int(i) not in id_to_row:
            raise ExerciseError(f"replicate {replicate}: {what} holds a row that is not one of its rows "
                                "(the sets must not be mixed up)")
        counts[id_to_row[int(i)]] += 1
    drawn = {}
    for clip in np.unique(groups):
        k = np.unique(counts[groups == clip])
        if len(k) != 1:
            raise ExerciseError(
                f"replicate {replicate}: the rows of clip {clip} in {what} appear {sorted(k.tolist())} times: a "
                "replicate must take whole clips (draw clip ids, then every row of each drawn clip), not single rows")
        drawn[clip] = int(k[0])
    return drawn


def _replicate_draws(calls: list[tuple[np.ndarray, np.ndarray]], sets: tuple[tuple[dict, np.ndarray, str], ...],
                     n_clips: int) -> list[dict[Any, int]]:
    """Check every replicate (its row ids per set) and return how often it drew each clip."""
    draws = []
    for r, ids in enumerate(calls):
        per_set = [_is_whole(i, id_to_row, groups, what, r) for i, (id_to_row, groups, what) in zip(ids, sets)]
        for other, (_, _, what) in zip(per_set[1:], sets[1:]):
            if other != per_set[0]:
                raise ExerciseError(
                    f"replicate {r}: {sets[0][2]} and {what} drew different clips: draw the clip ids ONCE per "
                    "replicate and take the rows of those clips from both sets (the sets are paired by clip)")
        total = sum(per_set[0].values())
        if total != n_clips:
            raise ExerciseError(f"replicate {r} drew {total} clips; draw as many clips as there are ({n_clips}), "
                                "with replacement")
        draws.append(per_set[0])
    if not any(max(d.values()) > 1 for d in draws):
        raise ExerciseError("no replicate drew a clip twice: draw the clips WITH replacement")
    mean_draws = np.mean([[d[c] for c in sorted(draws[0])] for d in draws], axis=0)
    if len(draws) >= 100 and (mean_draws.min() < 0.6 or mean_draws.max() > 1.4):
        raise ExerciseError(f"clips are drawn unevenly (mean draws per replicate from {mean_draws.min():.2f} to "
                            f"{mean_draws.max():.2f}; expected about 1 each): draw every clip with equal chance")
    if len({tuple(sorted(d.items())) for d in draws}) < len(draws) // 2:
        raise ExerciseError("most replicates drew the same clips: draw new clip ids for every replicate")
    return draws


def _percentile_interval(replicates: np.ndarray, centre: float, how: str) -> tuple[float, float]:
    shifted = replicates - ((replicates.mean() if how == "mean" else np.median(replicates)) - centre)
    low, high = np.percentile(shifted, [2.5, 97.5])
    return float(low), float(high)


def check_clip_bootstrap(bootstrap: Callable[..., Any]) -> None:
    """``bootstrap(metric, a, b, groups_a, groups_b, n_boot, seed)`` -> ``(low, high)``: the point value
    ``metric(a, b)`` and ``n_boot`` replicates, each drawing (once, for both sets) as many clip ids as
    there are clips, with replacement, and taking every row of each drawn clip from both sets; the
    replicates shifted to have the point value as their mean; their 2.5th and 97.5th percentiles."""
    rng = np.random.default_rng(7)
    clips = np.array([3, 5, 8, 11, 14, 20, 21, 22, 30, 31, 37, 40, 41, 44, 50, 52])  # 16 clip ids, not 0..15
    a, groups_a = _grouped_set(rng, clips, (2, 6), 0)
    b, groups_b = _grouped_set(rng, clips, (1, 5), 10_000)
    sets = tuple(({int(i): row for row, i in enumerate(x[:, 0])}, g, what)
                 for x, g, what in ((a, groups_a, "the first set"), (b, groups_b, "the second set")))
    intervals = []
    for seed, n_boot in ((3, 200), (3, 200), (4, 200)):
        metric = _Recorder()
        got = _pair(_run(bootstrap, _BOOTSTRAP_LIBRARY, metric, a.copy(), b.copy(), groups_a.copy(), groups_b.copy(),
                         n_boot, seed), "the bootstrap")
        expect(len(metric.calls) == n_boot + 1, f"the metric was called {len(metric.calls)} times; expected "
                                                f"n_boot + 1 = {n_boot + 1} (the point value and every replicate)")
        full = [i for i, (x, y, _) in enumerate(metric.calls)
                if sorted(x.tolist()) == sorted(a[:, 0].astype(int).tolist())
                and sorted(y.tolist()) == sorted(b[:, 0].astype(int).tolist())]
        expect(bool(full), "no call of the metric saw both whole sets: compute the point value metric(a, b) too")
        point = metric.calls[full[0]][2]
        replicates = [c for i, c in enumerate(metric.calls) if i != full[0]]
        _replicate_draws([(x, y) for x, y, _ in replicates], sets, len(clips))
        low, high = _percentile_interval(np.array([v for _, _, v in replicates]), point, "mean")
        expect_close(got, [low, high], "the interval (2.5th and 97.5th percentiles of the replicates, shifted so "
                                       "that their mean is the point value)", atol=1e-9, rtol=1e-9)
        intervals.append(got)
    expect(np.array_equal(intervals[0], intervals[1]), "the same seed must give the same interval")
    expect(not np.array_equal(intervals[0], intervals[2]), "another seed should give other replicates")


def check_matched_floor(floor: Callable[..., Any]) -> None:
    """``floor(train, train_styles, train_contents, reference, ref_styles, ref_contents, metric, repeats,
    seed)`` -> ``(mean, std)`` over ``repeats`` values of ``metric(picked training rows, reference)``,
    where each repeat picks, for every (style, content) pair of the reference, as many training rows
    of that pair as the reference has (without replacement; with replacement when the pair has fewer),
    falling back to training rows of the same content for a pair training never saw; std with ddof=0."""
    rng = np.random.default_rng(11)
    # (style, content): training rows, reference rows. Pair (0, 2) is never trained on: its content
    # has training rows of styles 1 and 2 only, which the reference does not ask for.
    layout = {(0, 0): (5, 3), (1, 0): (4, 3), (2, 0): (6, 2), (0, 1): (4, 2), (1, 1): (2, 4), (2, 1): (5, 0),
              (1, 2): (3, 0), (2, 2): (3, 0), (0, 2): (0, 3)}
    labels = {"train": [], "ref": []}
    for pair, (n_train, n_ref) in layout.items():
        labels["train"] += [pair] * n_train
        labels["ref"] += [pair] * n_ref
    order = {k: rng.permutation(len(v)) for k, v in labels.items()}
    train_labels = np.array(labels["train"])[order["train"]]
    ref_labels = np.array(labels["ref"])[order["ref"]]
    train = np.column_stack([np.arange(len(train_labels)), rng.normal(size=(len(train_labels), 3))])
    reference = np.column_stack([10_000 + np.arange(len(ref_labels)), rng.normal(size=(len(ref_labels), 3))])
    library = _FLOOR
    repeats = 6
    metric = _Recorder()
    got = _pair(_run(floor, library, train.copy(), train_labels[:, 0].copy(), train_labels[:, 1].copy(),
                     reference.copy(), ref_labels[:, 0].copy(), ref_labels[:, 1].copy(), metric, repeats, 5),
                "the matched floor")
    expect(len(metric.calls) == repeats, f"the metric was called {len(metric.calls)} times; expected once per "
                                         f"repeat ({repeats})")
    picks = []
    for r, (x, y, _) in enumerate(metric.calls):
        expect(sorted(y.tolist()) == sorted(reference[:, 0].astype(int).tolist()),
               f"repeat {r}: the second argument of the metric must be the whole reference set, each row once")
        expect(len(x) == len(reference), f"repeat {r}: {len(x)} training rows picked; expected one per reference row "
                                         f"({len(reference)})")
        expect(bool(np.all((x >= 0) & (x < len(train)))), f"repeat {r}: the picked rows must be training rows")
        picked = train_labels[x]
        for pair, (n_train, n_ref) in layout.items():
            if n_train == 0 or n_ref == 0:  # the unseen pair is checked by content below
                continue
            mine = x[(picked[:, 0] == pair[0]) & (picked[:, 1] == pair[1])]
            expect(len(mine) == n_ref, f"repeat {r}: {len(mine)} training rows of (style, content) {pair} picked; the "
                                       f"reference has {n_ref} rows of that pair")
            if n_train >= n_ref:
                expect(len(set(mine.tolist())) == len(mine),
                       f"repeat {r}: a training row of {pair} was picked twice although the pair has {n_train} rows "
                       f"for the {n_ref} wanted: draw without replacement while the pool is large enough")
        for content in range(3):
            wanted = int((ref_labels[:, 1] == content).sum())
            expect(int((picked[:, 1] == content).sum()) == wanted,
                   f"repeat {r}: {int((picked[:, 1] == content).sum())} picked rows of content {content}, expected "
                   f"{wanted}: a pair with no training rows falls back to training rows of the SAME CONTENT")
        picks.append(tuple(sorted(x.tolist())))
    expect(len(set(picks)) > 1, "every repeat picked the same training rows: draw anew in each repeat")
    values = np.array([v for _, _, v in metric.calls])
    expect_close(got, [values.mean(), values.std()], "(mean, std) of the repeats' values (std with ddof=0)",
                 atol=1e-9, rtol=1e-9)


def _flatten(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in values.items():
        flat |= _flatten(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value}
    return flat


#: Settings that say how a run is driven, not what it learns (``recipe.RESUMABLE_KEYS`` less max_steps).
_DRIVING_KEYS = {"checkpoint_every", "log_every", "device", "compile"}


def check_new_variant(make_variant: Callable[..., dict]) -> None:
    """``make_variant(data, classifiers, out_dir, budget, steps)`` -> the metrics of a NEW variant, the
    full model without the foot-skate term: ``ablation.variant_config("full", budget, max_steps=steps)``
    with ``losses.foot_skate = 0``, trained into ``out_dir`` and scored by ``evaluate_model`` with the
    given (shared) classifiers, ``budget.n_samples`` windows, ``budget.sampling_steps`` DDIM steps,
    seed 0, features dumped to ``out_dir / "features.npz"``."""
    import json
    import tempfile
    from pathlib import Path

    from smlib import ablation
    from smlib.layout import n_diffused
    from smlib.runs import load_checkpoint, read_history

    data, classifiers = _study_inputs()
    budget, steps = ablation.BUDGETS["quick"], 3
    if make_variant in VARIANT_RUNS:  # the visible check's run of this answer
        out_dir, metrics = VARIANT_RUNS.pop(make_variant)
    else:
        out_dir = Path(tempfile.mkdtemp(prefix="smlib-variant-")) / "no_foot_skate"
        metrics = _run(make_variant, _VARIANT, data, classifiers, out_dir, budget, steps)
    expect(isinstance(metrics, dict), f"return the metrics dict of evaluate_model, got {type(metrics).__name__}")
    expect((out_dir / "config.json").is_file(), "no config.json in out_dir: train the variant into out_dir")
    saved = _flatten(json.loads((out_dir / "config.json").read_text()))
    full = ablation.variant_config("full", budget, seed=0, max_steps=steps,
                                   n_channels=n_diffused(len(data.normalizer.active), True))
    expected = _flatten(full.to_dict())
    differ = sorted(k for k in set(saved) | set(expected)
                    if k.split(".")[-1] not in _DRIVING_KEYS and saved.get(k) != expected.get(k))
    detail = ", ".join(f"{k}: {saved.get(k)!r} (full model {expected.get(k)!r})" for k in differ)
    expect(differ == ["losses.foot_skate"] and saved["losses.foot_skate"] == 0,
           f"the run's config should differ from the full model's only in losses.foot_skate (0); it differs in "
           f"{detail or 'nothing'}")
    step = int(load_checkpoint(out_dir / "checkpoint.pt")["step"])
    history = read_history(out_dir)
    expect(step == steps and len(history.get("step", ())) and int(history["step"][-1]) == steps,
           f"the run should have trained the requested {steps} steps; its checkpoint is at step {step}")
    expect("foot_skate" not in history, "the history logs a foot_skate term: the variant must not compute it")
    kept = {"noise", "root", "foot", "velocity", "acceleration", "adversarial"}
    expect(kept <= set(history), f"the variant should keep every other term; its history lacks "
                                 f"{sorted(kept - set(history))}")
    reference = data.heldout.unpadded()
    for key, value in (("reference", "heldout, unpadded windows"), ("n_reference", len(reference)),
                       ("checkpoint_step", steps), ("n_generated", budget.n_samples),
                       ("sampling_steps", budget.sampling_steps)):
        expect(metrics.get(key) == value, f"metrics[{key!r}] is {metrics.get(key)!r}; expected {value!r} (the study's "
                                          "protocol: the unpadded held-out windows, the budget's count and sampler)")
    expect((out_dir / "features.npz").is_file(), "dump the features to out_dir / 'features.npz' (features_path=)")
    with np.load(out_dir / "features.npz") as dump:
        real, generated = dump["real"], dump["generated"]
    expect_close(real, classifiers.features(reference.windows)[0],
                 "the dumped real features (the shared content classifier on the unpadded held-out windows)",
                 atol=1e-5, rtol=1e-5)
    expect_close(metrics["fid"], _fid_by_eigen(generated, real), "metrics['fid'] recomputed from the dumped features",
                 atol=1e-6, rtol=1e-4)


def check_ratio_interval(ratio_interval: Callable[..., Any]) -> None:
    """``ratio_interval(generated, reference, real, groups, real_groups, metric, n_boot, seed)`` ->
    ``(ratio, low, high)``: ``metric(generated, real) / metric(reference, real)`` and a paired
    whole-clip bootstrap: each replicate draws the clip ids once (as many as there are clips, with
    replacement), takes the same rows of ``generated`` and ``reference`` (they are paired row by row)
    and the real rows of the drawn clips, and records ``log metric(gen*, real*) - log metric(ref*, real*)``;
    the log-ratios are shifted so that their median is the log of the point ratio, and the interval is
    ``exp`` of their 2.5th and 97.5th percentiles."""
    rng = np.random.default_rng(21)
    clips = np.array([2, 4, 6, 9, 12, 15, 16, 19, 23, 24, 28, 33, 35, 38, 43, 47])
    generated, groups = _grouped_set(rng, clips, (1, 4), 0)
    reference = generated.copy()
    reference[:, 0] += 10_000
    reference[:, 1:] = 0.7 * generated[:, 1:] + 0.5 * rng.normal(size=generated[:, 1:].shape)
    real, real_groups = _grouped_set(rng, clips, (2, 6), 20_000)
    n = len(generated)
    sets = (({i: i for i in range(n)}, groups, "the generated (and reference) rows"),
            ({20_000 + i: i for i in range(len(real))}, real_groups, "the real rows"))
    results = []
    for seed in (1, 1, 2):
        n_boot = 200
        metric = _Recorder()
        got = _pair(_run(ratio_interval, _BOOTSTRAP_LIBRARY, generated.copy(), reference.copy(), real.copy(),
                         groups.copy(), real_groups.copy(), metric, n_boot, seed), "the ratio interval", 3)
        expect(len(metric.calls) == 2 * (n_boot + 1), f"the metric was called {len(metric.calls)} times; expected "
                                                      f"2 (n_boot + 1) = {2 * (n_boot + 1)}: two FIDs per replicate")
        calls = {"generated": [], "reference": []}
        for x, y, value in metric.calls:
            expect(bool(np.all(y >= 20_000)), "the second argument of every metric call must be (resampled) real rows")
            kind = "generated" if np.all(x < 10_000) else "reference" if np.all((x >= 10_000) & (x < 20_000)) else None
            expect(kind is not None, "the first argument of a metric call mixes generated and reference rows")
            positions = x if kind == "generated" else x - 10_000
            calls[kind].append((tuple(sorted(positions.tolist())), tuple(sorted(y.tolist())), value, positions, y))
        full = (tuple(range(n)), tuple(sorted(real[:, 0].astype(int).tolist())))
        points = {}
        for kind in calls:
            match = [i for i, c in enumerate(calls[kind]) if c[:2] == full]
            expect(bool(match), f"no call scored the whole {kind} set against the whole real set (the point ratio)")
            points[kind] = calls[kind].pop(match[0])[2]
        partners: dict[tuple, list] = {}
        for c in calls["reference"]:
            partners.setdefault(c[:2], []).append(c)
        logs, draws = [], []
        for key, value, positions, y in ((c[:2], c[2], c[3], c[4]) for c in calls["generated"]):
            expect(bool(partners.get(key)), "a replicate scored the generated rows without scoring the SAME rows of "
                                            "the reference model against the SAME real rows: resample pairs of rows "
                                            "(one draw for both models) and one real set per replicate")
            logs.append(np.log(value) - np.log(partners[key].pop()[2]))
            draws.append((positions, y))
        _replicate_draws(draws, sets, len(clips))
        point = points["generated"] / points["reference"]
        low, high = _percentile_interval(np.array(logs), float(np.log(point)), "median")
        expect_close(got, [point, np.exp(low), np.exp(high)],
                     "(ratio, low, high): the point ratio and exp of the 2.5th and 97.5th percentiles of the "
                     "log-ratios shifted to have the log point ratio as their median", atol=1e-9, rtol=1e-9)
        results.append(got)
    expect(np.array_equal(results[0], results[1]), "the same seed must give the same interval")
    expect(not np.array_equal(results[0], results[2]), "another seed should give other replicates")


def check_clip_predictions(predict: Callable[..., Any]) -> None:
    """``predict(classifiers, clips)`` -> ``(content [N], style [N])`` for whole clips ``[T_i, 132]``: each
    clip cut into windows (``windows.make_windows``), each classifier run in eval mode on the windows'
    input (``classifiers.classifier_input``), its softmax probabilities averaged over the clip's
    windows, and the most probable class taken."""
    from smlib.classifiers import classifier_input
    from smlib.windows import make_windows

    data, _ = _study_inputs()
    clips = [data.clips[i] for i in np.flatnonzero(data.clip_split == "heldout")]
    train = [data.clips[i] for i in np.flatnonzero(data.clip_split == "train")]
    clips += [np.concatenate([c, train[(i * 7 + 3) % len(train)][: 24 + 8 * (i % 5)]])  # two motions in one clip
              for i, c in enumerate(train)]
    clips.append(data.clips[0][:20])  # a clip of one window
    classifiers = _random_classifiers(data)
    got = _run(predict, _PREDICTIONS, classifiers, [c.copy() for c in clips])
    expect(isinstance(got, (tuple, list)) and len(got) == 2, "return (content labels, style labels)")
    counts = [len(make_windows(c)) for c in clips]
    x = classifier_input(classifiers.normalizer, np.concatenate([make_windows(c) for c in clips]))
    bounds = np.cumsum([0] + counts)
    for net, labels, what in ((classifiers.content, got[0], "content"), (classifiers.style, got[1], "style")):
        with torch.no_grad():
            p = torch.softmax(net.eval()(x).double(), -1).numpy()
        expected = np.array([p[a:b].mean(0).argmax() for a, b in zip(bounds[:-1], bounds[1:])])
        labels = _array(labels, f"{what} labels").reshape(-1)
        expect(labels.shape == expected.shape, f"{what}: expected one label per clip ({len(clips)}), got {labels.shape}")
        wrong = np.flatnonzero(labels != expected)
        expect(not len(wrong), f"{what} labels of {len(wrong)} of {len(clips)} clips differ from the class with the highest "
                               f"mean probability over the clip's windows (first: clip {wrong[:1].tolist()}, expected "
                               f"{expected[wrong[:1]].tolist()}, got {labels[wrong[:1]].tolist()})")


def check_leave_style_out(leave_out: Callable[..., Any]) -> None:
    """``leave_out(data, style)`` -> a new ``PreparedData`` in which no training or validation window
    has ``style``: every clip of that style is held out (``clip_split``), the held-out windows are
    those of every held-out clip in clip order (``windows.window_clips``), the normaliser is fitted
    again on the remaining training windows, ``split_rule`` names the style left out, and ``data``
    itself is left as it was; an unknown style raises ValueError."""
    from smlib.data import load_dataset
    from smlib.windows import continuous_quaternion_signs, make_windows, padded_windows
    from smlib.xia import STYLES

    library = _LEAVE_OUT
    for validation, style in ((False, "old"), (True, "proud")):
        data = load_dataset(progress=False, validation=validation)
        before = (data.clip_split.copy(), data.train.windows.copy(), data.heldout.clips.copy(),
                  data.normalizer.mean.copy(), data.split_rule)
        got = _run(leave_out, library, data, style)
        after = (data.clip_split, data.train.windows, data.heldout.clips, data.normalizer.mean, data.split_rule)
        expect(all(np.array_equal(b, a) for b, a in zip(before, after)),
               "the data given was changed: build a new PreparedData (dataclasses.replace) and leave `data` alone")
        label = STYLES.index(style)
        split = np.where(data.clip_styles == label, "heldout", data.clip_split)
        expect(np.array_equal(np.asarray(got.clip_split), split),
               f"clip_split: every {style} clip should be 'heldout', every other clip where it was")
        for name in ("train", "validation"):
            mine, theirs = getattr(got, name), getattr(data, name)
            keep = theirs.styles != label
            expect(len(mine) == int(keep.sum()), f"{name}: {len(mine)} windows; expected the {int(keep.sum())} "
                                                 f"{name} windows of the other styles")
            expect(np.array_equal(mine.windows, theirs.windows[keep]) and np.array_equal(mine.clips, theirs.clips[keep])
                   and np.array_equal(mine.padded, theirs.padded[keep]),
                   f"{name}: expected the {name} windows of the other styles, unchanged and in their order")
        held = np.flatnonzero(split == "heldout")
        windows = np.concatenate([make_windows(data.clips[i]) for i in held])
        if data.quaternion_signs == "continuous":
            windows = continuous_quaternion_signs(windows)
        owner = np.repeat(held, [len(make_windows(data.clips[i])) for i in held])
        heldout = got.heldout
        expect(np.array_equal(heldout.clips, owner), f"heldout: expected the windows of clips {held.tolist()} in clip "
                                                     f"order, got windows of clips {np.unique(heldout.clips).tolist()}")
        expect_close(heldout.windows, windows, "heldout windows (as windows.window_clips cuts them)", atol=1e-9)
        expect(np.array_equal(heldout.styles, data.clip_styles[owner])
               and np.array_equal(heldout.contents, data.clip_contents[owner])
               and np.array_equal(heldout.padded, np.concatenate([padded_windows(len(data.clips[i])) for i in held])),
               "heldout: each window's style, content and padded flag should be its clip's")
        frames = got.train.windows[..., :128].reshape(-1, 128)
        expect_close(got.normalizer.mean, frames.mean(axis=0), "the normaliser's mean (fitted on the new training "
                                                               "windows only)", atol=1e-9)
        expect_close(got.normalizer.std, np.maximum(frames.std(axis=0), data.normalizer.std_floor),
                     "the normaliser's std (fitted on the new training windows, same std floor)", atol=1e-9)
        expect(np.array_equal(got.normalizer.constant, frames.max(axis=0) == frames.min(axis=0)),
               "the normaliser's constant channels (fitted on the new training windows)")
        expect(style in got.split_rule and got.split_rule != data.split_rule,
               f"split_rule is {got.split_rule!r}: name the style left out (runs record the split)")
        expect(got.data_hash == data.data_hash, "keep data_hash: the input files are the same")
    try:
        _run(leave_out, library, data, "sleepy")
    except ValueError:
        return
    raise ExerciseError("leave_out(data, 'sleepy') should raise ValueError for an unknown style")


# ----------------------------------------------------------------------------------------------
# Exercises that ask for a derivation, a test, a design or a prediction (one per notebook)
# ----------------------------------------------------------------------------------------------


def _fk_variant(bug: str | None) -> Callable[..., np.ndarray]:
    """Forward kinematics ``fk(rotations [F, J, 4], root [F, 3], offsets [J, 3], parents) -> [F, J, 3]``,
    one joint at a time; ``bug`` plants one of the mistakes a test must catch (None: the right one)."""
    def fk(rotations: Any, root: Any, offsets: Any, parents: Any) -> np.ndarray:
        rotations, root, offsets = (np.asarray(v, np.float64) for v in (rotations, root, offsets))
        if bug == "conjugate":
            rotations = rotations * np.array([1.0, -1.0, -1.0, -1.0])
        local = _quat_matrix(rotations)
        frames, joints = rotations.shape[:2]
        glob, pos = np.zeros((frames, joints, 3, 3)), np.zeros((frames, joints, 3))
        for j, p in enumerate(parents):
            if p < 0:
                glob[:, j], pos[:, j] = local[:, j], (0.0 if bug == "no_root" else root)
                continue
            glob[:, j] = local[:, j] @ glob[:, p] if bug == "order" else glob[:, p] @ local[:, j]
            turn = {"own_rotation": glob[:, j], "local_only": local[:, p]}.get(bug, glob[:, p])
            pos[:, j] = pos[:, p] + np.einsum("fij,j->fi", turn, offsets[j])
        return pos

    fk.__name__ = f"fk_{bug}"
    return fk


#: The mistakes check_fk_test plants, and what each does.
FK_BUGS = {"own_rotation": "each bone turned by its own joint's global rotation instead of its parent's",
           "order": "global rotations composed as R_local G_parent instead of G_parent R_local",
           "no_root": "the root translation dropped",
           "conjugate": "every rotation applied the other way round (q* instead of q)",
           "local_only": "each bone turned by its parent's LOCAL rotation only (no chain)"}


def check_fk_test(test: Callable[[Callable[..., Any]], None]) -> None:
    """``test(fk)`` passes on a right forward kinematics and fails on each of five planted bugs (``FK_BUGS``)."""
    failure = _run_test(test, _reference_fk, _FK_LIBRARY)
    expect(failure is None, f"your test fails on a CORRECT forward kinematics: {failure}")
    missed = [f"{bug} ({what})" for bug, what in FK_BUGS.items() if _run_test(test, _fk_variant(bug), _FK_LIBRARY) is None]
    expect(not missed, f"your test passes {len(missed)} of {len(FK_BUGS)} buggy versions: {'; '.join(missed)}")


def _jump_moments(betas: np.ndarray, s: int, t: int) -> tuple[float, float]:
    """Scale and std of x_t given x_s, by composing the one-step kernels one at a time (s < t, or s = -1: x_0)."""
    scale, var = 1.0, 0.0
    for k in range(s + 1, t + 1):
        scale, var = scale * np.sqrt(1 - betas[k]), (1 - betas[k]) * var + betas[k]
    return scale, float(np.sqrt(var))


def check_jump(jump: Callable[[Any, int, int], tuple[Any, Any]]) -> None:
    """``jump(betas, s, t)`` -> ``(scale, std)`` of ``q(x_t | x_s)``, checked against the kernels of every step
    between ``s`` and ``t`` composed one by one, on three schedules."""
    u = np.arange(101) / 100
    f = np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2
    schedules = {"linear, 1000 steps": np.linspace(1e-4, 0.02, 1000), "cosine, 100 steps": np.minimum(1 - f[1:] / f[:-1], 0.999),
                 "random, 60 steps": np.random.default_rng(8).uniform(1e-3, 0.2, 60)}
    for name, betas in schedules.items():
        T = len(betas)
        for s, t in ((-1, 0), (-1, T - 1), (0, 1), (0, T // 2), (T // 3, T // 3 + 1), (T // 4, T - 1), (T - 2, T - 1)):
            scale, std = _jump_moments(betas, s, t)
            got = _jump_pair(jump, betas, s, t)
            expect_close(np.array(got[0]), scale, f"the scale of q(x_{t} | x_{s}), {name}", atol=1e-10, rtol=1e-8)
            expect_close(np.array(got[1]), std, f"the std of q(x_{t} | x_{s}), {name}", atol=1e-10, rtol=1e-8)


def check_loss_weights(weights: Callable[[Any], tuple[Any, Any]]) -> None:
    """``weights(alpha_bar [T])`` -> ``(w_eps, w_v)``: checked by converting perturbed estimates and measuring the
    ratio of the squared errors at seven levels of the linear schedule."""
    alpha_bar = np.cumprod(1 - np.linspace(1e-4, 0.02, 1000))
    switched = (*_SCHEDULES, "smlib.diffusion.Diffusion.snr", "smlib.diffusion.to_x0_eps", "smlib.diffusion.from_x0",
                "smlib.models.Denoiser.loss_weight", "smlib.models.Denoiser.preconditioning")
    got = _run(weights, switched, torch.tensor(alpha_bar))
    expect(isinstance(got, (tuple, list)) and len(got) == 2, "weights(alpha_bar) should return (w_eps, w_v)")
    rng = np.random.default_rng(9)
    t = np.array([0, 3, 50, 250, 500, 800, 999])
    a, b = np.sqrt(alpha_bar[t])[:, None], np.sqrt(1 - alpha_bar[t])[:, None]
    x0, eps = rng.normal(size=(len(t), 16)), rng.normal(size=(len(t), 16))
    x_t = a * x0 + b * eps
    x0_hat = x0 + 0.3 * rng.normal(size=x0.shape)
    eps_hat = (x_t - a * x0_hat) / b  # the eps prediction that gives x0_hat (Eq. 8 solved for eps)
    v, v_hat = a * eps - b * x0, a * eps_hat - b * x0_hat
    x_err = ((x0_hat - x0) ** 2).sum(1)
    for label, value, measured in (("w_eps", got[0], ((eps_hat - eps) ** 2).sum(1) / x_err),
                                   ("w_v", got[1], ((v_hat - v) ** 2).sum(1) / x_err)):
        value = _array(value, label)
        expect(value.shape == alpha_bar.shape, f"{label} should have shape {alpha_bar.shape}, got {value.shape}")
        expect_close(value[t], measured, f"{label} at t = {t.tolist()} (the measured ratio of squared errors)",
                     atol=1e-9, rtol=1e-7)


def _receptive_field_by_gradient(layers: list[tuple[int, int]]) -> int:
    """How many input frames one output frame of a conv chain depends on, from autograd."""
    x = torch.zeros(1, 1, 512, dtype=torch.float64, requires_grad=True)
    h = x
    for kernel, stride in layers:
        h = torch.nn.functional.conv1d(h, torch.ones(1, 1, kernel, dtype=torch.float64), stride=stride)
    h[0, 0, h.shape[-1] // 2].backward()
    hit = torch.nonzero(x.grad[0, 0]).flatten()
    return int(hit[-1] - hit[0] + 1)


def check_block_facts(parameters: Callable[[int, int, int], int], receptive_field: Callable[[list], int]) -> None:
    """The parameter counts against the block's tensors, and the receptive fields against autograd on the chain."""
    generator = torch.Generator().manual_seed(0)
    for c_in, c_out, cond_dim in ((16, 32, 24), (32, 32, 24), (24, 12, 10), (64, 128, 256)):
        expected = sum(v.numel() for v in _resblock_parameters(c_in, c_out, cond_dim, generator).values())
        got = _run(parameters, _RESBLOCK, c_in, c_out, cond_dim)
        expect(int(got) == expected, f"parameters({c_in}, {c_out}, {cond_dim}): expected {expected}, got {got}")
    chains = ([(3, 1)], [(3, 1), (3, 1)], [(3, 1)] * 5, [(3, 1), (3, 2), (3, 1)], [(3, 2), (3, 2), (3, 2), (3, 1)],
              [(4, 2), (4, 2), (3, 1)], [(3, 1), (3, 1), (3, 2), (3, 1), (3, 1), (3, 2), (3, 1), (3, 1)], [(1, 1), (5, 3), (2, 1)])
    for layers in chains:
        expected = _receptive_field_by_gradient(layers)
        got = _run(receptive_field, _RESBLOCK, list(layers))
        expect(int(got) == expected, f"receptive_field({layers}): expected {expected} frames, got {got}")


def check_ground_penalty(penalty: Callable[[Any, float], Any]) -> None:
    """The penalty's gradient moves no foot horizontally and no foot above the floor, a deeper foot costs more,
    and a batch repeated twice costs the same (a mean, not a sum)."""
    feet, sunk, floor, below = _ground_feet()
    hurt, grad = _ground_value(penalty, sunk, floor)
    mask = np.zeros(sunk.shape[:3], bool)
    for index in below:
        mask[index] = True
    expect(bool(np.all(grad[mask][:, 1] < 0)), "the gradient must lift every foot below the floor")
    expect(np.abs(grad[..., [0, 2]]).max() < 1e-12, "the penalty must not move feet horizontally (d/dx = d/dz = 0)")
    expect(np.abs(grad[~mask]).max() < 1e-12, "the penalty must not move feet that are above the floor")
    deeper = sunk.copy()
    deeper[1, 7, 2, 1] -= 0.1
    expect(_ground_value(penalty, deeper, floor)[0] > hurt, "a deeper foot must cost more")
    twice, _ = _ground_value(penalty, np.concatenate([sunk, sunk]), floor)
    expect(abs(twice - hurt) < 1e-9 * max(1.0, abs(hurt)), f"a batch repeated twice should cost the same (a mean): "
                                                           f"{hurt:.6g} once, {twice:.6g} twice")


def _train_step_variant(bug: str) -> Callable[..., float]:
    """``train_step(model, ema, x0, optimizer, alpha_bar, decay, generator) -> loss``: one eps-prediction
    step with an EMA, with ``bug`` planted (one of ``TRAIN_STEP_BUGS``)."""
    def train_step(model: Any, ema: list, x0: torch.Tensor, optimizer: Any, alpha_bar: torch.Tensor, decay: float,
                   generator: torch.Generator) -> float:
        t = torch.randint(0, len(alpha_bar), (x0.shape[0],), generator=generator)
        noise = torch.randn(x0.shape, generator=generator)
        level = (t + 1).clamp(max=len(alpha_bar) - 1) if bug == "level_off_by_one" else t
        a = alpha_bar[level].sqrt().to(x0.dtype).reshape(-1, *[1] * (x0.dim() - 1))
        b = (1 - alpha_bar[level]).sqrt().to(x0.dtype).reshape(-1, *[1] * (x0.dim() - 1))
        loss = (model(a * x0 + b * noise, t) - (x0 if bug == "x0_target" else noise)).square().mean()

        def update_ema() -> None:
            keep = 1 - decay if bug == "decay_swapped" else decay
            with torch.no_grad():
                for e, p in zip(ema, model.parameters()):
                    e.mul_(keep).add_(p.detach(), alpha=1 - keep)

        if bug != "no_zero_grad":
            optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if bug == "ema_first":
            update_ema()
        optimizer.step()
        if bug != "ema_first":
            update_ema()
        return float(loss.detach())

    train_step.__name__ = f"train_step_{bug}"
    return train_step


#: The mistakes check_train_step_test plants, and what each does.
TRAIN_STEP_BUGS = {"ema_first": "the EMA updated before the optimiser step (it averages stale weights)",
                   "no_zero_grad": "no zero_grad: each step's gradient is added to the last one's",
                   "level_off_by_one": "x_t diffused to level t + 1 while the model is told t",
                   "x0_target": "the loss compares the prediction with x0 instead of the noise",
                   "decay_swapped": "the EMA keeps 1 - decay of the old average instead of decay"}


def check_train_step_test(test: Callable[[Callable[..., float]], None]) -> None:
    """``test(train_step)`` passes on a right step and fails on each of five planted bugs (``TRAIN_STEP_BUGS``)."""
    failure = _run_test(test, _train_step, _TRAIN_STEP)
    expect(failure is None, f"your test fails on a CORRECT training step: {failure}")
    missed = [f"{bug} ({what})" for bug, what in TRAIN_STEP_BUGS.items()
              if _run_test(test, _train_step_variant(bug), _TRAIN_STEP) is None]
    expect(not missed, f"your test passes {len(missed)} of {len(TRAIN_STEP_BUGS)} buggy steps: {'; '.join(missed)}")


def _choose_t0_by_brute_force(records: list[dict], method: str, ceiling: float) -> float | None:
    best = None
    for t0 in sorted({r["t0"] for r in records if r["method"] == method}):
        rows = [r for r in records if r["method"] == method and r["t0"] == t0 and not r["same_style"]]
        if not rows:
            continue
        hit = sum(r["style_correct"] for r in rows) / len(rows)
        kept = sum(r["contact_f1"] for r in rows) / len(rows)
        if hit >= ceiling and (best is None or kept > best[1]):
            best = (t0, kept)
    return None if best is None else best[0]


def check_choose_t0(choose: Callable[[list, str, float], Any]) -> None:
    """``choose(records, method, ceiling)`` against a brute-force search, on made-up records at four ceilings
    and on the committed evaluation of the pretrained model."""
    import json

    from smlib.config import repo_root

    rng = np.random.default_rng(16)
    cases = []
    for _ in range(6):
        records = _transfer_records(rng, (0.1, 0.25, 0.4, 0.5, 0.75, 0.9), ("sdedit", "inversion"))
        for ceiling in (0.3, 0.5, 0.62, 0.99):
            cases.append((records, "sdedit", ceiling))
    path = repo_root() / "results" / "transfer_pretrained_cpu.json"
    if path.is_file():
        table = json.loads(path.read_text())
        for method in ("sdedit", "inversion"):
            cases.append((table["clips"], method, table["style_accuracy_real"]))
    for records, method, ceiling in cases:
        expected = _choose_t0_by_brute_force(records, method, ceiling)
        got = _run(choose, _CHOOSE_T0, [dict(r) for r in records], method, ceiling)
        ok = (got is None) if expected is None else (got is not None and abs(float(got) - expected) < 1e-12)
        expect(ok, f"choose(records, {method!r}, ceiling={ceiling:.3g}) on {len(records)} records: expected "
                   f"{expected}, got {got}")


def _chi_mean(df: int) -> float:
    """E[sqrt(X / df)] for X ~ chi^2_df, by quadrature of the chi-square density."""
    from scipy import integrate
    from scipy.special import gammaln

    log_norm = df / 2 * np.log(2) + gammaln(df / 2)
    spread = 12 * np.sqrt(2 * df)  # the density is negligible further than 12 sd from its mean df
    low, high = max(0.0, df - spread), df + spread + 60
    value, _ = integrate.quad(lambda x: np.sqrt(x / df) * np.exp((df / 2 - 1) * np.log(x) - x / 2 - log_norm)
                              if x > 0 else 0.0, low, high, points=[df], limit=400)
    return float(value)


def check_fid_expectation(expected_fid: Callable[[float, float, float, float, int], float]) -> None:
    """``expected_fid(mu1, s1, mu2, s2, n)`` against the moments of the sample mean and the sample std (the
    latter by quadrature of the chi-square density)."""
    cases = ((0.0, 1.0, 0.0, 1.0, 2), (0.0, 1.0, 0.0, 1.0, 10), (1.0, 2.0, -0.5, 0.5, 5), (3.0, 1.0, 3.0, 3.0, 3),
             (0.2, 0.7, 0.1, 0.9, 40), (0.0, 1.0, 1.0, 1.0, 1000))
    for mu1, s1, mu2, s2, n in cases:
        c = _chi_mean(n - 1)  # E[sample std] / s
        expected = (mu1 - mu2) ** 2 + (s1**2 + s2**2) / n + s1**2 + s2**2 - 2 * c * c * s1 * s2
        got = _run(expected_fid, _FID_LIBRARY, mu1, s1, mu2, s2, n)
        expect_close(np.asarray(_array(got, "expected FID")).reshape(()), expected,
                     f"expected_fid({mu1}, {s1}, {mu2}, {s2}, n={n})", atol=1e-7, rtol=1e-6)


def _seed_pairs_by_search(variant: np.ndarray, full: np.ndarray, half_width: float) -> int:
    from scipy import stats

    spread = float(np.std(variant - full, ddof=1))
    n = max(2, int((stats.norm.ppf(0.975) * spread / half_width) ** 2))  # t > z: no smaller n can do
    while stats.t.ppf(0.975, n - 1) * spread / np.sqrt(n) > half_width:
        n += 1
    return n


def check_seed_pairs(seed_pairs: Callable[[Any, Any, float], int]) -> None:
    """``seed_pairs(pilot_variant, pilot_full, half_width)`` against a search over n, on 20 pilots."""
    rng = np.random.default_rng(18)
    cases = []
    for k, rho, spread in ((4, 0.9, 0.1), (5, 0.0, 0.08), (3, 0.95, 0.2), (6, 0.5, 0.05), (8, 0.8, 0.15)):
        shared = rng.normal(size=k)
        full = 3.0 + spread * shared
        variant = 3.1 + spread * (rho * shared + np.sqrt(1 - rho**2) * rng.normal(size=k))
        for half_width in (0.3, 0.1, 0.05, 0.02):
            cases.append((variant, full, half_width))
    switched = ("smlib.ablation.ratio_interval", "smlib.metrics.bootstrap_ci")
    for variant, full, half_width in cases:
        expected = _seed_pairs_by_search(variant, full, half_width)
        got = _run(seed_pairs, switched, variant.copy(), full.copy(), half_width)
        expect(int(got) == expected, f"seed_pairs(pilot of {len(full)} pairs, std of the differences "
                                     f"{np.std(variant - full, ddof=1):.4f}, half_width={half_width}): expected "
                                     f"{expected}, got {got}")


def _ancestral_moments(betas: np.ndarray, mean: float, std: float) -> tuple[float, float]:
    """Mean and variance of ancestral DDPM's output (``sigma_t^2 = beta_t``, the exact denoiser) for the 1-D
    target ``N(mean, std^2)``: each step is ``x_{t-1} = slope_t x_t + offset_t + sqrt(beta_t) z`` (the
    posterior mean at ``E[x0 | x_t]``, linear in ``x_t``), so the moments of ``x_T ~ N(0, 1)`` are carried
    down the chain exactly; the output is ``E[x0 | x_1]`` of the last step."""
    alpha_bar = np.cumprod(1 - betas)
    before = np.concatenate([[1.0], alpha_bar[:-1]])
    m, v = 0.0, 1.0  # the moments of x_t
    for t in range(len(betas) - 1, -1, -1):
        a = np.sqrt(alpha_bar[t])
        gain = a * std**2 / (alpha_bar[t] * std**2 + 1 - alpha_bar[t])  # E[x0 | x_t] = mean + gain (x_t - a mean)
        if t == 0:
            return mean + gain * (m - a * mean), gain**2 * v
        to_x0 = betas[t] * np.sqrt(before[t]) / (1 - alpha_bar[t])
        to_xt = (1 - before[t]) * np.sqrt(1 - betas[t]) / (1 - alpha_bar[t])
        slope, offset = to_x0 * gain + to_xt, to_x0 * mean * (1 - gain * a)
        m, v = slope * m + offset, slope**2 * v + betas[t]
    raise AssertionError("unreachable")


def check_schedule_design(design: Callable[[], Any], steps: int = 20, tolerance: float = 0.1) -> None:
    """``design()``'s betas: the sampler's output for each target of ``DESIGN_TARGETS``, measured by the exact
    recursion of its mean and variance, has the target's mean and its std within ``tolerance`` (relative)."""
    betas = _array(_run(design, _DESIGN), "the designed betas").reshape(-1)
    expect(betas.shape == (steps,), f"design() should return {steps} betas, got {betas.shape[0]}")
    for mean, std in DESIGN_TARGETS:
        m, v = _ancestral_moments(betas, mean, std)
        ratio = np.sqrt(v) / std
        expect(abs(m - mean) < 1e-3 and abs(ratio - 1) <= tolerance,
               f"target N({mean}, {std}^2): the sampler's output is N({m:.4f}, {np.sqrt(v):.4f}^2), its std "
               f"{ratio:.3f} times the target's (allowed: 1 +- {tolerance})")
