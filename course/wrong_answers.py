"""Answers to the course's exercises, right and wrong, for ``tests/test_exercises.py``.

For every check in ``course.checks`` this module registers the teachers' answer (it must
pass), at least three plausible wrong answers a student might write (each must fail) and an
answer that only calls the library, and (``no_work``) answers that hand the check the library
function under another name: an alias, a default argument, a partial, a closure, a bound method
saved earlier (they must fail too: the library is switched off at its code while a check runs).
Each answer is the tuple of arguments the check takes. One section per notebook.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

from course import checks as exercises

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
    from smlib.editing import style_transfer

    return style_transfer(model.diffusion, model, x0, t0, sampling_steps=sampling_steps, noise=noise, clip_x0=None,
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


import dataclasses

import scipy.linalg


def _fid(a, b, *, ddof=1, root="sqrtm", two=2.0, squared_mean=True):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    s_a, s_b = np.atleast_2d(np.cov(a, rowvar=False, ddof=ddof)), np.atleast_2d(np.cov(b, rowvar=False, ddof=ddof))
    diff = a.mean(0) - b.mean(0)
    mean_term = diff @ diff if squared_mean else np.sqrt(diff @ diff)
    if root == "sqrtm":
        trace = np.trace(scipy.linalg.sqrtm(s_a @ s_b)).real
    elif root == "none":  # the product without its square root
        trace = np.trace(s_a @ s_b)
    elif root == "elementwise":
        trace = np.trace(np.sqrt(np.abs(s_a @ s_b)))
    else:  # the square root of the trace
        trace = np.sqrt(np.trace(s_a @ s_b))
    return float(mean_term + np.trace(s_a) + np.trace(s_b) - two * trace)


def _fid_by_eigh(a, b):  # another right answer: the symmetric route
    s_a, s_b = np.cov(a, rowvar=False, ddof=1).reshape(a.shape[1], -1), np.cov(b, rowvar=False, ddof=1).reshape(b.shape[1], -1)
    w, v = np.linalg.eigh(s_a)
    root = v @ np.diag(np.sqrt(np.clip(w, 0, None))) @ v.T
    trace = np.sqrt(np.clip(np.linalg.eigvalsh(root @ s_b @ root), 0, None)).sum()
    return float(((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(s_a) + np.trace(s_b) - 2 * trace)


register(exercises.check_fid,
         right=[(_fid,), (_fid_by_eigh,)],
         wrong={"population covariances (ddof=0)": (lambda a, b: _fid(a, b, ddof=0),),
                "no matrix square root": (lambda a, b: _fid(a, b, root="none"),),
                "element-wise square root of the product": (lambda a, b: _fid(a, b, root="elementwise"),),
                "square root of the trace": (lambda a, b: _fid(a, b, root="trace"),),
                "cross term without the factor 2": (lambda a, b: _fid(a, b, two=1.0),),
                "distance of the means not squared": (lambda a, b: _fid(a, b, squared_mean=False),)},
         library=(lambda a, b: __import__("smlib.metrics", fromlist=["fid"]).fid(a, b),))


def _clip_bootstrap(metric, a, b, groups_a, groups_b, n_boot=200, seed=0, *, level=0.95, rows=False, paired=True,
                    replace=True, sides="two", normal=False, recentre=True, only_a=False, draws=None):
    rng = np.random.default_rng(seed)
    point = metric(a, b)
    clips = np.union1d(groups_a, groups_b)
    replicates = []
    for _ in range(n_boot):
        if rows:
            rows_a, rows_b = rng.integers(0, len(a), len(a)), rng.integers(0, len(b), len(b))
        else:
            count = len(clips) if draws is None else draws(a, b, clips)
            drawn = clips[rng.integers(0, len(clips), count)] if replace else rng.permutation(clips)
            other = drawn if paired else clips[rng.integers(0, len(clips), count)]
            rows_a = np.concatenate([np.flatnonzero(groups_a == c) for c in drawn])
            rows_b = np.arange(len(b)) if only_a else np.concatenate([np.flatnonzero(groups_b == c) for c in other])
        replicates.append(metric(a[rows_a], b[rows_b]))
    replicates = np.array(replicates)
    if recentre:
        replicates = replicates - (replicates.mean() - point)
    if normal:
        spread = 1.959964 * replicates.std(ddof=1)
        return point - spread, point + spread
    tail = 100 * (1 - level) / 2
    if sides == "upper":
        return float(np.percentile(replicates, 0)), float(np.percentile(replicates, 100 - 2 * tail))
    return tuple(float(v) for v in np.percentile(replicates, [tail, 100 - tail]))


register(exercises.check_clip_bootstrap,
         right=[(_clip_bootstrap,)],
         wrong={"resampling windows instead of clips": (lambda *args: _clip_bootstrap(*args, rows=True),),
                "a 90% interval": (lambda *args: _clip_bootstrap(*args, level=0.90),),
                "one-sided (the lowest replicate to the 95th percentile)": (lambda *args: _clip_bootstrap(*args, sides="upper"),),
                "normal approximation (point +- 1.96 sd)": (lambda *args: _clip_bootstrap(*args, normal=True),),
                "the two sets drawn independently": (lambda *args: _clip_bootstrap(*args, paired=False),),
                "only the first set resampled": (lambda *args: _clip_bootstrap(*args, only_a=True),),
                "clips drawn without replacement": (lambda *args: _clip_bootstrap(*args, replace=False),),
                "as many clips drawn as there are rows": (lambda *args: _clip_bootstrap(*args, draws=lambda a, b, c: len(a)),),
                "replicates not re-centred": (lambda *args: _clip_bootstrap(*args, recentre=False),)},
         library=(lambda metric, a, b, ga, gb, n_boot, seed: __import__("smlib.metrics", fromlist=["bootstrap_ci"])
                  .bootstrap_ci(metric, a, b, n_boot=n_boot, seed=seed, groups_a=ga, groups_b=gb),))


def _matched_floor(train, train_styles, train_contents, reference, ref_styles, ref_contents, metric, repeats=5,
                   seed=0, *, match="pair", replace="when_short", fallback="content", ddof=0, same_seed=False):
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(repeats):
        if same_seed:
            rng = np.random.default_rng(seed)
        picks = np.empty(len(reference), np.int64)
        for s, c in set(zip(ref_styles.tolist(), ref_contents.tolist())):
            want = np.flatnonzero((ref_styles == s) & (ref_contents == c))
            if match == "pair":
                pool = np.flatnonzero((train_styles == s) & (train_contents == c))
            elif match == "style":
                pool = np.flatnonzero(train_styles == s)
            else:
                pool = np.arange(len(train))
            if len(pool) == 0:
                pool = np.flatnonzero(train_contents == c if fallback == "content" else train_styles == s)
            with_replacement = True if replace == "always" else len(pool) < len(want)
            picks[want] = rng.choice(pool, len(want), replace=with_replacement)
        values.append(metric(train[picks], reference))
    return float(np.mean(values)), float(np.std(values, ddof=ddof))


register(exercises.check_matched_floor,
         right=[(_matched_floor,)],
         wrong={"random training rows (labels not matched)": (lambda *a: _matched_floor(*a, match="none"),),
                "matching the style only": (lambda *a: _matched_floor(*a, match="style"),),
                "always with replacement": (lambda *a: _matched_floor(*a, replace="always"),),
                "unseen pairs fall back to the same style": (lambda *a: _matched_floor(*a, fallback="style"),),
                "std with ddof=1": (lambda *a: _matched_floor(*a, ddof=1),),
                "the same draw in every repeat": (lambda *a: _matched_floor(*a, same_seed=True),)},
         library=(lambda train, ts, tc, ref, rs, rc, metric, repeats, seed:
                  __import__("smlib.metrics", fromlist=["matched_real_floor"])
                  .matched_real_floor(train, ref, (ts, tc), (rs, rc), seed=seed, repeats=repeats, metric=metric),))


# ----------------------------------------------------------------------------------------------
# notebooks/08
# ----------------------------------------------------------------------------------------------


def _new_variant(data, classifiers, out_dir, budget, steps, *, variant="full", change=None, honour_steps=True,
                 windows="unpadded", own_classifiers=False, dump=True):
    from smlib import ablation
    from smlib.evaluate import evaluate_model
    from smlib.runs import load_run
    from smlib.train import train

    cfg = ablation.variant_config(variant, budget, seed=0, max_steps=steps if honour_steps else None)
    change = {"foot_skate": 0.0} if change is None else change
    cfg = dataclasses.replace(cfg, losses=dataclasses.replace(cfg.losses, **change))
    train(cfg, data, out_dir, progress=False)
    return evaluate_model(load_run(out_dir), data, None if own_classifiers else classifiers,
                          n_samples=budget.n_samples, sampling_steps=budget.sampling_steps, seed=0,
                          n_boot=budget.n_boot, windows=windows, say=lambda message: None,
                          features_path=out_dir / "features.npz" if dump else None)


register(exercises.check_new_variant,
         right=[(_new_variant,)],
         wrong={"the existing no_physical variant (velocity and acceleration off too)":
                    (lambda *a: _new_variant(*a, variant="no_physical", change={}),),
                "the foot-contact term switched off instead": (lambda *a: _new_variant(*a, change={"use_foot": False}),),
                "the budget's steps instead of the requested ones": (lambda *a: _new_variant(*a, honour_steps=False),),
                "scored against every held-out window, padded ones included": (lambda *a: _new_variant(*a, windows="all"),),
                "scored with classifiers of its own": (lambda *a: _new_variant(*a, own_classifiers=True),),
                "no features dumped": (lambda *a: _new_variant(*a, dump=False),)},
         library=(lambda data, classifiers, out_dir, budget, steps: __import__("smlib.ablation", fromlist=["x"])
                  .run_ablation(budget, data, out_dir, variants=("no_physical",), max_steps=steps, progress=False),))


def _ratio_interval(generated, reference, real, groups, real_groups, metric, n_boot=200, seed=0, *, level=0.95,
                    paired=True, real_too=True, rows=False, normal=False, centre="median"):
    rng = np.random.default_rng(seed)
    point = metric(generated, real) / metric(reference, real)
    clips = np.union1d(groups, real_groups)
    take = lambda g, drawn: np.concatenate([np.flatnonzero(g == c) for c in drawn])
    logs = []
    for _ in range(n_boot):
        drawn = clips[rng.integers(0, len(clips), len(clips))]
        if rows:
            pairs, other, r = (rng.integers(0, len(generated), len(generated)),) * 2 + (rng.integers(0, len(real), len(real)),)
        else:
            pairs = take(groups, drawn)
            other = pairs if paired else take(groups, clips[rng.integers(0, len(clips), len(clips))])
            r = take(real_groups, drawn) if real_too else np.arange(len(real))
        logs.append(np.log(metric(generated[pairs], real[r])) - np.log(metric(reference[other], real[r])))
    logs = np.array(logs)
    if normal:
        spread = 1.959964 * logs.std(ddof=1)
        return point, point * np.exp(-spread), point * np.exp(spread)
    logs -= (np.median(logs) if centre == "median" else logs.mean()) - np.log(point)
    tail = 100 * (1 - level) / 2
    low, high = np.exp(np.percentile(logs, [tail, 100 - tail]))
    return float(point), float(low), float(high)


register(exercises.check_ratio_interval,
         right=[(_ratio_interval,)],
         wrong={"a 90% interval": (lambda *a: _ratio_interval(*a, level=0.90),),
                "one-sided resample (the real set kept whole)": (lambda *a: _ratio_interval(*a, real_too=False),),
                "unpaired (the two models' rows drawn independently)": (lambda *a: _ratio_interval(*a, paired=False),),
                "normal approximation of the log-ratio": (lambda *a: _ratio_interval(*a, normal=True),),
                "resampling windows instead of clips": (lambda *a: _ratio_interval(*a, rows=True),),
                "re-centred on the mean instead of the median": (lambda *a: _ratio_interval(*a, centre="mean"),)},
         library=(lambda gen, ref, real, groups, real_groups, metric, n_boot, seed:
                  __import__("smlib.ablation", fromlist=["ratio_interval"]).ratio_interval(
                      gen, ref, real, n_boot=n_boot, seed=seed, groups=groups, real_groups=real_groups),))


# ----------------------------------------------------------------------------------------------
# notebooks/09
# ----------------------------------------------------------------------------------------------


def _clip_predictions(classifiers, clips, *, how="mean", mode="eval", windows="all"):
    from smlib.classifiers import classifier_input
    from smlib.windows import make_windows

    cut = [make_windows(c)[:1] if windows == "first" else make_windows(c) for c in clips]
    bounds = np.cumsum([0] + [len(w) for w in cut])
    x = classifier_input(classifiers.normalizer, np.concatenate(cut))
    labels = []
    for net in (classifiers.content, classifiers.style):
        with torch.no_grad():
            logits = (net.eval() if mode == "eval" else net.train())(x)
        scores = torch.softmax(logits, -1).numpy() if how != "logits" else logits.numpy()
        if how == "vote":
            labels.append(np.array([np.bincount(scores[a:b].argmax(-1), minlength=scores.shape[1]).argmax()
                                    for a, b in zip(bounds[:-1], bounds[1:])]))
        else:
            labels.append(np.array([scores[a:b].mean(0).argmax() for a, b in zip(bounds[:-1], bounds[1:])]))
    return tuple(labels)


register(exercises.check_clip_predictions,
         right=[(_clip_predictions,)],
         wrong={"a majority vote of the windows": (lambda c, clips: _clip_predictions(c, clips, how="vote"),),
                "mean logits instead of mean probabilities": (lambda c, clips: _clip_predictions(c, clips, how="logits"),),
                "dropout left on (training mode)": (lambda c, clips: _clip_predictions(c, clips, mode="train"),),
                "the first window only": (lambda c, clips: _clip_predictions(c, clips, windows="first"),),
                "content and style swapped": (lambda c, clips: _clip_predictions(c, clips)[::-1],)},
         library=(lambda classifiers, clips: __import__("smlib.evaluate", fromlist=["x"]).clip_predictions(classifiers, clips),))


def _leave_style_out(data, style, *, refit=True, move=True, validation=True, copy=True, rename=True):
    from smlib.normalize import Normalizer
    from smlib.windows import window_clips
    from smlib.xia import STYLES

    if style not in STYLES:
        raise ValueError(f"unknown style {style!r}")
    label = STYLES.index(style)
    split = np.where(data.clip_styles == label, "heldout" if move else "dropped", data.clip_split)
    train = data.train.subset(data.train.styles != label)
    kept_validation = data.validation.subset(data.validation.styles != label) if validation else data.validation
    heldout = window_clips(data.clips, data.clip_styles, data.clip_contents, np.flatnonzero(split == "heldout"),
                           data.quaternion_signs)
    normalizer = Normalizer.fit(train.windows, data.normalizer.std_floor) if refit else data.normalizer
    changes = dict(clip_split=split, train=train, validation=kept_validation, heldout=heldout, normalizer=normalizer,
                   split_rule=f"{data.split_rule}-without-{style}" if rename else data.split_rule)
    if copy:
        return dataclasses.replace(data, **changes)
    for key, value in changes.items():
        setattr(data, key, value)
    return data


register(exercises.check_leave_style_out,
         right=[(_leave_style_out,)],
         wrong={"the normaliser kept (fitted with the left-out style)": (lambda d, s: _leave_style_out(d, s, refit=False),),
                "the style's clips dropped, not held out": (lambda d, s: _leave_style_out(d, s, move=False),),
                "validation windows of the style kept": (lambda d, s: _leave_style_out(d, s, validation=False),),
                "the data changed in place": (lambda d, s: _leave_style_out(d, s, copy=False),),
                "split_rule not renamed": (lambda d, s: _leave_style_out(d, s, rename=False),)},
         library=(lambda data, style: __import__("smlib.data", fromlist=["PreparedData"]).PreparedData.from_clips(
             [n for n, st in zip(data.clip_names, data.clip_styles) if st != __import__("smlib.xia", fromlist=["x"]).STYLES.index(style)],
             [c for c, st in zip(data.clips, data.clip_styles) if st != __import__("smlib.xia", fromlist=["x"]).STYLES.index(style)]),))


# ----------------------------------------------------------------------------------------------
# Answers that do no work: the library function reached by another name
# ----------------------------------------------------------------------------------------------

import functools  # noqa: E402
import importlib  # noqa: E402


def _smlib(dotted: str) -> Any:
    """The object at a dotted path, looked up now (as a notebook cell before the check would)."""
    module, _, name = dotted.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except ModuleNotFoundError:
        owner, _, attribute = module.rpartition(".")
        return getattr(getattr(importlib.import_module(owner), attribute), name)


def no_work(check: Callable[..., None], dotted: str, call: Callable[..., Any] | None = None,
            bound: Callable[[], Any] | None = None) -> None:
    """Register the answers that hand the check the library function ``dotted`` under another name.

    ``call(library, *args)`` adapts the library callable to the exercise's signature (None: it has
    the exercise's signature already, so the plain alias is an answer). ``bound()`` makes, now, a
    bound method that does the work, for a method of an object built in an earlier cell; it is
    called as ``call(bound_method, *args)``. Each answer must fail: the library function is
    switched off at its code, whatever holds it.
    """
    library = _smlib(dotted)
    adapt = call if call is not None else (lambda f, *a, **k: f(*a, **k))

    def default_argument(*args: Any, _library: Any = library, **kwargs: Any) -> Any:
        return adapt(_library, *args, **kwargs)

    alias = ("an alias of the library function" if call is None else
             "the library function under another name, adapted to the exercise's signature")
    answers = {alias: (library if call is None else (lambda *a, **k: adapt(library, *a, **k)),),
               "the library function in a default argument": (default_argument,),
               "functools.partial of the library function": (functools.partial(adapt, library),),
               "the library function in a closure": ((lambda f: lambda *a, **k: adapt(f, *a, **k))(library),)}
    if bound is not None:
        method = bound()
        answers["a bound method saved in an earlier cell"] = (lambda *a, **k: adapt(method, *a, **k),)
    EXERCISES[check.__name__]["no_work"] = answers


def _built_diffusions() -> dict[tuple, Any]:
    from smlib.diffusion import Diffusion

    return {args: Diffusion(*args) for args in ((), ("linear", 25), ("linear", 1000))}


_BUILT = _built_diffusions()  # built before any check runs, as a notebook's earlier cell would


def _diffusion(*args: Any) -> Any:
    return _BUILT[args]


def _schedule_of(make: Any, kind: str, T: int) -> dict:
    d = make(kind, T)
    return {"betas": d.betas, "alphas": d.alphas, "alphas_cumprod": d.alphas_cumprod, "snr": d.snr()}


def _posterior_of(make: Any, betas: Any) -> tuple:
    d = make("linear", len(betas))
    return d.posterior_mean_coef1, d.posterior_mean_coef2, d.posterior_variance


def _guided_by(guidance: Any, p_c: Any, p_s: Any, p_n: Any, ws: float, wc: float) -> Any:
    table = {0: p_c, 1: p_s, 2: p_n}

    def model(x, t, style, content):
        return table[0 if (style[0] == 0 and content[0] == 0) else 1 if style[0] == 1 else 2]

    labels = torch.zeros(len(p_c), dtype=torch.long)
    if isinstance(guidance, type):
        return guidance(model, ws, wc, null_style=1, null_content=1)(p_c, torch.zeros(len(p_c)), style=labels,
                                                                      content=labels)
    guidance.__self__.model, guidance.__self__.style_scale, guidance.__self__.content_scale = model, ws, wc
    return guidance(p_c, torch.zeros(len(p_c)), style=labels, content=labels)


def _saved_guidance() -> Any:
    from smlib.diffusion import ClassifierFreeGuidance

    return ClassifierFreeGuidance(lambda *a, **k: None, 0.0, 0.0, null_style=1, null_content=1).forward


def _saved_denoiser() -> Any:
    from smlib.models import Denoiser, ModelConfig

    return Denoiser(ModelConfig(prediction="x0", preconditioning="edm"), _diffusion()).preconditioning


def _saved_ema() -> Any:
    from smlib.train import EMA

    return EMA(torch.nn.Linear(1, 1, bias=False), 0.9999).update


def _decay_by(update: Any, n: int, decay: float) -> float:
    from smlib.train import EMA

    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(0.0)
    ema = EMA(net, decay) if update is EMA else update.__self__
    ema.decay = decay
    with torch.no_grad():
        ema.model.weight.fill_(0.0)
        net.weight.fill_(1.0)
    (ema.update if update is EMA else update)(net, n)
    return 1 - float(ema.model.weight)


def _train_steps_with(make_ema: Any, model, ema, batches, optimizer, diffusion, decay, generator):
    averaged = make_ema(model, decay)
    return _nb05_train_steps(model, list(averaged.model.parameters()), batches, optimizer, diffusion, decay, generator)


no_work(exercises.check_schedules, "smlib.diffusion.Diffusion", _schedule_of)
no_work(exercises.check_q_sample, "smlib.diffusion.Diffusion.q_sample",
        lambda q, x0, t, noise, betas: q(_diffusion(), x0, t, noise) if not hasattr(q, "__self__") else q(x0, t, noise),
        bound=lambda: _diffusion().q_sample)
no_work(exercises.check_snr_crossing, "smlib.diffusion.Diffusion.snr",
        lambda snr, betas: int(torch.nonzero((snr(_diffusion()) if not hasattr(snr, "__self__") else snr()) < 1)[0]),
        bound=lambda: _diffusion().snr)
no_work(exercises.check_windows, "smlib.windows.make_windows",
        lambda make, clip: (make(clip), __import__("smlib.windows", fromlist=["x"]).padded_windows(len(clip))))
no_work(exercises.check_contacts, "smlib.features.foot_contacts")
no_work(exercises.check_quat_mul, "smlib.rotations.quat_mul")
no_work(exercises.check_posterior, "smlib.diffusion.Diffusion", _posterior_of)
no_work(exercises.check_ddpm_sample, "smlib.diffusion.Diffusion.ddpm_sample",
        lambda sample, model, shape, betas, generator: (
            sample(_diffusion("linear", len(betas)), model, shape, generator=generator, dtype=torch.float64, clip_x0=None)
            if not hasattr(sample, "__self__") else sample(model, shape, generator=generator, dtype=torch.float64,
                                                          clip_x0=None)).x0,
        bound=lambda: _diffusion("linear", 25).ddpm_sample)
no_work(exercises.check_guided, "smlib.diffusion.ClassifierFreeGuidance", _guided_by, bound=_saved_guidance)
no_work(exercises.check_resblock, "smlib.models.ResBlock")
no_work(exercises.check_preconditioning, "smlib.models.Denoiser.preconditioning",
        lambda pre, alpha_bar, s: tuple(c.reshape(-1) for c in pre(torch.arange(len(alpha_bar))))
        if hasattr(pre, "__self__") else _library_preconditioning(alpha_bar, s),
        bound=_saved_denoiser)
no_work(exercises.check_timestep_embedding, "smlib.models.timestep_embedding")
no_work(exercises.check_total_loss, "smlib.losses.total_loss", lambda total, terms, weights: total(terms, weights)[0])
no_work(exercises.check_acceleration_loss, "smlib.losses.acceleration_loss")
no_work(exercises.check_foot_skate, "smlib.losses.foot_skate_loss")
no_work(exercises.check_ema_decay, "smlib.train.EMA", _decay_by, bound=_saved_ema)
no_work(exercises.check_train_steps, "smlib.train.EMA", _train_steps_with)
no_work(exercises.check_ddim_step, "smlib.diffusion.Diffusion.ddim_step",
        lambda step, x_t, t, t_next, x0_hat, alpha_bar: (step(x_t, t, t_next, x0_hat) if hasattr(step, "__self__")
                                                          else step(_diffusion(), x_t, t, t_next, x0_hat)),
        bound=lambda: _diffusion().ddim_step)
no_work(exercises.check_sdedit, "smlib.editing.style_transfer",
        lambda transfer, model, x0, t0, steps, alpha_bar, noise, **cond: transfer(
            model.diffusion, model, x0, t0, sampling_steps=steps, noise=noise, clip_x0=None, **cond).x0)
no_work(exercises.check_hold_known, "smlib.diffusion.Diffusion.q_sample",
        lambda q, x, known, mask, alpha_bar_s, noise: torch.lerp(x, known, mask) if alpha_bar_s is None else torch.lerp(
            x, (q if hasattr(q, "__self__") else functools.partial(q, _diffusion()))(
                known, int(torch.argmin((_diffusion().alphas_cumprod - alpha_bar_s).abs())), noise), mask),
        bound=lambda: _diffusion().q_sample)
no_work(exercises.check_fid, "smlib.metrics.fid")
no_work(exercises.check_clip_bootstrap, "smlib.metrics.bootstrap_ci",
        lambda ci, metric, a, b, ga, gb, n_boot, seed: ci(metric, a, b, n_boot=n_boot, seed=seed, groups_a=ga,
                                                          groups_b=gb))
no_work(exercises.check_matched_floor, "smlib.metrics.matched_real_floor",
        lambda floor, train, ts, tc, ref, rs, rc, metric, repeats, seed: floor(train, ref, (ts, tc), (rs, rc), seed=seed,
                                                                                repeats=repeats, metric=metric))
no_work(exercises.check_new_variant, "smlib.ablation.run_ablation",
        lambda run, data, classifiers, out_dir, budget, steps: run(budget, data, out_dir, variants=("no_physical",),
                                                                   max_steps=steps, progress=False))
no_work(exercises.check_ratio_interval, "smlib.ablation.ratio_interval",
        lambda ratio, gen, ref, real, groups, real_groups, metric, n_boot, seed: ratio(
            gen, ref, real, n_boot=n_boot, seed=seed, groups=groups, real_groups=real_groups))
no_work(exercises.check_clip_predictions, "smlib.evaluate.clip_predictions")
no_work(exercises.check_leave_style_out, "smlib.data.PreparedData.from_clips",
        lambda from_clips, data, style: from_clips(
            [n for n, st in zip(data.clip_names, data.clip_styles) if st != __import__("smlib.xia", fromlist=["x"]).STYLES.index(style)],
            [c for c, st in zip(data.clips, data.clip_styles) if st != __import__("smlib.xia", fromlist=["x"]).STYLES.index(style)]))



# ----------------------------------------------------------------------------------------------
# Derivations, tests, designs and predictions (one exercise per notebook)
# ----------------------------------------------------------------------------------------------


def _axis_quat(axis: str, degrees: float) -> np.ndarray:
    half = np.radians(degrees) / 2
    q = np.zeros(4)
    q[0], q["xyz".index(axis) + 1] = np.cos(half), np.sin(half)
    return q


def _matrix_fk(rotations, root, offsets, parents):
    """A slow reference written in the test: rotation matrices composed down the chain."""
    def matrix(q):
        w, x, y, z = q / np.linalg.norm(q)
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    out = np.zeros((*rotations.shape[:2], 3))
    for f in range(rotations.shape[0]):
        glob = {}
        for j, p in enumerate(parents):
            if p < 0:
                glob[j], out[f, j] = matrix(rotations[f, j]), root[f]
            else:
                glob[j] = glob[p] @ matrix(rotations[f, j])
                out[f, j] = out[f, p] + glob[p] @ offsets[j]
    return out


def _fk_test(fk, *, hand=True, random=True, rotate_children=True, translate=True, lengths_only=False,
             shape_only=False):
    parents = [-1, 0, 1, 2, 1]
    offsets = np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    if shape_only:
        got = fk(np.tile([1.0, 0, 0, 0], (2, 5, 1)), np.zeros((2, 3)), offsets, parents)
        assert np.shape(got) == (2, 5, 3), "wrong shape"
        return
    if hand:  # root at (1, 2, 3) turned 90 degrees about y, joint 1 turned 90 degrees about z
        rotations = np.tile([1.0, 0, 0, 0], (1, 5, 1))
        rotations[0, 0] = _axis_quat("y", 90)
        if rotate_children:
            rotations[0, 1] = _axis_quat("z", 90)
        root = np.array([[1.0, 2, 3]]) if translate else np.zeros((1, 3))
        expected = _matrix_fk(rotations, root, offsets, parents)
        assert np.allclose(fk(rotations, root, offsets, parents), expected, atol=1e-9), "hand-made pose wrong"
    if random:
        rng = np.random.default_rng(0)
        rotations = rng.normal(size=(3, 5, 4))
        if not rotate_children:
            rotations[:, 1:] = [1.0, 0, 0, 0]
        root = rng.normal(size=(3, 3)) if translate else np.zeros((3, 3))
        got = fk(rotations, root, offsets, parents)
        if lengths_only:
            for j, p in enumerate(parents[1:], start=1):
                assert np.allclose(np.linalg.norm(got[:, j] - got[:, p], axis=-1), np.linalg.norm(offsets[j])), "bones"
            return
        assert np.allclose(got, _matrix_fk(rotations, root, offsets, parents), atol=1e-9), "random poses wrong"


def _library_fk_test(fk):
    from smlib.kinematics import forward_kinematics

    rotations = np.random.default_rng(0).normal(size=(2, 3, 4))
    offsets = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    expected = forward_kinematics(rotations, np.zeros((2, 3)), offsets, [-1, 0, 1])
    assert np.allclose(fk(rotations, np.zeros((2, 3)), offsets, [-1, 0, 1]), expected)


register(exercises.check_fk_test,
         right=[(_fk_test,), (lambda fk: _fk_test(fk, hand=False),)],
         wrong={"checks the shape only": (lambda fk: _fk_test(fk, shape_only=True),),
                "bone lengths only (every bug keeps them)": (lambda fk: _fk_test(fk, hand=False, lengths_only=True),),
                "only the root rotated": (lambda fk: _fk_test(fk, rotate_children=False),),
                "the root left at the origin": (lambda fk: _fk_test(fk, translate=False, rotate_children=False),)},
         library=(_library_fk_test,))


def _jump(betas, s, t, *, sqrt=True, from_zero=False, difference=False, shift=0):
    alpha_bar = torch.cumprod(1 - betas.double(), 0)
    at = alpha_bar[t]
    as_ = torch.tensor(1.0, dtype=torch.float64) if s < 0 else alpha_bar[min(s + shift, len(betas) - 1)]
    if from_zero:
        as_ = torch.tensor(1.0, dtype=torch.float64)
    ratio = at / as_
    scale = (at - as_ + 1) if difference else ratio
    return (scale.sqrt() if sqrt else scale), (1 - ratio).sqrt()


register(exercises.check_jump,
         right=[(_jump,)],
         wrong={"q(x_t | x_0) whatever s is": (lambda b, s, t: _jump(b, s, t, from_zero=True),),
                "scale without the square root": (lambda b, s, t: _jump(b, s, t, sqrt=False),),
                "alpha_bar_t - alpha_bar_s for the scale": (lambda b, s, t: _jump(b, s, t, difference=True),),
                "alpha_bar of the step after s": (lambda b, s, t: _jump(b, s, t, shift=1),)},
         library=(lambda betas, s, t: (__import__("smlib.diffusion", fromlist=["Diffusion"]).Diffusion("linear", len(betas))
                                       .alphas_cumprod[t].sqrt(), 0.0),))


def _loss_weights(alpha_bar, *, eps="snr", v="one_plus_snr"):
    snr = alpha_bar / (1 - alpha_bar)
    table = {"snr": snr, "inverse": 1 / snr, "sqrt": snr.sqrt(), "one_plus_snr": 1 + snr, "one": torch.ones_like(snr),
             "alpha_bar": alpha_bar}
    return table[eps], table[v]


register(exercises.check_loss_weights,
         right=[(_loss_weights,), (lambda ab: (ab / (1 - ab), 1 / (1 - ab)),)],
         wrong={"1 / SNR for eps": (lambda ab: _loss_weights(ab, eps="inverse"),),
                "sqrt(SNR) for eps": (lambda ab: _loss_weights(ab, eps="sqrt"),),
                "SNR for v too": (lambda ab: _loss_weights(ab, v="snr"),),
                "v as good as x0 (weight 1)": (lambda ab: _loss_weights(ab, v="one"),)},
         library=(lambda ab: (__import__("smlib.diffusion", fromlist=["Diffusion"]).Diffusion().snr(), 1 + ab),))


def _block_parameters(c_in, c_out, cond_dim, *, biases=True, film_double=True, skip=True, norms=True):
    conv = 3 * c_in * c_out + 3 * c_out * c_out + (2 * c_out if biases else 0)
    film = (2 if film_double else 1) * c_out * (cond_dim + (1 if biases else 0))
    norm = 2 * c_in + 2 * c_out if norms else 0
    shortcut = c_out * c_in + (c_out if biases else 0) if skip and c_in != c_out else 0
    return conv + film + norm + shortcut


def _receptive_field(layers, *, strides=True, own_stride=False):
    field, jump = 1, 1
    for kernel, stride in layers:
        if own_stride:
            jump *= stride if strides else 1
        field += (kernel - 1) * jump
        if not own_stride:
            jump *= stride if strides else 1
    return field


def _library_block_parameters(c_in, c_out, cond_dim):
    from smlib.models import ResBlock

    return sum(p.numel() for p in ResBlock(c_in, c_out, cond_dim, 4).parameters())


register(exercises.check_block_facts,
         right=[(_block_parameters, _receptive_field)],
         wrong={"no biases counted": (lambda *a: _block_parameters(*a, biases=False), _receptive_field),
                "FiLM gives one number per channel": (lambda *a: _block_parameters(*a, film_double=False), _receptive_field),
                "no skip conv when the widths differ": (lambda *a: _block_parameters(*a, skip=False), _receptive_field),
                "strides ignored": (_block_parameters, lambda l: _receptive_field(l, strides=False)),
                "each layer's own stride counted": (_block_parameters, lambda l: _receptive_field(l, own_stride=True))},
         library=(_library_block_parameters, _receptive_field))


def _ground(feet, floor, *, how="squared", axis=1, sign=1.0, reduce="mean"):
    depth = sign * (floor - feet[..., axis])
    table = {"squared": depth.clamp(min=0).square(), "hinge": torch.relu(depth), "abs": depth.abs(),
             "softplus": torch.nn.functional.softplus(depth), "step": (depth > 0).to(feet.dtype) + 0 * depth}
    value = table[how]
    return value.mean() if reduce == "mean" else value.sum()


register(exercises.check_ground_penalty,
         right=[(_ground,), (lambda f, fl: _ground(f, fl, how="hinge"),)],
         wrong={"|y - floor| (punishes every lifted foot)": (lambda f, fl: _ground(f, fl, how="abs"),),
                "softplus (not zero above the floor)": (lambda f, fl: _ground(f, fl, how="softplus"),),
                "feet above the floor punished (sign flipped)": (lambda f, fl: _ground(f, fl, sign=-1.0),),
                "a count of sunk feet (no gradient)": (lambda f, fl: _ground(f, fl, how="step"),),
                "a sum over the batch": (lambda f, fl: _ground(f, fl, reduce="sum"),),
                "the z axis taken as up": (lambda f, fl: _ground(f, fl, axis=2),)},
         library=(lambda f, fl: __import__("smlib.losses", fromlist=["foot_skate_loss"]).foot_skate_loss(
             f, torch.ones(f.shape[0], 4, f.shape[1], dtype=f.dtype)),))


class _RecordingModel(torch.nn.Module):
    """eps_hat = W x_t + c (over channels), remembering the inputs of its last call."""

    def __init__(self, channels: int = 3):
        super().__init__()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            self.weight = torch.nn.Parameter(0.3 * torch.randn(channels, channels, dtype=torch.float64))
            self.bias = torch.nn.Parameter(0.1 * torch.randn(channels, 1, dtype=torch.float64))
        self.seen = []

    def forward(self, x_t, t):
        self.seen.append((x_t.detach().clone(), t.clone()))
        return torch.einsum("ij,bjt->bit", self.weight, x_t) + self.bias


def _train_step_test(train_step, *, replay=True, two_steps=True, ema=True, target=True, decay_check=True):
    T, decay, lr = 50, 0.9, 0.1
    alpha_bar = torch.cumprod(1 - torch.linspace(1e-3, 0.2, T, dtype=torch.float64), 0)
    x0 = torch.randn(4, 3, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    model = _RecordingModel()
    start = [p.detach().clone() for p in model.parameters()]
    averaged = [p.detach().clone() for p in model.parameters()]
    optimizer = torch.optim.SGD(model.parameters(), lr=lr)
    draws = torch.Generator().manual_seed(2)
    for step in range(2 if two_steps else 1):
        before = [p.detach().clone() for p in model.parameters()]
        loss = train_step(model, averaged, x0, optimizer, alpha_bar, decay, torch.Generator().manual_seed(3 + step))
        draws = torch.Generator().manual_seed(3 + step)
        t = torch.randint(0, T, (4,), generator=draws)
        noise = torch.randn(x0.shape, generator=draws)
        x_t = alpha_bar[t].sqrt()[:, None, None] * x0 + (1 - alpha_bar[t]).sqrt()[:, None, None] * noise
        seen_x, seen_t = model.seen[-1]
        if replay:
            assert torch.equal(seen_t, t), "the model was not given the drawn timesteps"
            assert torch.allclose(seen_x, x_t), "x_t is not sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise"
        weight, bias = (p.detach().clone().requires_grad_() for p in before)
        eps_hat = torch.einsum("ij,bjt->bit", weight, seen_x) + bias
        wanted = (eps_hat - (noise if target else x0)).square().mean()
        wanted.backward()
        assert abs(loss - wanted.item()) < 1e-9, "the returned loss is not mean((eps_hat - noise)^2)"
        for p, b, g in zip(model.parameters(), before, (weight.grad, bias.grad)):
            assert torch.allclose(p.detach(), b - lr * g), "the step did not use this step's gradient alone"
        if ema:
            for i, p in enumerate(model.parameters()):
                start[i] = (decay if decay_check else 1 - decay) * start[i] + (1 - (decay if decay_check else 1 - decay)) \
                    * p.detach()
                assert torch.allclose(averaged[i], start[i]), "the EMA is not decay e + (1 - decay) p after the step"


def _library_train_step_test(train_step):
    from smlib.train import loss_terms

    loss_terms(None, None, None)


register(exercises.check_train_step_test,
         right=[(_train_step_test,)],
         wrong={"no replay of the draws": (lambda s: _train_step_test(s, replay=False),),
                "one step only": (lambda s: _train_step_test(s, two_steps=False),),
                "the EMA not checked": (lambda s: _train_step_test(s, ema=False),),
                "the test's EMA keeps 1 - decay": (lambda s: _train_step_test(s, decay_check=False),)},
         library=(_library_train_step_test,))


def _choose_t0(records, method, ceiling, *, same=False, pick="f1", at_least=True, fallback=None, ties="small"):
    table = {}
    for r in records:
        if r["method"] == method and (same or not r["same_style"]):
            table.setdefault(r["t0"], []).append(r)
    scored = []
    for t0, rows in sorted(table.items()):
        hit = sum(r["style_correct"] for r in rows) / len(rows)
        kept = sum(r["contact_f1"] for r in rows) / len(rows)
        scored.append((t0, hit, kept))
    ok = [s for s in scored if (s[1] >= ceiling if at_least else s[1] > ceiling)]
    if not ok:
        return max(scored, key=lambda s: s[1])[0] if fallback == "most_style" else None
    if pick == "style":
        return max(ok, key=lambda s: s[1])[0]
    best = max(s[2] for s in ok)
    chosen = [s[0] for s in ok if s[2] == best]
    return min(chosen) if ties == "small" else max(chosen)


def _library_choose_t0(records, method, ceiling):
    from smlib.evaluate import evaluate_transfer

    return evaluate_transfer(None, None)


register(exercises.check_choose_t0,
         right=[(_choose_t0,)],
         wrong={"same-style transfers counted": (lambda *a: _choose_t0(*a, same=True),),
                "the most style, not the most footfalls": (lambda *a: _choose_t0(*a, pick="style"),),
                "the most style when none reaches the ceiling": (lambda *a: _choose_t0(*a, fallback="most_style"),),
                "a tie goes to the larger t0": (lambda *a: _choose_t0(*a, ties="large"),)},
         library=(_library_choose_t0,))


def _expected_fid(mu1, s1, mu2, s2, n, *, bias=True, c4=True, squared=True, ddof=1):
    from scipy.special import gammaln

    df = n - 1
    c = float(np.exp(gammaln(n / 2) - gammaln(df / 2)) * np.sqrt(2 / df)) if c4 else 1.0
    scale = np.sqrt((n - ddof) / (n - 1))  # E[std with this ddof] / E[std with ddof=1]
    c *= 1 / scale if ddof == 0 else 1.0
    mean_term = (mu1 - mu2) ** 2 + ((s1**2 + s2**2) / n if bias else 0.0)
    var = (s1**2 + s2**2) * ((n - 1) / n if ddof == 0 else 1.0)
    return mean_term + var - 2 * (c * c if squared else c) * s1 * s2 * (1.0 if ddof == 1 else (n - 1) / n)


register(exercises.check_fid_expectation,
         right=[(_expected_fid,)],
         wrong={"the population FID (no bias)": (lambda *a: _expected_fid(*a, bias=False, c4=False),),
                "only the mean term biased": (lambda *a: _expected_fid(*a, c4=False),),
                "E[s1 s2] with one factor c4": (lambda *a: _expected_fid(*a, squared=False),),
                "the sample std with ddof=0": (lambda *a: _expected_fid(*a, ddof=0),)},
         library=(lambda mu1, s1, mu2, s2, n: __import__("smlib.metrics", fromlist=["fid"]).fid(
             np.random.default_rng(0).normal(mu1, s1, (n, 1)), np.random.default_rng(1).normal(mu2, s2, (n, 1))),))


def _seed_pairs(variant, full, half_width, *, paired=True, quantile="t", ddof=1, df_shift=-1, width=1.0):
    from scipy import stats

    if paired:
        spread = float(np.std(variant - full, ddof=ddof))
    else:
        spread = float(np.sqrt(np.var(variant, ddof=ddof) + np.var(full, ddof=ddof)))
    n = np.arange(2, 10_000)
    q = stats.t.ppf(0.975, n + df_shift) if quantile == "t" else stats.norm.ppf(0.975)
    return int(n[np.argmax(width * q * spread / np.sqrt(n) <= half_width)])


register(exercises.check_seed_pairs,
         right=[(_seed_pairs,)],
         wrong={"the two models' spreads added (pairing ignored)": (lambda *a: _seed_pairs(*a, paired=False),),
                "the normal quantile 1.96 instead of t": (lambda *a: _seed_pairs(*a, quantile="z"),),
                "the pilot's std with ddof=0": (lambda *a: _seed_pairs(*a, ddof=0),),
                "t with n degrees of freedom": (lambda *a: _seed_pairs(*a, df_shift=0),),
                "the whole width held to half_width": (lambda *a: _seed_pairs(*a, width=2.0),)},
         library=(lambda v, f, h: __import__("smlib.ablation", fromlist=["ratio_interval"]).ratio_interval(v, f),))


def _designed_betas(*, start=0.0015, end=0.999, steps=20):
    return torch.tensor(np.geomspace(start, end, steps))


def _cosine_betas(steps=20):
    u = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((u + 0.008) / 1.008 * torch.pi / 2) ** 2
    return (1 - f[1:] / f[:-1]).clamp(max=0.999)


register(exercises.check_schedule_design,
         right=[(_designed_betas,)],
         wrong={"the linear schedule scaled to 20 steps": (lambda: torch.linspace(0.005, 0.999, 20),),
                "the cosine schedule": (_cosine_betas,),
                "a chain that never reaches noise": (lambda: _designed_betas(end=0.05),),
                "the designed schedule run backwards": (lambda: _designed_betas().flip(0),),
                "40 steps": (lambda: _designed_betas(steps=40),)},
         library=(lambda: __import__("smlib.diffusion", fromlist=["cosine_beta_schedule"]).cosine_beta_schedule(20),))


def _oracle_fk_test(fk, library):
    rotations = np.random.default_rng(0).normal(size=(2, 3, 4))
    offsets, root = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.zeros((2, 3))
    assert np.allclose(fk(rotations, root, offsets, [-1, 0, 1]), library(rotations, root, offsets, [-1, 0, 1]))


no_work(exercises.check_fk_test, "smlib.kinematics.forward_kinematics", lambda library, fk: _oracle_fk_test(fk, library))
no_work(exercises.check_jump, "smlib.diffusion.Diffusion",
        lambda D, betas, s, t: (D("linear", len(betas)).alphas_cumprod[t].sqrt(), 0.0))
no_work(exercises.check_loss_weights, "smlib.diffusion.Diffusion", lambda D, ab: (D().snr(), 1 + D().snr()))
no_work(exercises.check_block_facts, "smlib.models.ResBlock",
        lambda R, c_in, c_out, cond: sum(p.numel() for p in R(c_in, c_out, cond, 4).parameters()))
EXERCISES["check_block_facts"]["no_work"] = {label: (answer[0], _receptive_field)
                                             for label, answer in EXERCISES["check_block_facts"]["no_work"].items()}
no_work(exercises.check_ground_penalty, "smlib.losses.foot_skate_loss",
        lambda f, feet, floor: f(feet, torch.ones(feet.shape[0], 4, feet.shape[1], dtype=feet.dtype)))
no_work(exercises.check_train_step_test, "smlib.train.loss_terms", lambda f, step: f(None, None, None))
no_work(exercises.check_choose_t0, "smlib.evaluate.evaluate_transfer", lambda f, records, method, ceiling: f(None, None))
no_work(exercises.check_fid_expectation, "smlib.metrics.fid",
        lambda f, mu1, s1, mu2, s2, n: f(np.random.default_rng(0).normal(mu1, s1, (n, 1)),
                                         np.random.default_rng(1).normal(mu2, s2, (n, 1))))
no_work(exercises.check_seed_pairs, "smlib.ablation.ratio_interval", lambda f, v, full, h: f(v, full))
no_work(exercises.check_schedule_design, "smlib.diffusion.cosine_beta_schedule", lambda f: f(20))
