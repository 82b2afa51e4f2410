"""smlib.windows: the reference's 32-frame windows, their padding, and sign continuity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from smlib import windows as W
from smlib.errors import DataError
from synthetic import synthetic_clip


def loop_windows(clip: np.ndarray) -> np.ndarray:
    """The reference's loop, written out: start at -8, slice, pad, step 8, stop at N - j < 24."""
    windows, j = [], -8
    while True:
        piece = clip[max(j, 0) : j + 32]
        missing = 32 - len(piece)
        windows.append(np.pad(piece, ((math.ceil(missing / 2), missing // 2), (0, 0)), "symmetric"))
        j += 8
        if len(clip) - j < 24:
            return np.stack(windows)


@pytest.mark.parametrize("n_frames", [1, 2, 5, 15, 16, 23, 24, 25, 31, 32, 33, 39, 40, 41, 95, 200])
def test_make_windows_matches_the_reference_loop_and_count(n_frames):
    clip = np.random.default_rng(n_frames).normal(size=(n_frames, 3))
    windows = W.make_windows(clip)
    assert np.array_equal(windows, loop_windows(clip))
    assert len(windows) == 1 + max(0, (n_frames - 16) // 8) == W.count_windows(n_frames)


def test_window_padding_matches_numpy_symmetric_for_every_short_length():
    for length in range(1, 32):
        clip = np.arange(length, dtype=float)[:, None] * [1.0, -2.0]
        missing = 32 - length
        expected = np.pad(clip, ((math.ceil(missing / 2), missing // 2), (0, 0)), "symmetric")
        # the window holding the whole clip: the first for L <= 24, else the second ([0, L))
        window = W.make_windows(clip)[0 if length <= 24 else 1]
        assert np.array_equal(window, expected), length


def test_first_window_is_mirrored_although_frames_follow():
    clip = np.arange(100.0)[:, None]
    first = W.make_windows(clip)[0, :, 0]
    assert first.tolist() == [3, 2, 1, 0, *range(24), 23, 22, 21, 20]


def test_make_windows_rejects_an_empty_clip():
    with pytest.raises(DataError, match=r"shape \(0, 132\)"):
        W.make_windows(np.zeros((0, 132)))


def test_continuous_signs_on_a_synthetic_flip():
    clip = synthetic_clip(40, 0)
    windows = W.make_windows(clip)
    flipped = windows.copy()
    flipped[:, 5:17, 4:8] *= -1  # joint 1 jumps to the other hemisphere and back
    flipped[:, :, 8:12] *= -1  # joint 2 is on the negative hemisphere throughout
    fixed = W.continuous_quaternion_signs(flipped)
    expected = W.continuous_quaternion_signs(windows)
    assert np.allclose(fixed, expected)



@pytest.mark.parametrize("n_frames", [5, 24, 31, 32, 40, 82])
def test_padded_windows_mark_exactly_the_windows_with_mirrored_frames(n_frames):
    clip = np.arange(n_frames, dtype=float)[:, None]
    windows = W.make_windows(clip)[..., 0]
    padded = W.padded_windows(n_frames)
    assert padded.shape == (len(windows),) and padded[0]  # the first slice is always 24 frames
    real = ~padded
    # an unpadded window is 32 consecutive frames of the clip; a padded one repeats a frame
    assert (np.diff(windows[real], axis=1) == 1).all()
    assert all((np.diff(w) != 1).any() for w in windows[padded])


def test_window_clips_label_each_window_and_its_padding():
    clips = [synthetic_clip(n, i) for i, n in enumerate([40, 70])]
    sets = W.window_clips(clips, np.array([3, 5]), np.array([0, 1]), np.array([1, 0]), quaternion_signs="as_is")
    assert sets.clips.tolist() == [1] * W.count_windows(70) + [0] * W.count_windows(40)
    assert sets.styles.tolist() == [5] * W.count_windows(70) + [3] * W.count_windows(40)
    assert sets.padded.tolist() == W.padded_windows(70).tolist() + W.padded_windows(40).tolist()
    unpadded = sets.unpadded()
    assert len(unpadded) == int((~sets.padded).sum()) and not unpadded.padded.any()


def test_crop_windows_start_at_every_frame_inside_the_clip():
    clip = synthetic_clip(40, 0)
    crops = W.crop_windows(clip)
    assert crops.shape == (9, 32, clip.shape[1])
    for start in (0, 3, 8):
        np.testing.assert_array_equal(crops[start], clip[start : start + 32])
    assert W.crop_windows(synthetic_clip(31, 0)).shape == (0, 32, clip.shape[1])


def test_augmented_windows_hold_the_reference_windows_and_their_mirror_images():
    from smlib.features import mirror_features

    clips = [synthetic_clip(n, i) for i, n in enumerate([20, 45, 70])]
    args = (clips, np.array([3, 5, 6]), np.array([0, 1, 2]), np.array([0, 2]))
    reference = W.window_clips(*args, quaternion_signs="as_is")
    plain = W.augmented_windows(*args, quaternion_signs="as_is")
    np.testing.assert_array_equal(plain.windows, reference.windows)  # no lever: the reference's windows
    crops = W.augmented_windows(*args, crops=True, quaternion_signs="as_is")
    assert len(crops) == (70 - 31) + int(reference.padded.sum())  # every start of the long clip + the padded edges
    assert sorted(crops.clips.tolist()) == sorted([2] * 39 + reference.clips[reference.padded].tolist())
    for window in reference.windows:  # a superset of the stride-8 windows
        assert np.any(np.all(crops.windows == window, axis=(1, 2)))
    both = W.augmented_windows(*args, crops=True, mirror=True, quaternion_signs="as_is")
    half = len(crops)
    assert len(both) == 2 * half and both.styles.tolist() == 2 * crops.styles.tolist()
    np.testing.assert_allclose(both.windows[half:], mirror_features(crops.windows))
    np.testing.assert_array_equal(both.padded, np.tile(crops.padded, 2))
