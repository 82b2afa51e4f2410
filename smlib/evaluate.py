"""Honest evaluation of a trained run: ``evaluate_model`` (what ``smlib evaluate`` runs).

The reference's measurement is broken in ways that change the number (docs/reference.md,
section 6); here:

- B7/B8: the classifiers are real nets trained with cross-entropy on labels (``smlib.classifiers``);
- B9: the real statistics come from HELD-OUT windows that neither the diffusion model nor the
  classifiers nor the normaliser saw (or, while making decisions, from the validation windows);
- B10: generated labels follow the reference set's label distribution;
- B10/B13: no BatchNorm and no minibatch statistic, so a clip's features never depend on its batch.

And the protocol is like with like (decision D12): by default the reference set is the
**unpadded** windows (a mirror-padded window carries a seam that inflates the real jitter),
generated sets have the same count and labels, floors are measured at that count from training
windows (label-matched: the same labels), and every interval resamples whole clips. The
all-window figures of earlier versions are reported beside, labelled ``*_all_windows``.

The measurements themselves live in ``smlib.metrics`` (notebook 07), the classifiers in
``smlib.classifiers``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from smlib.classifiers import Classifiers, classifier_input, resolve_classifiers
from smlib.config import budget
from smlib.data import PreparedData
from smlib.errors import DataError, EvaluationError
from smlib.features import foot_contacts
from smlib.diffusion import SAMPLERS
from smlib.files import atomic_write
from smlib.layout import CONTACT_CHANNELS, N_ROTATION
from smlib.metrics import (
    accuracy, bootstrap_ci, fid, foot_skating, jitter, joint_positions, kernel_inception_distance, matched_real_floor,
    mean_pairwise_distance, multimodality, nearest_distances, real_floor, root_speed,
)
from smlib.normalize import Normalizer
from smlib.recipe import FINAL_TIMESTEP
from smlib.runs import Run, check_data
from smlib.windows import WindowSet

__all__ = [
    "REFERENCE_SPLITS", "WINDOW_CHOICES", "matched_labels", "GeneratedWindows", "generate_windows",
    "denoising_error", "jsonable", "reference_windows", "evaluate_model", "clip_predictions", "evaluate_transfer",
    "format_transfer", "format_metrics", "MAX_LAG", "timing", "transfer_scores", "evaluate_clips", "format_clips",
]

REFERENCE_SPLITS = ("heldout", "validation")
WINDOW_CHOICES = ("unpadded", "all")


# ----------------------------------------------------------------------------------------------
# Generating windows with the reference set's labels
# ----------------------------------------------------------------------------------------------


def matched_labels(styles: np.ndarray, contents: np.ndarray, n: int, seed: int = 0,
                   return_index: bool = False) -> Any:
    """``n`` (style, content) labels with the label distribution of the given set (fix B10).

    Whole copies of the set's labels, then a seeded random subset of it for the remainder; with
    ``n == len(styles)`` they are exactly the set's labels. ``return_index`` also returns which
    row of the set each label copies (for pairing generated windows with real clips).
    """
    if n < 1 or len(styles) == 0:
        raise EvaluationError(f"need n >= 1 labels from a non-empty set; got n={n}, set of {len(styles)}")
    copies, rest = divmod(n, len(styles))
    index = np.concatenate([np.tile(np.arange(len(styles)), copies),
                            np.sort(np.random.default_rng(seed).choice(len(styles), rest, replace=False))])
    labels = np.asarray(styles)[index].astype(np.int64), np.asarray(contents)[index].astype(np.int64)
    return (*labels, index) if return_index else labels


@dataclass
class GeneratedWindows:
    """What ``generate_windows`` returns: raw features and the de-normalised quaternion norms."""

    raw: np.ndarray  # [N, T, 132] raw features, unit quaternions, contacts 0/1
    quat_norms: np.ndarray  # [N, J_active, T] |q| of de-normalised rotations BEFORE renormalising
    contacts_from: str  # "head" (the model's contact head) or "rule" (the data's contact rule)
    seconds: float


@torch.no_grad()
def generate_windows(run: Run, styles: np.ndarray, contents: np.ndarray, sampler: str = "ddim",
                     sampling_steps: int = 50, seed: int = 0, batch_size: int = 256,
                     final_timestep: int | None = None) -> GeneratedWindows:
    """Sample one window per (style, content) label pair from ``run``.

    Batched; DDIM (``sampling_steps`` network calls) or full-chain DDPM. The starting noise is
    drawn on the CPU from ``seed``, so a seed gives the same clips on any device. A multi-task
    model gives root and contacts from its heads (``Run.decode``); a model without heads diffuses
    the root with the rotations and its contacts come from the data's rule.
    """
    if sampler not in SAMPLERS:
        raise EvaluationError(f"unknown sampler {sampler!r}; expected one of {', '.join(SAMPLERS)}")
    final_timestep = FINAL_TIMESTEP if final_timestep is None else final_timestep
    device = run.device
    noise_generator = torch.Generator().manual_seed(seed)
    step_generator = torch.Generator(device=device).manual_seed(seed + 1)  # DDPM's per-step noise
    start = time.perf_counter()
    raws, norms = [], []
    for first in range(0, len(styles), batch_size):
        cond = {key: torch.as_tensor(labels[first:first + batch_size], dtype=torch.long, device=device)
                for key, labels in (("style", styles), ("content", contents))}
        shape = (len(cond["style"]), run.n_diffused, run.config.model.window)
        x_T = torch.randn(shape, generator=noise_generator).to(device)
        if sampler == "ddim":
            result = run.diffusion.ddim_sample(run.model, x_T=x_T, sampling_steps=sampling_steps,
                                               final_timestep=final_timestep, generator=step_generator, **cond)
        else:
            result = run.diffusion.ddpm_sample(run.model, x_T=x_T, generator=step_generator, **cond)
        raws.append(run.decode(result))
        norms.append(_raw_quat_norms(run.normalizer, result.x0[:, :len(run.normalizer.active)].double().cpu()).numpy())
    raw = np.concatenate(raws)
    if not run.multitask:  # no contact head: label contacts as the data does
        raw[..., CONTACT_CHANNELS] = np.stack([foot_contacts(p) for p in joint_positions(raw)])
    return GeneratedWindows(raw, np.concatenate(norms), "head" if run.multitask else "rule",
                            time.perf_counter() - start)


def _raw_quat_norms(normalizer: Normalizer, rot: torch.Tensor) -> torch.Tensor:
    """``|q|`` per joint of de-normalised active rotations ``[B, C, T]``, before renormalising.

    Returns ``[B, J, T]`` for the joints with at least one active channel: how far the model's
    raw output is from unit quaternions (the real data is exactly 1).
    """
    mean, std = (torch.as_tensor(a[:N_ROTATION], dtype=rot.dtype) for a in (normalizer.mean, normalizer.std))
    full = mean[None, :, None].repeat(len(rot), 1, rot.shape[-1])
    active = torch.as_tensor(normalizer.active)
    full[:, active] = rot * std[active, None] + mean[active, None]
    joints = np.unique(normalizer.active // 4)
    return full.reshape(len(rot), N_ROTATION // 4, 4, -1)[:, joints].norm(dim=2)


@torch.no_grad()
def denoising_error(run: Run, windows: WindowSet, timesteps: Any = (0, 10, 25, 50, 100, 200, 400, 700, 999),
                    seed: int = 0, batch_size: int = 256) -> dict[str, np.ndarray]:
    """How well the model's one-step estimate ``x0_hat`` recovers real windows noised to level ``t``.

    Each window (raw ``[N, T, 132]``, e.g. ``data.heldout.unpadded()``) is encoded (``Run.encode``),
    noised with Eq. 7 at every ``t`` (one seeded noise per window, the same at every level) and
    denoised once under its own labels. Returns ``timesteps [K]``, ``error [K]`` (root mean square
    of ``x0_hat - x0`` over the diffused channels, in z-score units) and ``input_noise [K]``
    (``sqrt(1 - alpha_bar_t)``, the RMS error of the noisy input itself, up to the ``a`` scale):
    an estimate that improves on what it was given has ``error < input_noise``. Taught in
    notebooks/03, section 6.
    """
    x0, _ = run.encode(windows.windows)
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(seed)).to(x0.device)
    styles = torch.as_tensor(windows.styles, device=x0.device)
    contents = torch.as_tensor(windows.contents, device=x0.device)
    kind = run.model.prediction
    errors = []
    for t in timesteps:
        squared = 0.0
        for first in range(0, len(x0), batch_size):
            part = slice(first, first + batch_size)
            t_batch = torch.full((len(x0[part]),), int(t), dtype=torch.long, device=x0.device)
            x_t = run.diffusion.q_sample(x0[part], t_batch, noise[part])
            prediction = run.model(x_t, t_batch, styles[part], contents[part])[kind]
            x0_hat = run.diffusion.convert(prediction, x_t, t_batch, kind, "x0")
            squared += float((x0_hat - x0[part]).double().square().sum())
        errors.append(math.sqrt(squared / x0.numel()))
    grid = np.asarray(timesteps, dtype=np.int64)
    return {"timesteps": grid, "error": np.asarray(errors),
            "input_noise": run.diffusion.sqrt_one_minus_alphas_cumprod[grid].numpy()}


# ----------------------------------------------------------------------------------------------
# The evaluation
# ----------------------------------------------------------------------------------------------


def _scores(prefix: str, generated: np.ndarray, real: np.ndarray, train: np.ndarray, n_boot: int, seed: int,
            labels: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
            groups: tuple[np.ndarray, np.ndarray]) -> dict[str, Any]:
    """FID and KID of generated vs real features, with clip-resampled 95% intervals and the floors.

    ``labels``: (train styles, contents) and (real styles, contents), for the matched floor;
    ``groups``: the clip of each generated and each real row (paired clip bootstrap).
    """
    n = min(len(generated), len(train))
    floor, floor_std = real_floor(train, real, n, seed=seed)
    matched, matched_std = matched_real_floor(train, real, *labels, seed=seed)
    kid_floor, _ = real_floor(train, real, n, seed=seed, metric=kernel_inception_distance)
    value = fid(generated, real)
    intervals = dict(n_boot=n_boot, seed=seed, groups_a=groups[0], groups_b=groups[1])
    return {
        f"{prefix}fid": value,
        f"{prefix}fid_ci95": bootstrap_ci(fid, generated, real, floor=0.0, **intervals),
        f"{prefix}fid_real_floor": floor,
        f"{prefix}fid_real_floor_std": floor_std,
        f"{prefix}fid_real_floor_n": n,
        f"{prefix}fid_over_floor": value / floor if floor > 0 else float("nan"),
        f"{prefix}fid_real_floor_matched": matched,
        f"{prefix}fid_real_floor_matched_std": matched_std,
        f"{prefix}fid_over_matched_floor": value / matched if matched > 0 else float("nan"),
        f"{prefix}kid": kernel_inception_distance(generated, real),
        f"{prefix}kid_ci95": bootstrap_ci(kernel_inception_distance, generated, real, **intervals),
        f"{prefix}kid_real_floor": kid_floor,
    }


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def _ratio_intervals(gen: dict[str, np.ndarray], real: dict[str, np.ndarray], groups: tuple[np.ndarray, np.ndarray],
                     n_boot: int, seed: int) -> dict[str, list[float]]:
    """95% intervals of the generated / real ratios of jitter, foot skating and nearest-training
    distance, resampling whole clips, paired as for FID (``metrics.bootstrap_ci``).

    ``gen`` / ``real`` hold ``positions [N, T, J, 3]``, ``contacts [N, T, 4]`` and ``nn [N]``.
    The rows are passed to ``bootstrap_ci`` as their indices, so each replicate recomputes the
    pooled statistic (e.g. jitter over all drawn windows) exactly as the point estimate does.
    """
    measures = {
        "jitter_ratio": lambda d, rows: jitter(d["positions"][rows]),
        "foot_skating_ratio": lambda d, rows: foot_skating(d["positions"][rows], d["contacts"][rows]),
        "nn_train_ratio": lambda d, rows: float(d["nn"][rows].mean()),
    }
    rows_a, rows_b = np.arange(len(gen["nn"]))[:, None], np.arange(len(real["nn"]))[:, None]
    intervals = {}
    for key, measure in measures.items():
        def ratio(a: np.ndarray, b: np.ndarray, measure=measure) -> float:
            return _ratio(measure(gen, a[:, 0].astype(int)), measure(real, b[:, 0].astype(int)))

        intervals[f"{key}_ci95"] = list(bootstrap_ci(ratio, rows_a, rows_b, n_boot=n_boot, seed=seed,
                                                     groups_a=groups[0], groups_b=groups[1]))
    return intervals


def jsonable(value: Any) -> Any:
    """Plain Python types with NaN/inf as None, so ``json.dump`` writes strict JSON."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def reference_windows(data: PreparedData, split: str = "heldout", windows: str = "unpadded") -> WindowSet:
    """The real windows a model is compared with: ``split``'s windows, unpadded ones by default."""
    if split not in REFERENCE_SPLITS:
        raise EvaluationError(f"unknown reference split {split!r}; expected one of {', '.join(REFERENCE_SPLITS)}")
    if windows not in WINDOW_CHOICES:
        raise EvaluationError(f"windows={windows!r}; expected one of {', '.join(WINDOW_CHOICES)}")
    chosen = data.windows(split)
    return chosen.unpadded() if windows == "unpadded" else chosen


