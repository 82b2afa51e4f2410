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
