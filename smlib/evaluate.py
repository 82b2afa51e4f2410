"""Honest evaluation: classifiers, FID (Eq. 13), KID, accuracies, diversity and motion quality.

The paper scores a model by the Frechet distance between Gaussians fitted to the penultimate
features of a pre-trained content classifier, on generated and on real clips (Eq. 13):

    FID = |mu_g - mu_r|^2 + tr(S_g + S_r - 2 (S_g S_r)^(1/2))

The reference's version of this measurement is broken in ways that change the number (see
reference_pipeline.md section 6); here each is fixed:

- B7/B8: the classifiers are real ``MotionClassifier`` nets trained with cross-entropy on labels
  (never fed the labels as inputs).
- B9: real statistics come from HELD-OUT windows that neither the diffusion model nor the
  classifiers saw; the reference compared against the model's own training windows.
- B10: generated labels follow the held-out label distribution, not a fixed unbalanced walk.
- B10/B13: no BatchNorm and no minibatch-statistic channel, so a clip's features never depend on
  which other clips share its batch.

FID is biased upwards at small sample counts (the bias shrinks like 1/N), so a number means
something only next to the **real floor**: the FID between real training windows and the held-out
windows at the same count as the generated set. Every score is reported with a bootstrap 95%
interval.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import scipy.linalg
import scipy.spatial
import torch
import torch.nn.functional as F
from torch import nn

from smlib.config import DEFAULT_CACHE, budget
from smlib.data import CONTENTS, N_MOTION, N_ROTATION, STYLES, Normalizer, PreparedData
from smlib.errors import CheckpointError, DataError, SmlibError
from smlib.features import features_to_motion, foot_contacts
from smlib.kinematics import forward_kinematics
from smlib.postprocess import foot_skating
from smlib.sampling import decode
from smlib.train import check_data

CLASSIFIERS_FORMAT = 2  # 2: trained on windows with continuous quaternion signs
FPS = 30.0
#: Training steps per classifier. On the 56-file data (191 training, 84 held-out windows) 200
#: steps reach 97% held-out content and 85% style accuracy (mean of 3 seeds) in ~20 s of one CPU
#: core for both; more steps only overfit the training windows.
CLASSIFIER_STEPS = 200


class EvaluationError(SmlibError):
    """Features or samples that cannot be scored as asked."""


# ----------------------------------------------------------------------------------------------
# Frechet distance, KID, bootstrap
# ----------------------------------------------------------------------------------------------


def _as_features(name: str, x: Any) -> np.ndarray:
    x = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
    if x.ndim != 2:
        raise EvaluationError(f"{name}: expected features [N, D], got shape {tuple(x.shape)}")
    if not np.isfinite(x).all():
        raise EvaluationError(f"{name}: features contain NaN or inf")
    return x


def _check_pair(feat_a: Any, feat_b: Any, min_count: int = 2) -> tuple[np.ndarray, np.ndarray]:
    a, b = _as_features("feat_a", feat_a), _as_features("feat_b", feat_b)
    if a.shape[1] != b.shape[1]:
        raise EvaluationError(f"feature dimensions differ: feat_a has {a.shape[1]}, feat_b has {b.shape[1]}")
    for name, x in (("feat_a", a), ("feat_b", b)):
        if len(x) < min_count:
            raise EvaluationError(
                f"{name}: {len(x)} samples; a covariance needs at least {min_count} "
                f"(and more than D={x.shape[1]} for a full-rank one)")
    return a, b


def frechet_distance(mu1: Any, sigma1: Any, mu2: Any, sigma2: Any, eps: float = 1e-6) -> float:
    """Frechet distance between N(mu1, sigma1) and N(mu2, sigma2) (Eq. 13).

    ``mu [D]``, ``sigma [D, D]``. The matrix square root is ``scipy.linalg.sqrtm`` of
    ``sigma1 @ sigma2``. Safeguards: if it is not finite (singular covariances), ``eps * I`` is
    added to both covariances and it is retried; a complex result whose imaginary diagonal is
    below 1e-3 is taken as rounding error and dropped, a larger one raises.
    """
    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    sigma1 = np.atleast_2d(np.asarray(sigma1, np.float64))
    sigma2 = np.atleast_2d(np.asarray(sigma2, np.float64))
    d = mu1.shape[0]
    if mu1.shape != (d,) or mu2.shape != (d,) or sigma1.shape != (d, d) or sigma2.shape != (d, d):
        raise EvaluationError(
            f"expected mu [D] and sigma [D, D] with one D; got mu1 {mu1.shape}, sigma1 {sigma1.shape}, "
            f"mu2 {mu2.shape}, sigma2 {sigma2.shape}")
    covmean = scipy.linalg.sqrtm(sigma1 @ sigma2)
    if not np.isfinite(covmean).all():
        offset = eps * np.eye(d)
        covmean = scipy.linalg.sqrtm((sigma1 + offset) @ (sigma2 + offset))
    if np.iscomplexobj(covmean):
        worst = np.abs(np.diagonal(covmean).imag).max()
        if worst > 1e-3:
            raise EvaluationError(f"sqrtm(sigma1 @ sigma2) has an imaginary component {worst:.3g} > 1e-3")
        covmean = covmean.real
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * np.trace(covmean))


def _trace_sqrt_product(centred_a: np.ndarray, centred_b: np.ndarray) -> float:
    """``tr sqrtm(S_a S_b)`` for sample covariances ``S = X^T X / (n - 1)`` of centred ``X [n, D]``.

    The nonzero eigenvalues of ``S_a S_b`` are the squared singular values of
    ``X_a X_b^T / sqrt((n_a - 1)(n_b - 1))``, so the trace is that matrix's nuclear norm: exact
    for any count (no singular-covariance trouble when n < D) and an [n_a, n_b] SVD instead of a
    [D, D] Schur decomposition.
    """
    cross = centred_a @ centred_b.T
    scale = math.sqrt((len(centred_a) - 1) * (len(centred_b) - 1))
    return float(np.linalg.svd(cross, compute_uv=False).sum() / scale)


def fid(feat_a: Any, feat_b: Any) -> float:
    """FID between two feature sets ``[N_a, D]`` and ``[N_b, D]`` (means, ``np.cov`` ddof=1).

    Equals ``frechet_distance(mean_a, cov_a, mean_b, cov_b)``, computed through the exact
    nuclear-norm identity of ``_trace_sqrt_product`` so it is stable and fast at any count.
    """
    a, b = _check_pair(feat_a, feat_b)
    mu_a, mu_b = a.mean(0), b.mean(0)
    ca, cb = a - mu_a, b - mu_b
    trace_a = (ca * ca).sum() / (len(a) - 1)
    trace_b = (cb * cb).sum() / (len(b) - 1)
    value = ((mu_a - mu_b) ** 2).sum() + trace_a + trace_b - 2.0 * _trace_sqrt_product(ca, cb)
    return float(max(value, 0.0))  # rounding can leave -1e-12 for identical sets


def kernel_inception_distance(feat_a: Any, feat_b: Any, degree: int = 3, coef0: float = 1.0) -> float:
    """KID: the unbiased MMD^2 between two feature sets with the kernel ``(x.y / D + coef0)^degree``.

    Unlike FID it has no small-sample bias: on two samples of one distribution its expectation
    is exactly 0, so it can be negative (Binkowski et al. 2018).
    """
    a, b = _check_pair(feat_a, feat_b)
    d = a.shape[1]
    k_aa = (a @ a.T / d + coef0) ** degree
    k_bb = (b @ b.T / d + coef0) ** degree
    k_ab = (a @ b.T / d + coef0) ** degree
    m, n = len(a), len(b)
    within_a = (k_aa.sum() - np.trace(k_aa)) / (m * (m - 1))
    within_b = (k_bb.sum() - np.trace(k_bb)) / (n * (n - 1))
    return float(within_a + within_b - 2.0 * k_ab.mean())


def bootstrap_ci(metric: Callable[[np.ndarray, np.ndarray], float], feat_a: Any, feat_b: Any,
                 n_boot: int = 200, level: float = 0.95, seed: int = 0,
                 floor: float | None = None) -> tuple[float, float]:
    """Bootstrap ``level`` interval of ``metric(feat_a, feat_b)``, resampling both sets.

    Resampling with replacement duplicates points, which by itself inflates FID (fewer distinct
    samples); the replicates are therefore re-centred on the point estimate (bootstrap bias
    correction) before taking percentiles, so the interval describes the sampling spread.
    Overlapping windows cut from one clip are not independent samples, so on motion windows the
    interval is on the optimistic (narrow) side. ``floor`` bounds the interval below for
    metrics that cannot go lower (FID >= 0), since the re-centring can shift replicates past it.
    """
    a, b = _check_pair(feat_a, feat_b)
    rng = np.random.default_rng(seed)
    point = metric(a, b)
    replicates = np.array([metric(a[rng.integers(0, len(a), len(a))], b[rng.integers(0, len(b), len(b))])
                           for _ in range(n_boot)])
    replicates = replicates - (replicates.mean() - point)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(replicates, [tail, 100.0 - tail])
    if floor is not None:
        low, high = max(low, floor), max(high, floor)
    return float(low), float(high)


def real_floor(train_feats: Any, heldout_feats: Any, n: int, seed: int = 0, repeats: int = 5,
               metric: Callable[[np.ndarray, np.ndarray], float] = fid) -> tuple[float, float]:
    """The score of REAL data at count ``n``: ``metric(n random train windows, all held-out)``.

    A generated set of ``n`` clips scored against the held-out windows cannot be expected to do
    better than this. Returns the mean and standard deviation over ``repeats`` random subsets.
    """
    train, heldout = _check_pair(train_feats, heldout_feats)
    if not 2 <= n <= len(train):
        raise EvaluationError(f"real floor at n={n} needs 2 <= n <= {len(train)} (the training windows)")
    rng = np.random.default_rng(seed)
    values = [metric(train[rng.choice(len(train), n, replace=False)], heldout) for _ in range(repeats)]
    return float(np.mean(values)), float(np.std(values))


def label_matched_indices(train_styles: np.ndarray, train_contents: np.ndarray, styles: np.ndarray,
                          contents: np.ndarray, seed: int = 0) -> np.ndarray:
    """Indices of training windows with the labels ``(styles[i], contents[i])``, one per label.

    Drawn without replacement within each (style, content) pair while the pair has enough
    windows. A pair with no training windows (the 56-file split holds 8 such pairs out) falls
    back to windows of the same content.
    """
    train_styles, train_contents = np.asarray(train_styles), np.asarray(train_contents)
    styles, contents = np.asarray(styles), np.asarray(contents)
    rng, picks = np.random.default_rng(seed), np.empty(len(styles), np.int64)
    for s, c in sorted(set(zip(styles.tolist(), contents.tolist()))):
        want = np.flatnonzero((styles == s) & (contents == c))
        pool = np.flatnonzero((train_styles == s) & (train_contents == c))
        if len(pool) == 0:
            pool = np.flatnonzero(train_contents == c)
        if len(pool) == 0:
            raise EvaluationError(f"no training window of content {c}: cannot match the label pair ({s}, {c})")
        picks[want] = rng.choice(pool, len(want), replace=len(pool) < len(want))
    return picks


def matched_real_floor(train_feats: Any, heldout_feats: Any, train_labels: tuple[np.ndarray, np.ndarray],
                       heldout_labels: tuple[np.ndarray, np.ndarray], seed: int = 0, repeats: int = 5,
                       metric: Callable[[np.ndarray, np.ndarray], float] = fid) -> tuple[float, float]:
    """``real_floor`` with training windows drawn to the held-out labels (``label_matched_indices``).

    Random training windows follow the training label mix (on the 56-file split: more walks
    than the held-out set), which inflates the plain floor; a generated set with the held-out
    labels should be compared with this one. Mean and std over ``repeats`` draws.
    """
    train, heldout = _check_pair(train_feats, heldout_feats)
    values = [metric(train[label_matched_indices(*train_labels, *heldout_labels, seed=seed + r)], heldout)
              for r in range(repeats)]
    return float(np.mean(values)), float(np.std(values))


# ----------------------------------------------------------------------------------------------
# The feature extractors: content and style classifiers
# ----------------------------------------------------------------------------------------------


class _ResidualBlock(nn.Module):
    """GroupNorm -> LeakyReLU -> conv, twice, plus a 1x1 skip; then halve the time axis.

    GroupNorm normalises each clip on its own, so nothing here depends on the batch (B10/B13).
    """

    def __init__(self, c_in: int, c_out: int, groups: int = 8):
        super().__init__()
        self.body = nn.Sequential(
            nn.GroupNorm(groups, c_in), nn.LeakyReLU(0.2), nn.Conv1d(c_in, c_out, 3, padding=1),
            nn.GroupNorm(groups, c_out), nn.LeakyReLU(0.2), nn.Conv1d(c_out, c_out, 3, padding=1),
        )
        self.skip = nn.Conv1d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, c_in, T] -> [B, c_out, T // 2]``."""
        return F.avg_pool1d((self.body(x) + self.skip(x)) / math.sqrt(2.0), 2)


