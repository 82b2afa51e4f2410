"""smlib.classifiers: batch-independent features, held-out accuracy, seeding, the classifiers file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

import smlib.classifiers as E
from smlib.data import PreparedData
from smlib.errors import CheckpointError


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


def test_the_classifiers_are_fitted_on_the_training_windows_alone(xia: PreparedData):
    """Other validation and held-out windows (and labels) leave the fitted weights bit for bit as
    they were: the judge of every model never saw the windows it is judged on."""
    from smlib.windows import WindowSet

    def other(windows: WindowSet, shift: int) -> WindowSet:  # the same count, other windows and labels
        order = np.roll(np.arange(len(windows)), shift)
        return WindowSet(windows.windows[order][:, ::-1] * 1.5, (windows.styles + 1) % 8, (windows.contents + 1) % 5,
                         windows.clips, windows.padded)

    base = dataclasses.replace(xia, validation=xia.heldout.subset(np.arange(12)))
    changed = dataclasses.replace(base, heldout=other(base.heldout, 7), validation=other(base.validation, 3))
    a, b = E.train_classifiers(base, steps=3, seed=0), E.train_classifiers(changed, steps=3, seed=0)
    for name in ("content", "style"):
        for (key, p), q in zip(getattr(a, name).state_dict().items(), getattr(b, name).state_dict().values()):
            assert torch.equal(p, q), (name, key)
    assert a.report["heldout_style_accuracy"] != b.report["heldout_style_accuracy"]  # the change is seen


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

