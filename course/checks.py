"""The visible self-checks of the course's exercises, and the switch-off they run under.

Each ``check_*`` function runs the student's code on small fixed inputs and tests what any
correct answer must satisfy: the shapes, invariants, a limit, a tiny case worked by hand. The
exact values are the hidden tests of the same names in ``course.hidden``, which the notebooks'
check cells run between ``### BEGIN HIDDEN TESTS`` and ``### END HIDDEN TESTS`` and students do
not receive. While the student's code runs, the library functions the exercise re-implements are
**switched off** at their code (``unavailable``): calling one raises ``ExerciseError("write this
one yourself ...")`` under whatever name reaches it. A check raises ``ExerciseError`` (an
``AssertionError``) whose one-line message says what is wrong, with a hint; it returns None when
the answer passes.

``tests/test_exercises.py`` runs, for every check, the teachers' answer (it must pass), wrong
answers and answers that do no work (each must fail); ``docs/teaching.md`` explains the design.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import types
from typing import Any, Callable, Iterator

import numpy as np
import torch


class ExerciseError(AssertionError):
    """An answer that is not right yet; the one-line message says what is wrong and how to look.

    In a notebook (IPython) it is shown as that line alone, without a traceback: the check's own
    lines are not the student's business, and the expected values are not printed.
    """

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))  # one line, however the message was wrapped

    def _render_traceback_(self) -> list[str]:
        return [f"{type(self).__name__}: {self}"]


# ----------------------------------------------------------------------------------------------
# Switching library functions off while a student's answer runs
# ----------------------------------------------------------------------------------------------


def _resolve(dotted: str) -> Any:
    """``"smlib.diffusion.Diffusion.q_sample"`` -> the object stored there, as stored (a classmethod,
    staticmethod or property is returned undecorated by ``getattr``: it is looked up statically)."""
    parts = dotted.split(".")
    for split in range(len(parts) - 1, 0, -1):
        try:
            owner: Any = importlib.import_module(".".join(parts[:split]))
        except ModuleNotFoundError:
            continue
        try:
            for name in parts[split:-1]:
                owner = getattr(owner, name)
            return inspect.getattr_static(owner, parts[-1])
        except AttributeError:
            break
    raise ExerciseError(f"unavailable({dotted!r}): no such smlib function, method or class")


def _functions(dotted: str, value: Any) -> list[types.FunctionType]:
    """The Python functions whose code runs when ``value`` is called: a function (and whatever it
    wraps), the accessors of a property, the function of a classmethod or staticmethod, and for a
    class its own ``__init__``, ``__call__`` and ``forward``."""
    if isinstance(value, (classmethod, staticmethod)):
        value = value.__func__
    if isinstance(value, property):
        found = [f for f in (value.fget, value.fset, value.fdel) if f is not None]
    elif isinstance(value, type):
        found = [vars(value)[name] for name in ("__init__", "__call__", "forward") if name in vars(value)]
        found = [f.__func__ if isinstance(f, (classmethod, staticmethod)) else f for f in found]
    else:
        found = [value]
    chain = []
    for function in found:
        while isinstance(function, types.FunctionType):  # a decorator's wrapper and what it wraps
            chain.append(function)
            function = getattr(function, "__wrapped__", None)
    if not chain or any(not (f.__module__ or "").startswith("smlib") for f in chain):
        raise ExerciseError(f"unavailable({dotted!r}): not a function, method or class of smlib")
    return chain


def _switched_off_code(function: types.FunctionType, dotted: str) -> types.CodeType:
    """A code object that raises "write this one yourself", with as many free variables as
    ``function``'s closure has cells (a function's code can only be swapped for such a one)."""
    cells = [f"cell_{i}" for i in range(len(function.__code__.co_freevars))]
    message = f"write this one yourself: {dotted} is switched off while this check runs"
    body = (f"def factory({', '.join(cells)}):\n"
            f"    def {function.__name__}(*args, **kwargs):\n"
            f"        ({', '.join(cells)}{',' if cells else ''})\n"
            f"        raise __import__('sys').modules[{__name__!r}].ExerciseError({message!r})\n"
            f"    return {function.__name__}\n")
    namespace: dict[str, Any] = {}
    exec(compile(body, function.__code__.co_filename, "exec"), namespace)
    code = namespace["factory"].__code__.co_consts
    stub = next(c for c in code if isinstance(c, types.CodeType))
    return stub.replace(co_name=function.__code__.co_name, co_qualname=function.__code__.co_qualname,
                        co_filename=function.__code__.co_filename,
                        co_firstlineno=function.__code__.co_firstlineno)


@contextlib.contextmanager
def unavailable(*names: str) -> Iterator[None]:
    """Switch the named smlib functions, methods and classes (public dotted paths) off while the
    block runs.

    The code of each function is swapped for code that raises ``ExerciseError("write this one
    yourself ...")``, so the function fails under every name it is reachable by: an alias
    (``my_q = q_sample``), a re-export, a bound method saved earlier (``qs = linear.q_sample``),
    a ``functools.partial``, a closure or a default argument that holds it. A class is switched
    off by its ``__init__``, ``__call__`` and ``forward``. Everything is put back on exit, also
    when the block fails.
    """
    targets = [(dotted, function) for dotted in names for function in _functions(dotted, _resolve(dotted))]
    saved: list[tuple[types.FunctionType, types.CodeType]] = []
    try:
        for dotted, function in targets:
            if any(function is done for done, _ in saved):
                continue
            stub = _switched_off_code(function, dotted)
            saved.append((function, function.__code__))
            function.__code__ = stub
        yield
    finally:
        for function, code in reversed(saved):
            function.__code__ = code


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
        raise ExerciseError(f"{what}: expected shape {expected.shape}, got {got.shape} (hint: check which axes you "
                            "reduce over and how the inputs broadcast)")
    if not np.all(np.isfinite(got)):
        raise ExerciseError(f"{what}: got NaN or infinite values (hint: look for a division by zero, a log or "
                            "square root of a negative number)")
    if not np.allclose(got, expected, atol=atol, rtol=rtol):
        worst = np.unravel_index(np.argmax(np.abs(got - expected)), got.shape)
        raise ExerciseError(f"{what}: wrong value at index {tuple(int(i) for i in worst)}, got {got[worst]:.6g} "
                            f"(off by {np.abs(got - expected).max():.3g} at worst; hint: work this case out by hand "
                            "from the exercise's formula and compare it with your code line by line)")


def expect(condition: bool, message: str) -> None:
    """ExerciseError(message) unless ``condition``."""
    if not condition:
        raise ExerciseError(message)


def run_answer(student: Callable[..., Any], switched_off: tuple[str, ...], *args: Any, **kwargs: Any) -> Any:
    """``student(*args, **kwargs)`` with the library functions named in ``switched_off`` switched off."""
    with unavailable(*switched_off):
        return student(*args, **kwargs)


_run = run_answer


# ----------------------------------------------------------------------------------------------
# notebooks/01: the forward process
# ----------------------------------------------------------------------------------------------

_SCHEDULES = ("smlib.diffusion.linear_beta_schedule", "smlib.diffusion.cosine_beta_schedule", "smlib.diffusion.Diffusion")


# ----------------------------------------------------------------------------------------------
# notebooks/00
# ----------------------------------------------------------------------------------------------

_WINDOWING = ("smlib.windows.make_windows", "smlib.windows.window_slices", "smlib.windows.count_windows",
              "smlib.windows.padded_windows", "smlib.windows.window_clips")


def _clip_positions(names: tuple[str, ...]) -> list[np.ndarray]:
    """World joint positions ``[T, 31, 3]`` at 30 fps of some Xia clips (forward kinematics)."""
    from smlib.bvh import read_bvh
    from smlib.features import motion_to_features
    from smlib.xia import ensure_xia

    folder = ensure_xia(progress=False)
    return [motion_to_features(read_bvh(folder / f"{name}.bvh"), return_positions=True)[1] for name in names]


_CONTACT_CLIPS = ("neutral_01_000", "angry_13_000", "old_16_000", "sexy_22_000")


# ----------------------------------------------------------------------------------------------
# notebooks/02
# ----------------------------------------------------------------------------------------------

_SAMPLERS = ("smlib.diffusion.Diffusion.q_posterior", "smlib.diffusion.Diffusion.ddpm_step",
             "smlib.diffusion.Diffusion.ddpm_sample", "smlib.diffusion.Diffusion.ddim_step",
             "smlib.diffusion.Diffusion.ddim_sample", "smlib.editing.style_transfer",
             "smlib.diffusion.Diffusion.predict_x0", "smlib.diffusion.Diffusion.convert",
             "smlib.diffusion.to_x0_eps")


class _EpsModel:
    """The exact toy denoiser, hiding everything but ``model(x_t, t) -> eps_hat``."""

    def __init__(self, toy: Any):
        self._call = toy.__call__

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self._call(x_t, t)


# ----------------------------------------------------------------------------------------------
# notebooks/03
# ----------------------------------------------------------------------------------------------

_RESBLOCK = ("smlib.models.ResBlock", "smlib.models.Stage")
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


# ----------------------------------------------------------------------------------------------
# notebooks/04
# ----------------------------------------------------------------------------------------------

_TOTAL_LOSS = ("smlib.losses.total_loss", "smlib.losses.LossWeights.enabled", "smlib.losses.LossWeights.active_terms")


# ----------------------------------------------------------------------------------------------
# notebooks/05
# ----------------------------------------------------------------------------------------------


def _tiny_denoiser(seed: int) -> tuple[Any, Any]:
    """A small EDM-preconditioned x0 denoiser without heads (6 channels, 16 frames), and its diffusion."""
    from smlib.diffusion import Diffusion
    from smlib.models import Denoiser, ModelConfig

    diffusion = Diffusion("linear", 1000)
    cfg = ModelConfig(n_channels=6, n_styles=2, n_contents=2, window=16, prediction="x0", preconditioning="edm",
                      multitask=False, width=8, width_mult=(1, 2), mid_attention=False, time_dim=16, cond_dim=16,
                      head_width=8, norm_groups=4, skip_kernel=3, root_velocity=False)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = Denoiser(cfg, diffusion)
    return model, diffusion


_TRAIN_STEP = ("smlib.train.loss_terms", "smlib.train.EMA", "smlib.train.EMA.update", "smlib.train.train",
               "smlib.losses.noise_loss")


# ----------------------------------------------------------------------------------------------
# notebooks/06
# ----------------------------------------------------------------------------------------------

_DDIM = ("smlib.diffusion.Diffusion.ddim_step", "smlib.diffusion.Diffusion.ddpm_step", "smlib.diffusion.to_x0_eps",
         "smlib.diffusion.from_x0", "smlib.diffusion.Diffusion.predict_eps", "smlib.diffusion.Diffusion.convert")
_SDEDIT = ("smlib.diffusion.Diffusion.ddim_step", "smlib.editing.style_transfer",
           "smlib.diffusion.Diffusion.ddim_sample",
           "smlib.diffusion.Diffusion.q_sample", "smlib.diffusion.Diffusion.ddim_invert",
           "smlib.diffusion.Diffusion.timestep_grid",
           "smlib.diffusion.Diffusion.start_step", "smlib.editing.transfer", "smlib.diffusion.to_x0_eps")


def _toy_styles() -> tuple[Any, Any]:
    """Two 'styles' of a 2-D toy: Gaussians at (-2, 0) and (2, 0), the second coordinate the 'content'."""
    from smlib.diffusion import Diffusion
    from smlib.toy import GaussianMixtureDenoiser

    diffusion = Diffusion("linear", 1000)
    model = GaussianMixtureDenoiser(diffusion, means=[[-2.0, 0.0], [2.0, 0.0]], stds=[[0.4, 1.0]],
                                    labels=[[0, 0], [1, 0]])
    return model, diffusion


# ----------------------------------------------------------------------------------------------
# notebooks/07
# ----------------------------------------------------------------------------------------------


_FID_LIBRARY = ("smlib.metrics.fid", "smlib.metrics.frechet_distance")
_BOOTSTRAP_LIBRARY = ("smlib.metrics.bootstrap_ci", "smlib.metrics.resample_rows", "smlib.ablation.ratio_interval")


class _Recorder:
    """A metric for the bootstrap checks: it records which rows (column 0 holds a row id) each call
    saw and returns a skewed function of them, so that percentiles differ from a normal fit."""

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray, float]] = []

    def __call__(self, x: Any, y: Any) -> float:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if x.ndim != 2 or y.ndim != 2:
            raise ExerciseError(f"the metric takes two feature arrays [N, D]; got shapes {x.shape} and {y.shape}")
        value = float(np.exp(2.0 * (x[:, 1].mean() - y[:, 1].mean())) + (x[:, 2] ** 2).mean() + 0.1)
        self.calls.append((np.rint(x[:, 0]).astype(np.int64), np.rint(y[:, 0]).astype(np.int64), value))
        return value


def _grouped_set(rng: np.random.Generator, clips: np.ndarray, rows_per_clip: tuple[int, int], first_id: int,
                 dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Features ``[N, dim + 1]`` (column 0: a unique row id from ``first_id``) and each row's clip."""
    groups = np.concatenate([np.full(rng.integers(*rows_per_clip), c) for c in clips])
    rng.shuffle(groups)
    values = rng.lognormal(0.0, 0.6, size=(len(groups), dim)) * rng.choice([-1, 1], size=(len(groups), dim))
    return np.column_stack([first_id + np.arange(len(groups)), values]), groups


def _pair(got: Any, what: str, size: int = 2) -> np.ndarray:
    values = _array(got, what).reshape(-1)
    expect(values.shape == (size,), f"{what} should return {size} numbers, got {values.shape[0]}")
    expect(bool(np.all(np.isfinite(values))), f"{what} returned {values.tolist()}: a two-sided interval has two "
                                               "finite ends")
    return values


# ----------------------------------------------------------------------------------------------
# notebooks/08
# ----------------------------------------------------------------------------------------------


_STUDY: dict[str, Any] = {}  # the data and shared classifiers of check_new_variant, made once


def _study_inputs() -> tuple[Any, Any]:
    if not _STUDY:
        from smlib.classifiers import train_classifiers
        from smlib.data import load_dataset

        _STUDY["data"] = load_dataset(progress=False)
        _STUDY["classifiers"] = train_classifiers(_STUDY["data"], steps=20, seed=0)
    return _STUDY["data"], _STUDY["classifiers"]


# ----------------------------------------------------------------------------------------------
# notebooks/09
# ----------------------------------------------------------------------------------------------


def _random_classifiers(data: Any) -> Any:
    """A content and a style classifier with seeded random weights, left in TRAINING mode (dropout on),
    whose confident outputs vary from window to window, so that averaging probabilities, averaging
    logits and voting disagree."""
    from smlib.classifiers import Classifiers, MotionClassifier

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(17)
        nets = [MotionClassifier(n, feature_dim=32, width=16).train() for n in (6, 8)]
        for net in nets:  # confident, window-dependent outputs: a mean of probabilities is not one of logits
            net.head.weight.data *= 400.0
    return Classifiers(*nets, data.normalizer, data.data_hash)




#: What each of the other exercises switches off while the answer runs (public smlib names only).
_CONTACTS = ("smlib.features.foot_contacts", "smlib.features.motion_to_features")
_QUAT_MUL = ("smlib.rotations.quat_mul",)
_GUIDANCE = ("smlib.diffusion.ClassifierFreeGuidance", "smlib.diffusion.ClassifierFreeGuidance.forward")
_PRECONDITIONING = ("smlib.models.Denoiser.preconditioning", "smlib.models.Denoiser.loss_weight")
_EMBEDDING = ("smlib.models.timestep_embedding",)
_ACCELERATION = ("smlib.losses.acceleration_loss", "smlib.losses.velocity_loss")
_FOOT_SKATE = ("smlib.losses.foot_skate_loss", "smlib.metrics.foot_skating")
_EMA = ("smlib.train.EMA", "smlib.train.EMA.update")
_FLOOR = ("smlib.metrics.label_matched_indices", "smlib.metrics.matched_real_floor", "smlib.metrics.real_floor")
_VARIANT = ("smlib.ablation.run_ablation",)
_PREDICTIONS = ("smlib.evaluate.clip_predictions",)
_LEAVE_OUT = ("smlib.data.PreparedData.from_clips", "smlib.data.prepare", "smlib.data.load_dataset")
_HOLD_KNOWN = ("smlib.diffusion.Diffusion.q_sample", "smlib.diffusion.Diffusion.ddim_sample", "smlib.diffusion.Diffusion.ddpm_sample")


# ----------------------------------------------------------------------------------------------
# The visible checks: what any correct answer must satisfy (the exact values are hidden tests)
# ----------------------------------------------------------------------------------------------


def _tensor(value: Any, what: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``value`` as a finite float64 array (of ``shape``, when given)."""
    got = _array(value, what)
    expect(shape is None or got.shape == shape, f"{what}: expected shape {shape}, got {got.shape} (hint: check "
                                                "which axes you reduce over and how the inputs broadcast)")
    expect(bool(np.all(np.isfinite(got))), f"{what}: got NaN or infinite values (hint: look for a division by "
                                           "zero, a log or square root of a negative number)")
    return got


def _raises_value_error(call: Callable[[], Any], what: str) -> None:
    try:
        call()
    except ValueError:
        return
    raise ExerciseError(f"{what} should raise ValueError")


def check_schedules(schedule: Callable[[str, int], dict]) -> None:
    """``schedule(kind, T)``: four ``[T]`` entries, betas in (0, 1), alphas = 1 - betas, alpha_bar their
    running product, the SNR positive and falling; an unknown kind raises ValueError."""
    for kind in ("linear", "cosine"):
        got = _run(schedule, _SCHEDULES, kind, 100)
        expect(isinstance(got, dict), f"schedule({kind!r}, 100) should return a dict, got {type(got).__name__}")
        for key in ("betas", "alphas", "alphas_cumprod", "snr"):
            expect(key in got, f"schedule({kind!r}, 100) has no {key!r}; keys: {sorted(got)}")
        betas, alphas, alpha_bar, snr = (_tensor(got[k], f"schedule({kind!r}, 100)[{k!r}]", (100,))
                                         for k in ("betas", "alphas", "alphas_cumprod", "snr"))
        expect(bool(np.all((betas > 0) & (betas < 1))), f"{kind}: every beta must lie between 0 and 1")
        expect_close(alphas, 1 - betas, f"{kind}: alphas (1 - betas)", atol=1e-9)
        expect_close(alpha_bar, np.cumprod(alphas), f"{kind}: alphas_cumprod (the running product)", atol=1e-9)
        expect(bool(np.all(snr > 0) and np.all(np.diff(snr) < 0)), f"{kind}: the SNR must be positive and fall with t")
    _raises_value_error(lambda: _run(schedule, _SCHEDULES, "quadratic", 100), "schedule('quadratic', 100)")


def check_q_sample(q_sample: Callable[..., Any]) -> None:
    """``q_sample(x0 [B, C, T], t [B], noise, betas)``: the input's shape; without noise, each clip scaled by
    one factor in (0, 1] that shrinks as t grows."""
    betas = torch.linspace(1e-4, 0.02, 1000, dtype=torch.float64)
    x0 = torch.randn(3, 2, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    got = _tensor(_run(q_sample, (*_SCHEDULES, "smlib.diffusion.Diffusion.q_sample"), x0, torch.tensor([5, 300, 900]),
                       torch.zeros_like(x0), betas), "q_sample(x0, t, zero noise, betas)", (3, 2, 4))
    scale = (got / x0.numpy()).reshape(3, -1)
    expect(bool(np.allclose(scale, scale[:, :1], atol=1e-9)), "with zero noise each clip must be x0 times one number")
    expect(bool(np.all(scale[:, 0] > 0) and np.all(scale[:, 0] <= 1) and np.all(np.diff(scale[:, 0]) < 0)),
           "with zero noise the factor on x0 must lie in (0, 1] and shrink as t grows (hint: which alpha_bar?)")


def check_snr_crossing(crossing: Callable[[Any], int]) -> None:
    """``crossing(betas)``: on betas (0.1, 0.5, 0.9), alpha_bar is (0.9, 0.45, 0.045) and the SNR (9, 0.82,
    0.047): the first step below 1 is t = 1."""
    got = _run(crossing, (*_SCHEDULES, "smlib.diffusion.Diffusion.snr"), torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64))
    expect(int(got) == 1, f"crossing(betas = (0.1, 0.5, 0.9)) gave {got}; the SNR is (9, 0.82, 0.047)")


def check_windows(windows: Callable[[np.ndarray], tuple[Any, Any]]) -> None:
    """``windows(clip [N, C])`` -> ``(windows [K, 32, C], padded [K] bool)``: 32-frame windows that keep the
    channels, a window not marked padded being 32 consecutive frames of the clip, and a 1-frame clip
    giving one padded window."""
    rng = np.random.default_rng(0)
    for n in (1, 40, 100):
        clip = rng.normal(size=(n, 3))
        got = _run(windows, _WINDOWING, clip.copy())
        expect(isinstance(got, tuple) and len(got) == 2, "windows(clip) should return (windows, padded)")
        cut, padded = _array(got[0], "the windows"), np.asarray(got[1])
        expect(cut.ndim == 3 and cut.shape[1:] == (32, 3), f"a clip of {n} frames: windows should be [K, 32, 3], got "
                                                           f"{cut.shape}")
        expect(padded.shape == (len(cut),), f"a clip of {n} frames: one padded flag per window, got {padded.shape}")
        for window, flag in zip(cut, padded.astype(bool)):
            if not flag:
                starts = [s for s in range(n - 31) if np.array_equal(clip[s:s + 32], window)]
                expect(bool(starts), f"a clip of {n} frames: a window marked unpadded is not 32 frames of the clip")
        expect(n > 1 or (len(cut) == 1 and bool(padded[0])), "a 1-frame clip should give one padded window")


def check_contacts(contacts: Callable[[np.ndarray], Any]) -> None:
    """``contacts(positions [T, 31, 3])`` -> ``[T, 4]`` of 0/1: a body standing still is in contact
    everywhere, one moving a metre per frame nowhere."""
    still = np.ones((10, 31, 3))
    switched = _CONTACTS
    got = _tensor(_run(contacts, switched, still.copy()), "contacts of a still body", (10, 4))
    expect(bool(np.all(got == 1)), "a body standing still should have every foot joint in contact")
    moving = still + np.arange(10.0)[:, None, None]
    got = _tensor(_run(contacts, switched, moving), "contacts of a body moving a metre per frame", (10, 4))
    expect(bool(np.all(got == 0)), "a body moving a metre per frame should have no contact")


def check_quat_mul(quat_mul: Callable[[np.ndarray, np.ndarray], Any]) -> None:
    """``quat_mul(a, b)`` on ``[..., 4]`` (w, x, y, z): the identity (1, 0, 0, 0) changes nothing on either
    side, norms multiply, leading axes broadcast, and i j = k."""
    rng = np.random.default_rng(3)
    q, one = rng.normal(size=(5, 4)), np.tile([1.0, 0, 0, 0], (5, 1))
    switched = _QUAT_MUL
    expect_close(_run(quat_mul, switched, one, q), q, "quat_mul(identity, q)")
    expect_close(_run(quat_mul, switched, q, one), q, "quat_mul(q, identity)")
    p = rng.normal(size=(5, 4))
    got = _tensor(_run(quat_mul, switched, q, p), "quat_mul(q, p)", (5, 4))
    expect_close(np.linalg.norm(got, axis=-1), np.linalg.norm(q, axis=-1) * np.linalg.norm(p, axis=-1), "|q p|")
    _tensor(_run(quat_mul, switched, rng.normal(size=(6, 1, 4)), rng.normal(size=(1, 5, 4))), "[6, 1, 4] times "
            "[1, 5, 4]", (6, 5, 4))
    expect_close(_run(quat_mul, switched, np.array([0.0, 1, 0, 0]), np.array([0.0, 0, 1, 0])), [0.0, 0, 0, 1], "i j")


def check_posterior(posterior: Callable[[Any], tuple[Any, Any, Any]]) -> None:
    """``posterior(betas [T])`` -> ``(coef1, coef2, variance)``, each ``[T]``: at t = 0 (alpha_bar_{-1} = 1)
    the posterior is x0 itself (coef1 1, coef2 0, variance 0); the variance is never negative."""
    got = _run(posterior, (*_SCHEDULES, *_SAMPLERS), torch.linspace(1e-4, 0.02, 100, dtype=torch.float64))
    expect(isinstance(got, (tuple, list)) and len(got) == 3, "posterior(betas) should return (coef1, coef2, variance)")
    coef1, coef2, variance = (_tensor(v, name, (100,)) for v, name in zip(got, ("coef1", "coef2", "variance")))
    expect_close([coef1[0], coef2[0], variance[0]], [1.0, 0.0, 0.0], "(coef1, coef2, variance) at t = 0", atol=1e-9)
    expect(bool(np.all(variance >= 0)), "the posterior variance must not be negative")


def check_ddpm_sample(ddpm_sample: Callable[..., Any]) -> None:
    """``ddpm_sample(model, shape, betas, generator)``: samples of ``shape`` near the target N(0.7, 0.15^2)
    of a 25-step chain, the same for generators of the same seed."""
    from smlib.diffusion import Diffusion
    from smlib.toy import GaussianMixtureDenoiser

    diffusion = Diffusion("linear", 25)
    model = _EpsModel(GaussianMixtureDenoiser(diffusion, means=[[0.7]], stds=0.15))
    switched = (*_SCHEDULES, *_SAMPLERS, "smlib.toy.GaussianMixtureDenoiser.sample")
    runs = [_run(ddpm_sample, switched, model, (2000, 1), diffusion.betas.clone(), torch.Generator().manual_seed(0))
            for _ in range(2)]
    x = _tensor(runs[0], "ddpm_sample(model, (2000, 1), ...)", (2000, 1))
    expect(abs(x.mean() - 0.7) < 0.1 and 0.05 < x.std() < 0.5, f"the samples have mean {x.mean():.3f} and std "
           f"{x.std():.3f}; the target is N(0.7, 0.15^2) (hint: follow Eq. 3 from t = T - 1 down to 0)")
    expect(np.array_equal(_array(runs[1], "again"), x), "generators of the same seed gave different samples: draw "
                                                        "every random number from `generator`")


def check_guided(guided: Callable[..., Any]) -> None:
    """``guided(p_c, p_no_style, p_no_content, style_scale, content_scale)``: the conditional prediction
    itself at zero scales, and itself again when every branch agrees."""
    p = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    q = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    switched = _GUIDANCE
    expect_close(_run(guided, switched, p, q, q, 0.0, 0.0), p, "guided at zero scales (p_c)")
    expect_close(_run(guided, switched, p, p, p, 2.0, 3.0), p, "guided when every branch predicts the same")


def check_resblock(block_class: Callable[..., Any]) -> None:
    """``block_class(c_in, c_out, cond_dim, groups)``: an ``nn.Module`` mapping ``[B, c_in, T]`` to
    ``[B, c_out, T]`` whose fresh instance with ``c_in == c_out`` is the identity."""
    x, cond = torch.randn(2, 16, 9), torch.randn(2, 12)
    for c_out in (16, 32):
        with unavailable(*_RESBLOCK):
            block = block_class(16, c_out, 12, 8)
            expect(isinstance(block, torch.nn.Module), f"block_class should build an nn.Module, got {type(block).__name__}")
            with torch.no_grad():
                out = block(x, cond)
        got = _tensor(out, f"block_class(16, {c_out}, 12, 8) on x [2, 16, 9]", (2, c_out, 9))
        if c_out == 16:
            expect_close(got, x, "a fresh block with c_in == c_out (it must start as the identity)", atol=1e-6)


def check_preconditioning(preconditioning: Callable[[Any, float], tuple[Any, Any, Any]]) -> None:
    """``preconditioning(alpha_bar [T], sigma_data)`` -> ``(c_skip, c_out, c_in)``, each ``[T]`` and
    positive; where there is almost no noise, c_skip is about 1 and c_out about 0."""
    alpha_bar = torch.cumprod(1 - torch.linspace(1e-4, 0.02, 1000, dtype=torch.float64), 0)
    got = _run(preconditioning, _PRECONDITIONING,
               alpha_bar, 1.0)
    expect(isinstance(got, (tuple, list)) and len(got) == 3, "preconditioning should return (c_skip, c_out, c_in)")
    c_skip, c_out, c_in = (_tensor(v, name, (1000,)) for v, name in zip(got, ("c_skip", "c_out", "c_in")))
    expect(bool(np.all(c_skip > 0) and np.all(c_out > 0) and np.all(c_in > 0)), "every coefficient must be positive")
    expect(abs(c_skip[0] - 1) < 1e-3 and c_out[0] < 0.02, "at t = 0 (almost no noise) c_skip should be about 1 "
                                                          "and c_out about 0")


def check_timestep_embedding(embedding: Callable[[Any, int], Any]) -> None:
    """``embedding(t [B], dim)`` -> ``[B, dim]`` in [-1, 1]; at t = 0 every sine is 0 and every cosine 1."""
    got = _tensor(_run(embedding, _EMBEDDING, torch.tensor([0, 3, 999]), 16),
                  "embedding(t, 16)", (3, 16))
    expect(bool(np.all(np.abs(got) <= 1 + 1e-6)), "sines and cosines lie in [-1, 1]")
    expect_close(got[0], [0.0] * 8 + [1.0] * 8, "embedding of t = 0 ([sines..., cosines...])", atol=1e-6)


def check_total_loss(total_loss: Callable[..., Any]) -> None:
    """``total_loss(terms, weights)``: a scalar tensor; the noise term alone with lambda 2 and value 3 gives 6,
    and a term that ``weights`` switches off adds nothing."""
    from smlib.losses import LossWeights

    three = {"noise": torch.tensor(3.0, dtype=torch.float64, requires_grad=True)}
    got = _run(total_loss, _TOTAL_LOSS, three, LossWeights.ablation("full", noise=2.0))
    expect(isinstance(got, torch.Tensor), f"total_loss should return a scalar tensor, got {type(got).__name__}")
    expect_close(got, np.float64(6.0), "total_loss({'noise': 3}) with lambda_noise = 2", atol=1e-9)
    off = dict(three, adversarial=torch.tensor(5.0, dtype=torch.float64))
    expect_close(_run(total_loss, _TOTAL_LOSS, off, LossWeights.ablation("no_disc", noise=2.0)), np.float64(6.0),
                 "total_loss with an adversarial term under 'no_disc' (switched off)", atol=1e-9)


def check_acceleration_loss(acceleration_loss: Callable[..., Any]) -> None:
    """``acceleration_loss(x0_hat, target)``: a scalar tensor with a gradient to ``x0_hat``; 0 for a clip
    against itself and for steady motion against a still clip, positive otherwise."""
    switched = _ACCELERATION
    x = torch.randn(2, 3, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(1), requires_grad=True)
    got = _run(acceleration_loss, switched, x, torch.zeros(2, 3, 10, dtype=torch.float64))
    expect(isinstance(got, torch.Tensor) and got.requires_grad and got.numel() == 1,
           "acceleration_loss must return a scalar tensor that keeps the gradient to x0_hat")
    expect(float(got.detach()) > 0, "a random clip against a still one should have a positive loss")
    expect_close(_run(acceleration_loss, switched, x.detach(), x.detach()), np.float64(0), "a clip against itself")
    ramp = torch.arange(12.0, dtype=torch.float64).expand(2, 3, 12) * 0.7 + 3
    expect_close(_run(acceleration_loss, switched, ramp, torch.zeros_like(ramp)), np.float64(0),
                 "steady motion (constant velocity) against a still clip", atol=1e-9)


def check_foot_skate(foot_skate: Callable[..., Any]) -> None:
    """``foot_skate(feet [B, T, 4, 3], contacts [B, 4, T])``: 0 with every foot in the air, 0 for planted
    feet that only move up and down, positive for planted feet that slide."""
    switched = _FOOT_SKATE
    feet = torch.randn(1, 6, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    down, up = torch.ones(1, 4, 6, dtype=torch.float64), torch.zeros(1, 4, 6, dtype=torch.float64)
    expect_close(_run(foot_skate, switched, feet, up), np.float64(0), "every foot in the air", atol=1e-12)
    vertical = torch.zeros_like(feet)
    vertical[..., 1] = feet[..., 1]
    expect_close(_run(foot_skate, switched, vertical, down), np.float64(0), "planted feet moving up and down only",
                 atol=1e-12)
    expect(float(_run(foot_skate, switched, feet, down)) > 0, "planted feet that slide should cost something")


def check_ema_decay(ema_decay: Callable[[int, float], float]) -> None:
    """``ema_decay(n, decay)``: 0.1 at the first update, never above ``decay``, ``decay`` itself late on."""
    switched = _EMA
    expect_close(_run(ema_decay, switched, 0, 0.9999), 0.1, "ema_decay(0, 0.9999) (1 / 10)", atol=1e-12)
    expect_close(_run(ema_decay, switched, 10**7, 0.999), 0.999, "ema_decay(10**7, 0.999)", atol=1e-12)
    expect(all(_run(ema_decay, switched, n, 0.5) <= 0.5 for n in (0, 5, 50)), "the decay must never exceed `decay`")


def check_train_steps(train_steps: Callable[..., Any]) -> None:
    """``train_steps(model, ema, batches, optimizer, diffusion, decay, generator)``: one optimiser step per
    batch, one finite loss per step, the EMA tensors moved in place."""
    model, diffusion = _tiny_denoiser(0)
    x0 = torch.randn(4, 6, 16, generator=torch.Generator().manual_seed(1))
    batches = [{"x0": x0, "style": torch.zeros(4, dtype=torch.long), "content": torch.zeros(4, dtype=torch.long)}] * 2
    ema = [parameter.detach().clone() for parameter in model.parameters()]
    start = [e.clone() for e in ema]
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    steps: list[int] = []
    handle = optimizer.register_step_post_hook(lambda *a: steps.append(1))
    try:
        got = _run(train_steps, _TRAIN_STEP, model, ema, batches, optimizer, diffusion, 0.9999,
                   torch.Generator().manual_seed(5))
    finally:
        handle.remove()
    expect(len(steps) == 2, f"2 batches should make 2 optimiser steps, got {len(steps)}")
    expect(isinstance(got, (list, tuple)) and len(got) == 2, "return a list of the losses, one per step")
    _tensor([float(v) for v in got], "the losses", (2,))
    expect(any(not torch.equal(a, b) for a, b in zip(ema, start)), "the EMA tensors did not change: update them "
                                                                   "in place after every step")


def check_ddim_step(ddim_step: Callable[..., Any]) -> None:
    """``ddim_step(x_t, t, t_next, x0_hat, alpha_bar)``: ``x_t``'s shape; ``t_next=None`` returns ``x0_hat``;
    when x_t holds no noise (x_t = sqrt(alpha_bar_t) x0_hat) the step rescales it to sqrt(alpha_bar_s) x0_hat."""
    alpha_bar = torch.cumprod(1 - torch.linspace(1e-4, 0.02, 1000, dtype=torch.float64), 0)
    x0_hat = torch.randn(5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    x_t = torch.randn(5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    expect_close(_run(ddim_step, _DDIM, x_t, 40, None, x0_hat, alpha_bar), x0_hat, "ddim_step(..., t_next=None)")
    clean = alpha_bar[500].sqrt() * x0_hat
    expect_close(_run(ddim_step, _DDIM, clean, 500, 480, x0_hat, alpha_bar), alpha_bar[480].sqrt() * x0_hat,
                 "a step from x_t without noise", atol=1e-9)


def check_sdedit(sdedit: Callable[..., Any]) -> None:
    """``sdedit(model, x0, t0, sampling_steps, alpha_bar, noise, **cond)``: ``x0``'s shape, finite, and the
    same twice for the same noise."""
    model, diffusion = _toy_styles()
    x0 = torch.randn(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
    noise = torch.randn(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    runs = [_run(sdedit, _SDEDIT, model, x0, 0.3, 10, diffusion.alphas_cumprod, noise,
                 style=torch.ones(6, dtype=torch.long)) for _ in range(2)]
    got = _tensor(runs[0], "sdedit(model, x0 [6, 2], t0=0.3, sampling_steps=10, ...)", (6, 2))
    expect(np.array_equal(got, _array(runs[1], "again")), "two runs with the same noise differ: DDIM is deterministic")


def check_hold_known(hold_known: Callable[..., Any]) -> None:
    """``hold_known(x, known, mask, alpha_bar_s, noise)``: ``x`` unchanged where the mask is 0, ``known``
    itself at the clean end (``alpha_bar_s=None``) where it is 1."""
    switched = _HOLD_KNOWN
    g = torch.Generator().manual_seed(9)
    x, known, noise = (torch.randn(2, 3, 4, dtype=torch.float64, generator=g) for _ in range(3))
    mask = (torch.arange(4) < 2).double()[None, None]
    got = _tensor(_run(hold_known, switched, x, known, mask, 0.5, noise), "hold_known(x, known, mask, 0.5, noise)",
                  (2, 3, 4))
    expect_close(got[..., 2:], x[..., 2:], "the unknown part (mask 0) must stay x")
    clean = _run(hold_known, switched, x, known, mask, None, noise)
    expect_close(_array(clean, "clean")[..., :2], known[..., :2], "the known part at the clean end (alpha_bar_s=None)")


def check_fid(fid: Callable[[np.ndarray, np.ndarray], float]) -> None:
    """``fid(a [N_a, D], b [N_b, D])``: one number; 0 for a set against itself; a set against itself
    shifted by c is |c|^2 (the covariances are equal)."""
    a = np.random.default_rng(13).normal(size=(40, 3)) @ np.array([[1.0, 0.3, 0], [0, 1, 0.2], [0, 0, 2]])
    expect_close(np.asarray(_run(fid, _FID_LIBRARY, a.copy(), a.copy())).reshape(()), np.float64(0),
                 "fid(a, a)", atol=1e-6)
    shift = np.array([1.0, -2.0, 0.5])
    expect_close(np.asarray(_run(fid, _FID_LIBRARY, a.copy(), a + shift)).reshape(()), np.float64(5.25),
                 "fid(a, a + c) with |c|^2 = 5.25", atol=1e-6)


def check_clip_bootstrap(bootstrap: Callable[..., Any]) -> None:
    """``bootstrap(metric, a, b, groups_a, groups_b, n_boot, seed)``: two finite numbers, low <= high,
    after n_boot + 1 calls of the metric; the same for the same seed."""
    rng = np.random.default_rng(7)
    clips = np.array([3, 5, 8, 11, 14, 20])
    a, groups_a = _grouped_set(rng, clips, (2, 4), 0)
    b, groups_b = _grouped_set(rng, clips, (1, 3), 10_000)
    runs = []
    for _ in range(2):
        metric = _Recorder()
        runs.append(_pair(_run(bootstrap, _BOOTSTRAP_LIBRARY, metric, a.copy(), b.copy(), groups_a.copy(),
                               groups_b.copy(), 30, 3), "the bootstrap"))
        expect(len(metric.calls) == 31, f"the metric was called {len(metric.calls)} times; expected n_boot + 1 = 31")
    expect(runs[0][0] <= runs[0][1], f"the interval {runs[0].tolist()} has low > high")
    expect(np.array_equal(runs[0], runs[1]), "the same seed must give the same interval")


def check_matched_floor(floor: Callable[..., Any]) -> None:
    """``floor(train, train_styles, train_contents, reference, ref_styles, ref_contents, metric, repeats,
    seed)`` -> ``(mean, std)``: finite, std >= 0, one metric call per repeat, each scoring as many
    training rows as the reference has against the whole reference."""
    rng = np.random.default_rng(11)
    train = np.column_stack([np.arange(12), rng.normal(size=(12, 3))])
    reference = np.column_stack([10_000 + np.arange(4), rng.normal(size=(4, 3))])
    styles, contents = np.tile([0, 1], 6), np.repeat([0, 1], 6)
    metric = _Recorder()
    library = _FLOOR
    got = _pair(_run(floor, library, train.copy(), styles.copy(), contents.copy(), reference.copy(),
                     np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1]), metric, 3, 5), "the matched floor")
    expect(len(metric.calls) == 3 and got[1] >= 0, "expected one metric call per repeat (3) and a std >= 0")
    expect(all(len(x) == 4 and sorted(y.tolist()) == list(range(10_000, 10_004)) for x, y, _ in metric.calls),
           "each repeat scores 4 picked training rows against the whole reference")


def check_new_variant(make_variant: Callable[..., dict]) -> None:
    """``make_variant(data, classifiers, out_dir, budget, steps)``: a metrics dict, and the run's
    ``config.json`` and ``features.npz`` in ``out_dir``. (The hidden test reuses this run.)"""
    import tempfile
    from pathlib import Path

    from smlib import ablation

    data, classifiers = _study_inputs()
    out_dir = Path(tempfile.mkdtemp(prefix="smlib-variant-")) / "no_foot_skate"
    metrics = _run(make_variant, _VARIANT, data, classifiers, out_dir,
                   ablation.BUDGETS["quick"], 3)
    expect(isinstance(metrics, dict), f"return the metrics dict of evaluate_model, got {type(metrics).__name__}")
    for name in ("config.json", "features.npz"):
        expect((out_dir / name).is_file(), f"no {name} in out_dir: train into out_dir and dump the features there")
    VARIANT_RUNS[make_variant] = (out_dir, metrics)


#: The run of the last visible check_new_variant per answer: the hidden test grades it without training again.
VARIANT_RUNS: dict[Any, tuple[Any, dict]] = {}


def check_ratio_interval(ratio_interval: Callable[..., Any]) -> None:
    """``ratio_interval(generated, reference, real, groups, real_groups, metric, n_boot, seed)`` ->
    ``(ratio, low, high)``: finite, low <= ratio <= high, two metric calls per replicate and for the point."""
    rng = np.random.default_rng(21)
    clips = np.array([2, 4, 6, 9, 12, 15])
    generated, groups = _grouped_set(rng, clips, (1, 3), 0)
    reference = generated.copy()
    reference[:, 0] += 10_000
    real, real_groups = _grouped_set(rng, clips, (2, 4), 20_000)
    metric = _Recorder()
    got = _pair(_run(ratio_interval, _BOOTSTRAP_LIBRARY, generated, reference, real, groups, real_groups, metric, 20, 1),
                "the ratio interval", 3)
    expect(len(metric.calls) == 42, f"the metric was called {len(metric.calls)} times; expected 2 (n_boot + 1) = 42")
    expect(got[1] <= got[0] <= got[2], f"(ratio, low, high) = {got.tolist()}: the ratio must lie in its interval")


def check_clip_predictions(predict: Callable[..., Any]) -> None:
    """``predict(classifiers, clips)`` -> ``(content [N], style [N])``: one label per clip, each a class of
    its classifier."""
    data, _ = _study_inputs()
    classifiers = _random_classifiers(data)
    clips = [data.clips[i][:60] for i in range(3)] + [data.clips[3][:20]]
    got = _run(predict, _PREDICTIONS, classifiers, [c.copy() for c in clips])
    expect(isinstance(got, (tuple, list)) and len(got) == 2, "return (content labels, style labels)")
    for labels, classes, what in ((got[0], 6, "content"), (got[1], 8, "style")):
        labels = _array(labels, f"{what} labels").reshape(-1)
        expect(labels.shape == (4,), f"{what}: expected one label per clip (4), got {labels.shape}")
        expect(bool(np.all((labels >= 0) & (labels < classes) & (labels == np.round(labels)))),
               f"{what}: labels must be class numbers 0 .. {classes - 1}, got {labels.tolist()}")


def check_leave_style_out(leave_out: Callable[..., Any]) -> None:
    """``leave_out(data, style)``: a new ``PreparedData`` with no training window of ``style``, ``data``
    itself left as it was; an unknown style raises ValueError."""
    from smlib.data import load_dataset
    from smlib.xia import STYLES

    library = _LEAVE_OUT
    data = load_dataset(progress=False)
    before = data.clip_split.copy()
    got = _run(leave_out, library, data, "old")
    expect(got is not data and np.array_equal(data.clip_split, before), "leave `data` as it was and return a new one")
    expect(not np.any(np.asarray(got.train.styles) == STYLES.index("old")), "the training windows still hold 'old'")
    _raises_value_error(lambda: _run(leave_out, library, data, "sleepy"), "leave_out(data, 'sleepy')")



# ----------------------------------------------------------------------------------------------
# Exercises that ask for a derivation, a test, a design or a prediction (one per notebook)
# ----------------------------------------------------------------------------------------------


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]`` (w, x, y, z)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _reference_fk(rotations: Any, root: Any, offsets: Any, parents: Any) -> np.ndarray:
    """A right forward kinematics ``fk(rotations [F, J, 4], root [F, 3], offsets [J, 3], parents) -> [F, J, 3]``,
    one joint at a time (the implementation a student's test must pass)."""
    rotations, root, offsets = (np.asarray(v, np.float64) for v in (rotations, root, offsets))
    local = _quat_matrix(rotations)
    frames, joints = rotations.shape[:2]
    glob, pos = np.zeros((frames, joints, 3, 3)), np.zeros((frames, joints, 3))
    for j, p in enumerate(parents):
        if p < 0:
            glob[:, j], pos[:, j] = local[:, j], root
            continue
        glob[:, j] = glob[:, p] @ local[:, j]
        pos[:, j] = pos[:, p] + np.einsum("fij,j->fi", glob[:, p], offsets[j])
    return pos


def _frozen_fk(rotations: Any, root: Any, offsets: Any, parents: Any) -> np.ndarray:
    """A forward kinematics that ignores its input: every joint at the origin, ``[F, J, 3]``."""
    return np.zeros((np.shape(rotations)[0], len(parents), 3))


def _run_test(test: Callable[[Any], Any], subject: Callable[..., Any], switched_off: tuple[str, ...]) -> str | None:
    """Run a student's test on one implementation: None when it passes, the failure's message when it
    raises AssertionError; ``write this one yourself`` errors (the library switched off) propagate."""
    try:
        _run(test, switched_off, subject)
    except ExerciseError as error:
        if "write this one yourself" in str(error):
            raise
        return " ".join(str(error).split()) or "AssertionError"
    except AssertionError as error:
        return " ".join(str(error).split()) or "AssertionError"
    return None


_FK_LIBRARY = ("smlib.kinematics.forward_kinematics", "smlib.features.motion_to_features",
               "smlib.bvh.Motion.world_positions")


def check_fk_test(test: Callable[[Callable[..., Any]], None]) -> None:
    """``test(fk)`` raises AssertionError unless ``fk(rotations [F, J, 4], root [F, 3], offsets [J, 3], parents)
    -> positions [F, J, 3]`` (numpy; w, x, y, z quaternions; ``parents[j] < j``, -1 for the root) is forward
    kinematics: it passes on a right implementation and fails on one that ignores its input. (The hidden
    test plants the mistakes it must catch.)"""
    failure = _run_test(test, _reference_fk, _FK_LIBRARY)
    expect(failure is None, f"your test fails on a CORRECT forward kinematics: {failure}")
    expect(_run_test(test, _frozen_fk, _FK_LIBRARY) is not None,
           "your test passes a forward kinematics that puts every joint at the origin whatever the pose")


def _jump_pair(jump: Callable[..., Any], betas: np.ndarray, s: int, t: int) -> tuple[float, float]:
    """``jump(betas, s, t)`` run with the library switched off, as two floats ``(scale, std)``."""
    got = _run(jump, _SCHEDULES + ("smlib.diffusion.Diffusion.q_sample",), torch.tensor(betas), s, t)
    expect(isinstance(got, (tuple, list)) and len(got) == 2, f"jump(betas, {s}, {t}) should return (scale, std)")
    scale, std = (float(np.asarray(_array(v, what)).reshape(())) for v, what in zip(got, ("scale", "std")))
    expect(np.isfinite(scale) and np.isfinite(std), f"jump(betas, {s}, {t}) is not finite")
    return scale, std


def check_jump(jump: Callable[[Any, int, int], tuple[Any, Any]]) -> None:
    """``jump(betas, s, t)`` -> ``(scale, std)`` of ``q(x_t | x_s) = N(scale x_s, std^2)`` for ``-1 <= s < t``
    (``s = -1`` is the clean clip ``x_0``): one step is the forward kernel ``(sqrt(1 - beta_t), sqrt(beta_t))``,
    a jump keeps unit variance (``scale^2 + std^2 = 1``), and two jumps in a row are one (the scales multiply)."""
    for betas in (np.linspace(1e-4, 0.02, 1000), np.random.default_rng(8).uniform(1e-3, 0.2, 60)):
        T = len(betas)
        for t in (1, T // 2, T - 1):
            expect_close(np.array(_jump_pair(jump, betas, t - 1, t)), np.array([np.sqrt(1 - betas[t]), np.sqrt(betas[t])]),
                         f"one step, q(x_{t} | x_{t - 1}) (the forward kernel)", atol=1e-10, rtol=1e-8)
        for s, u, t in ((-1, T // 3, T - 1), (0, T // 4, T // 2), (T // 3, T // 2, T - 2)):
            scale, std = _jump_pair(jump, betas, s, t)
            expect(abs(scale**2 + std**2 - 1) < 1e-8, f"q(x_{t} | x_{s}): scale^2 + std^2 = {scale**2 + std**2:.6g}; "
                                                       "every jump keeps unit variance")
            expect(abs(_jump_pair(jump, betas, s, u)[0] * _jump_pair(jump, betas, u, t)[0] - scale) < 1e-9 * max(1, scale),
                   f"a jump from x_{s} to x_{u}, then to x_{t}, should be the jump from x_{s} to x_{t}")


def check_loss_weights(weights: Callable[[Any], tuple[Any, Any]]) -> None:
    """``weights(alpha_bar [T])`` -> ``(w_eps, w_v)``, each ``[T]``: the factors with
    ``|eps_hat - eps|^2 = w_eps |x0_hat - x0|^2`` and ``|v_hat - v|^2 = w_v |x0_hat - x0|^2`` when the three
    predictions are converted into each other at the same ``x_t`` (``v = a eps - b x0``): finite, positive,
    falling as the noise grows, and at ``alpha_bar = 1/2`` (a = b) worked by hand: ``w_eps = 1``, ``w_v = 2``."""
    switched = (*_SCHEDULES, "smlib.diffusion.Diffusion.snr", "smlib.diffusion.to_x0_eps", "smlib.diffusion.from_x0",
                "smlib.models.Denoiser.loss_weight", "smlib.models.Denoiser.preconditioning")
    alpha_bar = torch.tensor(np.cumprod(1 - np.linspace(1e-4, 0.02, 1000)))
    for levels in (alpha_bar, torch.tensor([0.99, 0.5, 0.01], dtype=torch.float64)):
        got = _run(weights, switched, levels.clone())
        expect(isinstance(got, (tuple, list)) and len(got) == 2, "weights(alpha_bar) should return (w_eps, w_v)")
        for label, value in zip(("w_eps", "w_v"), got):
            value = _array(value, label)
            expect(value.shape == tuple(levels.shape), f"{label} should have shape {tuple(levels.shape)}, got {value.shape}")
            expect(bool(np.all(np.isfinite(value)) and np.all(value > 0)), f"{label} must be finite and positive")
            expect(bool(np.all(np.diff(value) < 0)), f"{label} must fall as alpha_bar falls (more noise: an x0 error "
                                                     "costs less)")
    w_eps, w_v = (_array(v, "weights")[1] for v in got)
    expect_close(np.array([w_eps, w_v]), np.array([1.0, 2.0]), "(w_eps, w_v) at alpha_bar = 1/2", atol=1e-9)


def check_block_facts(parameters: Callable[[int, int, int], int], receptive_field: Callable[[list], int]) -> None:
    """``parameters(c_in, c_out, cond_dim)`` -> the number of trainable parameters of the FiLM residual
    block (``norm1, conv1 (k=3), film, norm2, conv2 (k=3)``, a 1x1 ``skip`` when ``c_in != c_out``): a
    positive integer that grows with each width; ``receptive_field(layers)`` -> how many input frames one
    output frame of a chain of 1-D convolutions ``[(kernel, stride), ...]`` (first layer first) sees: a
    single convolution sees its kernel, a 1x1 one frame, and a layer added on top never sees fewer."""
    counts = {}
    for sizes in ((16, 32, 24), (16, 48, 24), (16, 32, 40), (32, 32, 24), (48, 48, 24)):
        got = _run(parameters, _RESBLOCK, *sizes)
        expect(isinstance(got, (int, np.integer)) or float(got) == int(got), f"parameters{sizes} should be an integer")
        counts[sizes] = int(got)
        expect(counts[sizes] > 0, f"parameters{sizes}: expected a positive count, got {got}")
    for small, large in (((16, 32, 24), (16, 48, 24)), ((16, 32, 24), (16, 32, 40)), ((32, 32, 24), (48, 48, 24))):
        expect(counts[large] > counts[small], f"parameters{large} should exceed parameters{small}")
    for layers, frames in (([(1, 1)], 1), ([(3, 1)], 3), ([(5, 2)], 5)):
        got = _run(receptive_field, _RESBLOCK, list(layers))
        expect(int(got) == frames, f"receptive_field({layers}): one convolution sees its kernel, {frames} frames; got {got}")
    chain: list[tuple[int, int]] = []
    field = 1
    for layer in ((3, 1), (3, 2), (3, 1), (4, 2), (3, 1)):
        chain.append(layer)
        got = int(_run(receptive_field, _RESBLOCK, list(chain)))
        expect(got > field, f"receptive_field({chain}) = {got}: a layer of kernel > 1 on top must see more than {field}")
        field = got


def _ground_feet() -> tuple[np.ndarray, np.ndarray, float, list[tuple[int, int, int]]]:
    """Feet ``[3, 12, 4, 3]`` all on or above the floor (some exactly on it), the same with four feet 1 to 20 cm
    below, the floor, and which feet are below."""
    rng = np.random.default_rng(14)
    floor = 0.3
    feet = rng.normal(size=(3, 12, 4, 3))
    feet[..., 1] = floor + np.abs(feet[..., 1])
    feet[0, :3, 1, 1] = floor  # feet planted exactly on the floor
    sunk = feet.copy()
    below = [(0, 4, 0), (1, 7, 2), (2, 0, 3), (2, 11, 1)]
    for (b, t, j), depth in zip(below, (0.01, 0.05, 0.2, 0.02)):
        sunk[b, t, j, 1] = floor - depth
    return feet, sunk, floor, below


_GROUND = ("smlib.losses.foot_skate_loss", "smlib.metrics.foot_skating")


def _ground_value(penalty: Callable[[Any, float], Any], x: np.ndarray, floor: float) -> tuple[float, np.ndarray]:
    """The penalty of feet ``x [B, T, 4, 3]`` and its gradient ``[B, T, 4, 3]``, the library switched off."""
    probe = torch.tensor(x, requires_grad=True)
    got = _run(penalty, _GROUND, probe, floor)
    expect(isinstance(got, torch.Tensor) and got.numel() == 1, "penalty should return a scalar tensor")
    expect(got.requires_grad, "penalty must carry the gradient to the feet")
    (grad,) = torch.autograd.grad(got.reshape(()), probe, allow_unused=True)
    grad = np.zeros_like(x) if grad is None else grad.double().numpy()
    expect(bool(np.all(np.isfinite(grad))) and np.isfinite(float(got.detach())), "the penalty or its gradient is not finite")
    return float(got.detach()), grad


def check_ground_penalty(penalty: Callable[[Any, float], Any]) -> None:
    """``penalty(feet [B, T, 4, 3], floor)`` -> a scalar tensor, a loss on feet below the floor (y up): zero
    when no foot is below ``floor`` (also when feet stand exactly on it, and so is its gradient), positive when one
    is, with a finite gradient that lifts every foot below the floor (d/dy < 0)."""
    feet, sunk, floor, below = _ground_feet()
    clean, grad = _ground_value(penalty, feet, floor)
    expect(abs(clean) < 1e-12 and np.abs(grad).max() < 1e-12,
           f"no foot is below the floor (some stand exactly on it): the penalty should be 0 with zero gradient, got "
           f"{clean:.3g} (largest gradient {np.abs(grad).max():.3g})")
    hurt, grad = _ground_value(penalty, sunk, floor)
    expect(hurt > 0, f"feet 1 to 20 cm below the floor: the penalty should be positive, got {hurt:.3g}")
    lift = np.array([grad[b, t, j, 1] for b, t, j in below])
    expect(bool(np.all(lift < 0)), "the gradient must lift every foot below the floor (d penalty / dy < 0 there); got "
                                   f"d/dy = {lift.round(6).tolist()}")


def _train_step(model: Any, ema: list, x0: torch.Tensor, optimizer: Any, alpha_bar: torch.Tensor, decay: float,
                generator: torch.Generator) -> float:
    """A right ``train_step``: one eps-prediction step, then the EMA (the step a student's test must pass)."""
    t = torch.randint(0, len(alpha_bar), (x0.shape[0],), generator=generator)
    noise = torch.randn(x0.shape, generator=generator)
    a = alpha_bar[t].sqrt().to(x0.dtype).reshape(-1, *[1] * (x0.dim() - 1))
    b = (1 - alpha_bar[t]).sqrt().to(x0.dtype).reshape(-1, *[1] * (x0.dim() - 1))
    loss = (model(a * x0 + b * noise, t) - noise).square().mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        for e, p in zip(ema, model.parameters()):
            e.mul_(decay).add_(p.detach(), alpha=1 - decay)
    return float(loss.detach())


def _idle_train_step(model: Any, ema: list, x0: torch.Tensor, optimizer: Any, alpha_bar: torch.Tensor, decay: float,
                     generator: torch.Generator) -> float:
    """A ``train_step`` that trains nothing: it asks the model about ``x0`` at ``t = 0`` and returns that loss,
    with no draw, no optimiser step and no EMA update."""
    with torch.no_grad():
        return float(model(x0, torch.zeros(x0.shape[0], dtype=torch.long)).square().mean())


def check_train_step_test(test: Callable[[Callable[..., float]], None]) -> None:
    """``test(train_step)`` raises AssertionError unless ``train_step(model, ema, x0, optimizer, alpha_bar, decay,
    generator) -> float`` is the step of the contract: ``t = torch.randint(0, T, (B,), generator=generator)``, then
    ``noise = torch.randn(x0.shape, generator=generator)``, ``x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise``,
    ``loss = mean((model(x_t, t) - noise)^2)``, a fresh gradient, ``optimizer.step()``, then every EMA tensor
    ``e <- decay e + (1 - decay) p`` in place; it returns ``loss.item()``. The test must pass on a right step
    and fail on a step that trains nothing. (The hidden test plants the mistakes it must catch.)"""
    failure = _run_test(test, _train_step, _TRAIN_STEP)
    expect(failure is None, f"your test fails on a CORRECT training step: {failure}")
    expect(_run_test(test, _idle_train_step, _TRAIN_STEP) is not None,
           "your test passes a training step that trains nothing (no draw, no optimiser step, no EMA update)")


def _transfer_records(rng: np.random.Generator, t0s: tuple[float, ...], methods: tuple[str, ...],
                      n_clips: int = 6, n_styles: int = 4) -> list[dict]:
    """Per-transfer records like ``evaluate_transfer``'s ``clips``: style hit rates rising with t0, footfalls
    kept falling, and same-style transfers that score the source's own style (easy hits)."""
    records = []
    for method in methods:
        for k, t0 in enumerate(t0s):
            for clip in range(n_clips):
                for style in range(n_styles):
                    same = style == clip % n_styles
                    hit = rng.random() < (0.9 if same else min(0.95, 0.1 + 0.22 * k + 0.1 * rng.random()))
                    records.append({"clip": f"clip_{clip}", "method": method, "t0": t0, "style": f"style_{style}",
                                    "same_style": bool(same), "style_correct": bool(hit),
                                    "contact_f1": float(np.clip(0.95 - 0.12 * k + 0.3 * (rng.random() - 0.5), 0, 1))})
    rng.shuffle(records)
    return records


_CHOOSE_T0 = ("smlib.evaluate.evaluate_transfer", "smlib.evaluate.format_transfer")


def check_choose_t0(choose: Callable[[list, str, float], Any]) -> None:
    """``choose(records, method, ceiling)`` -> the ``t0`` of ``method`` to transfer with: among the ``t0`` whose
    style accuracy over the transfers to ANOTHER style (``same_style`` False) reaches ``ceiling``, the one
    that keeps the most footfalls (highest mean ``contact_f1`` over those transfers; a tie goes to the
    smaller ``t0``); None when no ``t0`` reaches the ceiling. Checked here: a ``t0`` of that method, None for a
    ceiling above 1, and a tie worked by hand."""
    t0s = (0.1, 0.25, 0.4, 0.5, 0.75, 0.9)
    records = _transfer_records(np.random.default_rng(16), t0s, ("sdedit", "inversion"))
    for method in ("sdedit", "inversion"):
        got = _run(choose, _CHOOSE_T0, [dict(r) for r in records], method, 0.0)
        expect(got is not None and any(abs(float(got) - t0) < 1e-12 for t0 in t0s),
               f"choose(records, {method!r}, ceiling=0): every t0 reaches it; expected one of {list(t0s)}, got {got}")
        got = _run(choose, _CHOOSE_T0, [dict(r) for r in records], method, 1.01)
        expect(got is None, f"choose(records, {method!r}, ceiling=1.01): no t0 reaches it; expected None, got {got}")
    tie = [{"method": "m", "t0": t0, "same_style": False, "style_correct": True, "contact_f1": 0.5, "clip": "c",
            "style": "s"} for t0 in (0.6, 0.3)]
    got = _run(choose, _CHOOSE_T0, tie, "m", 0.5)
    expect(got is not None and abs(float(got) - 0.3) < 1e-12, f"two t0 (0.6, 0.3) with the same scores: the tie goes "
                                                              f"to the smaller, 0.3; got {got}")


def check_fid_expectation(expected_fid: Callable[[float, float, float, float, int], float]) -> None:
    """``expected_fid(mu1, s1, mu2, s2, n)`` -> the expected value of FID (Eq. 13, sample covariance with
    ddof=1) between ``n`` draws of ``N(mu1, s1^2)`` and ``n`` draws of ``N(mu2, s2^2)``, in one dimension,
    derived in closed form: finite, the same with the two distributions swapped, positive for two equal
    distributions (finite samples differ), and for large ``n`` the FID of the distributions themselves."""
    def value(*args: float) -> float:
        got = float(np.asarray(_array(_run(expected_fid, _FID_LIBRARY, *args), "expected FID")).reshape(()))
        expect(np.isfinite(got), f"expected_fid{args} is not finite")
        return got

    for mu1, s1, mu2, s2, n in ((1.0, 2.0, -0.5, 0.5, 5), (0.2, 0.7, 0.1, 0.9, 40)):
        expect(abs(value(mu1, s1, mu2, s2, n) - value(mu2, s2, mu1, s1, n)) < 1e-9,
               f"expected_fid({mu1}, {s1}, {mu2}, {s2}, n={n}) should not change when the two distributions swap")
    for n in (2, 10, 100):
        expect(value(0.0, 1.0, 0.0, 1.0, n) > 0, f"expected_fid(0, 1, 0, 1, n={n}) should be positive: two samples "
                                                   "of one distribution differ")
    expect(value(0.0, 1.0, 0.0, 1.0, 100) < value(0.0, 1.0, 0.0, 1.0, 10), "more draws should bring two samples of "
                                                                           "one distribution closer")
    expect_close(value(1.0, 2.0, -0.5, 0.5, 10**6), (1.0 + 0.5) ** 2 + (2.0 - 0.5) ** 2,
                 "expected_fid(1, 2, -0.5, 0.5, n=10**6) (the FID of the two distributions, Eq. 13)", atol=1e-3)


def check_seed_pairs(seed_pairs: Callable[[Any, Any, float], int]) -> None:
    """``seed_pairs(pilot_variant [k], pilot_full [k], half_width)`` -> the smallest number ``n >= 2`` of seed
    pairs (seed i trains both models) for which the two-sided 95% t-interval of the mean paired log-FID
    difference has half-width at most ``half_width``, planning with the spread of the pilot's differences
    (sample std, ddof=1): an integer, at least 2, 2 when the differences do not vary, and never fewer pairs for
    a narrower interval."""
    switched = ("smlib.ablation.ratio_interval", "smlib.metrics.bootstrap_ci")
    full = 3.0 + np.arange(5) / 8
    got = _run(seed_pairs, switched, full + 0.125, full.copy(), 0.01)
    expect(int(got) == 2, f"seed_pairs: pilot differences all 0.125 (spread 0): expected 2 pairs, got {got}")
    rng = np.random.default_rng(18)
    for k in (4, 6):
        full = 3.0 + 0.1 * rng.normal(size=k)
        variant = full + 0.1 + 0.1 * rng.normal(size=k)
        counts = []
        for half_width in (0.3, 0.1, 0.05, 0.02):
            got = _run(seed_pairs, switched, variant.copy(), full.copy(), half_width)
            expect(float(got) == int(got) and int(got) >= 2, f"seed_pairs(..., {half_width}) should be an integer >= 2, "
                                                             f"got {got}")
            counts.append(int(got))
        expect(counts == sorted(counts) and counts[-1] > counts[0],
               f"seed_pairs for half-widths 0.3, 0.1, 0.05, 0.02: {counts}; a narrower interval needs more pairs")


#: Targets of check_schedule_design: (mean, std) of three 1-D Gaussians, wide to narrow.
DESIGN_TARGETS = ((-0.5, 0.4), (0.7, 0.15), (0.0, 0.05))
_DESIGN = (*_SCHEDULES, *_SAMPLERS, "smlib.toy.GaussianMixtureDenoiser.sample")


def check_schedule_design(design: Callable[[], Any], steps: int = 20) -> None:
    """``design()`` -> ``betas [steps]`` in (0, 1) with ``alpha_bar_T <= 1e-3`` (the chain starts from noise) for
    which ancestral DDPM (``sigma_t^2 = beta_t``) with the EXACT denoiser reproduces each target of
    ``DESIGN_TARGETS``: the output's std within 10% of the target's. Checked here: the count, the range and
    the end in noise (the hidden test measures the sampler's output)."""
    betas = _array(_run(design, _DESIGN), "the designed betas").reshape(-1)
    expect(betas.shape == (steps,), f"design() should return {steps} betas, got {betas.shape[0]}")
    expect(bool(np.all((betas > 0) & (betas < 1))), f"every beta must lie in (0, 1); got {betas.min():.3g} to {betas.max():.3g}")
    alpha_bar_T = float(np.prod(1 - betas))
    expect(alpha_bar_T <= 1e-3, f"alpha_bar_T = {alpha_bar_T:.3g}: the chain must end in noise (alpha_bar_T <= 1e-3), "
                                "or x_T ~ N(0, 1) is not what the forward process gives")