def _motion(raw: np.ndarray, positions: np.ndarray) -> dict[str, float]:
    """Jitter, foot skating, root speed and contact rate of raw windows ``[N, T, 132]``."""
    contacts = raw[..., CONTACT_CHANNELS]
    return {"jitter": jitter(positions), "foot_skating": foot_skating(positions, contacts),
            "root_speed": root_speed(raw), "contact_rate": float((contacts > 0.5).mean())}


def evaluate_model(run: Run, data: PreparedData, classifiers: Classifiers | str | Path | None = None,
                   n_samples: int | None = None, sampler: str = "ddim", sampling_steps: int = 50, seed: int = 0,
                   batch_size: int = 256, n_boot: int | None = None, features_path: str | Path | None = None,
                   split: str = "heldout", windows: str = "unpadded", final_timestep: int | None = None,
                   say: Callable[[str], None] = print) -> dict[str, Any]:
    """Score a trained run against the real windows of ``split`` (``"heldout"`` for results,
    ``"validation"`` for decisions) of ``data``, the data it was trained on.

    Generates ``n_samples`` windows (default: as many as there are reference windows) whose
    labels copy the reference set's, then measures, next to the same numbers for real clips:

    - ``fid`` (content-classifier features, Eq. 13), ``style_fid``, ``kid``, ``style_kid``, each
      with a 95% interval that resamples whole clips, and the real floor at the same count
      (``*_real_floor``: random training windows; ``*_real_floor_matched``: training windows with
      the reference labels, the fair floor for a generated set with those labels);
    - ``content_accuracy`` / ``style_accuracy`` of the generated clips w.r.t. their labels;
    - ``diversity`` (mean pairwise content-feature distance) and ``multimodality`` (the same
      within each (style, content) condition);
    - ``jitter``, ``foot_skating``, ``root_speed``, ``contact_rate`` and the generated / real
      ratios, the real ones on the same windows (unpadded by default); ``jitter_all_windows_real``
      etc. on every window of the split, padded ones included, as a labelled extra;
    - ``quat_norm_*`` of the de-normalised rotations before renormalisation;
    - ``nn_train_*``: distance to the nearest training window, for generated and for real
      windows (a generated / real ratio well below 1 means copying);
    - ``jitter_ratio_ci95``, ``foot_skating_ratio_ci95``, ``nn_train_ratio_ci95``: 95% intervals
      of those ratios, resampling whole clips (``_ratio_intervals``).

    ``features_path`` writes ``real`` and ``generated`` content features ``[N, D]`` (and the
    style ones, and each row's clip) to an ``.npz``; ``fid(real, generated)`` recomputes ``fid``.
    Returns a JSON-ready dict. Taught in notebooks/07, section 7.
    """
    start = time.perf_counter()
    check_data(run, data)
    reference = reference_windows(data, split, windows)
    if len(reference) < 2 or len(data.train) < 2:
        raise DataError(f"evaluation needs real and training windows; the data has {len(reference)} "
                        f"{windows} {split} and {len(data.train)} training windows")
    classifiers = resolve_classifiers(data, classifiers, getattr(run, "path", None) and Path(run.path).parent,
                                      seed=0, say=say)
    n = len(reference) if n_samples is None else int(n_samples)
    if n < 2:
        raise EvaluationError(f"n_samples={n}: FID needs at least 2 generated windows")
    n_boot = budget(200, 50) if n_boot is None else n_boot
    styles, contents, copied = matched_labels(reference.styles, reference.contents, n, seed, return_index=True)
    marks = {"classifiers": time.perf_counter()}
    final_timestep = FINAL_TIMESTEP if final_timestep is None else final_timestep
    gen = generate_windows(run, styles, contents, sampler, sampling_steps, seed, batch_size, final_timestep)
    marks["sampling"] = time.perf_counter()

    train = data.train
    train_unpadded = train.unpadded() if windows == "unpadded" and (~train.padded).sum() >= 2 else train
    gen_content, gen_style = classifiers.features(gen.raw)
    real_content, real_style = classifiers.features(reference.windows)
    train_content, train_style = classifiers.features(train_unpadded.windows)
    gen_pred, real_pred = classifiers.predict(gen.raw), classifiers.predict(reference.windows)

    everything = data.windows(split)  # the reference windows are these, or their unpadded ones
    all_positions = joint_positions(everything.windows)
    gen_positions = joint_positions(gen.raw)
    real_positions = all_positions[~everything.padded] if windows == "unpadded" else all_positions
    gen_motion = _motion(gen.raw, gen_positions)
    real_motion = _motion(reference.windows, real_positions)
    all_motion = _motion(everything.windows, all_positions)

    bank = classifier_input(classifiers.normalizer, train.windows).flatten(1)
    nn_gen = nearest_distances(classifier_input(classifiers.normalizer, gen.raw).flatten(1), bank)
    nn_real = nearest_distances(classifier_input(classifiers.normalizer, reference.windows).flatten(1), bank)
    marks["features"] = time.perf_counter()

    metrics: dict[str, Any] = {
        "reference": f"{split}, {windows} windows", "n_generated": n, "n_reference": len(reference),
        "n_heldout": len(reference) if split == "heldout" else len(data.heldout), "n_train": len(train),
        "n_train_floor": len(train_unpadded), "sampler": sampler,
        "sampling_steps": sampling_steps if sampler == "ddim" else run.diffusion.num_timesteps, "seed": seed,
        "final_timestep": final_timestep if sampler == "ddim" else 0,
        "checkpoint_step": int(getattr(run, "step", -1)), "data_hash": data.data_hash,
        "data_split": data.split_name,
        "classifier_heldout_content_accuracy": classifiers.report.get("heldout_content_accuracy"),
        "classifier_heldout_style_accuracy": classifiers.report.get("heldout_style_accuracy"),
    }
    labels = ((train_unpadded.styles, train_unpadded.contents), (reference.styles, reference.contents))
    groups = (reference.clips[copied], reference.clips)
    metrics |= _scores("", gen_content, real_content, train_content, n_boot, seed, labels, groups)
    metrics |= _scores("style_", gen_style, real_style, train_style, n_boot, seed, labels, groups)
    marks["scores"] = time.perf_counter()
    metrics |= {
        "content_accuracy": accuracy(gen_pred[0], contents), "style_accuracy": accuracy(gen_pred[1], styles),
        "content_accuracy_real": accuracy(real_pred[0], reference.contents),
        "style_accuracy_real": accuracy(real_pred[1], reference.styles),
        "diversity": mean_pairwise_distance(gen_content),
        "diversity_real": mean_pairwise_distance(real_content),
        "multimodality": multimodality(gen_content, styles, contents),
        "multimodality_real": multimodality(real_content, reference.styles, reference.contents),
        "contacts_from": gen.contacts_from,
        "quat_norm_mean": float(gen.quat_norms.mean()), "quat_norm_min": float(gen.quat_norms.min()),
        "quat_norm_max": float(gen.quat_norms.max()),
        "quat_norm_abs_error": float(np.abs(gen.quat_norms - 1).mean()),
        "nn_train_generated": float(nn_gen.mean()), "nn_train_real": float(nn_real.mean()),
        "nn_train_ratio": _ratio(float(nn_gen.mean()), float(nn_real.mean())),
    }
    for key in ("jitter", "foot_skating", "root_speed", "contact_rate"):
        metrics[key], metrics[f"{key}_real"] = gen_motion[key], real_motion[key]
        metrics[f"{key}_all_windows_real"] = all_motion[key]
        if key in ("jitter", "foot_skating"):
            metrics[f"{key}_ratio"] = _ratio(gen_motion[key], real_motion[key])
            metrics[f"{key}_ratio_all_windows"] = _ratio(gen_motion[key], all_motion[key])
    metrics |= _ratio_intervals(
        {"positions": gen_positions, "contacts": gen.raw[..., CONTACT_CHANNELS], "nn": nn_gen},
        {"positions": real_positions, "contacts": reference.windows[..., CONTACT_CHANNELS], "nn": nn_real},
        groups, n_boot, seed)
    previous = start
    for stage, mark in marks.items():  # where the time went: classifiers, sampling, features, scores
        metrics[f"seconds_{stage}"], previous = mark - previous, mark
    metrics["seconds_total"] = time.perf_counter() - start
    if features_path is not None:
        arrays = dict(real=real_content, generated=gen_content, real_style=real_style, generated_style=gen_style,
                      styles=styles, contents=contents, real_clips=groups[1], generated_clips=groups[0])
        atomic_write(features_path, lambda handle: np.savez(handle, **arrays))
    return jsonable(metrics)


