"""The clip reader: Xia files bit for bit, what users bring (aliases, channel orders, rates, T-poses,
other bones), real CMU files, bad input. References: the golden features, bvhio, scipy's Slerp,
and the foreign-set builder's transforms (numpy + scipy)."""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from smlib import skeleton
from smlib.bvh import Motion, read_bvh, write_bvh
from smlib.clips import (
    JOINT_ALIASES, MIN_FPS, Clip, leg_length, match_joints, quat_slerp, read_clip, resample, rest_pose_frames,
)
from smlib.errors import BVHError, DataError
from smlib.features import motion_to_features
from smlib.layout import CONTACT_CHANNELS, POSITION_CHANNELS, ROTATION_CHANNELS

with warnings.catch_warnings():  # bvhio imports PyGLM the old way
    warnings.simplefilter("ignore", PendingDeprecationWarning)
    import bvhio

ROOT = Path(__file__).resolve().parent.parent
REAL = Path(__file__).resolve().parent / "data" / "cmu"
_spec = importlib.util.spec_from_file_location("build_foreign_clips", ROOT / "data_scripts" / "build_foreign_clips.py")
foreign = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(foreign)


@pytest.fixture(scope="module")
def motions(bvh_dir: Path) -> dict[str, Motion]:
    return {p.stem: read_bvh(p) for p in sorted(bvh_dir.glob("*.bvh"))}


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _same_rotations(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference between two quaternion arrays ``[..., 4]``, q and -q alike."""
    sign = np.sign(np.sum(a * b, axis=-1, keepdims=True))
    return float(np.abs(a - sign * b).max())


def _rotations(features: np.ndarray) -> np.ndarray:
    return features[:, ROTATION_CHANNELS].reshape(len(features), 31, 4)


# ------------------------------------------------------------------------------- Xia: bit for bit
def test_every_xia_file_gives_exactly_the_features_it_gave(motions, bvh_dir: Path) -> None:
    """All 56: the same array as motion_to_features (every 4th frame), nothing dropped or scaled."""
    assert len(motions) == 56
    for stem, motion in motions.items():
        clip = read_clip(bvh_dir / f"{stem}.bvh")
        assert isinstance(clip, Clip) and clip.source == str(bvh_dir / f"{stem}.bvh")
        assert (clip.rest_frames, clip.stride, clip.scale, clip.renamed, clip.reordered) == (0, 4, 1.0, (), False), stem
        assert clip.source_frames == motion.n_frames and clip.source_fps == pytest.approx(120, abs=0.01)
        assert np.array_equal(clip.features, motion_to_features(motion)), stem


def test_xia_features_match_the_golden_reference(bvh_dir: Path, reference_features, full_reference_dir) -> None:
    stems = sorted(s for s in reference_features if "__" not in s)
    assert len(stems) == (56 if full_reference_dir else 8)
    for stem in stems:
        features = read_clip(bvh_dir / f"{stem}.bvh").features
        assert features.shape == reference_features[stem].shape, stem
        assert np.abs(features - reference_features[stem]).max() < 1e-5, stem


def test_no_first_frame_of_a_xia_clip_is_taken_for_a_rest_pose(motions) -> None:
    """At 120 fps and at 30 fps: every Xia first frame has a body joint far from the zero pose."""
    for stem, motion in motions.items():
        assert rest_pose_frames(motion.rotations, 120.0) == 0, stem
        assert rest_pose_frames(motion.rotations[::4], 30.0) == 0, stem


# ------------------------------------------------------------------------------- rest pose
@pytest.mark.parametrize("fps", [120, 60, 30])
def test_an_added_cmu_t_pose_is_dropped_on_every_xia_clip(motions, fps: int) -> None:
    """The conversion's T-pose as frame 0, at 120, 60 and 30 fps: dropped, the rest unchanged."""
    for stem, motion in motions.items():
        source = motion.downsample(120 // fps)
        with_tpose = foreign.with_tpose(source)
        clip, plain = read_clip(with_tpose, where=stem), read_clip(source, where=stem)
        assert clip.rest_frames == 1 and plain.rest_frames == 0, stem
        assert np.array_equal(clip.features, plain.features), stem


def test_a_clip_that_moves_out_of_a_rest_pose_smoothly_keeps_its_first_frame(motions) -> None:
    """Frame 0 at the zero pose but no jump: the capture starts from a T-pose and moves on."""
    motion = motions["neutral_01_000"]
    tpose = foreign.with_tpose(motion).rotations[0]
    first = motion.rotations[0]
    blend = np.stack([quat_slerp(tpose, first, np.full(31, w)) for w in np.linspace(0, 1, 60)])  # 0.5 s at 120 fps
    rotations = np.concatenate([blend, motion.rotations[1:]])
    assert rest_pose_frames(rotations, 120.0) == 0
    assert rest_pose_frames(np.concatenate([tpose[None], rotations[30:]]), 120.0) == 1  # a jump from frame 0


# ------------------------------------------------------------------------------- names, channels, order
def test_finger_aliases_case_and_cmu_names_are_matched(motions, tmp_path: Path) -> None:
    motion = motions["old_13_000"]
    expected = motion_to_features(motion)
    for names, renamed in [
        ({"LeftHandIndex1": "LFingers", "RightHandIndex1": "RFingers"}, 2),
        ({n: n.lower() for n in skeleton.JOINT_NAMES}, 31 - sum(n.lower() == n for n in skeleton.JOINT_NAMES)),
        ({n: JOINT_ALIASES[n][0] for n in skeleton.JOINT_NAMES if JOINT_ALIASES[n]}, sum(map(bool, JOINT_ALIASES.values()))),
        ({n: f"Subject1:{n.upper()}" for n in skeleton.JOINT_NAMES}, 31),
    ]:
        path = _write(tmp_path, "clip.bvh", foreign.bvh_text(foreign.renamed(motion, names), decimals=9))
        clip = read_clip(path)
        assert len(clip.renamed) == renamed and all(b in skeleton.JOINT_NAMES for _, b in clip.renamed)
        assert np.abs(clip.features - expected).max() < 1e-6
        assert np.array_equal(clip.features[:, CONTACT_CHANNELS], expected[:, CONTACT_CHANNELS])


def test_any_euler_orders_position_channels_and_joint_order(motions, tmp_path: Path) -> None:
    """Random per-joint Euler orders (scipy's decomposition), shuffled root position channels,
    constant position channels on three other joints, children listed in reverse."""
    rng = np.random.default_rng(3)
    for stem in ("angry_01_000", "proud_18_000", "sexy_22_000"):
        motion = motions[stem]
        choices = foreign.shuffled_channels(motion, rng)
        path = _write(tmp_path, f"{stem}.bvh", foreign.bvh_text(motion, **choices, decimals=9))
        assert read_bvh(path).joint_names != list(skeleton.JOINT_NAMES)  # another depth-first order
        clip = read_clip(path)
        assert clip.reordered and clip.renamed == ()
        assert set(clip.ignored_channels) == {skeleton.JOINT_NAMES[j] for j in choices["position_joints"]}
        expected = motion_to_features(motion)  # other Euler orders may give -q for q: the signs are free
        assert _same_rotations(_rotations(clip.features), _rotations(expected)) < 1e-6, stem
        assert np.abs(clip.features[:, 124:] - expected[:, 124:]).max() < 1e-6, stem


def test_extra_leaf_joints_are_ignored(motions, tmp_path: Path) -> None:
    motion = motions["neutral_16_000"]
    text = foreign.bvh_text(motion, decimals=9)
    extra = "\t\t\t\t\t\tJOINT LeftToeBase_End\n\t\t\t\t\t\t{\n\t\t\t\t\t\t\tOFFSET 0 0 1\n\t\t\t\t\t\t\tCHANNELS 3 Zrotation Yrotation Xrotation\n\t\t\t\t\t\t\tEnd Site\n\t\t\t\t\t\t\t{\n\t\t\t\t\t\t\t\tOFFSET 0 0 1\n\t\t\t\t\t\t\t}\n\t\t\t\t\t\t}\n"
    lines = text.split("\n")
    toe = lines.index("\t\t\t\t\tJOINT LeftToeBase")
    lines.insert(toe + 4, extra.rstrip("\n"))
    body = "\n".join(lines).split("Frame Time:")
    rows = body[1].split("\n")
    n_before = sum(len(line.split()) - 2 for line in lines[:toe + 4] if "CHANNELS" in line)  # values before the new joint
    rows = [rows[0]] + [" ".join(r.split()[:n_before] + ["0", "0", "0"] + r.split()[n_before:]) if r.strip() else r
                        for r in rows[1:]]
    path = _write(tmp_path, "extra.bvh", body[0] + "Frame Time:" + "\n".join(rows))
    clip = read_clip(path)
    assert clip.ignored_joints == ("LeftToeBase_End",)
    assert np.abs(clip.features - motion_to_features(motion)).max() < 1e-6


# ------------------------------------------------------------------------------- frame rates
def test_slerp_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    q0, q1 = (Rotation.random(500, random_state=s) for s in (1, 2))
    w = rng.random(500)
    ours = quat_slerp(q0.as_quat()[:, [3, 0, 1, 2]], q1.as_quat()[:, [3, 0, 1, 2]], w)
    theirs = np.stack([Slerp([0, 1], Rotation.concatenate([q0[i], q1[i]]))(w[i]).as_quat() for i in range(500)])
    assert _same_rotations(ours, theirs[:, [3, 0, 1, 2]]) < 1e-12
    same = quat_slerp(q0.as_quat()[:, [3, 0, 1, 2]], q0.as_quat()[:, [3, 0, 1, 2]], w)  # the degenerate case
    assert _same_rotations(same, q0.as_quat()[:, [3, 0, 1, 2]]) < 1e-12


@pytest.mark.parametrize("fps", [24.0, 25.0, 29.97, 50.0, 59.94, 100.0])
def test_other_rates_are_resampled_by_slerp_as_scipy_does(motions, fps: float) -> None:
    source = foreign.slerp_resample(motions["childlike_13_000"], fps)
    ours, stride = resample(source)
    theirs = foreign.slerp_resample(source, 30.0)
    assert stride is None and ours.n_frames == theirs.n_frames and ours.frame_time == pytest.approx(1 / 30)
    assert _same_rotations(ours.rotations, theirs.rotations) < 1e-9
    assert np.abs(ours.root_positions - theirs.root_positions).max() < 1e-9


def test_whole_multiples_keep_every_nth_frame(motions) -> None:
    motion = motions["angry_16_000"]
    for fps, step in [(120.0, 4), (60.0, 2), (30.0, 1), (240.0, 8)]:
        source = Motion(motion.joint_names, motion.parents, motion.offsets, motion.rotations, motion.root_positions,
                        1.0 / fps)
        out, stride = resample(source)
        assert stride == step and np.array_equal(out.rotations, motion.rotations[::step])


def test_a_clip_at_60_fps_and_back_gives_the_120_fps_features(motions, tmp_path: Path) -> None:
    """120 -> 60 -> 30 fps (scipy, then the reader) equals 120 -> 30; and 120 -> 50 -> 30 stays close."""
    motion = motions["strutting_01_000"]
    expected = motion_to_features(motion)
    at_120 = Motion(motion.joint_names, motion.parents, motion.offsets, motion.rotations, motion.root_positions, 1 / 120)
    sixty = read_clip(_write(tmp_path, "60.bvh", foreign.bvh_text(foreign.slerp_resample(at_120, 60.0), decimals=9)))
    assert sixty.stride == 2 and len(sixty.features) == len(expected)
    assert _same_rotations(_rotations(sixty.features), _rotations(expected)) < 1e-6
    assert np.abs(sixty.features[:, 124:] - expected[:, 124:]).max() < 1e-6
    fifty = read_clip(foreign.slerp_resample(motion, 50.0))
    assert fifty.stride is None
    n = min(len(fifty.features), len(expected))
    angle = 2 * np.degrees(np.arccos(np.clip(np.abs(np.sum(_rotations(fifty.features[:n]) * _rotations(expected[:n]),
                                                                 -1)), 0, 1)))
    assert np.median(angle) < 0.5 and angle.max() < 20  # interpolated between 50-fps samples
    assert np.abs(fifty.features[:n, POSITION_CHANNELS] - expected[:n, POSITION_CHANNELS]).max() < 0.5


def test_a_rate_too_low_to_convert_is_one_line_naming_it(motions, tmp_path: Path) -> None:
    path = _write(tmp_path, "slow.bvh", foreign.bvh_text(foreign.slerp_resample(motions["neutral_13_000"], 15.0)))
    with pytest.raises(BVHError) as error:
        read_clip(path)
    message = str(error.value)
    assert "\n" not in message and str(path) in message and "15 fps" in message and f"at least {MIN_FPS:g}" in message


# ------------------------------------------------------------------------------- bones
def test_a_uniformly_bigger_body_gives_the_same_features(motions) -> None:
    for stem in ("depressed_01_000", "old_22_000"):
        motion = motions[stem]
        clip = read_clip(motion.scaled(1.1), where=stem)
        assert clip.scale == pytest.approx(1 / 1.1, rel=1e-12)
        assert np.abs(clip.features - motion_to_features(motion)).max() < 1e-9


def test_limbs_scaled_by_1_1_give_the_original_features_up_to_the_root_scaling(motions) -> None:
    """Rotations are kept exactly; the root path is the source's times the leg-length ratio."""
    motion = motions["proud_01_000"]
    factors = {"thigh": 1.1, "shin": 1.1, "upper_arm": 1.1, "forearm": 1.1}
    bodied, root_factor = foreign.other_bones(motion, factors)
    clip = read_clip(bodied)
    assert leg_length(bodied.offsets) == pytest.approx(1.1 * leg_length(skeleton.OFFSETS))
    assert clip.scale == pytest.approx(1 / 1.1, rel=1e-12)
    expected = motion_to_features(motion)
    assert _same_rotations(_rotations(clip.features)[:, 1:], _rotations(expected)[:, 1:]) < 1e-12
    root = motion.root_positions[::4] * root_factor / 1.1
    assert np.abs(clip.features[:, POSITION_CHANNELS] - root).max() < 1e-9
    assert 1.05 < root_factor < 1.1  # the hips ride higher on 1.1x legs (the pelvis is not scaled)
    agree = np.mean(clip.features[:, CONTACT_CHANNELS] == expected[:, CONTACT_CHANNELS])
    assert agree > 0.95


def test_the_builder_s_variants_read_back(motions, tmp_path: Path) -> None:
    """Every variant of a held-out clip reads back onto the training skeleton with the right report."""
    motion = motions["sexy_01_002"]
    variants = foreign.foreign_variants(motion, np.random.default_rng(1))
    assert set(variants) == set(foreign.VARIANTS)
    expected = motion_to_features(motion)
    for variant, (text, changes) in variants.items():
        clip = read_clip(_write(tmp_path, f"{variant}.bvh", text))
        assert clip.rest_frames == (variant == "cmu")
        assert clip.stride == {"60fps": 2, "30fps": 1}.get(variant, 4) and abs(len(clip.features) - len(expected)) <= 1
        n = min(len(clip.features), len(expected))
        # the resampled variants sample the Xia clip at k/60 s, a little off its .008333-s frames
        tolerance = 1e-3 if variant.endswith("fps") else 1e-6
        assert _same_rotations(_rotations(clip.features[:n])[:, 1:], _rotations(expected[:n])[:, 1:]) < tolerance, variant
        if "limbs" in changes:
            assert clip.scale != 1.0 and all(0.84 < f < 1.16 and abs(f - 1) >= 0.1 for f in changes["limbs"].values())
        else:
            assert clip.scale == pytest.approx(1.0)


def test_repeated_clips_continue_their_path_for_20_seconds(motions) -> None:
    motion = motions["childlike_16_000"]
    long = foreign.repeated(motion)
    assert long.n_frames == 2400
    clip = read_clip(long)
    assert clip.n_frames == 600
    steps = np.linalg.norm(np.diff(clip.features[:, [124, 126]], axis=0), axis=1)
    assert steps.max() < 3 * np.linalg.norm(np.diff(motion_to_features(motion)[:, [124, 126]], axis=0), axis=1).max()


# ------------------------------------------------------------------------------- real CMU files
@pytest.mark.parametrize("name", ["16_15_first16.bvh", "43_01_first16.bvh"])
def test_real_cmu_files_agree_with_bvhio(name: str) -> None:
    """The conversion's T-pose is dropped, every 4th frame kept, the local rotations as bvhio reads
    them, the root path scaled by the leg ratio."""
    path = REAL / name
    clip = read_clip(path)
    assert clip.rest_frames == 1 and clip.stride == 4 and clip.n_frames == 4 and clip.source_frames == 16
    bvh = bvhio.readAsBvh(str(path))  # the joints' channels as bvhio turns them into local rotations
    joints = [joint for joint, _, _ in bvh.Root.layout()]
    assert [joint.Name for joint in joints] == list(skeleton.JOINT_NAMES)
    theirs = np.array([[[k.Rotation.w, k.Rotation.x, k.Rotation.y, k.Rotation.z]
                        for k in (joint.Keyframes[frame] for joint in joints)] for frame in range(1, 16, 4)])
    assert _same_rotations(_rotations(clip.features)[:, 1:], theirs[:, 1:]) < 1e-6  # bvhio works in float32
    offsets = np.array([list(joint.Offset) for joint in joints])
    source_legs = np.mean([sum(np.linalg.norm(offsets[skeleton.JOINT_NAMES.index(n)]) for n in leg)
                           for leg in (("LeftLeg", "LeftFoot"), ("RightLeg", "RightFoot"))])
    assert clip.scale == pytest.approx(leg_length(skeleton.OFFSETS) / source_legs, rel=1e-5)
    root = np.array([list(joints[0].Keyframes[frame].Position) for frame in range(1, 16, 4)])
    assert np.abs(clip.features[:, POSITION_CHANNELS] - root * clip.scale).max() < 1e-4


def test_real_cmu_t_pose_frames_are_the_ones_the_builder_adds() -> None:
    motion = read_bvh(REAL / "16_15_first16.bvh")
    added = foreign.with_tpose(motion).rotations[0]
    assert _same_rotations(added, motion.rotations[0]) < 1e-12


# ------------------------------------------------------------------------------- bad input
def test_another_topology_names_the_joints_it_lacks(motions, tmp_path: Path) -> None:
    motion = motions["angry_13_000"]
    keep = [j for j, n in enumerate(skeleton.JOINT_NAMES) if n not in ("LThumb", "RThumb")]
    parents = [keep.index(skeleton.PARENTS[j]) if skeleton.PARENTS[j] >= 0 else -1 for j in keep]
    thumbless = Motion([skeleton.JOINT_NAMES[j] for j in keep], parents, motion.offsets[keep],
                       motion.rotations[:, keep], motion.root_positions, motion.frame_time)
    path = tmp_path / "thumbless.bvh"
    write_bvh(path, thumbless)
    with pytest.raises(BVHError) as error:
        read_clip(path)
    message = str(error.value)
    assert "\n" not in message and str(path) in message and "lacks the joints LThumb, RThumb" in message
    with pytest.raises(DataError, match="the clip: .*lacks the joints LThumb, RThumb"):
        read_clip(thumbless)


def test_a_joint_under_another_parent_is_another_topology(motions) -> None:
    motion = motions["angry_13_000"]
    parents = skeleton.PARENTS.copy()
    parents[skeleton.JOINT_NAMES.index("LeftHand")] = skeleton.JOINT_NAMES.index("Spine1")
    moved = Motion(list(skeleton.JOINT_NAMES), parents, motion.offsets, motion.rotations, motion.root_positions)
    with pytest.raises(DataError, match="joint 'LeftHand' hangs from 'Spine1', expected from LeftForeArm"):
        read_clip(moved, where="moved.bvh")
    names = list(skeleton.JOINT_NAMES)
    names[22] = "RFingers"  # two joints for RightHandIndex1
    with pytest.raises(DataError, match="are both the training joint RightHandIndex1"):
        match_joints(Motion(names, skeleton.PARENTS, motion.offsets, motion.rotations, motion.root_positions))


def test_a_small_other_skeleton_is_refused_in_one_line(tmp_path: Path) -> None:
    path = _write(tmp_path, "robot.bvh", "HIERARCHY\nROOT Pelvis\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition "
                  "Zposition Zrotation Yrotation Xrotation\n JOINT Spine\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation "
                  "Yrotation Xrotation\n  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\nMOTION\nFrames: 2\n"
                  "Frame Time: 0.0333333\n0 0 0 0 0 0 0 0 0\n0 0 0 0 0 0 0 0 0\n")
    with pytest.raises(BVHError) as error:
        read_clip(path)
    assert "\n" not in str(error.value) and "lacks the joints Hips (or hip), LHipJoint" in str(error.value)


def test_a_short_clip_names_its_length_and_the_minimum(motions, tmp_path: Path) -> None:
    path = tmp_path / "short.bvh"
    write_bvh(path, motions["neutral_18_000"])  # 79 frames at 120 fps -> 20 at 30 fps
    with pytest.raises(BVHError) as error:
        read_clip(path, min_frames=32)
    message = str(error.value)
    assert "\n" not in message and str(path) in message and "20 frames at 30 fps" in message
    assert "expected at least 32" in message
    assert read_clip(path, min_frames=20).n_frames == 20


def test_non_finite_values_name_the_frame(motions, tmp_path: Path) -> None:
    motion = motions["old_16_000"]
    lines = foreign.bvh_text(motion).split("\n")
    first = lines.index("MOTION") + 3
    lines[first + 6] = lines[first + 6].replace(lines[first + 6].split()[5], "nan", 1)
    path = _write(tmp_path, "nan.bvh", "\n".join(lines))
    with pytest.raises(BVHError, match=r"nan\.bvh:\d+: frame 7 has a non-finite value"):
        read_clip(path)
    rotations = motion.rotations.copy()
    rotations[11, 3, 2] = np.nan
    broken = Motion(motion.joint_names, motion.parents, motion.offsets, rotations, motion.root_positions,
                    motion.frame_time)
    with pytest.raises(DataError, match="walk.bvh: frame 12 has a non-finite value"):
        read_clip(broken, where="walk.bvh")


def test_missing_file_and_wrong_argument() -> None:
    with pytest.raises(DataError, match="no such file"):
        read_clip("/nonexistent/clip.bvh")
    with pytest.raises(DataError, match="takes a BVH path or a Motion"):
        read_clip(np.zeros((10, 132)))


def test_describe_is_one_line_saying_what_was_done(tmp_path: Path, motions) -> None:
    text, _ = foreign.foreign_variants(motions["neutral_01_002"], np.random.default_rng(0))["cmu"]
    line = read_clip(_write(tmp_path, "walk.bvh", text)).describe()
    assert "\n" not in line and line.startswith(str(tmp_path / "walk.bvh"))
    for words in ("LFingers as LeftHandIndex1", "rest-pose first frame dropped", "1 frame in 4 kept", "root path x"):
        assert words in line


def test_the_builder_writes_a_labelled_set_the_reader_takes(bvh_dir: Path, tmp_path: Path) -> None:
    """Three takes of a walk: the last is held out and gives the five variants and a 20-s clip."""
    from smlib.xia import read_labels

    src = tmp_path / "xia"
    src.mkdir()
    for take in range(3):
        (src / f"neutral_01_00{take}.bvh").write_bytes((bvh_dir / f"neutral_01_00{take}.bvh").read_bytes())
    manifest = foreign.build(src, tmp_path / "foreign", seed=0, say=lambda *a: None)
    labels = read_labels(tmp_path / "foreign")
    assert sorted(labels) == sorted([f"neutral_01_002__{v}.bvh" for v in foreign.VARIANTS] + ["long_walk.bvh"])
    assert set(labels.values()) == {("neutral", "walk")}
    assert {m["variant"] for m in manifest} == {*foreign.VARIANTS, "long"}
    for name in labels:
        clip = read_clip(tmp_path / "foreign" / name, min_frames=32)
        assert clip.n_frames == (600 if name.startswith("long") else pytest.approx(79, abs=1)), name
