"""smlib.metrics: the Frechet distance against closed forms, KID, bootstrap intervals (whole clips),
real floors, and the motion statistics."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import smlib.metrics as E
from smlib.errors import EvaluationError, SmlibError


def gaussian(n: int, mean, cov, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).multivariate_normal(mean, cov, size=n)


def random_rotation(d: int, seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(d, d)))
    return q * np.sign(np.diag(r))


def test_frechet_distance_matches_closed_forms():
    # 1-D: (m1 - m2)^2 + (s1 - s2)^2 with standard deviations s
    assert E.frechet_distance([1.0], [[4.0]], [-2.0], [[9.0]]) == pytest.approx(9.0 + 1.0)
    # diagonal covariances: sum over dimensions of the 1-D answer
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, -1.0])
    var1, var2 = np.array([1.0, 4.0, 0.25]), np.array([9.0, 1.0, 1.0])
    expected = ((mu1 - mu2) ** 2).sum() + ((np.sqrt(var1) - np.sqrt(var2)) ** 2).sum()
    assert E.frechet_distance(mu1, np.diag(var1), mu2, np.diag(var2)) == pytest.approx(expected)
    # commuting covariances Q D1 Q^T, Q D2 Q^T: the same formula on the eigenvalues
    q = random_rotation(3, seed=1)
    value = E.frechet_distance(mu1, q @ np.diag(var1) @ q.T, mu2, q @ np.diag(var2) @ q.T)
    assert value == pytest.approx(expected, rel=1e-9)


def test_fid_of_a_set_with_itself_is_zero_and_identical_gaussians_give_zero():
    x = np.random.default_rng(0).normal(size=(300, 8))
    assert E.fid(x, x) == pytest.approx(0.0, abs=1e-9)
    cov = np.cov(x, rowvar=False)
    assert E.frechet_distance(x.mean(0), cov, x.mean(0), cov) == pytest.approx(0.0, abs=1e-8)


def test_fid_equals_frechet_distance_of_the_sample_moments():
    a = gaussian(400, np.zeros(6), np.eye(6), seed=0)
    b = gaussian(300, np.full(6, 0.3), np.diag(np.linspace(0.5, 3, 6)), seed=1)
    moments = E.frechet_distance(a.mean(0), np.cov(a, rowvar=False), b.mean(0), np.cov(b, rowvar=False))
    assert E.fid(a, b) == pytest.approx(moments, rel=1e-9)


def test_fid_is_exact_when_there_are_fewer_samples_than_dimensions():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(40, 64)), rng.normal(size=(30, 64)) + 0.2
    ca, cb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    # tr sqrt(Sa Sb) from the symmetric PSD form sqrt(Sa) Sb sqrt(Sa), eigenvalues clipped at 0
    w, v = np.linalg.eigh(ca)
    root_a = (v * np.sqrt(np.clip(w, 0, None))) @ v.T
    eig = np.clip(np.linalg.eigvalsh(root_a @ cb @ root_a), 0, None)
    expected = ((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(ca) + np.trace(cb) - 2 * np.sqrt(eig).sum()
    assert E.fid(a, b) == pytest.approx(expected, rel=1e-6)
    assert E.frechet_distance(a.mean(0), ca, b.mean(0), cb) == pytest.approx(expected, rel=1e-6)


def test_fid_invariances():
    a = gaussian(200, np.zeros(5), np.eye(5), seed=3)
    b = gaussian(150, np.ones(5), np.diag([1, 2, 3, 4, 5.0]), seed=4)
    q, shift = random_rotation(5, seed=5), np.arange(5.0)
    reference = E.fid(a, b)
    assert E.fid(b, a) == pytest.approx(reference, rel=1e-10)  # symmetric
    assert E.fid(a @ q.T + shift, b @ q.T + shift) == pytest.approx(reference, rel=1e-9)  # rigid motion
    assert E.fid(a[::-1], b[np.random.default_rng(0).permutation(len(b))]) == pytest.approx(reference, rel=1e-10)
    assert E.fid(2 * a, 2 * b) == pytest.approx(4 * reference, rel=1e-9)  # squared-distance units


def test_frechet_distance_retries_with_eps_when_sqrtm_is_not_finite(monkeypatch):
    calls = []
    real_sqrtm = scipy.linalg.sqrtm

    def flaky_sqrtm(m):
        calls.append(m.copy())
        return np.full_like(m, np.nan) if len(calls) == 1 else real_sqrtm(m)

    monkeypatch.setattr(scipy.linalg, "sqrtm", flaky_sqrtm)
    value = E.frechet_distance([0.0, 0.0], np.diag([1.0, 0.0]), [0.0, 0.0], np.diag([4.0, 0.0]), eps=1e-6)
    assert len(calls) == 2 and np.allclose(calls[1], np.diag([(1 + 1e-6) * (4 + 1e-6), 1e-12]))
    assert value == pytest.approx(1.0, abs=1e-5)  # (1 - 2)^2 on the first axis, nothing on the second


def test_frechet_distance_rejects_a_large_imaginary_part(monkeypatch):
    monkeypatch.setattr(scipy.linalg, "sqrtm", lambda m: np.eye(len(m)) * (1 + 0.5j))
    with pytest.raises(EvaluationError, match="imaginary component"):
        E.frechet_distance([0.0], [[1.0]], [0.0], [[1.0]])


def test_kid_is_unbiased_on_samples_of_one_distribution():
    rng = np.random.default_rng(6)
    same = [E.kernel_inception_distance(rng.normal(size=(40, 16)), rng.normal(size=(50, 16))) for _ in range(200)]
    mean, sem = np.mean(same), np.std(same) / np.sqrt(len(same))
    assert abs(mean) < 3 * sem  # expectation exactly 0: FID at this count would be clearly positive
    assert min(same) < 0 < max(same)
    shifted = E.kernel_inception_distance(rng.normal(size=(40, 16)), rng.normal(size=(50, 16)) + 0.5)
    assert shifted > mean + 10 * np.std(same)


def test_label_matched_indices_follow_the_requested_labels():
    train_s, train_c = np.array([0, 0, 1, 1, 1, 2]), np.array([0, 1, 0, 0, 1, 1])
    styles, contents = np.array([1, 1, 0, 2, 2]), np.array([0, 0, 1, 0, 1])
    picks = E.label_matched_indices(train_s, train_c, styles, contents, seed=0)
    assert picks.shape == (5,)
    assert (train_s[picks[:3]] == styles[:3]).all() and (train_c[picks] == contents).all()
    assert len(set(picks[:2])) == 2  # drawn without replacement inside a pair that has two windows
    assert train_c[picks[3]] == 0  # pair (2, 0) has no training window: same content instead
    with pytest.raises(SmlibError, match="content 5"):
        E.label_matched_indices(train_s, train_c, np.array([0]), np.array([5]))


def test_matched_floor_is_lower_when_the_mixes_differ():
    """Two well-separated classes; training is 90% class 0, held-out 50/50: matching lowers the floor."""
    rng = np.random.default_rng(0)
    def draw(labels):
        return rng.normal(size=(len(labels), 4)) + 4.0 * labels[:, None]
    train_labels = (np.zeros(400, int), (np.arange(400) % 10 == 0).astype(int))
    held_labels = (np.zeros(100, int), np.arange(100) % 2)
    train, held = draw(train_labels[1]), draw(held_labels[1])
    plain, _ = E.real_floor(train, held, 100, seed=0)
    matched, _ = E.matched_real_floor(train, held, train_labels, held_labels, seed=0)
    assert matched < 0.5 * plain


def test_root_speed_of_a_straight_walk_and_of_a_clip_on_the_spot():
    raw = np.zeros((2, 31, 132))
    raw[0, :, 124] = np.arange(31) * 3.0  # 3 units per frame along x
    raw[0, :, 126] = np.arange(31) * 4.0  # and 4 along z: 5 per frame
    assert E.root_speed(raw[:1], fps=30) == pytest.approx(150.0)
    assert E.root_speed(raw[1:]) == 0.0
    assert E.root_speed(raw) == pytest.approx(75.0)


def test_fid_small_sample_bias_and_the_real_floor():
    rng = np.random.default_rng(7)
    pool, heldout = rng.normal(size=(400, 32)), rng.normal(size=(400, 32))
    small, _ = E.real_floor(pool, heldout, 20, seed=0)
    large, _ = E.real_floor(pool, heldout, 400, seed=0)
    assert small > 1.5 * large > 0  # same distribution, yet FID shrinks as the count grows
    assert E.real_floor(pool, heldout, 20, seed=0) == E.real_floor(pool, heldout, 20, seed=0)
    with pytest.raises(EvaluationError, match="2 <= n <= 400"):
        E.real_floor(pool, heldout, 401)


def test_bootstrap_interval_contains_the_estimate_and_is_reproducible():
    a = gaussian(80, np.zeros(4), np.eye(4), seed=8)
    b = gaussian(60, np.full(4, 0.5), np.eye(4), seed=9)
    for metric in (E.fid, E.kernel_inception_distance):
        low, high = E.bootstrap_ci(metric, a, b, n_boot=100, seed=0)
        assert low < metric(a, b) < high
        assert (low, high) == E.bootstrap_ci(metric, a, b, n_boot=100, seed=0)
    narrow = np.diff(E.bootstrap_ci(E.fid, np.tile(a, (3, 1)), np.tile(b, (3, 1)), n_boot=100))
    assert narrow < np.diff(E.bootstrap_ci(E.fid, a, b, n_boot=100))


def test_feature_errors_say_what_is_wrong():
    x = np.zeros((10, 4))
    with pytest.raises(EvaluationError, match="feature dimensions differ: feat_a has 4, feat_b has 5"):
        E.fid(x, np.zeros((10, 5)))
    with pytest.raises(EvaluationError, match="1 samples; a covariance needs at least 2"):
        E.kernel_inception_distance(x[:1], x)
    with pytest.raises(EvaluationError, match=r"expected features \[N, D\]"):
        E.fid(np.zeros(10), x)
    with pytest.raises(EvaluationError, match="NaN"):
        E.fid(np.full((10, 4), np.nan), x)
    with pytest.raises(EvaluationError, match="one D"):
        E.frechet_distance(np.zeros(3), np.eye(3), np.zeros(2), np.eye(2))
    assert issubclass(EvaluationError, SmlibError)


def test_bootstrap_interval_respects_a_floor():
    from smlib.metrics import bootstrap_ci, fid

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(20, 4)), rng.normal(size=(20, 4))
    free = bootstrap_ci(fid, a, b, n_boot=50, seed=0)
    floored = bootstrap_ci(fid, a, b, n_boot=50, seed=0, floor=0.0)
    assert floored[0] >= 0.0 and floored[1] == max(free[1], 0.0)
    assert floored[0] == max(free[0], 0.0)



def test_aligned_pose_distance_finds_the_shift_between_two_takes():
    rng = np.random.default_rng(0)
    clip = np.zeros((60, 132))
    clip[:, :124] = rng.normal(size=(60, 124))
    clip[:, :124].reshape(60, 31, 4)[..., 0] += 3  # near-identity quaternions
    later = clip[7:]  # the same motion, starting 7 frames later
    assert E.pose_distance(clip, later) > 0.1
    assert E.aligned_pose_distance(clip, later) == pytest.approx(0.0, abs=1e-9)
    assert E.aligned_pose_distance(clip, clip) == pytest.approx(0.0, abs=1e-9)


def test_seam_peaks_sees_one_bad_frame_that_the_mean_hides():
    t = np.arange(80, dtype=np.float64)
    positions = np.zeros((1, 80, 2, 3))
    positions[0, :, :, 0] = 0.01 * np.sin(t / 3)[:, None]  # gentle motion everywhere
    positions[0, 40:, :, 0] += 0.002  # a small jolt at frame 40 ...
    positions[0, 38:42, :, 0] = positions[0, 38, :, 0]  # ... beside frames held perfectly still
    near_mean, elsewhere_mean = E.seam_jitter(positions, [40])
    peak, elsewhere_peak = E.seam_peaks(positions, [40])
    assert peak > elsewhere_peak
    assert peak / elsewhere_peak > near_mean / elsewhere_mean


def test_accuracy_counts_matches_and_is_nan_without_labels():
    assert E.accuracy(np.array([1, 2, 3]), np.array([1, 0, 3])) == pytest.approx(2 / 3)
    assert np.isnan(E.accuracy(np.array([]), np.array([])))


def test_bootstrap_with_groups_resamples_whole_clips():
    """Ten identical windows per clip carry no more information than one: with clip groups the
    interval is the one of the clips themselves, several times wider than a window bootstrap's."""
    rng = np.random.default_rng(5)
    clips_a, clips_b = rng.normal(size=(8, 3)), rng.normal(0.7, 1.0, size=(8, 3))
    ids = np.arange(8)
    windows_a, windows_b, groups = np.repeat(clips_a, 10, 0), np.repeat(clips_b, 10, 0), np.repeat(ids, 10)
    mean_gap = lambda x, y: float(np.linalg.norm(x.mean(0) - y.mean(0)))  # noqa: E731
    by_clip = E.bootstrap_ci(mean_gap, windows_a, windows_b, n_boot=200, seed=0, groups_a=groups, groups_b=groups)
    one_per_clip = E.bootstrap_ci(mean_gap, clips_a, clips_b, n_boot=200, seed=0, groups_a=ids, groups_b=ids)
    assert by_clip == pytest.approx(one_per_clip, rel=1e-9)
    by_window = E.bootstrap_ci(mean_gap, windows_a, windows_b, n_boot=200, seed=0)
    assert np.diff(by_clip)[0] > 2 * np.diff(by_window)[0]
    rows = E.resample_rows(np.random.default_rng(0), 80, groups)  # one replicate: every drawn clip whole
    assert len(rows) == 80 and all(np.isin(np.flatnonzero(groups == g), rows).all() for g in groups[rows])


def test_bootstrap_leaves_out_replicates_that_are_not_finite():
    """A ratio whose resampled denominator is 0 gives inf; the interval comes from the other draws."""
    a = np.arange(8.0)[:, None]
    b = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0])[:, None]
    ratio = lambda x, y: float(x.mean() / y.mean())  # noqa: E731
    with np.errstate(divide="ignore"):
        low, high = E.bootstrap_ci(ratio, a, b, n_boot=200, seed=0, groups_a=np.repeat([0, 1], 4),
                                   groups_b=np.repeat([0, 1], 4))
    assert np.isfinite(low) and np.isfinite(high) and low <= ratio(a, b) <= high