# ----------------------------------------------------------------------------------------------
# Style transfer that keeps the clip
# ----------------------------------------------------------------------------------------------


def clip_predictions(classifiers: Classifiers, clips: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(content, style) labels ``[N]`` of whole clips ``[T_i, 132]``: the classifiers' probabilities
    averaged over each clip's 32-frame windows (``windows.make_windows``)."""
    from smlib.windows import make_windows

    windows = [make_windows(clip) for clip in clips]
    x = classifier_input(classifiers.normalizer, np.concatenate(windows))
    with torch.no_grad():
        probabilities = [torch.softmax(net.eval()(x), -1).numpy() for net in (classifiers.content, classifiers.style)]
    bounds = np.cumsum([0] + [len(w) for w in windows])
    return tuple(np.array([p[a:b].mean(0).argmax() for a, b in zip(bounds[:-1], bounds[1:])])
                 for p in probabilities)


def _other_takes(data: PreparedData, index: int) -> list[np.ndarray]:
    """The other takes of clip ``index``'s motion (same style and file index) in the data."""
    from smlib.xia import parse_clip_name

    name = parse_clip_name(data.clip_names[index] + ".bvh")
    return [data.clips[other] for other, stem in enumerate(data.clip_names)
            if other != index and (parse_clip_name(stem + ".bvh").style, parse_clip_name(stem + ".bvh").file_index)
            == (name.style, name.file_index)]


def _contact_floor(data: PreparedData, indices: np.ndarray, index: int, cleanup: bool) -> float:
    """Contact F1 against clip ``index``'s contacts of *another* clip of the split given those
    contacts (and cleaned up): what ``keep_contacts`` scores with no transfer at all."""
    from smlib.metrics import contact_f1
    from smlib.postprocess import remove_foot_skating

    other = data.clips[indices[(list(indices).index(index) + 1) % len(indices)]]
    source = data.clips[index]
    n = min(len(other), len(source))
    given = np.array(other[:n])
    given[:, CONTACT_CHANNELS] = source[:n, CONTACT_CHANNELS]
    positions = remove_foot_skating(given).world_positions() if cleanup else joint_positions(given[None])[0]
    return contact_f1(foot_contacts(positions), source[:n, CONTACT_CHANNELS])


def evaluate_transfer(run: Run, data: PreparedData, classifiers: Classifiers | str | Path | None = None,
                      t0s: tuple[float, ...] = (0.1, 0.25, 0.5, 0.75), methods: tuple[str, ...] = ("sdedit", "inversion"),
                      split: str = "heldout", sampling_steps: int = 50, keep_root: bool = True,
                      root_guidance: float = 0.0, guidance: float = 0.0, keep_contacts: bool = False,
                      cleanup: bool = False, seed: int = 0, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Style transfer of every ``split`` clip into all 8 styles, for every ``t0`` and method.

    For each result, next to its source: the target-style and content accuracy of the project's
    classifiers (``clip_predictions``), the F1 of its foot-contact frames (found from its joint
    positions by the data's rule) against the source's, the mean distance of its ground path to
    the source's, and its pose distance to the source (``metrics.aligned_pose_distance``) with,
    where the data has other takes of the same motion, that distance divided by the distance of
    the closest other take (each at its best time shift); and its foot skating
    (``metrics.foot_skating``) next to the source's. ``guidance``, ``keep_root``,
    ``root_guidance`` and ``keep_contacts`` are ``editing.transfer``'s; with ``cleanup`` the
    contacts and skating are those of the result after ``postprocess.remove_foot_skating`` (what an
    animator exports), the pose distance that of the network's output. With ``keep_contacts``,
    ``contact_f1_floor`` is what the same contacts and clean-up give another clip of the split:
    the agreement that comes from the contacts alone.
    Returns the classifiers' accuracy on the real source clips (``*_accuracy_real``, the ceiling),
    ``rows`` (one per method and t0, means over clips and styles, and the same for the
    results whose style is the source's own: ``same_*``) and ``clips`` (every result). Taught in
    notebooks/06, section 11.
    """
    from smlib.editing import transfer
    from smlib.features import foot_contacts, joint_positions
    from smlib.metrics import aligned_pose_distance, contact_f1, root_path_error
    from smlib.postprocess import remove_foot_skating
    from smlib.xia import STYLES

    check_data(run, data)
    classifiers = resolve_classifiers(data, classifiers, getattr(run, "path", None) and Path(run.path).parent, say=say)
    indices = np.flatnonzero(data.clip_split == split)
    if not len(indices):
        raise EvaluationError(f"the data has no {split} clips")
    real_content, real_style = clip_predictions(classifiers, [data.clips[i] for i in indices])
    records = []
    start = time.perf_counter()
    for index in indices:
        source = data.clips[index]
        if len(source) < 2 * run.config.model.time_multiple:
            continue
        style, content = int(data.clip_styles[index]), int(data.clip_contents[index])
        takes = min((aligned_pose_distance(source, take) for take in _other_takes(data, index)), default=float("nan"))
        floor = _contact_floor(data, indices, index, cleanup) if keep_contacts else float("nan")
        source_positions = joint_positions(source[None])[0]
        source_skating = foot_skating(source_positions, foot_contacts(source_positions))
        for method in methods:
            for t0 in t0s:
                out = transfer(run, source, "all", t0, method=method, content=content, source_style=style,
                               sampling_steps=sampling_steps, keep_root=keep_root, root_guidance=root_guidance,
                               guidance=guidance, keep_contacts=keep_contacts, seed=seed)
                predicted_content, predicted_style = clip_predictions(classifiers, list(out))
                positions = (np.stack([remove_foot_skating(clip).world_positions() for clip in out]) if cleanup
                             else joint_positions(out))
                contacts = [foot_contacts(p) for p in positions]
                for target, result in enumerate(out):
                    distance = aligned_pose_distance(result, source)
                    records.append({
                        "clip": data.clip_names[index], "method": method, "t0": t0, "style": STYLES[target],
                        "same_style": target == style, "style_correct": bool(predicted_style[target] == target),
                        "content_correct": bool(predicted_content[target] == content),
                        "contact_f1": contact_f1(contacts[target], source[:, CONTACT_CHANNELS]),
                        "root_path_error": root_path_error(result, source), "pose_distance": distance,
                        "pose_distance_takes": takes, "pose_ratio": distance / takes if takes > 0 else float("nan"),
                        "foot_skating": foot_skating(positions[target], contacts[target]),
                        "foot_skating_source": source_skating, "contact_f1_floor": floor,
                    })
    rows = []
    for method in methods:
        for t0 in t0s:
            mine = [r for r in records if r["method"] == method and r["t0"] == t0]
            same = [r for r in mine if r["same_style"]]
            row = {"method": method, "t0": t0, "n": len(mine)}
            for prefix, group in (("", mine), ("same_", same)):
                for key, value in (("style_accuracy", "style_correct"), ("content_accuracy", "content_correct"),
                                   ("contact_f1", "contact_f1"), ("root_path_error", "root_path_error"),
                                   ("pose_distance", "pose_distance"), ("pose_ratio", "pose_ratio"),
                                   ("foot_skating", "foot_skating"), ("foot_skating_source", "foot_skating_source"),
                                   ("contact_f1_floor", "contact_f1_floor")):
                    values = np.array([float(r[value]) for r in group])
                    row[prefix + key] = float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
            rows.append(row)
    return jsonable({"split": split, "sampling_steps": sampling_steps, "keep_root": keep_root,
                     "root_guidance": root_guidance, "guidance": guidance, "keep_contacts": keep_contacts,
                     "cleanup": cleanup,
                     "style_accuracy_real": accuracy(real_style, data.clip_styles[indices]),
                     "content_accuracy_real": accuracy(real_content, data.clip_contents[indices]),
                     "seconds": time.perf_counter() - start, "rows": rows,
                     "clips": records})


#: The lag search of ``timing``: half a second, under half a repeated 2-4 s clip's period.
MAX_LAG = 15
_TOES, _FOOT, _ROOT_HEIGHT = (5, 10), (4, 5, 9, 10), 125


def timing(result: np.ndarray, source: np.ndarray, max_lag: int = MAX_LAG) -> tuple[int, float]:
    """(lag, correlation at lag 0) of two foot-height signals ``[T]`` (a result's and its source's).

    The lag is the shift of the result within ``max_lag`` frames (and at least half the clip of
    overlap) with the largest correlation; positive: the result runs ahead of the source."""
    a, b = result - result.mean(), source - source.mean()

    def correlation(shift: int) -> float:
        x, y = (a[shift:], b[: len(b) - shift]) if shift >= 0 else (a[:shift], b[-shift:])
        denominator = np.linalg.norm(x) * np.linalg.norm(y)
        return float(x @ y / denominator) if denominator > 0 else 0.0

    shifts = [s for s in range(-max_lag, max_lag + 1) if len(a) - abs(s) >= len(a) // 2]
    return int(-max(shifts, key=correlation)), correlation(0)


def transfer_scores(result: np.ndarray, source: np.ndarray) -> dict[str, float]:
    """How a transferred clip ``[T, 132]`` keeps its source ``[T, 132]`` and stands on the floor.

    ``contact_f1`` (its contacts by the data's rule against the source's), ``root_path_error``,
    ``toe_contact_height`` (mean |toe height| over its toes' contact frames; the floor is y = 0),
    ``toe_min``, ``root_height_max``, ``jitter_ratio`` (``metrics.jitter`` over the source's), and
    the ``lag`` / ``foot_height_correlation`` of ``timing`` on the mean foot-joint heights."""
    from smlib.metrics import contact_f1, jitter, root_path_error

    positions, source_positions = joint_positions(result[None])[0], joint_positions(source[None])[0]
    contacts = foot_contacts(positions)
    toes = positions[:, list(_TOES), 1]
    down = toes[contacts[:, [1, 3]] > 0.5]
    lag, correlation = timing(positions[:, list(_FOOT), 1].mean(1), source_positions[:, list(_FOOT), 1].mean(1))
    return {"contact_f1": contact_f1(contacts, source[:, CONTACT_CHANNELS]),
            "root_path_error": root_path_error(result, source),
            "toe_contact_height": float(np.abs(down).mean()) if down.size else float("nan"),
            "toe_min": float(toes.min()), "root_height_max": float(result[:, _ROOT_HEIGHT].max()),
            "jitter_ratio": jitter(positions[None]) / jitter(source_positions[None]),
            "lag": lag, "foot_height_correlation": correlation}


def evaluate_clips(run: Run, clips: str | Path, classifiers: Classifiers, *, t0: float = 0.5,
                   method: str = "sdedit", sampling_steps: int = 50, seed: int = 0,
                   familiarity: Any = None, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Style transfer of every clip a folder's ``labels.csv`` lists into all 8 styles, scored.

    Each clip is read by ``clips.read_clip`` (any rate, CMU names, rest pose, bone lengths) and
    transferred by ``editing.transfer`` with its labels; each result gets ``style_correct`` (the
    classifiers name the target style) and ``transfer_scores``. A clip that cannot be read is
    listed under ``skipped`` with its one-line error; with a ``familiarity``
    (``editing.Familiarity``) each clip's distance to the training clips is recorded and a clip
    beyond its threshold is ``warned``. Returns ``summary`` (means over all results, the share
    of results with a toe under -1, the lowest toe), ``clips`` (one row per clip) and ``results``.
    """
    from smlib.clips import read_clip
    from smlib.editing import transfer
    from smlib.errors import SmlibError
    from smlib.xia import STYLES, read_labels

    folder = Path(clips)
    labels = read_labels(folder)
    shortest = 2 * run.config.model.time_multiple
    results, rows, skipped = [], [], []
    start = time.perf_counter()
    for file, (style, content) in sorted(labels.items()):
        try:
            clip = read_clip(folder / file, min_frames=shortest)
        except SmlibError as error:
            skipped.append({"file": file, "error": str(error)})
            say(f"skipped {error}")
            continue
        distance = familiarity.check(run, clip.features, file) if familiarity is not None else float("nan")
        out = transfer(run, clip.features, "all", t0, method=method, content=content, source_style=style,
                       sampling_steps=sampling_steps, seed=seed)
        _, predicted = clip_predictions(classifiers, list(out))
        mine = [{"file": file, "target": STYLES[target], "style_correct": bool(predicted[target] == target),
                 **transfer_scores(result, clip.features)} for target, result in enumerate(out)]
        results += mine
        rows.append({"file": file, "style": style, "content": content, "read": clip.describe(),
                     "distance": distance,
                     "warned": bool(familiarity is not None and distance > familiarity.threshold),
                     **_means(mine)})
    if not results:
        raise EvaluationError(f"{folder}: none of the {len(labels)} clips in labels.csv could be transferred")
    return jsonable({"folder": folder.name, "t0": t0, "method": method, "sampling_steps": sampling_steps,
                     "seed": seed, "seconds": time.perf_counter() - start, "summary": _means(results),
                     "clips": rows, "skipped": skipped, "results": results})


def _means(records: list[dict[str, Any]]) -> dict[str, float]:
    """Means of the scores over ``records``, the share with a toe under -1 and the lowest toe."""
    keys = ("style_correct", "contact_f1", "root_path_error", "toe_contact_height", "toe_min", "root_height_max",
            "jitter_ratio", "lag", "foot_height_correlation")
    row = {}
    for key in keys:
        values = np.array([float(r[key]) for r in records])
        row["style_accuracy" if key == "style_correct" else key] = (float(np.nanmean(values)) if np.isfinite(values).any()
                                                                   else float("nan"))
    row["abs_lag"] = float(np.mean([abs(r["lag"]) for r in records]))
    row["below_floor"] = float(np.mean([r["toe_min"] < -1 for r in records]))
    row["toe_min_lowest"] = float(min(r["toe_min"] for r in records))
    row["n_results"] = len(records)
    return row


def format_clips(result: dict[str, Any]) -> str:
    """The rows of ``evaluate_clips`` as a text table, one line per clip and the summary."""
    keys = ("style_accuracy", "contact_f1", "root_path_error", "toe_contact_height", "toe_min_lowest",
            "jitter_ratio", "abs_lag", "foot_height_correlation")
    short = ("style", "F1", "path", "toe@c", "toemin", "jitter", "|lag|", "corr")
    lines = [f"{'clip':32} " + " ".join(f"{k:>7}" for k in short) + "  warned"]
    for row in [*result["clips"], {"file": "all", **result["summary"], "warned": ""}]:
        cells = " ".join(f"{row[k]:7.2f}" if row.get(k) is not None else f"{'n/a':>7}" for k in keys)
        lines.append(f"{row['file'][:32]:32} {cells}  {row['warned']}")
    lines += [f"skipped {item['file']}: {item['error']}" for item in result["skipped"]]
    return "\n".join(lines)


def format_transfer(result: dict[str, Any]) -> str:
    """The rows of ``evaluate_transfer`` as a text table."""
    keys = ("style_accuracy", "content_accuracy", "contact_f1", "root_path_error", "pose_distance", "pose_ratio",
            "same_pose_distance", "same_pose_ratio", "foot_skating", "foot_skating_source")
    if result.get("keep_contacts"):
        keys += ("contact_f1_floor",)
    lines = [f"{'method':10} {'t0':>5} " + " ".join(f"{k:>18}" for k in keys)]
    for row in result["rows"]:
        cells = " ".join(f"{row[k]:18.3f}" if row.get(k) is not None else f"{'n/a':>18}" for k in keys)
        lines.append(f"{row['method']:10} {row['t0']:5.2f} {cells}")
    if "style_accuracy_real" in result:
        lines.append(f"the real source clips: style accuracy {result['style_accuracy_real']:.3f}, "
                     f"content accuracy {result['content_accuracy_real']:.3f}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# the printed summary (what smlib evaluate prints)
# ----------------------------------------------------------------------------------------------

#: (key, label, key of the same measurement on real clips)
_SUMMARY = [("fid", "FID (content features, Eq. 13)", "fid_real_floor_matched"),
            ("style_fid", "FID (style features)", "style_fid_real_floor_matched"),
            ("kid", "KID (content features)", "kid_real_floor"),
            ("content_accuracy", "content accuracy", "content_accuracy_real"),
            ("style_accuracy", "style accuracy", "style_accuracy_real"),
            ("diversity", "diversity", "diversity_real"),
            ("multimodality", "multimodality", "multimodality_real"),
            ("root_speed", "root speed (units/s)", "root_speed_real"),
            ("foot_skating", "foot skating (units/s)", "foot_skating_real"),
            ("jitter", "jitter (units/s^2)", "jitter_real"),
            ("nn_train_generated", "distance to nearest train window", "nn_train_real"),
            ("quat_norm_mean", "|q| before renormalising", None)]


def format_metrics(metrics: dict[str, Any]) -> str:
    """A small table of the headline metrics: generated clips, real clips (for FID: the
    label-matched real floor at the same count; KID: the random floor), and the 95% interval."""
    def cell(value: Any) -> str:
        return f"{value:12.4g}" if isinstance(value, (int, float)) else f"{'n/a':>12}"

    lines = [f"{metrics['n_generated']} generated vs {metrics['n_reference']} real windows "
             f"({metrics['reference']}; {metrics['sampler']}, {metrics['sampling_steps']} steps, "
             f"seed {metrics['seed']})",
             f"{'metric':34} {'generated':>12} {'real|floor':>12}  95% interval (whole clips resampled)"]
    for key, label, real_key in _SUMMARY:
        ci = metrics.get(f"{key}_ci95")
        interval = f"  [{ci[0]:.4g}, {ci[1]:.4g}]" if ci and None not in ci else ""
        real = cell(metrics.get(real_key)) if real_key else ""
        lines.append(f"{label:34} {cell(metrics.get(key))} {real:>12}{interval}")
    return "\n".join(lines)
