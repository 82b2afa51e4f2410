"""The measurements of notebook 07: Frechet distance (Eq. 13), KID, bootstrap intervals over whole
clips, real floors, and the motion statistics FID does not see (jitter, foot skating, root speed,
diversity).

The paper scores a model by the Frechet distance between Gaussians fitted to classifier features
of generated and real clips (Eq. 13):

    FID = |mu_g - mu_r|^2 + tr(S_g + S_r - 2 (S_g S_r)^(1/2))

A number means something only next to a **floor**: FID is biased upwards at small counts (the
bias shrinks like 1/N), so real data at the same count does not score 0. ``real_floor`` and
``matched_real_floor`` measure it. **Intervals resample whole clips**: the overlapping windows
of one clip are not independent samples, so ``bootstrap_ci(..., groups_a=, groups_b=)`` draws
clips, not windows (notebook 07, section 5).

Everything here is plain numpy (and torch for distances); nothing trains or samples.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np
import scipy.linalg
import scipy.spatial
import torch

from smlib.errors import EvaluationError, SmlibError
from smlib import features
from smlib.layout import GROUND_CHANNELS
from smlib.skeleton import FOOT_JOINTS

__all__ = [
    "FPS", "accuracy", "frechet_distance", "fid", "kernel_inception_distance", "resample_rows", "bootstrap_ci",
    "real_floor", "label_matched_indices", "matched_real_floor", "joint_positions", "jitter", "root_speed",
    "mean_pairwise_distance", "multimodality", "nearest_distances", "foot_skating", "local_positions",
    "pose_distance", "aligned_pose_distance", "root_path_error", "contact_f1", "seam_jitter", "seam_peaks",
]

FPS = 30.0


def accuracy(predicted: np.ndarray, labels: np.ndarray) -> float:
    """Fraction of ``predicted`` equal to ``labels`` (NaN when there are none)."""
    return float((np.asarray(predicted) == np.asarray(labels)).mean()) if len(labels) else float("nan")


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


def _group_rows(groups: np.ndarray) -> dict[Any, np.ndarray]:
    """Group id -> the row indices of that group."""
    return {g: np.flatnonzero(groups == g) for g in np.unique(groups)}


def resample_rows(rng: np.random.Generator, n: int, groups: np.ndarray | None = None,
                  drawn: np.ndarray | None = None) -> np.ndarray:
    """Row indices of one bootstrap replicate of ``n`` rows: rows with replacement, or, given
    ``groups [n]``, whole groups with replacement (all rows of each drawn group; ``drawn`` fixes
    which groups, so that two sets can share one draw)."""
    if groups is None:
        return rng.integers(0, n, n)
    rows = _group_rows(np.asarray(groups))
    ids = np.array(list(rows)) if drawn is None else drawn
    if drawn is None:
        ids = ids[rng.integers(0, len(ids), len(ids))]
    return np.concatenate([rows[g] for g in ids if g in rows] or [np.zeros(0, np.int64)])


def bootstrap_ci(metric: Callable[[np.ndarray, np.ndarray], float], feat_a: Any, feat_b: Any,
                 n_boot: int = 200, level: float = 0.95, seed: int = 0, floor: float | None = None,
                 groups_a: Any = None, groups_b: Any = None) -> tuple[float, float]:
    """Bootstrap ``level`` interval of ``metric(feat_a, feat_b)``, resampling both sets.

    Without groups, rows are resampled with replacement. Windows cut from one clip overlap and
    are not independent, so for motion give each row its clip: ``groups_a [N_a]`` and
    ``groups_b [N_b]`` make each replicate draw whole clips. When both are given they are
    **paired**: one draw of clip ids picks the rows of both sets (a generated window belongs to
    the held-out clip whose labels it copies), so what the sets share moves together.

    Resampling duplicates points, which by itself inflates FID (fewer distinct samples); the
    replicates are therefore re-centred on the point estimate (bootstrap bias correction)
    before taking percentiles, so the interval describes the sampling spread; replicates that are
    not finite (a ratio whose drawn denominator is 0) are left out. With few clips (16 held-out
    here) a percentile interval is itself rough, and likely too narrow. ``floor`` bounds
    the interval below for metrics that cannot go lower (FID >= 0). Taught in notebooks/07, section 5.
    """
    a, b = _check_pair(feat_a, feat_b)
    groups_a = None if groups_a is None else np.asarray(groups_a)
    groups_b = None if groups_b is None else np.asarray(groups_b)
    for name, groups, x in (("groups_a", groups_a, a), ("groups_b", groups_b, b)):
        if groups is not None and groups.shape != (len(x),):
            raise EvaluationError(f"{name} has shape {groups.shape}; expected one group id per row ({len(x)})")
    rng = np.random.default_rng(seed)
    point = metric(a, b)
    shared = np.union1d(groups_a, groups_b) if groups_a is not None and groups_b is not None else None
    replicates = []
    while len(replicates) < n_boot:
        drawn = None if shared is None else shared[rng.integers(0, len(shared), len(shared))]
        rows_a = resample_rows(rng, len(a), groups_a, drawn)
        rows_b = resample_rows(rng, len(b), groups_b, drawn)
        if len(rows_a) >= 2 and len(rows_b) >= 2:  # a draw may miss one set's clips entirely
            replicates.append(metric(a[rows_a], b[rows_b]))
    replicates = np.array(replicates)
    replicates = replicates[np.isfinite(replicates)]  # e.g. a ratio whose drawn denominator is 0
    if not len(replicates) or not np.isfinite(point):
        return float("nan"), float("nan")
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



def joint_positions(raw: np.ndarray) -> np.ndarray:
    """World joint positions ``[N, T, 31, 3]`` of raw feature windows ``[N, T, 128|132]``
    (``features.joint_positions``)."""
    return features.joint_positions(np.asarray(raw, np.float64))


def jitter(positions: np.ndarray, fps: float = FPS) -> float:
    """Mean absolute acceleration of the joints ``[N, T, J, 3]`` (units / s^2); lower is smoother."""
    return float(np.abs(np.diff(positions, n=2, axis=1)).mean() * fps**2)


def root_speed(raw: np.ndarray, fps: float = FPS) -> float:
    """Mean horizontal root speed of raw windows ``[N, T, 128|132]`` (units / s).

    Content FID hardly sees where a clip goes (its classifier is trained on windows moved at
    random on the floor): a model whose root stands still can score well. This shows it.
    """
    ground = np.asarray(raw)[..., list(GROUND_CHANNELS)]  # root x, z (y is up)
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


def foot_skating(positions: Any, contacts: Any, fps: float = FPS, foot_joints: tuple[int, ...] = FOOT_JOINTS) -> float:
    """Mean horizontal foot speed while in contact (BVH units per second); lower is better.

    A step from frame t-1 to t counts when the foot is in contact at both frames
    (``contacts >= 0.5``). Accepts ``positions [..., T, J, 3]`` with ``contacts [..., T, 4]``;
    a clip with no contact steps scores 0. Taught in notebooks/07, section 6.
    """
    positions = np.asarray(positions.detach().cpu() if isinstance(positions, torch.Tensor) else positions, np.float64)
    contacts = np.asarray(contacts.detach().cpu() if isinstance(contacts, torch.Tensor) else contacts) >= 0.5
    if positions.shape[-1] != 3 or contacts.shape[-1] != len(foot_joints) or positions.shape[:-2] != contacts.shape[:-1]:
        raise SmlibError(
            f"foot_skating needs positions [..., T, J, 3] and contacts [..., T, {len(foot_joints)}] with the "
            f"same T; got {positions.shape} and {contacts.shape}"
        )
    feet = positions[..., list(foot_joints), :][..., [0, 2]]   # [..., T, 4, 2] ground plane
    speed = np.linalg.norm(np.diff(feet, axis=-3), axis=-1) * fps  # [..., T-1, 4]
    planted = contacts[..., 1:, :] & contacts[..., :-1, :]
    return float(speed[planted].mean()) if planted.any() else 0.0


# ----------------------------------------------------------------------------------------------
# Keeping a clip: style transfer, editing (notebook 06, section 9)
# ----------------------------------------------------------------------------------------------


def local_positions(raw: np.ndarray) -> np.ndarray:
    """Joint positions ``[..., T, 31, 3]`` relative to the root and to the facing: the pose alone.

    The root's ground position, height and yaw are set to zero before forward kinematics, so two
    clips that walk different paths but move their limbs alike come out alike.
    """
    still = np.array(raw, dtype=np.float64)
    still[..., 124:128] = 0.0
    return features.joint_positions(still)


def pose_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean joint distance (units) between two clips' poses (``local_positions``), frame by frame
    over the frames both have: ``[T_a, 132]`` vs ``[T_b, 132]``, or batches ``[..., T, 132]``."""
    n = min(np.shape(a)[-2], np.shape(b)[-2])
    pa, pb = local_positions(np.asarray(a)[..., :n, :]), local_positions(np.asarray(b)[..., :n, :])
    return float(np.linalg.norm(pa - pb, axis=-1).mean())