class MotionClassifier(nn.Module):
    """A 1-D conv net over normalised motion ``[B, 128, T]`` (124 rotation + 4 root channels).

    ``features(x) -> [B, feature_dim]`` is the penultimate layer used for FID (Eq. 13);
    ``forward(x) -> logits [B, n_classes]``. Always evaluate it in ``eval()`` mode (dropout off).
    """

    def __init__(self, n_classes: int, in_channels: int = 128, width: int = 32, feature_dim: int = 256,
                 depth: int = 2, dropout: float = 0.2):
        super().__init__()
        self.config = dict(n_classes=n_classes, in_channels=in_channels, width=width,
                           feature_dim=feature_dim, depth=depth, dropout=dropout)
        widths = [width * 2 ** i for i in range(depth + 1)]
        self.stem = nn.Conv1d(in_channels, widths[0], 3, padding=1)
        self.blocks = nn.Sequential(*[_ResidualBlock(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.to_features = nn.Sequential(nn.GroupNorm(8, widths[-1]), nn.LeakyReLU(0.2))
        self.project = nn.Linear(widths[-1], feature_dim)
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(feature_dim, n_classes)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, C, T] -> [B, feature_dim]``: conv stack, mean over time, linear + LeakyReLU."""
        h = self.to_features(self.blocks(self.stem(x))).mean(-1)
        return F.leaky_relu(self.project(h), 0.2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, C, T] -> logits [B, n_classes]``."""
        return self.head(self.dropout(self.features(x)))


def classifier_steps() -> int:
    """``CLASSIFIER_STEPS``, or 40 in fast mode."""
    return budget(CLASSIFIER_STEPS, 40)


def classifier_input(normalizer: Normalizer, raw: Any) -> torch.Tensor:
    """Raw features ``[N, T, 132|128]`` -> the classifiers' input, z-scores ``[N, 128, T]`` float32."""
    raw = torch.as_tensor(np.asarray(raw) if not isinstance(raw, torch.Tensor) else raw)
    return normalizer.normalize(raw[..., :N_MOTION].transpose(-1, -2).double()).float()


def _random_world_move(raw: torch.Tensor, generator: torch.Generator, shift: float) -> torch.Tensor:
    """Turn each raw window ``[B, T, 128]`` about the vertical axis and slide it on the floor.

    The labels do not depend on where the actor stands or faces, so this is a label-preserving
    augmentation: rotation channels are facing-relative and stay; root x, z rotate and shift,
    and the yaw turns with them (wrapped to (-pi, pi]).
    """
    angle = (torch.rand(len(raw), 1, generator=generator, dtype=raw.dtype) * 2 - 1) * math.pi
    offset = (torch.rand(len(raw), 1, 2, generator=generator, dtype=raw.dtype) * 2 - 1) * shift
    x, z, yaw = raw[..., 124], raw[..., 126], raw[..., 127]
    cos, sin = torch.cos(angle), torch.sin(angle)
    moved = raw.clone()
    moved[..., 124] = cos * x + sin * z + offset[..., 0]
    moved[..., 126] = -sin * x + cos * z + offset[..., 1]
    moved[..., 127] = torch.remainder(yaw + angle + math.pi, 2 * math.pi) - math.pi
    return moved


@dataclass
class Classifiers:
    """The content and style classifiers that every model on one data split is judged by."""

    content: MotionClassifier
    style: MotionClassifier
    normalizer: Normalizer
    data_hash: str
    report: dict[str, Any] = field(default_factory=dict)  # held-out accuracies, steps, seed, time

    @torch.no_grad()
    def features(self, raw: Any, batch_size: int = 512) -> tuple[np.ndarray, np.ndarray]:
        """Raw windows ``[N, T, 132]`` -> (content features ``[N, D]``, style features ``[N, D]``)."""
        content, style = self.content.eval(), self.style.eval()
        x = classifier_input(self.normalizer, raw)
        parts = [(content.features(b), style.features(b)) for b in x.split(batch_size)]
        return (torch.cat([p[0] for p in parts]).double().numpy(),
                torch.cat([p[1] for p in parts]).double().numpy())

    @torch.no_grad()
    def predict(self, raw: Any) -> tuple[np.ndarray, np.ndarray]:
        """Raw windows ``[N, T, 132]`` -> (content labels ``[N]``, style labels ``[N]``)."""
        x = classifier_input(self.normalizer, raw)
        return (self.content.eval()(x).argmax(-1).numpy(), self.style.eval()(x).argmax(-1).numpy())

    def save(self, path: str | Path) -> Path:
        """Write ``classifiers.pt`` atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {
            "format_version": CLASSIFIERS_FORMAT,
            "content": {"config": self.content.config, "state": self.content.state_dict()},
            "style": {"config": self.style.config, "state": self.style.state_dict()},
            "normalizer": self.normalizer.to_dict(),
            "data_hash": self.data_hash,
            "report": self.report,
        }
        tmp = path.with_name(f".{path.name}.tmp")
        torch.save(state, tmp)
        tmp.replace(path)
        return path


def load_classifiers(path: str | Path, data: PreparedData | None = None) -> Classifiers:
    """Read ``classifiers.pt``; CheckpointError if missing, corrupt or trained on other data."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such classifiers file; train them with train_classifiers(data)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        if state.get("format_version") != CLASSIFIERS_FORMAT:
            raise KeyError(f"format_version {state.get('format_version')} (expected {CLASSIFIERS_FORMAT})")
        nets = []
        for key in ("content", "style"):
            net = MotionClassifier(**state[key]["config"])
            net.load_state_dict(state[key]["state"])
            nets.append(net.eval().requires_grad_(False))
        bundle = Classifiers(*nets, Normalizer.from_dict(state["normalizer"]), str(state["data_hash"]),
                             dict(state.get("report", {})))
    except CheckpointError:
        raise
    except Exception as error:  # a truncated or foreign file: name it and say why
        why = f"{type(error).__name__}: {error}"
        raise CheckpointError(f"{path}: not a readable classifiers file ({why})") from None
    if data is not None and data.data_hash and bundle.data_hash != data.data_hash:
        raise CheckpointError(
            f"{path}: classifiers were trained on data {bundle.data_hash[:12]}, the data given is "
            f"{data.data_hash[:12]}; train new ones with train_classifiers(data)")
    return bundle


def _fit(net: MotionClassifier, raw: torch.Tensor, labels: torch.Tensor, normalizer: Normalizer,
         steps: int, batch_size: int, lr: float, generator: torch.Generator, augment: bool) -> list[float]:
    """Cross-entropy training on random minibatches of raw windows ``[N, T, 128]`` (fix B7/B8)."""
    optimizer = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    shift = float(normalizer.std[124:127:2].mean())  # about one std of the floor position
    losses = []
    net.train()
    for _ in range(steps):
        index = torch.randint(len(raw), (min(batch_size, len(raw)),), generator=generator)
        batch = _random_world_move(raw[index], generator, shift) if augment else raw[index]
        loss = F.cross_entropy(net(classifier_input(normalizer, batch)), labels[index])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


def _accuracy(predicted: np.ndarray, labels: np.ndarray) -> float:
    return float((np.asarray(predicted) == np.asarray(labels)).mean()) if len(labels) else float("nan")


def train_classifiers(data: PreparedData, steps: int | None = None, seed: int = 0,
                      path: str | Path | None = None, batch_size: int = 64, lr: float = 2e-3,
                      augment: bool = True, width: int = 32, depth: int = 2,
                      feature_dim: int = 256) -> Classifiers:
    """Train the content and the style classifier on the TRAIN windows only; report held-out accuracy.

    ``steps`` defaults to ``CLASSIFIER_STEPS`` per classifier (fast mode: 40). ``augment``
    turns and slides each window on the floor (``_random_world_move``): it made no measurable
    difference to held-out accuracy (3 seeds: content 0.97 vs 0.98, style 0.85 vs 0.84 without)
    but makes the features ignore where the actor stands and faces, which no label depends on.
    Randomness (initialisation, minibatches, augmentation, dropout) comes from ``seed`` alone;
    the global RNG is left as it was. Saved to ``path`` (``classifiers.pt``) when given.
    """
    steps = classifier_steps() if steps is None else int(steps)
    if len(data.train) < 2:
        raise DataError(f"train_classifiers needs training windows; the data has {len(data.train)}")
    raw = torch.from_numpy(np.ascontiguousarray(data.train.windows[..., :N_MOTION]))
    start = time.perf_counter()
    nets, curves = {}, {}
    with torch.random.fork_rng(devices=[]):
        for offset, (name, labels, n_classes) in enumerate(
                (("content", data.train.contents, len(CONTENTS)), ("style", data.train.styles, len(STYLES)))):
            torch.manual_seed(seed * 2 + offset)
            generator = torch.Generator().manual_seed(seed * 2 + offset)
            net = MotionClassifier(n_classes, N_MOTION, width, feature_dim, depth)
            curves[name] = _fit(net, raw, torch.from_numpy(labels.astype(np.int64)), data.normalizer, steps,
                                batch_size, lr, generator, augment)
            nets[name] = net.eval().requires_grad_(False)
    bundle = Classifiers(nets["content"], nets["style"], data.normalizer, data.data_hash)
    report: dict[str, Any] = {
        "steps": steps, "seed": seed, "augment": augment, "train_seconds": time.perf_counter() - start,
        "final_loss_content": float(np.mean(curves["content"][-10:])),
        "final_loss_style": float(np.mean(curves["style"][-10:])),
    }
    for split in ("train", "heldout"):
        windows = getattr(data, split)
        if len(windows):
            content, style = bundle.predict(windows.windows)
            report[f"{split}_content_accuracy"] = _accuracy(content, windows.contents)
            report[f"{split}_style_accuracy"] = _accuracy(style, windows.styles)
    bundle.report = report
    if path is not None:
        bundle.save(path)
    return bundle


def resolve_classifiers(data: PreparedData, classifiers: Classifiers | str | Path | None = None,
                        run_dir: str | Path | None = None, seed: int = 0,
                        say: Callable[[str], None] = print) -> Classifiers:
    """The classifiers to judge models on ``data`` by, trained once per data split.

    ``classifiers`` may be a ``Classifiers``, or a path: loaded if it exists, else trained and
    saved there. With None: ``run_dir/classifiers.pt`` if present, else the cache file
    ``~/.cache/smlib/classifiers/<data hash>-<steps>-<seed>.pt``, trained on first use. Training
    is announced through ``say``.
    """
    if isinstance(classifiers, Classifiers):
        return classifiers
    steps = classifier_steps()
    if classifiers is not None:
        path = Path(classifiers)
    elif run_dir is not None and (Path(run_dir) / "classifiers.pt").is_file():
        path = Path(run_dir) / "classifiers.pt"
    else:
        signs = "" if data.quaternion_signs == "continuous" else f"-{data.quaternion_signs}"
        path = DEFAULT_CACHE / "classifiers" / f"{data.data_hash[:16] or 'nohash'}{signs}-{steps}-{seed}-v{CLASSIFIERS_FORMAT}.pt"
    if path.is_file():
        return load_classifiers(path, data)
    say(f"no classifiers for this data at {path}; training them ({steps} steps each, seed {seed})")
    return train_classifiers(data, steps=steps, seed=seed, path=path)


# ----------------------------------------------------------------------------------------------
# Generating windows, and motion-quality measurements
# ----------------------------------------------------------------------------------------------


def matched_labels(styles: np.ndarray, contents: np.ndarray, n: int,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` (style, content) labels with the label distribution of the given set (fix B10).

    Whole copies of the set's labels, then a seeded random subset of it for the remainder; with
    ``n == len(styles)`` they are exactly the set's labels.
    """
    if n < 1 or len(styles) == 0:
        raise EvaluationError(f"need n >= 1 labels from a non-empty set; got n={n}, set of {len(styles)}")
    copies, rest = divmod(n, len(styles))
    index = np.concatenate([np.tile(np.arange(len(styles)), copies),
                            np.sort(np.random.default_rng(seed).choice(len(styles), rest, replace=False))])
    return np.asarray(styles)[index].astype(np.int64), np.asarray(contents)[index].astype(np.int64)


@dataclass
class GeneratedWindows:
    """What ``generate_windows`` returns: raw features and the de-normalised quaternion norms."""

    raw: np.ndarray  # [N, T, 132] raw features, unit quaternions, contacts 0/1
    quat_norms: np.ndarray  # [N, J_active, T] |q| of de-normalised rotations BEFORE renormalising
    contacts_from: str  # "head" (the model's contact head) or "rule" (the data's contact rule)
    seconds: float


@torch.no_grad()
def generate_windows(run: Any, styles: np.ndarray, contents: np.ndarray, sampler: str = "ddim", steps: int = 50,
                     seed: int = 0, batch_size: int = 256) -> GeneratedWindows:
    """Sample one window per (style, content) label pair from ``run`` (a ``smlib.train.Run``).

    Batched; DDIM (``steps`` network calls) or full-chain DDPM. The starting noise is drawn on
    the CPU from ``seed``, so a seed gives the same clips on any device. A multi-task model
    gives root and contacts from its heads (``smlib.sampling.decode``); a model without heads
    diffuses the root with the rotations and its contacts come from the data's rule.
    """
    if sampler not in ("ddim", "ddpm"):
        raise EvaluationError(f"unknown sampler {sampler!r}; expected 'ddim' or 'ddpm'")
    cfg, normalizer = run.config.model, run.normalizer
    device = next(run.model.parameters()).device
    noise_generator = torch.Generator().manual_seed(seed)
    step_generator = torch.Generator(device=device).manual_seed(seed + 1)  # DDPM's per-step noise
    start = time.perf_counter()
    raws, norms = [], []
    for first in range(0, len(styles), batch_size):
        cond = {key: torch.as_tensor(labels[first:first + batch_size], dtype=torch.long, device=device)
                for key, labels in (("style", styles), ("content", contents))}
        shape = (len(cond["style"]), cfg.n_channels, cfg.window)
        x_T = torch.randn(shape, generator=noise_generator).to(device)
        if sampler == "ddim":
            result = run.diffusion.ddim_sample(run.model, x_T=x_T, steps=steps, generator=step_generator,
                                               **cond)
        else:
            result = run.diffusion.ddpm_sample(run.model, x_T=x_T, generator=step_generator, **cond)
        raws.append(decode(run, result))
        norms.append(_raw_quat_norms(normalizer, result.x0[:, :len(normalizer.active)].double().cpu()).numpy())
    raw = np.concatenate(raws)
    if not cfg.multitask:  # no contact head: label contacts as the data does
        raw[..., N_MOTION:] = np.stack([foot_contacts(p) for p in joint_positions(raw)])
    return GeneratedWindows(raw, np.concatenate(norms), "head" if cfg.multitask else "rule",
                            time.perf_counter() - start)


def _raw_quat_norms(normalizer: Normalizer, rot: torch.Tensor) -> torch.Tensor:
    """``|q|`` per joint of de-normalised active rotations ``[B, C, T]``, before renormalising.

    Returns ``[B, J, T]`` for the joints with at least one active channel: how far the model's
    raw output is from unit quaternions (the real data is exactly 1).
    """
    mean, std = (torch.as_tensor(a[:124], dtype=rot.dtype) for a in (normalizer.mean, normalizer.std))
    full = mean[None, :, None].repeat(len(rot), 1, rot.shape[-1])
    active = torch.as_tensor(normalizer.active)
    full[:, active] = rot * std[active, None] + mean[active, None]
    joints = np.unique(normalizer.active // 4)
    return full.reshape(len(rot), 31, 4, -1)[:, joints].norm(dim=2)


def joint_positions(raw: np.ndarray) -> np.ndarray:
    """World joint positions ``[N, T, 31, 3]`` of raw feature windows ``[N, T, 128|132]``."""
    motions = [features_to_motion(clip) for clip in raw]
    rotations = np.stack([m.rotations for m in motions])
    roots = np.stack([m.root_positions for m in motions])
    return forward_kinematics(rotations, roots, motions[0].offsets, motions[0].parents)


def jitter(positions: np.ndarray, fps: float = FPS) -> float:
    """Mean absolute acceleration of the joints ``[N, T, J, 3]`` (units / s^2); lower is smoother."""
    return float(np.abs(np.diff(positions, n=2, axis=1)).mean() * fps**2)


def root_speed(raw: np.ndarray, fps: float = FPS) -> float:
    """Mean horizontal root speed of raw windows ``[N, T, 128|132]`` (units / s).

    Content FID hardly sees where a clip goes (its classifier is trained on windows moved at
    random on the floor): a model whose root stands still can score well. This shows it.
    """
    ground = np.asarray(raw)[..., [N_ROTATION, N_ROTATION + 2]]  # root x, z (y is up)
    return float(np.linalg.norm(np.diff(ground, axis=-2), axis=-1).mean() * fps)


def mean_pairwise_distance(feats: np.ndarray) -> float:
    """Mean Euclidean distance over all pairs of rows of ``[N, D]`` (nan if N < 2)."""
    if len(feats) < 2:
        return float("nan")
    d = scipy.spatial.distance.pdist(feats)
    return float(d.mean())


def multimodality(feats: np.ndarray, styles: np.ndarray, contents: np.ndarray) -> float:
    """Mean pairwise feature distance WITHIN a (style, content) condition, averaged over the
    conditions that have at least 2 samples: how varied the clips of one label pair are."""
    keys = np.asarray(styles) * 1000 + np.asarray(contents)
    values = [mean_pairwise_distance(feats[keys == k]) for k in np.unique(keys) if (keys == k).sum() >= 2]
    return float(np.mean(values)) if values else float("nan")


def nearest_distances(query: torch.Tensor, bank: torch.Tensor) -> np.ndarray:
    """Distance from each row of ``query [N, D]`` to its nearest row of ``bank [M, D]``."""
    return torch.cdist(query.double(), bank.double()).min(dim=1).values.numpy()


# ----------------------------------------------------------------------------------------------
# The evaluation
# ----------------------------------------------------------------------------------------------


def _scores(prefix: str, generated: np.ndarray, heldout: np.ndarray, train: np.ndarray, n_boot: int,
            seed: int, labels: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
            ) -> dict[str, Any]:
    """FID and KID of generated vs held-out features, with 95% intervals and the real floors.

    ``labels``: (train styles, contents) and (held-out styles, contents), for the matched floor.
    """
    n = min(len(generated), len(train))
    floor, floor_std = real_floor(train, heldout, n, seed=seed)
    matched, matched_std = matched_real_floor(train, heldout, *labels, seed=seed)
    kid_floor, _ = real_floor(train, heldout, n, seed=seed, metric=kernel_inception_distance)
    value = fid(generated, heldout)
    return {
        f"{prefix}fid": value,
        f"{prefix}fid_ci95": bootstrap_ci(fid, generated, heldout, n_boot, seed=seed, floor=0.0),
        f"{prefix}fid_real_floor": floor,
        f"{prefix}fid_real_floor_std": floor_std,
        f"{prefix}fid_real_floor_n": n,
        f"{prefix}fid_over_floor": value / floor if floor > 0 else float("nan"),
        f"{prefix}fid_real_floor_matched": matched,
        f"{prefix}fid_real_floor_matched_std": matched_std,
        f"{prefix}kid": kernel_inception_distance(generated, heldout),
        f"{prefix}kid_ci95": bootstrap_ci(kernel_inception_distance, generated, heldout, n_boot, seed=seed),
        f"{prefix}kid_real_floor": kid_floor,
    }


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def _jsonable(value: Any) -> Any:
    """Plain Python types with NaN/inf as None, so ``json.dump`` writes strict JSON."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def evaluate_model(run: Any, data: PreparedData, classifiers: Classifiers | str | Path | None = None,
                   n_samples: int | None = None, sampler: str = "ddim", steps: int = 50, seed: int = 0,
                   batch_size: int = 256, n_boot: int | None = None, features_path: str | Path | None = None,
                   say: Callable[[str], None] = print) -> dict[str, Any]:
    """Score a trained run against the HELD-OUT windows of ``data`` (the data it was trained on).

    Generates ``n_samples`` windows (default: as many as there are held-out windows) whose
    labels follow the held-out label distribution, then measures, next to the same numbers for
    real held-out clips:

    - ``fid`` (content-classifier features, Eq. 13), ``style_fid``, ``kid``, ``style_kid``, each
      with a bootstrap 95% interval and the real floor at the same count (``*_real_floor``:
      random training windows; ``*_real_floor_matched``: training windows with the held-out
      labels, the fairer floor for generated sets with those labels);
    - ``content_accuracy`` / ``style_accuracy`` of the generated clips w.r.t. their labels;
    - ``diversity`` (mean pairwise content-feature distance) and ``multimodality`` (the same
      within each (style, content) condition);
    - ``foot_skating`` (foot speed while in contact), ``jitter`` (mean |acceleration|) and
      their generated / real ratios; ``contact_rate``; ``root_speed`` (where the clips go);
    - ``quat_norm_*`` of the de-normalised rotations before renormalisation;
    - ``nn_train_*``: distance to the nearest training window, for generated and for held-out
      real windows (a generated/real ratio well below 1 means copying).

    ``features_path`` writes ``real`` and ``generated`` content features ``[N, D]`` (and the
    style ones) to an ``.npz``; ``fid(real, generated)`` recomputes ``fid``. JSON-serialisable.
    """
    start = time.perf_counter()
    check_data(run, data)
    if len(data.heldout) < 2 or len(data.train) < 2:
        raise DataError(f"evaluation needs held-out and training windows; the data has "
                        f"{len(data.heldout)} held-out and {len(data.train)} training windows")
    classifiers = resolve_classifiers(data, classifiers, getattr(run, "path", None) and Path(run.path).parent,
                                      seed=0, say=say)
    if classifiers.data_hash and data.data_hash and classifiers.data_hash != data.data_hash:
        raise CheckpointError(f"the classifiers were trained on data {classifiers.data_hash[:12]}, "
                              f"not on the data given ({data.data_hash[:12]})")
    n = len(data.heldout) if n_samples is None else int(n_samples)
    if n < 2:
        raise EvaluationError(f"n_samples={n}: FID needs at least 2 generated windows")
    n_boot = budget(200, 50) if n_boot is None else n_boot
    styles, contents = matched_labels(data.heldout.styles, data.heldout.contents, n, seed)
    marks = {"classifiers": time.perf_counter()}
    gen = generate_windows(run, styles, contents, sampler, steps, seed, batch_size)
    marks["sampling"] = time.perf_counter()

    real, train = data.heldout, data.train
    gen_content, gen_style = classifiers.features(gen.raw)
    real_content, real_style = classifiers.features(real.windows)
    train_content, train_style = classifiers.features(train.windows)
    gen_pred, real_pred = classifiers.predict(gen.raw), classifiers.predict(real.windows)

    gen_pos, real_pos = joint_positions(gen.raw), joint_positions(real.windows)
    gen_contacts, real_contacts = gen.raw[..., N_MOTION:], real.windows[..., N_MOTION:]
    skate_gen, skate_real = foot_skating(gen_pos, gen_contacts), foot_skating(real_pos, real_contacts)
    jitter_gen, jitter_real = jitter(gen_pos), jitter(real_pos)

    bank = classifier_input(classifiers.normalizer, train.windows).flatten(1)
    nn_gen = nearest_distances(classifier_input(classifiers.normalizer, gen.raw).flatten(1), bank)
    nn_real = nearest_distances(classifier_input(classifiers.normalizer, real.windows).flatten(1), bank)
    marks["features"] = time.perf_counter()

    metrics: dict[str, Any] = {
        "n_generated": n, "n_heldout": len(real), "n_train": len(train),
        "sampler": sampler, "steps": steps if sampler == "ddim" else run.diffusion.steps, "seed": seed,
        "checkpoint_step": int(getattr(run, "step", -1)), "data_hash": data.data_hash,
        "classifier_heldout_content_accuracy": classifiers.report.get("heldout_content_accuracy"),
        "classifier_heldout_style_accuracy": classifiers.report.get("heldout_style_accuracy"),
    }
    labels = ((train.styles, train.contents), (real.styles, real.contents))
    metrics |= _scores("", gen_content, real_content, train_content, n_boot, seed, labels)
    metrics |= _scores("style_", gen_style, real_style, train_style, n_boot, seed, labels)
    marks["scores"] = time.perf_counter()
    metrics |= {
        "content_accuracy": _accuracy(gen_pred[0], contents), "style_accuracy": _accuracy(gen_pred[1], styles),
        "content_accuracy_real": _accuracy(real_pred[0], real.contents),
        "style_accuracy_real": _accuracy(real_pred[1], real.styles),
        "diversity": mean_pairwise_distance(gen_content),
        "diversity_real": mean_pairwise_distance(real_content),
        "multimodality": multimodality(gen_content, styles, contents),
        "multimodality_real": multimodality(real_content, real.styles, real.contents),
        "root_speed": root_speed(gen.raw), "root_speed_real": root_speed(real.windows),
        "foot_skating": skate_gen, "foot_skating_real": skate_real,
        "foot_skating_ratio": _ratio(skate_gen, skate_real),
        "contacts_from": gen.contacts_from,
        "contact_rate": float((gen_contacts > 0.5).mean()),
        "contact_rate_real": float((real_contacts > 0.5).mean()),
        "jitter": jitter_gen, "jitter_real": jitter_real, "jitter_ratio": _ratio(jitter_gen, jitter_real),
        "quat_norm_mean": float(gen.quat_norms.mean()), "quat_norm_min": float(gen.quat_norms.min()),
        "quat_norm_max": float(gen.quat_norms.max()),
        "quat_norm_abs_error": float(np.abs(gen.quat_norms - 1).mean()),
        "nn_train_generated": float(nn_gen.mean()), "nn_train_real": float(nn_real.mean()),
        "nn_train_ratio": _ratio(float(nn_gen.mean()), float(nn_real.mean())),
    }
    previous = start
    for stage, mark in marks.items():  # where the time went: classifiers, sampling, features, scores
        metrics[f"seconds_{stage}"], previous = mark - previous, mark
    metrics["seconds_total"] = time.perf_counter() - start
    if features_path is not None:
        np.savez(features_path, real=real_content, generated=gen_content, real_style=real_style,
                 generated_style=gen_style, styles=styles, contents=contents)
    return _jsonable(metrics)


# ----------------------------------------------------------------------------------------------
# CLI: python -m smlib evaluate
# ----------------------------------------------------------------------------------------------

#: (key, label, key of the same measurement on real held-out clips)
_SUMMARY = [("fid", "FID (content features, Eq. 13)", "fid_real_floor"),
            ("style_fid", "FID (style features)", "style_fid_real_floor"),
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
    """A small table of the headline metrics: generated clips, real held-out clips (for FID and
    KID: the real floor at the same count), and the 95% interval where there is one."""
    def cell(value: Any) -> str:
        return f"{value:12.4g}" if isinstance(value, (int, float)) else f"{'n/a':>12}"

    lines = [f"{metrics['n_generated']} generated vs {metrics['n_heldout']} held-out windows "
             f"({metrics['sampler']}, {metrics['steps']} steps, seed {metrics['seed']})",
             f"{'metric':34} {'generated':>12} {'real|floor':>12}  95% interval"]
    for key, label, real_key in _SUMMARY:
        ci = metrics.get(f"{key}_ci95")
        interval = f"  [{ci[0]:.4g}, {ci[1]:.4g}]" if ci and None not in ci else ""
        real = cell(metrics.get(real_key)) if real_key else ""
        lines.append(f"{label:34} {cell(metrics.get(key))} {real:>12}{interval}")
    return "\n".join(lines)


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="RUN_DIR or RUN_DIR/checkpoint.pt")
    parser.add_argument("--data", help="BVH folder, zip or prepared .npz the run was trained on "
                                       "(default: $SMLIB_DATA, else the downloaded 56-file subset)")
    parser.add_argument("--out", default="metrics.json", help="where to write the metrics (JSON)")
    parser.add_argument("--n-samples", type=int, help="generated windows (default: as many as held out)")
    parser.add_argument("--sampler", choices=("ddim", "ddpm"), default="ddim")
    parser.add_argument("--steps", type=int, help="DDIM steps (default 50; fast mode 10)")
    parser.add_argument("--classifiers", help="classifiers.pt to use, or to train and write if absent "
                                              "(default: RUN_DIR/classifiers.pt, else a per-data cache file)")
    parser.add_argument("--dump-features", help="write the real and generated content features to this .npz")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="cpu, cuda, ...")


def cli_main(args: argparse.Namespace) -> int:
    from smlib.data import load_dataset
    from smlib.train import load_run

    try:
        run = load_run(args.checkpoint, device=args.device)
        data = load_dataset(args.data, progress=False)
        metrics = evaluate_model(run, data, args.classifiers, n_samples=args.n_samples, sampler=args.sampler,
                                 steps=budget(50, 10) if args.steps is None else args.steps, seed=args.seed,
                                 features_path=args.dump_features)
    except SmlibError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    print(format_metrics(metrics))
    print(f"wrote {out}" + (f" and {args.dump_features}" if args.dump_features else ""))
    return 0
