"""Answers to the course's exercises, right and wrong, for ``tests/test_exercises.py``.

For every check in ``smlib.exercises`` this module registers the teachers' answer (it must
pass), at least three plausible wrong answers a student might write (each must fail) and an
answer that only calls the library (it must fail too: the library is switched off while a
check runs). Each answer is the tuple of arguments the check takes. One section per notebook.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

from smlib import exercises

#: check name -> {"check": the check, "right": [answers], "wrong": {label: answer}, "library": answer}
EXERCISES: dict[str, dict[str, Any]] = {}


def register(check: Callable[..., None], right: list[tuple], wrong: dict[str, tuple], library: tuple) -> None:
    assert len(wrong) >= 3, f"{check.__name__}: register at least three wrong answers"
    EXERCISES[check.__name__] = {"check": check, "right": right, "wrong": wrong, "library": library}


# ----------------------------------------------------------------------------------------------
# notebooks/01
# ----------------------------------------------------------------------------------------------


def _schedule(kind: str, T: int, s: float = 0.008, scale_ends: bool = True, clip: bool = True,
              shift: int = 0, snr_upside_down: bool = False, cumsum: bool = False) -> dict:
    if kind == "linear":
        scale = 1000.0 / T if scale_ends else 1.0
        betas = torch.linspace(scale * 1e-4, scale * 0.02, T, dtype=torch.float64)
    elif kind == "cosine":
        u = (torch.arange(T + 1, dtype=torch.float64) + shift) / T
        f = torch.cos((u + s) / (1 + s) * torch.pi / 2) ** 2
        betas = 1 - f[1:] / f[:-1]
        betas = betas.clamp(max=0.999) if clip else betas
    else:
        raise ValueError(kind)
    alphas = 1 - betas
    alpha_bar = 1 - torch.cumsum(betas, 0) if cumsum else torch.cumprod(alphas, 0)
    snr = (1 - alpha_bar) / alpha_bar if snr_upside_down else alpha_bar / (1 - alpha_bar)
    return {"betas": betas, "alphas": alphas, "alphas_cumprod": alpha_bar, "snr": snr}


def _library_schedule(kind: str, T: int) -> dict:
    from smlib.diffusion import Diffusion

    d = Diffusion(kind, T)
    return {"betas": d.betas, "alphas": d.alphas, "alphas_cumprod": d.alphas_cumprod, "snr": d.snr()}


register(exercises.check_schedules,
         right=[(_schedule,)],
         wrong={"linear ends not scaled for T != 1000": (lambda k, T: _schedule(k, T, scale_ends=False),),
                "cosine not clipped at 0.999": (lambda k, T: _schedule(k, T, clip=False),),
                "cosine grid shifted by one step": (lambda k, T: _schedule(k, T, shift=1),),
                "alpha_bar as 1 - sum of betas": (lambda k, T: _schedule(k, T, cumsum=True),),
                "SNR upside down": (lambda k, T: _schedule(k, T, snr_upside_down=True),),
                "no error for an unknown kind": (lambda k, T: _schedule(k if k in ("linear", "cosine") else "linear", T),)},
         library=(_library_schedule,))


def _q_sample(x0, t, noise, betas, *, sqrt=True, off_by_one=False, shared_t=False, no_broadcast=False):
    alpha_bar = torch.cumprod(1 - betas, 0)
    index = t + 1 if off_by_one else t
    picked = alpha_bar[index.clamp(max=len(betas) - 1)].to(x0.dtype)
    if shared_t:
        picked = picked[:1].expand_as(picked)
    picked = picked[:, None, None] if not no_broadcast else picked
    a, b = (picked.sqrt(), (1 - picked).sqrt()) if sqrt else (picked, 1 - picked)
    return a * x0 + b * noise


register(exercises.check_q_sample,
         right=[(_q_sample,)],
         wrong={"alpha_bar without square roots": (lambda *a: _q_sample(*a, sqrt=False),),
                "alpha_bar of the next step": (lambda *a: _q_sample(*a, off_by_one=True),),
                "one timestep for the whole batch": (lambda *a: _q_sample(*a, shared_t=True),),
                "signal and noise swapped": (lambda x0, t, n, b: _q_sample(n, t, x0, b),)},
         library=(lambda x0, t, noise, betas: __import__("smlib.diffusion", fromlist=["Diffusion"]).Diffusion()
                  .q_sample(x0, t, noise),))


def _crossing(betas, *, below: bool = True, snr_of_alpha: bool = False, last: bool = False):
    alpha_bar = torch.cumprod(1 - betas, 0)
    snr = alpha_bar if snr_of_alpha else alpha_bar / (1 - alpha_bar)
    hits = torch.nonzero(snr < 1 if below else snr > 1)
    return int(hits[-1] if last else hits[0])


register(exercises.check_snr_crossing,
         right=[(_crossing,)],
         wrong={"alpha_bar < 1 instead of SNR < 1": (lambda b: _crossing(b, snr_of_alpha=True),),
                "the last step above 1": (lambda b: _crossing(b, below=False, last=True),),
                "the first step above 1": (lambda b: _crossing(b, below=False),),
                "the last step below 1": (lambda b: _crossing(b, last=True),)},
         library=(lambda betas: int(torch.nonzero(__import__("smlib.diffusion", fromlist=["Diffusion"])
                                                  .Diffusion().snr() < 1)[0]),))


# ----------------------------------------------------------------------------------------------
# notebooks/00
# ----------------------------------------------------------------------------------------------

import numpy as np  # noqa: E402


def _windows(clip, *, first=-8, left_ceil=True, mode="symmetric", stop_at=24, flags=True):
    out, padded, j = [], [], first
    while True:
        piece = clip[max(j, 0):j + 32]
        missing = 32 - len(piece)
        left = missing - missing // 2 if left_ceil else missing // 2
        out.append(np.pad(piece, ((left, missing - left), (0, 0)), mode=mode))
        padded.append(missing > 0 if flags else False)
        j += 8
        if len(clip) - j < stop_at:
            return np.stack(out), np.array(padded)


def _library_windows(clip):
    from smlib.windows import make_windows, padded_windows

    return make_windows(clip), padded_windows(len(clip))


register(exercises.check_windows,
         right=[(_windows,)],
         wrong={"first window at j = 0": (lambda c: _windows(c, first=0),),
                "floor of the missing frames on the left": (lambda c: _windows(c, left_ceil=False),),
                "'reflect' padding (the edge frame not repeated)": (lambda c: _windows(c, mode="reflect"),),
                "edge padding instead of a mirror": (lambda c: _windows(c, mode="edge"),),
                "stops one window late (fewer than 16 frames left)": (lambda c: _windows(c, stop_at=16),),
                "no window marked as padded": (lambda c: _windows(c, flags=False),)},
         library=(_library_windows,))


def _contacts(positions, *, joints=(4, 5, 9, 10), squared=True, first="copy", horizontal=False, forward=False):
    feet = positions[:, list(joints)]
    steps = np.diff(feet, axis=0)
    if horizontal:
        steps = steps[..., [0, 2]]
    moved = (steps ** 2).sum(-1)
    moved = moved if squared else np.sqrt(moved)
    still = (moved < 0.05).astype(float)
    if forward:  # frame t from the step t -> t + 1, the last frame copied
        return np.concatenate([still, still[-1:]])
    head = still[:1] if first == "copy" else np.zeros_like(still[:1])
    return np.concatenate([head, still])


register(exercises.check_contacts,
         right=[(_contacts,)],
         wrong={"distance instead of squared distance": (lambda p: _contacts(p, squared=False),),
                "frame 0 never in contact": (lambda p: _contacts(p, first="zero"),),
                "knees and ankles instead of ankles and toes": (lambda p: _contacts(p, joints=(3, 4, 8, 9)),),
                "horizontal displacement only": (lambda p: _contacts(p, horizontal=True),),
                "the step to the next frame (last frame copied)": (lambda p: _contacts(p, forward=True),)},
         library=(lambda p: __import__("smlib.features", fromlist=["foot_contacts"]).foot_contacts(p),))


def _quat_mul(a, b, *, dot_sign=-1.0, cross_sign=1.0, wxyz=True):
    a, b = np.broadcast_arrays(a, b)
    if not wxyz:  # treats the last component as w
        a, b = np.roll(a, 1, -1), np.roll(b, 1, -1)
    w1, v1, w2, v2 = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
    w = w1 * w2 + dot_sign * (v1 * v2).sum(-1, keepdims=True)
    v = w1 * v2 + w2 * v1 + cross_sign * np.cross(v1, v2)
    out = np.concatenate([w, v], -1)
    return out if wxyz else np.roll(out, -1, -1)


register(exercises.check_quat_mul,
         right=[(_quat_mul,)],
         wrong={"b a instead of a b (cross product reversed)": (lambda a, b: _quat_mul(a, b, cross_sign=-1.0),),
                "+ v1 . v2 in the scalar part": (lambda a, b: _quat_mul(a, b, dot_sign=1.0),),
                "no cross product": (lambda a, b: _quat_mul(a, b, cross_sign=0.0),),
                "(x, y, z, w) order": (lambda a, b: _quat_mul(a, b, wxyz=False),)},
         library=(lambda a, b: __import__("smlib.rotations", fromlist=["quat_mul"]).quat_mul(a, b),))



# ----------------------------------------------------------------------------------------------
# notebooks/02
# ----------------------------------------------------------------------------------------------


def _posterior(betas, *, prev_is_current=False, shift_start=False, variance_beta=False, sqrt_alpha=True):
    alpha_bar = torch.cumprod(1 - betas, 0)
    if prev_is_current:
        previous = alpha_bar
    elif shift_start:  # alpha_bar_{-1} taken as alpha_bar_0
        previous = torch.cat([alpha_bar[:1], alpha_bar[:-1]])
    else:
        previous = torch.cat([torch.ones(1, dtype=betas.dtype), alpha_bar[:-1]])
    alphas = 1 - betas
    coef1 = betas * previous.sqrt() / (1 - alpha_bar)
    coef2 = (1 - previous) * (alphas.sqrt() if sqrt_alpha else alphas) / (1 - alpha_bar)
    variance = betas if variance_beta else betas * (1 - previous) / (1 - alpha_bar)
    return coef1, coef2, variance


def _library_posterior(betas):
    from smlib.diffusion import Diffusion

    d = Diffusion("linear", len(betas))
    return d.posterior_mean_coef1, d.posterior_mean_coef2, d.posterior_variance


register(exercises.check_posterior,
         right=[(_posterior,)],
         wrong={"alpha_bar_t where alpha_bar_{t-1} belongs": (lambda b: _posterior(b, prev_is_current=True),),
                "alpha_bar_{-1} = alpha_bar_0 instead of 1": (lambda b: _posterior(b, shift_start=True),),
                "variance beta_t (not the posterior's)": (lambda b: _posterior(b, variance_beta=True),),
                "alpha_t without its square root in coef2": (lambda b: _posterior(b, sqrt_alpha=False),)},
         library=(_library_posterior,))


def _ddpm_sample(model, shape, betas, generator, *, sigma="sqrt_beta", last_noise=False, eq8_prev=False,
                 own_rng=False):
    betas = betas.double()
    alphas = 1 - betas
    alpha_bar = torch.cumprod(alphas, 0)
    previous = torch.cat([torch.ones(1, dtype=torch.float64), alpha_bar[:-1]])
    coef1 = betas * previous.sqrt() / (1 - alpha_bar)
    coef2 = (1 - previous) * alphas.sqrt() / (1 - alpha_bar)
    scale = {"sqrt_beta": betas.sqrt(), "beta": betas, "none": 0 * betas}[sigma]
    draw = (lambda: torch.randn(shape, dtype=torch.float64)) if own_rng else \
        (lambda: torch.randn(shape, generator=generator, dtype=torch.float64))
    x = draw()
    for t in range(len(betas) - 1, -1, -1):
        eps = model(x, torch.full((shape[0],), t, dtype=torch.long))
        level = previous[t] if eq8_prev else alpha_bar[t]
        x0_hat = (x - (1 - level).sqrt() * eps) / level.sqrt()
        if t == 0 and not last_noise:
            return x0_hat
        x = coef1[t] * x0_hat + coef2[t] * x + scale[t] * draw()
    return x


def _library_ddpm(model, shape, betas, generator):
    from smlib.diffusion import Diffusion

    return Diffusion("linear", len(betas)).ddpm_sample(model, shape, generator=generator, dtype=torch.float64,
                                                       clip_x0=None).x0


register(exercises.check_ddpm_sample,
         right=[(_ddpm_sample,)],
         wrong={"noise scale beta_t instead of sqrt(beta_t)": (lambda *a: _ddpm_sample(*a, sigma="beta"),),
                "no noise at all (the posterior means only)": (lambda *a: _ddpm_sample(*a, sigma="none"),),
                "noise added after the last step too": (lambda *a: _ddpm_sample(*a, last_noise=True),),
                "Eq. 8 with alpha_bar_{t-1}": (lambda *a: _ddpm_sample(*a, eq8_prev=True),),
                "draws from the global RNG, not the generator": (lambda *a: _ddpm_sample(*a, own_rng=True),)},
         library=(_library_ddpm,))


def _guided(p_c, p_s, p_n, ws, wc, *, convention="course"):
    if convention == "course":
        return p_c + ws * (p_c - p_s) + wc * (p_c - p_n)
    if convention == "from_unconditional":  # p_null + w (p_c - p_null), with w the course's scale
        return p_s + ws * (p_c - p_s) + p_n + wc * (p_c - p_n) - p_c
    if convention == "swapped_scales":
        return p_c + wc * (p_c - p_s) + ws * (p_c - p_n)
    if convention == "towards_null":
        return p_c + ws * (p_s - p_c) + wc * (p_n - p_c)
    raise ValueError(convention)


def _library_guided(p_c, p_s, p_n, ws, wc):
    from smlib.diffusion import ClassifierFreeGuidance

    table = {0: p_c, 1: p_s, 2: p_n}

    def model(x, t, style, content):
        return table[0 if (style[0] == 0 and content[0] == 0) else 1 if style[0] == 1 else 2]

    return ClassifierFreeGuidance(model, ws, wc, null_style=1, null_content=1)(
        p_c, torch.zeros(len(p_c)), style=torch.zeros(len(p_c), dtype=torch.long),
        content=torch.zeros(len(p_c), dtype=torch.long))


register(exercises.check_guided,
         right=[(_guided,)],
         wrong={"extrapolates from the unconditional branch (p_null + w (p_c - p_null))":
                    (lambda *a: _guided(*a, convention="from_unconditional"),),
                "style and content scales swapped": (lambda *a: _guided(*a, convention="swapped_scales"),),
                "towards the null branches (sign swapped)": (lambda *a: _guided(*a, convention="towards_null"),)},
         library=(_library_guided,))



# ----------------------------------------------------------------------------------------------
# notebooks/03
# ----------------------------------------------------------------------------------------------

import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402


def _resblock_class(*, one_plus=True, film_before_norm=False, zero_last=True, silu_first=True, shift_first=False):
    class Block(nn.Module):
        def __init__(self, c_in, c_out, cond_dim, groups):
            super().__init__()
            self.norm1 = nn.GroupNorm(groups, c_in)
            self.conv1 = nn.Conv1d(c_in, c_out, 3, padding=1)
            self.film = nn.Linear(cond_dim, 2 * c_out)
            self.norm2 = nn.GroupNorm(groups, c_out)
            self.conv2 = nn.Conv1d(c_out, c_out, 3, padding=1)
            if zero_last:
                nn.init.zeros_(self.conv2.weight)
                nn.init.zeros_(self.conv2.bias)
            self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

        def forward(self, x, cond):
            h = self.norm1(x)
            h = self.conv1(F.silu(h) if silu_first else h)
            scale, shift = self.film(cond)[:, :, None].chunk(2, dim=1)
            if shift_first:
                scale, shift = shift, scale
            gain = 1 + scale if one_plus else scale
            h = self.norm2(h * gain + shift) if film_before_norm else self.norm2(h) * gain + shift
            return self.skip(x) + self.conv2(F.silu(h))

    return Block


def _library_resblock(c_in, c_out, cond_dim, groups):
    from smlib.models import ResBlock

    return ResBlock(c_in, c_out, cond_dim, groups)


register(exercises.check_resblock,
         right=[(_resblock_class(),)],
         wrong={"FiLM as h * scale + shift (no 1 +)": (_resblock_class(one_plus=False),),
                "FiLM before the second norm (the norm undoes it)": (_resblock_class(film_before_norm=True),),
                "the last conv not zero-initialised": (_resblock_class(zero_last=False),),
                "no SiLU before the first conv": (_resblock_class(silu_first=False),),
                "scale and shift swapped": (_resblock_class(shift_first=True),)},
         library=(_library_resblock,))


def _preconditioning(alpha_bar, sigma_data, *, sqrt_in=True, edm_skip=False, swap=False):
    a, b, s = alpha_bar.sqrt(), (1 - alpha_bar).sqrt(), sigma_data
    if swap:
        a, b = b, a
    c_in = (b**2 + a**2 * s**2).rsqrt() if sqrt_in else 1 / (b**2 + a**2 * s**2)
    c_skip = s**2 * c_in**2 if edm_skip else a * s**2 * c_in**2
    return c_skip, b * s * c_in, c_in


def _library_preconditioning(alpha_bar, sigma_data):
    from smlib.diffusion import Diffusion
    from smlib.models import Denoiser, ModelConfig

    model = Denoiser(ModelConfig(prediction="x0", preconditioning="edm", sigma_data=sigma_data), Diffusion())
    return tuple(c.reshape(-1) for c in model.preconditioning(torch.arange(len(alpha_bar))))


register(exercises.check_preconditioning,
         right=[(_preconditioning,)],
         wrong={"c_in without its square root": (lambda ab, s: _preconditioning(ab, s, sqrt_in=False),),
                "EDM's c_skip on x_t / a, used on x_t": (lambda ab, s: _preconditioning(ab, s, edm_skip=True),),
                "signal and noise scales swapped": (lambda ab, s: _preconditioning(ab, s, swap=True),)},
         library=(_library_preconditioning,))


def _embedding(t, dim, *, cos_first=False, linspace=False, interleave=False):
    half = dim // 2
    k = torch.linspace(0, 1, half) if linspace else torch.arange(half, dtype=torch.float32) / half
    angles = t.float()[:, None] * (10000.0 ** -k)[None]
    parts = [torch.cos(angles), torch.sin(angles)] if cos_first else [torch.sin(angles), torch.cos(angles)]
    if interleave:
        return torch.stack(parts, -1).reshape(len(t), dim)
    return torch.cat(parts, 1)


register(exercises.check_timestep_embedding,
         right=[(_embedding,)],
         wrong={"cosines first": (lambda t, d: _embedding(t, d, cos_first=True),),
                "frequencies up to 10000^-1 (k / (half - 1))": (lambda t, d: _embedding(t, d, linspace=True),),
                "sines and cosines interleaved": (lambda t, d: _embedding(t, d, interleave=True),)},
         library=(lambda t, d: __import__("smlib.models", fromlist=["timestep_embedding"]).timestep_embedding(t, d),))



# ----------------------------------------------------------------------------------------------
# notebooks/04
# ----------------------------------------------------------------------------------------------


_NB04_SWITCHES = {"noise": None, "root": "use_root", "foot": "use_foot", "velocity": "use_physical",
                  "acceleration": "use_physical", "foot_skate": "use_physical", "adversarial": "use_discriminator"}


def _nb04_total(terms, weights, *, switches=None, use_lambdas=True, mean=False, detach=False):
    switches = _NB04_SWITCHES if switches is None else switches
    total, count = torch.zeros((), dtype=torch.float64), 0
    for name, value in terms.items():
        switch = switches[name]
        if switch is not None and not getattr(weights, switch):
            continue
        total = total + (getattr(weights, name) if use_lambdas else 1.0) * value.reshape(())
        count += 1
    total = total / max(count, 1) if mean else total
    return torch.tensor(float(total), dtype=torch.float64) if detach else total


register(exercises.check_total_loss,
         right=[(_nb04_total,)],
         wrong={"every present term, switches ignored": (lambda tm, w: _nb04_total(tm, w, switches=dict.fromkeys(_NB04_SWITCHES)),),
                "foot_skate not switched by use_physical": (lambda tm, w: _nb04_total(tm, w, switches={**_NB04_SWITCHES, "foot_skate": None}),),
                "foot_skate switched by use_foot": (lambda tm, w: _nb04_total(tm, w, switches={**_NB04_SWITCHES, "foot_skate": "use_foot"}),),
                "the lambdas left out": (lambda tm, w: _nb04_total(tm, w, use_lambdas=False),),
                "the mean of the weighted terms": (lambda tm, w: _nb04_total(tm, w, mean=True),),
                "a detached total": (lambda tm, w: _nb04_total(tm, w, detach=True),)},
         library=(lambda tm, w: __import__("smlib.losses", fromlist=["total_loss"]).total_loss(tm, w)[0],))


def _nb04_acceleration(x0_hat, target=None, *, order=2, dim=-1, reduce="mean", difference_of_squares=False,
                       ignore_target=False):
    a = x0_hat.diff(n=order, dim=dim)
    if target is not None and not ignore_target:
        b = target.diff(n=order, dim=dim)
        squared = a.square() - b.square() if difference_of_squares else (a - b).square()
    else:
        squared = a.square()
    if reduce == "sum":
        return squared.sum()
    if reduce == "batch":
        return squared.sum(dim=(1, 2)).mean()
    return squared.mean()


register(exercises.check_acceleration_loss,
         right=[(_nb04_acceleration,)],
         wrong={"first differences (Eq. 9)": (lambda x, y: _nb04_acceleration(x, y, order=1),),
                "second differences over the channels": (lambda x, y: _nb04_acceleration(x, y, dim=1),),
                "a sum instead of a mean": (lambda x, y: _nb04_acceleration(x, y, reduce="sum"),),
                "summed over channels and frames, mean over the batch (the reference)": (lambda x, y: _nb04_acceleration(x, y, reduce="batch"),),
                "difference of the squares": (lambda x, y: _nb04_acceleration(x, y, difference_of_squares=True),),
                "the target ignored (Eq. 10 as printed)": (lambda x, y: _nb04_acceleration(x, y, ignore_target=True),)},
         library=(lambda x, y: __import__("smlib.losses", fromlist=["acceleration_loss"]).acceleration_loss(x, y),))


def _nb04_foot_skate(feet, contacts, *, axes=(0, 2), planted="both", per="planted", squared=True):
    step = feet[:, 1:, :, list(axes)] - feet[:, :-1, :, list(axes)]  # [B, T-1, 4, k]
    now, before = contacts[:, :, 1:], contacts[:, :, :-1]
    down = {"both": now * before, "now": now, "either": torch.clamp(now + before, max=1)}[planted]
    down = down.transpose(1, 2).to(step.dtype)  # [B, T-1, 4]
    size = step.square().sum(-1) if squared else step.square().sum(-1).sqrt()
    total = (size * down).sum()
    return total / (down.sum().clamp_min(1) if per == "planted" else down.numel())


register(exercises.check_foot_skate,
         right=[(_nb04_foot_skate,)],
         wrong={"the height counted too": (lambda f, c: _nb04_foot_skate(f, c, axes=(0, 1, 2)),),
                "planted at the later frame only": (lambda f, c: _nb04_foot_skate(f, c, planted="now"),),
                "planted at either frame": (lambda f, c: _nb04_foot_skate(f, c, planted="either"),),
                "divided by every step, planted or not": (lambda f, c: _nb04_foot_skate(f, c, per="all"),),
                "step lengths, not squared": (lambda f, c: _nb04_foot_skate(f, c, squared=False),)},
         library=(lambda f, c: __import__("smlib.losses", fromlist=["foot_skate_loss"]).foot_skate_loss(f, c),))


# ----------------------------------------------------------------------------------------------
# notebooks/05
# ----------------------------------------------------------------------------------------------


def _nb05_decay(n, decay, *, shift=1, cap=True, use_max=False):
    warm = (shift + n) / (9 + shift + n)
    if not cap:
        return warm
    return max(decay, warm) if use_max else min(decay, warm)


def _nb05_library_decay(n, decay):
    from smlib.train import EMA

    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(0.0)
    ema = EMA(net, decay)
    with torch.no_grad():
        net.weight.fill_(1.0)
    ema.update(net, n)
    return 1 - float(ema.model.weight)


register(exercises.check_ema_decay,
         right=[(_nb05_decay,)],
         wrong={"no cap at the decay": (lambda n, d: _nb05_decay(n, d, cap=False),),
                "warm-up counted from 0: n / (9 + n)": (lambda n, d: _nb05_decay(n, d, shift=0),),
                "warm-up one update late: (2 + n) / (11 + n)": (lambda n, d: _nb05_decay(n, d, shift=2),),
                "max instead of min": (lambda n, d: _nb05_decay(n, d, use_max=True),),
                "decay to the power n": (lambda n, d: d ** n,)},
         library=(_nb05_library_decay,))


def _nb05_train_steps(model, ema, batches, optimizer, diffusion, decay, generator, *, zero_grad=True,
                      warmup=True, warmup_shift=1, weighted=True, ema_first=False, step_first=False,
                      swap_decay=False):
    losses = []
    alpha_bar = diffusion.alphas_cumprod

    def average(n):
        d = min(decay, (warmup_shift + n) / (9 + warmup_shift + n)) if warmup else decay
        with torch.no_grad():
            for avg, p in zip(ema, model.parameters()):
                if swap_decay:
                    avg.copy_((1 - d) * avg + d * p)
                else:
                    avg.mul_(d).add_(p.detach(), alpha=1 - d)

    for n, batch in enumerate(batches):
        x0 = batch["x0"]
        t = torch.randint(0, diffusion.num_timesteps, (len(x0),), generator=generator)
        noise = torch.randn(x0.shape, generator=generator)
        x_t = diffusion.q_sample(x0, t, noise)
        x0_hat = model(x_t, t, batch["style"], batch["content"])["x0"]
        weight = 1 / (1 - alpha_bar[t]).float()[:, None, None] if weighted else 1.0
        loss = (weight * (x0_hat - x0).square()).mean()
        if zero_grad:
            optimizer.zero_grad()
        if step_first:
            optimizer.step()
            loss.backward()
        else:
            loss.backward()
            if ema_first:
                average(n)
            optimizer.step()
        if not ema_first:
            average(n)
        losses.append(loss.item())
    return losses


def _nb05_library_train_steps(model, ema, batches, optimizer, diffusion, decay, generator):
    from smlib.train import EMA

    averaged = EMA(model, decay)
    return _nb05_train_steps(model, list(averaged.model.parameters()), batches, optimizer, diffusion, decay, generator)


register(exercises.check_train_steps,
         right=[(_nb05_train_steps,)],
         wrong={"no zero_grad: gradients pile up": (lambda *a: _nb05_train_steps(*a, zero_grad=False),),
                "the EMA without its warm-up": (lambda *a: _nb05_train_steps(*a, warmup=False),),
                "the warm-up one update late": (lambda *a: _nb05_train_steps(*a, warmup_shift=2),),
                "the x0 error without the EDM weight 1 / c_out^2": (lambda *a: _nb05_train_steps(*a, weighted=False),),
                "the EMA updated before the optimiser step": (lambda *a: _nb05_train_steps(*a, ema_first=True),),
                "optimizer.step() before loss.backward()": (lambda *a: _nb05_train_steps(*a, step_first=True),),
                "decay and 1 - decay swapped": (lambda *a: _nb05_train_steps(*a, swap_decay=True),)},
         library=(_nb05_library_train_steps,))


# ----------------------------------------------------------------------------------------------
# notebooks/06
# ----------------------------------------------------------------------------------------------


def _nb06_ddim_step(x_t, t, t_next, x0_hat, alpha_bar, *, sqrt=True, eps_at_next=False, no_direction=False,
                    end_at_zero=False):
    if t_next is None and not end_at_zero:
        return x0_hat
    s = 0 if t_next is None else t_next
    root = (lambda v: v.sqrt()) if sqrt else (lambda v: v)
    a_t = alpha_bar[s] if eps_at_next else alpha_bar[t]
    eps_hat = (x_t - root(a_t) * x0_hat) / root(1 - a_t)
    direction = 0 if no_direction else root(1 - alpha_bar[s]) * eps_hat
    return root(alpha_bar[s]) * x0_hat + direction


register(exercises.check_ddim_step,
         right=[(_nb06_ddim_step,)],
         wrong={"alpha_bar without square roots": (lambda *a: _nb06_ddim_step(*a, sqrt=False),),
                "eps_hat from the next level's alpha_bar": (lambda *a: _nb06_ddim_step(*a, eps_at_next=True),),
                "no noise direction: sqrt(alpha_bar_s) x0_hat only": (lambda *a: _nb06_ddim_step(*a, no_direction=True),),
                "the clean end taken as t = 0": (lambda *a: _nb06_ddim_step(*a, end_at_zero=True),)},
         library=(lambda x_t, t, t_next, x0_hat, alpha_bar: __import__("smlib.diffusion", fromlist=["Diffusion"])
                  .Diffusion().ddim_step(x_t, t, t_next, x0_hat),))


def _nb06_sdedit(model, x0, t0, sampling_steps, alpha_bar, noise, *, start_rule="round", whole_chain=False,
                 output="eps", frozen_eps=False, **cond):
    T = len(alpha_bar)
    start = int(round(t0 * (T - 1))) if start_rule == "round" else int(t0 * (T - 1))
    if whole_chain:
        n = sampling_steps
    else:
        n = max(1, round(sampling_steps * (start + 1) / T))
    grid = [int(v) for v in torch.linspace(start, 0, min(n, start + 1)).round()]
    x = alpha_bar[start].sqrt() * x0 + (1 - alpha_bar[start]).sqrt() * noise
    for i, t in enumerate(grid):
        out = model(x, torch.full((len(x),), t, dtype=torch.long), **cond)
        if frozen_eps:
            out = noise
        x0_hat = out if output == "x0" else (x - (1 - alpha_bar[t]).sqrt() * out) / alpha_bar[t].sqrt()
        x = _nb06_ddim_step(x, t, grid[i + 1] if i + 1 < len(grid) else None, x0_hat, alpha_bar)
    return x


def _nb06_library_sdedit(model, x0, t0, sampling_steps, alpha_bar, noise, **cond):
    return model.diffusion.style_transfer(model, x0, t0, sampling_steps=sampling_steps, noise=noise, clip_x0=None,
                                          **cond).x0


register(exercises.check_sdedit,
         right=[(_nb06_sdedit,)],
         wrong={"start = int(t0 (T - 1)), rounded down": (lambda *a, **k: _nb06_sdedit(*a, start_rule="floor", **k),),
                "sampling_steps steps from start, not a share of them": (lambda *a, **k: _nb06_sdedit(*a, whole_chain=True, **k),),
                "the model's eps taken as x0": (lambda *a, **k: _nb06_sdedit(*a, output="x0", **k),),
                "the starting noise as eps at every step (B4)": (lambda *a, **k: _nb06_sdedit(*a, frozen_eps=True, **k),)},
         library=(_nb06_library_sdedit,))


def _nb06_hold_known(x, known, mask, alpha_bar_s, noise, *, clean=False, sqrt=True, inverted=False, swapped=False):
    if alpha_bar_s is None or clean:
        level = known
    else:
        a, b = (alpha_bar_s ** 0.5, (1 - alpha_bar_s) ** 0.5) if sqrt else (alpha_bar_s, 1 - alpha_bar_s)
        a, b = (b, a) if swapped else (a, b)
        level = a * known + b * noise
    mask = 1 - mask if inverted else mask
    return mask * level + (1 - mask) * x


def _nb06_library_hold_known(x, known, mask, alpha_bar_s, noise):
    from smlib.diffusion import Diffusion

    diffusion = Diffusion()
    if alpha_bar_s is None:
        return torch.lerp(x, known, mask)
    s = int(torch.argmin((diffusion.alphas_cumprod - alpha_bar_s).abs()))
    return torch.lerp(x, diffusion.q_sample(known, s, noise), mask)


register(exercises.check_hold_known,
         right=[(_nb06_hold_known,)],
         wrong={"the known part pasted clean at every level": (lambda *a: _nb06_hold_known(*a, clean=True),),
                "alpha_bar without square roots": (lambda *a: _nb06_hold_known(*a, sqrt=False),),
                "the mask the wrong way round": (lambda *a: _nb06_hold_known(*a, inverted=True),),
                "signal and noise coefficients swapped": (lambda *a: _nb06_hold_known(*a, swapped=True),)},
         library=(_nb06_library_hold_known,))


# ----------------------------------------------------------------------------------------------
# notebooks/07
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/08
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/09
# ----------------------------------------------------------------------------------------------
