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


# ----------------------------------------------------------------------------------------------
# notebooks/02
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/03
# ----------------------------------------------------------------------------------------------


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
