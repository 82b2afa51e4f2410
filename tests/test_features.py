"""The 132-channel features: golden files from the reference code, inverse, contacts, phase."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from smlib import skeleton
from smlib.bvh import read_bvh, write_bvh
from smlib.xia import STYLES, parse_clip_name
from smlib.errors import DataError
from smlib.features import (
    facing_directions,
    features_to_motion,
    foot_contacts,
    gait_phase,
    motion_to_features,
)
from smlib.rotations import quat_rotate, yaw_quat

with warnings.catch_warnings():  # bvhio imports PyGLM the old way
    warnings.simplefilter("ignore", PendingDeprecationWarning)
    import bvhio

GOLDEN = Path(__file__).resolve().parent / "golden"


@pytest.fixture(scope="module")
def computed(bvh_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """stem -> (features [T, 132], positions [T, 31, 3]) for all 56 files."""
    return {p.stem: motion_to_features(read_bvh(p), return_positions=True) for p in sorted(bvh_dir.glob("*.bvh"))}


def test_all_channels_match_the_reference(computed, reference_features, full_reference_dir) -> None:
    """The 8 committed golden clips, and all 56 files when SMLIB_REFERENCE is set."""
    assert len(computed) == 56
    stems = [stem for stem in computed if stem in reference_features]
    assert len(stems) == (56 if full_reference_dir else 8)
    for stem in stems:
        features, positions = computed[stem]
        expected = reference_features[stem]
        assert features.shape == expected.shape == (len(expected), 132), stem
        assert np.abs(features - expected).max() < 1e-5, stem  # signs included
        assert np.abs(positions - reference_features[f"{stem}__positions"]).max() < 1e-5, stem


def test_committed_golden_subset_covers_the_data_and_is_cut_from_the_reference(golden_subset, full_reference_dir) -> None:
    clips = [key for key in golden_subset if "__" not in key]
    names = [parse_clip_name(f"{stem}.bvh") for stem in clips]
    assert {name.style for name in names} == set(STYLES)
    assert {name.content for name in names} == {"walk", "run", "jump", "punch", "kick"}  # all the test split has
    for stem in clips:
        T = len(golden_subset[stem])
        assert golden_subset[f"{stem}__phase"].shape == (T,) and golden_subset[f"{stem}__positions"].shape == (T, 31, 3)
    punch = [key for key in golden_subset if key.startswith("punch_test__")]
    assert len(punch) == 2 and all(golden_subset[key].shape[1] == 127 for key in punch)
    assert sum(path.stat().st_size for path in GOLDEN.iterdir()) < 1_000_000
    if full_reference_dir is None:
        return
    with np.load(full_reference_dir / "reference_features_full.npz") as full:
        for key in golden_subset:
            if not key.startswith("punch_test__"):
                assert np.array_equal(golden_subset[key], full[key]), key
    test = np.load(full_reference_dir / "reference_features_punch.npz", allow_pickle=True)["test"].item()
    styles = list(test["meta"]["style"])
    for key in punch:
        assert np.array_equal(golden_subset[key], test["motion"][styles.index(key.split("__")[1].split("_")[0])]), key
    for name in ("xia_full.info", "SHA256SUMS"):
        assert (GOLDEN / name).read_bytes() == (full_reference_dir / name).read_bytes(), name


def test_channel_layout(computed) -> None:
    features, positions = computed["neutral_01_000"]
    assert len(features) == int(np.ceil(327 / 4))
    quats = features[:, :124].reshape(-1, 31, 4)
    assert np.allclose(np.linalg.norm(quats, axis=-1), 1.0)
    assert np.array_equal(features[:, 124:127], positions[:, 0])  # root global x, y, z
    assert np.all(np.abs(features[:, 127]) <= np.pi)
    assert set(np.unique(features[:, 128:])) <= {0.0, 1.0}
    assert np.allclose(quats[:, list(skeleton.CONSTANT_JOINTS)], [1, 0, 0, 0])


def test_punch_release_from_the_older_reference(bvh_dir: Path, punch_reference, full_reference_dir) -> None:
    """31 global-root quaternions + root xyz, every 4th frame, whole-clip mirror padding."""
    assert len(punch_reference) == (8 if full_reference_dir else 2)
    for style, expected in punch_reference.items():
        motion = read_bvh(bvh_dir / f"{style}_18_000.bvh").downsample(4)
        clip = np.concatenate([motion.rotations.reshape(motion.n_frames, -1), motion.root_positions], axis=1)
        padded = _pad_whole_clip(clip)
        assert padded.shape == expected.shape, style
        assert np.abs(padded - expected).max() < 1e-8, style


def _pad_whole_clip(clip: np.ndarray) -> np.ndarray:
    """Mirror padding to ``max(4 * (T // 4) + 4, 12)`` frames, ceil left / floor right (numpy 'symmetric')."""
    missing = max(4 * (len(clip) // 4) + 4, 12) - len(clip)
    return np.pad(clip, (((missing + 1) // 2, missing // 2), (0, 0)), mode="symmetric")


def test_gait_phase_matches_the_reference(computed, reference_features) -> None:
    stems = [stem for stem in computed if stem in reference_features]
    assert len(stems) >= 8
    for stem in stems:
        features = computed[stem][0]
        phase = gait_phase(features[:, 128:])
        assert phase.shape == (len(features),)
        assert np.abs(phase - reference_features[f"{stem}__phase"]).max() < 1e-9, stem


def test_gait_phase_rules_on_hand_made_contacts() -> None:
    contacts = np.zeros((40, 4))
    contacts[[10, 11, 30, 31], 0] = 1  # left lands at 10 and 30
    contacts[[20, 21], 2] = 1  # right lands at 20
    phase = gait_phase(contacts)
    assert phase[10] == 0.0 and phase[20] == pytest.approx(np.pi) and phase[30] == pytest.approx(0.0, abs=1e-12)
    assert phase[15] == pytest.approx(np.pi / 2)
    assert phase[0] == pytest.approx(np.pi)  # mean step 10 frames, extrapolated backwards
    assert phase[39] == pytest.approx(np.pi * 9 / 11)  # after the last start: T - last + 1 = 11 > 10
    assert np.all((phase >= 0) & (phase < 2 * np.pi))
    assert np.array_equal(gait_phase(np.ones((5, 4))), np.zeros(5))  # no onsets, no phase


def test_features_to_motion_inverts_the_features(bvh_dir: Path, computed) -> None:
    for stem in ("angry_01_000", "old_16_000", "proud_22_000"):
        features, positions = computed[stem]
        rebuilt = features_to_motion(features)
        assert rebuilt.frame_time == pytest.approx(1 / 30) and rebuilt.joint_names == list(skeleton.JOINT_NAMES)
        assert np.abs(rebuilt.world_positions() - positions).max() < 1e-4, stem
        original = read_bvh(bvh_dir / f"{stem}.bvh").downsample(4)
        assert np.abs(rebuilt.world_positions() - original.world_positions()).max() < 1e-4, stem
        assert np.abs(features_to_motion(features[:, :128]).rotations - rebuilt.rotations).max() == 0.0


def test_rebuilt_clip_written_as_bvh_reads_the_same_in_bvhio(computed, tmp_path: Path) -> None:
    features, positions = computed["sexy_13_000"]
    write_bvh(tmp_path / "rebuilt.bvh", features_to_motion(features))
    root = bvhio.readAsHierarchy(str(tmp_path / "rebuilt.bvh"))
    joints = [joint for joint, _, _ in root.layout()]
    theirs = []
    for frame in range(len(features)):
        root.loadPose(frame)
        theirs.append([list(joint.PositionWorld) for joint in joints])
    assert np.abs(np.asarray(theirs) - positions).max() < 1e-3


def test_contacts_and_facing_on_a_synthetic_walk() -> None:
    # A rigid T-pose gliding along +X at 0.3 units/frame, turned to face +X.
    n = 30
    rest = skeleton.cmu_motion(np.tile([1.0, 0, 0, 0], (1, 31, 1)), np.zeros((1, 3))).world_positions()[0]
    turn = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])  # +90 deg about Y: +Z -> +X
    positions = quat_rotate(turn, rest)[None] + np.arange(n)[:, None, None] * np.array([0.3, 0, 0])
    positions[15:, list(skeleton.FOOT_JOINTS[:2]), 0] = positions[15, list(skeleton.FOOT_JOINTS[:2]), 0]  # left foot plants
    contacts = foot_contacts(positions)
    assert contacts.shape == (n, 4)
    assert np.array_equal(contacts[:, 2], np.zeros(n))  # 0.09 squared units per frame > 0.05
    assert np.array_equal(contacts[:, 0], (np.arange(n) > 15).astype(float))
    facing = facing_directions(positions)
    assert np.allclose(np.linalg.norm(facing, axis=-1), 1.0) and np.all(facing[:, 1] == 0)
    assert np.allclose(facing, [1.0, 0.0, 0.0], atol=0.01)  # the CMU rest pose is not quite symmetric
    features = motion_to_features(skeleton.cmu_motion(np.tile([1.0, 0, 0, 0], (8, 31, 1)), np.zeros((8, 3))), downsample=1)
    assert np.allclose(features[:, 127], 0.0, atol=0.01) and np.array_equal(features[:, 128:], np.ones((8, 4)))
    assert np.allclose(features[:, :4], yaw_quat(-features[:, 127]))  # root turned by q_face alone


def test_bad_inputs() -> None:
    motion = skeleton.cmu_motion(np.tile([1.0, 0, 0, 0], (4, 31, 1)), np.zeros((4, 3)))
    motion.joint_names[3] = "Knee"
    with pytest.raises(DataError, match="31-joint CMU skeleton"):
        motion_to_features(motion)
    with pytest.raises(DataError, match=r"expected \[T, 128\] or \[T, 132\]"):
        features_to_motion(np.zeros((10, 127)))


def _symmetric_offsets() -> np.ndarray:
    """The Xia bones with every right bone the mirror image of its left partner and the spine in x = 0."""
    offsets = np.array(skeleton.OFFSETS)
    partner = np.array(skeleton.MIRROR_JOINTS)
    offsets[partner == np.arange(len(partner)), 0] = 0.0
    left = [j for j, name in enumerate(skeleton.JOINT_NAMES) if name.startswith(("L", "Left"))]
    offsets[partner[left]] = offsets[left] * np.array([-1.0, 1.0, 1.0])
    return offsets


def _world(features: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    from smlib.kinematics import forward_kinematics
    from smlib.rotations import quat_mul, quat_normalize

    rotations = quat_normalize(features[:, :124].reshape(len(features), 31, 4))
    rotations[:, 0] = quat_normalize(quat_mul(yaw_quat(features[:, 127]), rotations[:, 0]))
    return forward_kinematics(rotations, features[:, 124:127], offsets, skeleton.PARENTS)


def test_mirror_reflects_the_world_positions_and_swaps_the_sides(computed) -> None:
    from smlib.features import mirror_features

    clip = max((features for features, _ in computed.values()), key=lambda f: np.ptp(f[:, 127]))  # turns most
    mirrored = mirror_features(clip)
    np.testing.assert_allclose(mirror_features(mirrored), clip, atol=1e-12)  # an involution
    offsets = _symmetric_offsets()
    expected = _world(clip, offsets)[:, list(skeleton.MIRROR_JOINTS)] * np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(_world(mirrored, offsets), expected, atol=1e-9)
    # the contacts of the mirrored motion, recomputed from its positions, are the swapped ones
    np.testing.assert_array_equal(foot_contacts(_world(mirrored, offsets)),
                                  foot_contacts(_world(clip, offsets))[:, list(skeleton.MIRROR_CONTACTS)])
    np.testing.assert_array_equal(mirrored[:, 128:], clip[:, 128:][:, [2, 3, 0, 1]])
    assert not np.allclose(mirrored[:, :124], clip[:, :124])
    yaw = mirror_features(np.concatenate([np.zeros((3, 127)), [[np.pi], [-0.5], [0.0]]], axis=1))[:, 127]
    np.testing.assert_allclose(yaw, [np.pi, 0.5, 0.0])  # -yaw, kept in (-pi, pi]
    with pytest.raises(DataError, match=r"mirror_features: features of shape \(5, 100\)"):
        mirror_features(np.zeros((5, 100)))
