"""smlib.evaluate: Frechet distance, KID, bootstrap, classifiers, evaluate_model and the CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

import smlib.evaluate as E
import smlib.train as T
from smlib.cli import main
from smlib.data import PreparedData, load_dataset
from smlib.errors import CheckpointError, SmlibError
from smlib.diffusion import Diffusion
from smlib.models import Denoiser, ModelConfig

TINY = ModelConfig(width=16, width_mult=(1, 2), attention_levels=(), mid_attention=False, n_heads=2,
                   cond_dim=32, head_width=16, norm_groups=8, disc_width=16)


def gaussian(n: int, mean, cov, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).multivariate_normal(mean, cov, size=n)


def random_rotation(d: int, seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(d, d)))
    return q * np.sign(np.diag(r))


# ------------------------------------------------------------------ Frechet distance, FID, KID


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
    with pytest.raises(E.EvaluationError, match="imaginary component"):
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
    with pytest.raises(E.EvaluationError, match="2 <= n <= 400"):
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
    with pytest.raises(E.EvaluationError, match="feature dimensions differ: feat_a has 4, feat_b has 5"):
        E.fid(x, np.zeros((10, 5)))
    with pytest.raises(E.EvaluationError, match="1 samples; a covariance needs at least 2"):
        E.kernel_inception_distance(x[:1], x)
    with pytest.raises(E.EvaluationError, match=r"expected features \[N, D\]"):
        E.fid(np.zeros(10), x)
    with pytest.raises(E.EvaluationError, match="NaN"):
        E.fid(np.full((10, 4), np.nan), x)
    with pytest.raises(E.EvaluationError, match="one D"):
        E.frechet_distance(np.zeros(3), np.eye(3), np.zeros(2), np.eye(2))
    assert issubclass(E.EvaluationError, SmlibError)


# ------------------------------------------------------------------ classifiers


@pytest.fixture(scope="module")
def xia(bvh_dir: Path, tmp_path_factory) -> PreparedData:
    return load_dataset(bvh_dir, progress=False, cache_dir=tmp_path_factory.mktemp("prepared"))


@pytest.fixture(scope="module")
def classifiers(xia: PreparedData, tmp_path_factory) -> E.Classifiers:
    return E.train_classifiers(xia, steps=40, seed=0, path=tmp_path_factory.mktemp("cls") / "classifiers.pt")


def test_classifier_features_do_not_depend_on_the_batch():
    torch.manual_seed(0)
    net = E.MotionClassifier(6).eval()
    clip, others = torch.randn(1, 128, 32), torch.randn(7, 128, 32) * 3
    alone = net.features(clip)
    in_batch = net.features(torch.cat([others[:3], clip, others[3:]]))[3:4]
    torch.testing.assert_close(alone, in_batch, rtol=0, atol=1e-5)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in net.modules())
    assert net(clip).shape == (1, 6) and alone.shape == (1, 256)


def test_classifiers_learn_content_and_style_of_held_out_windows(classifiers: E.Classifiers):
    report = classifiers.report
    # measured with 40 steps, seed 0: content 0.95, style 0.86 on the 84 held-out windows
    assert report["heldout_content_accuracy"] > 0.85
    assert report["heldout_style_accuracy"] > 0.70
    assert report["train_content_accuracy"] > 0.95


def test_classifier_training_is_seeded_and_leaves_the_global_rng_alone(xia: PreparedData):
    state = torch.random.get_rng_state()
    a = E.train_classifiers(xia, steps=2, seed=5)
    assert torch.equal(torch.random.get_rng_state(), state)
    b = E.train_classifiers(xia, steps=2, seed=5)
    assert all(torch.equal(p, q) for p, q in zip(a.style.state_dict().values(), b.style.state_dict().values()))


def test_classifiers_file_round_trip_and_errors(classifiers: E.Classifiers, xia: PreparedData, tmp_path: Path):
    path = classifiers.save(tmp_path / "classifiers.pt")
    loaded = E.load_classifiers(path, xia)
    windows = xia.heldout.windows[:5]
    assert np.array_equal(loaded.features(windows)[0], classifiers.features(windows)[0])
    assert loaded.report == classifiers.report
    other = dataclasses.replace(xia, data_hash="0" * 64)
    with pytest.raises(CheckpointError, match="classifiers were trained on data"):
        E.load_classifiers(path, other)
    with pytest.raises(CheckpointError, match="no such classifiers file"):
        E.load_classifiers(tmp_path / "missing.pt")
    (tmp_path / "broken.pt").write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="not a readable classifiers file"):
        E.load_classifiers(tmp_path / "broken.pt")


# ------------------------------------------------------------------ evaluate_model and the CLI


@pytest.fixture(scope="module")
def tiny_run(xia: PreparedData, tmp_path_factory) -> Path:
    """A real (2-step) training run: randomly initialised for all practical purposes."""
    cfg = T.TrainConfig(model=TINY, batch_size=8, max_steps=2, checkpoint_every=2, log_every=1, seed=3,
                        device="cpu")
    out = tmp_path_factory.mktemp("run")
    T.train(cfg, xia, out, progress=False)
    return out


def test_matched_labels_follow_the_held_out_distribution():
    styles, contents = np.array([0, 0, 1, 2]), np.array([3, 3, 4, 5])
    s, c = E.matched_labels(styles, contents, 4)
    assert s.tolist() == [0, 0, 1, 2] and c.tolist() == [3, 3, 4, 5]
    s, c = E.matched_labels(styles, contents, 10, seed=1)
    pairs = list(zip(s.tolist(), c.tolist()))
    assert pairs.count((0, 3)) in (4, 5) and pairs.count((1, 4)) in (2, 3) and len(pairs) == 10


def test_evaluate_model_end_to_end(tiny_run: Path, xia: PreparedData, classifiers: E.Classifiers, tmp_path: Path):
    run = T.load_run(tiny_run)
    dump = tmp_path / "features.npz"
    metrics = E.evaluate_model(run, xia, classifiers, n_samples=40, steps=4, seed=1, n_boot=20,
                               features_path=dump)
    json.dumps(metrics, allow_nan=False)
    for key in ("fid", "fid_real_floor", "style_fid", "kid", "content_accuracy", "style_accuracy",
                "content_accuracy_real", "diversity", "multimodality", "foot_skating", "foot_skating_real",
                "jitter", "jitter_ratio", "quat_norm_mean", "nn_train_generated", "nn_train_real",
                "root_speed", "root_speed_real"):
        assert np.isfinite(metrics[key]), key
    assert metrics["n_generated"] == 40 and metrics["n_heldout"] == len(xia.heldout)
    assert metrics["fid_ci95"][0] < metrics["fid"] < metrics["fid_ci95"][1]
    assert metrics["fid"] > 3 * metrics["fid_real_floor"]  # an untrained model is far from real data
    assert metrics["content_accuracy_real"] == classifiers.report["heldout_content_accuracy"]
    features = np.load(dump)
    assert features["generated"].shape == (40, 256) and features["real"].shape == (len(xia.heldout), 256)
    assert E.fid(features["real"], features["generated"]) == pytest.approx(metrics["fid"], rel=1e-12)
    again = E.evaluate_model(run, xia, classifiers, n_samples=40, steps=4, seed=1, n_boot=20)
    assert again["fid"] == metrics["fid"]  # seeded


def test_generate_windows_of_a_model_without_heads(xia: PreparedData):
    cfg = dataclasses.replace(TINY, multitask=False, n_channels=len(xia.normalizer.active) + 4)
    torch.manual_seed(0)
    run = T.Run(model=Denoiser(cfg).eval(), diffusion=Diffusion(), normalizer=xia.normalizer,
                config=T.TrainConfig(model=cfg), step=0, history={}, data_hash=xia.data_hash, path=Path("x"))
    gen = E.generate_windows(run, np.array([0, 1, 2]), np.array([0, 1, 2]), steps=3)
    assert gen.raw.shape == (3, 32, 132) and gen.contacts_from == "rule"
    assert set(np.unique(gen.raw[..., 128:])) <= {0.0, 1.0}


def test_evaluate_rejects_bad_requests(tiny_run: Path, xia: PreparedData, classifiers: E.Classifiers):
    run = T.load_run(tiny_run)
    with pytest.raises(E.EvaluationError, match="at least 2 generated"):
        E.evaluate_model(run, xia, classifiers, n_samples=1, steps=2)
    with pytest.raises(E.EvaluationError, match="unknown sampler 'plms'"):
        E.evaluate_model(run, xia, classifiers, n_samples=4, sampler="plms")
    stranger = dataclasses.replace(classifiers, data_hash="f" * 64)
    with pytest.raises(CheckpointError, match="classifiers were trained on data ffffffffffff"):
        E.evaluate_model(run, xia, stranger, n_samples=4, steps=2)


def test_cli_writes_metrics_and_trains_missing_classifiers(tiny_run: Path, xia: PreparedData, tmp_path: Path,
                                                           capsys, monkeypatch):
    monkeypatch.setattr(E, "classifier_steps", lambda: 3)  # the real budget is tested above
    npz = xia.save(tmp_path / "data.npz")
    out, dump, cls = tmp_path / "metrics.json", tmp_path / "features.npz", tmp_path / "new" / "classifiers.pt"
    code = main(["evaluate", "--checkpoint", str(tiny_run), "--data", str(npz), "--out", str(out),
                 "--n-samples", "24", "--steps", "3", "--classifiers", str(cls), "--dump-features", str(dump)])
    assert code == 0
    text = capsys.readouterr().out
    assert "training them" in text and "FID (content features" in text
    metrics = json.loads(out.read_text())
    features = np.load(dump)
    assert E.fid(features["real"], features["generated"]) == pytest.approx(metrics["fid"], rel=1e-12)
    assert cls.is_file() and E.load_classifiers(cls, xia).data_hash == xia.data_hash


def test_cli_reports_a_missing_checkpoint(tmp_path: Path, capsys):
    assert main(["evaluate", "--checkpoint", str(tmp_path / "nothing"), "--out", str(tmp_path / "m.json")]) == 2
    assert "nothing" in capsys.readouterr().err and not (tmp_path / "m.json").exists()


def test_bootstrap_interval_respects_a_floor():
    from smlib.evaluate import bootstrap_ci, fid

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(20, 4)), rng.normal(size=(20, 4))
    free = bootstrap_ci(fid, a, b, n_boot=50, seed=0)
    floored = bootstrap_ci(fid, a, b, n_boot=50, seed=0, floor=0.0)
    assert floored[0] >= 0.0 and floored[1] == max(free[1], 0.0)
    assert floored[0] == max(free[0], 0.0)