def aligned_pose_distance(a: np.ndarray, b: np.ndarray, max_shift: int = 20) -> float:
    """``pose_distance`` of two clips ``[T, 132]`` at the time shift (at most ``max_shift`` frames
    either way) that brings them closest, over the frames they then share (at least half of the
    shorter clip). Two takes of one motion rarely start in step; a clip and its own edit do."""
    a, b = np.asarray(a), np.asarray(b)
    pa, pb = local_positions(a), local_positions(b)
    shortest = min(len(pa), len(pb))
    best = np.inf
    for shift in range(-max_shift, max_shift + 1):
        x, y = (pa[shift:], pb) if shift >= 0 else (pa, pb[-shift:])
        n = min(len(x), len(y))
        if n >= max(2, shortest // 2):
            best = min(best, float(np.linalg.norm(x[:n] - y[:n], axis=-1).mean()))
    return best


def root_path_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance (units) between two clips' ground paths (root x, z) over their common frames."""
    n = min(np.shape(a)[-2], np.shape(b)[-2])
    ga = np.asarray(a)[..., :n, list(GROUND_CHANNELS)]
    gb = np.asarray(b)[..., :n, list(GROUND_CHANNELS)]
    return float(np.linalg.norm(ga - gb, axis=-1).mean())


def contact_f1(predicted: np.ndarray, reference: np.ndarray) -> float:
    """F1 score of the contact frames ``predicted`` against ``reference`` (``[..., T, 4]``, >= 0.5 = down),
    pooled over feet and frames: how well a result's footfalls keep the source's timing."""
    n = min(np.shape(predicted)[-2], np.shape(reference)[-2])
    p = np.asarray(predicted)[..., :n, :] >= 0.5
    r = np.asarray(reference)[..., :n, :] >= 0.5
    true_positive = float((p & r).sum())
    denominator = float(p.sum() + r.sum())
    return 2 * true_positive / denominator if denominator else 1.0


def seam_jitter(positions: np.ndarray, seams: Sequence[int], radius: int = 2, fps: float = FPS) -> tuple[float, float]:
    """Jitter (``jitter``'s units) at the frames within ``radius`` of each seam, and everywhere else.

    ``positions [N, T, J, 3]``; ``seams``: first frame of each joined piece. A seam that shows
    has a larger first number than second."""
    accel = np.abs(np.diff(np.asarray(positions), n=2, axis=1)).mean(axis=(0, 2, 3)) * fps**2  # [T - 2]
    near = np.zeros(len(accel), bool)
    for seam in seams:
        near[max(seam - 1 - radius, 0): seam - 1 + radius + 1] = True
    return float(accel[near].mean()) if near.any() else float("nan"), float(accel[~near].mean())


def seam_peaks(positions: np.ndarray, seams: Sequence[int], radius: int = 2, fps: float = FPS) -> tuple[float, float]:
    """The largest per-frame jitter within ``radius`` of each seam (mean over seams), and the same
    maximum over every span of that width away from the seams (mean over spans).

    A mean over the frames near a seam (``seam_jitter``) can hide one bad frame beside frames
    that a blend made smoother than real; a peak cannot. ``positions [N, T, J, 3]``."""
    accel = np.abs(np.diff(np.asarray(positions), n=2, axis=1)).mean(axis=(0, 2, 3)) * fps**2  # [T - 2]
    width = 2 * radius + 1
    if len(accel) < width:
        return float("nan"), float("nan")
    spans = np.lib.stride_tricks.sliding_window_view(accel, width).max(axis=1)  # span k covers k..k+width-1
    centres = np.arange(len(spans)) + radius
    at = [seam - 1 for seam in seams if radius <= seam - 1 < len(accel) - radius]
    near = np.zeros(len(spans), bool)
    for c in at:
        near[max(c - 2 * radius, 0): c + 1] = True  # spans that touch the seam's span
    seam_values = spans[np.searchsorted(centres, at)] if at else np.array([])
    return (float(seam_values.mean()) if len(seam_values) else float("nan"),
            float(spans[~near].mean()) if (~near).any() else float("nan"))
