"""BVH reading and writing: the Xia files, odd hierarchies, round trips, bvhio, bad input."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from smlib import skeleton
from smlib.bvh import Motion, read_bvh, write_bvh
from smlib.errors import BVHError, DataError
from smlib.rotations import euler_to_quat, quat_mul, quat_normalize, quat_to_matrix

with warnings.catch_warnings():  # bvhio imports PyGLM the old way
    warnings.simplefilter("ignore", PendingDeprecationWarning)
    import bvhio

SMALL = """HIERARCHY
ROOT Pelvis
{
  OFFSET 0.5 0.0 0.0
  CHANNELS 6 Zposition Xposition Yposition Xrotation Yrotation Zrotation
  JOINT Spine Upper
  {
    OFFSET 0.0 1.0 0.0
    CHANNELS 3 Yrotation Xrotation Zrotation
    End Site
    {
      OFFSET 0.0 0.5 0.0
    }
  }
  JOINT Slider
  {
    OFFSET 1.0 0.0 0.0
    CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    JOINT Stiff
    {
      OFFSET 0.0 0.0 2.0
      CHANNELS 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.05
1 2 3  10 20 30  -40 50 60  0.1 0.2 0.3 70 80 90
4 5 6  11 21 31  -41 51 61  0.4 0.5 0.6 71 81 91
7 8 9  12 22 32  -42 52 62  0.7 0.8 0.9 72 82 92
"""


def _same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    sign = np.sign(np.sum(a * b, axis=-1, keepdims=True))
    return float(np.abs(a - sign * b).max())


def _write(tmp_path: Path, text: str | bytes, name: str = "clip.bvh") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


def bvhio_positions(path: Path) -> tuple[np.ndarray, list[str]]:
    """World joint positions ``[F, J, 3]`` and joint names as the independent bvhio package sees them."""
    root = bvhio.readAsHierarchy(str(path))
    joints = [joint for joint, _, _ in root.layout()]
    first, last = root.getKeyframeRange()
    frames = []
    for frame in range(first, last + 1):
        root.loadPose(frame)
        frames.append([list(joint.PositionWorld) for joint in joints])
    return np.asarray(frames, dtype=np.float64), [joint.Name for joint in joints]


# ------------------------------------------------------------------------------- reading
def test_reads_a_xia_file(bvh_dir: Path) -> None:
    motion = read_bvh(bvh_dir / "angry_13_000.bvh")
    assert motion.n_frames == 140 and motion.n_joints == 31
    assert motion.frame_time == pytest.approx(0.008333)
    assert motion.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert set(motion.channels[1:]) == {("Zrotation", "Yrotation", "Xrotation")}
    assert np.allclose(motion.root_positions[0], [-19.591942, 16.333090, -0.452209], atol=0)
    assert _same_rotation(motion.rotations[0, 0], euler_to_quat([10.244971, 80.890898, 51.795407], "zyx")) == 0.0
    assert np.allclose(np.linalg.norm(motion.rotations, axis=-1), 1.0)
    assert motion.translations == {}


def test_every_xia_file_has_the_cmu_skeleton(bvh_dir: Path) -> None:
    paths = sorted(bvh_dir.glob("*.bvh"))
    assert len(paths) == 56
    for path in paths:
        motion = read_bvh(path)
        assert tuple(motion.joint_names) == skeleton.JOINT_NAMES, path.name
        assert np.array_equal(motion.parents, skeleton.PARENTS), path.name
        assert np.array_equal(motion.offsets, skeleton.OFFSETS), path.name
        assert sorted(motion.end_sites) == list(skeleton.END_SITES), path.name
        assert all(np.array_equal(o, np.zeros(3)) for o in motion.end_sites.values())
        assert motion.frame_time == pytest.approx(1 / 120, abs=1e-6)


def test_any_hierarchy_channel_orders_and_translations(tmp_path: Path) -> None:
    motion = read_bvh(_write(tmp_path, SMALL.replace("\n", "\r\n")))  # Windows line ends too
    assert motion.joint_names == ["Pelvis", "Spine Upper", "Slider", "Stiff"]
    assert motion.parents.tolist() == [-1, 0, 0, 2]
    assert np.allclose(motion.offsets, [[0.5, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 2]])
    assert list(motion.end_sites) == [1] and np.allclose(motion.end_sites[1], [0, 0.5, 0])
    assert motion.frame_time == 0.05 and motion.n_frames == 3
    # Root position channels come in Z X Y order here.
    assert np.allclose(motion.root_positions, [[2, 3, 1], [5, 6, 4], [8, 9, 7]])
    # Each joint composes its rotation channels in its own order.
    assert _same_rotation(motion.rotations[:, 0], euler_to_quat([[10, 20, 30], [11, 21, 31], [12, 22, 32]], "xyz")) < 1e-15
    assert _same_rotation(motion.rotations[:, 1], euler_to_quat([[-40, 50, 60], [-41, 51, 61], [-42, 52, 62]], "yxz")) < 1e-15
    assert _same_rotation(motion.rotations[:, 2], euler_to_quat([[70, 80, 90], [71, 81, 91], [72, 82, 92]], "zxy")) < 1e-15
    assert np.array_equal(motion.rotations[:, 3], np.tile([1.0, 0, 0, 0], (3, 1)))
    # A 6-channel joint's position channels replace its offset, frame by frame.
    assert list(motion.translations) == [2]
    assert np.allclose(motion.translations[2], [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [0.7, 0.8, 0.9]])
    world = motion.world_positions()
    expected_slider = motion.root_positions + np.einsum(
        "fij,fj->fi", quat_to_matrix(motion.rotations[:, 0]), motion.translations[2]
    )
    assert np.allclose(world[:, 2], expected_slider)


def test_zero_frames_and_blank_lines(tmp_path: Path) -> None:
    empty = re.sub(r"Frames: 3.*", "Frames: 0\nFrame Time: 0.05\n", SMALL, flags=re.DOTALL)
    motion = read_bvh(_write(tmp_path, empty))
    assert motion.n_frames == 0 and motion.rotations.shape == (0, 4, 4)
    spaced = SMALL.replace("Frame Time: 0.05\n", "Frame Time: 0.05\n\n").replace("MOTION\n", "MOTION\n\n")
    assert np.array_equal(read_bvh(_write(tmp_path, spaced)).root_positions, read_bvh(_write(tmp_path, SMALL)).root_positions)


# ---------------------------------------------------------------------------- round trips
def test_round_trip_of_a_xia_file(bvh_dir: Path, tmp_path: Path) -> None:
    original = read_bvh(bvh_dir / "neutral_01_000.bvh")
    write_bvh(tmp_path / "copy.bvh", original)
    copy = read_bvh(tmp_path / "copy.bvh")
    assert copy.joint_names == original.joint_names and np.array_equal(copy.parents, original.parents)
    assert np.abs(copy.offsets - original.offsets).max() < 1e-6
    assert sorted(copy.end_sites) == sorted(original.end_sites)
    assert copy.frame_time == pytest.approx(original.frame_time, abs=1e-9)
    assert _same_rotation(copy.rotations, original.rotations) < 1e-6
    assert np.abs(copy.world_positions() - original.world_positions()).max() < 1e-6


@pytest.mark.parametrize("order", ["zyx", "xyz", "yxz"])
def test_round_trip_of_random_rotations(tmp_path: Path, order: str) -> None:
    rng = np.random.default_rng(3)
    motion = skeleton.cmu_motion(quat_normalize(rng.normal(size=(60, 31, 4))), rng.uniform(-30, 30, (60, 3)))
    write_bvh(tmp_path / "random.bvh", motion, order=order)
    copy = read_bvh(tmp_path / "random.bvh")
    assert copy.channels[3] == tuple(f"{a.upper()}rotation" for a in order)
    assert _same_rotation(copy.rotations, motion.rotations) < 1e-6
    assert np.abs(copy.world_positions() - motion.world_positions()).max() < 1e-6
    assert copy.frame_time == pytest.approx(1 / 30, abs=1e-8)
    write_bvh(tmp_path / "fine.bvh", motion, order=order, decimals=10)
    fine = read_bvh(tmp_path / "fine.bvh")
    assert np.abs(fine.world_positions() - motion.world_positions()).max() < 1e-8


def test_round_trip_keeps_translations_and_end_sites(tmp_path: Path) -> None:
    motion = read_bvh(_write(tmp_path, SMALL))
    write_bvh(tmp_path / "small_copy.bvh", motion)
    copy = read_bvh(tmp_path / "small_copy.bvh")
    assert copy.joint_names == motion.joint_names
    assert copy.channels[2][:3] == ("Xposition", "Yposition", "Zposition") and copy.channels[3] == ("Zrotation", "Yrotation", "Xrotation")
    assert np.allclose(copy.translations[2], motion.translations[2]) and np.allclose(copy.end_sites[1], [0, 0.5, 0])
    assert np.abs(copy.world_positions() - motion.world_positions()).max() < 1e-6


def test_scale_multiplies_lengths_and_leaves_angles_alone(tmp_path: Path) -> None:
    motion = read_bvh(_write(tmp_path, SMALL))  # root, End Site and a joint with translations
    write_bvh(tmp_path / "native.bvh", motion)
    write_bvh(tmp_path / "scaled.bvh", motion, scale=0.25)
    native, scaled = read_bvh(tmp_path / "native.bvh"), read_bvh(tmp_path / "scaled.bvh")
    assert np.allclose(scaled.offsets, 0.25 * native.offsets, atol=1e-6) and np.allclose(scaled.end_sites[1], [0, 0.125, 0])
    assert np.allclose(scaled.root_positions, 0.25 * native.root_positions, atol=1e-6)
    assert np.allclose(scaled.translations[2], 0.25 * native.translations[2], atol=1e-6)
    assert np.array_equal(scaled.rotations, native.rotations)
    assert np.abs(scaled.world_positions() - 0.25 * native.world_positions()).max() < 1e-5
    assert motion.scaled(2.0).scaled(0.5).offsets.tolist() == motion.offsets.tolist()
    with pytest.raises(DataError, match=r"factor -1\.0: expected a positive"):
        motion.scaled(-1.0)


def test_write_rejects_joints_out_of_depth_first_order(tmp_path: Path) -> None:
    rotations = np.tile([1.0, 0, 0, 0], (1, 4, 1))
    motion = Motion(["a", "b", "c", "d"], [-1, 0, 0, 1], np.zeros((4, 3)), rotations, np.zeros((1, 3)))
    with pytest.raises(DataError, match="depth-first"):
        write_bvh(tmp_path / "x.bvh", motion)


def test_motion_checks_shapes() -> None:
    with pytest.raises(DataError, match=r"Motion.rotations has shape \(2, 3, 3\), expected \(2, 3, 4\)"):
        Motion(["a", "b", "c"], [-1, 0, 1], np.zeros((3, 3)), np.zeros((2, 3, 3)), np.zeros((2, 3)))
    with pytest.raises(DataError, match="frame_time"):
        Motion(["a"], [-1], np.zeros((1, 3)), np.tile([1.0, 0, 0, 0], (2, 1, 1)), np.zeros((2, 3)), frame_time=0)


# ----------------------------------------------------------------- independent check: bvhio
def test_bvhio_agrees_with_our_forward_kinematics_on_a_xia_file(bvh_dir: Path) -> None:
    motion = read_bvh(bvh_dir / "childlike_22_000.bvh").downsample(2)
    theirs, names = bvhio_positions(bvh_dir / "childlike_22_000.bvh")
    assert names == motion.joint_names
    assert np.abs(theirs[::2] - motion.world_positions()).max() < 1e-3  # bvhio works in float32


def test_bvhio_reads_our_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    # Random local turns up to ~70 degrees about random axes, root walking around.
    rotations = quat_normalize(np.concatenate([np.ones((40, 31, 1)), rng.normal(scale=0.35, size=(40, 31, 3))], -1))
    rotations[:, 0] = quat_mul(euler_to_quat(np.stack([np.zeros(40), np.linspace(-170, 170, 40), np.zeros(40)], -1), "zyx"), rotations[:, 0])
    motion = skeleton.cmu_motion(rotations, np.cumsum(rng.normal(size=(40, 3)), axis=0) + [0, 16, 0])
    write_bvh(tmp_path / "ours.bvh", motion)
    theirs, names = bvhio_positions(tmp_path / "ours.bvh")
    assert names == list(skeleton.JOINT_NAMES)
    assert theirs.shape == (40, 31, 3)
    assert np.abs(theirs - motion.world_positions()).max() < 1e-3


# ---------------------------------------------------------------------------- bad input
def _replace_line(text: str, number: int, new: str | None) -> str:
    lines = text.split("\n")
    if new is None:
        del lines[number - 1]
    else:
        lines[number - 1] = new
    return "\n".join(lines)


BAD_INPUTS = [
    # (description, mutated text, expected message, expected line)
    ("no hierarchy", "hello\nworld\n", "missing HIERARCHY", 1),
    ("no motion", SMALL.split("MOTION")[0], "missing MOTION section", None),
    ("hierarchy keyword", SMALL.replace("HIERARCHY", "HIERARCHIES"), "expected 'HIERARCHY'", 1),
    ("unknown channel", SMALL.replace("CHANNELS 3 Yrotation", "CHANNELS 3 Wrotation"), "unknown channel name 'Wrotation'", 9),
    ("channel count", SMALL.replace("CHANNELS 3 Yrotation", "CHANNELS three Yrotation"), "CHANNELS count is 'three'", 9),
    ("offset value", SMALL.replace("OFFSET 0.0 1.0 0.0", "OFFSET 0.0 one 0.0"), "OFFSET value is 'one'", 8),
    ("missing offset", _replace_line(SMALL, 8, ""), "'Spine Upper' has no OFFSET", 14),
    ("unclosed joint", _replace_line(SMALL, 25, ""), "not closed", None),
    ("extra brace", _replace_line(SMALL, 25, "}\n}"), "unmatched '}'", 26),
    ("stray word", _replace_line(SMALL, 4, "  OFFSETS 0 0 0"), "unexpected 'OFFSETS'", 4),
    ("frames word", SMALL.replace("Frames: 3", "Frames: three"), "Frames: 'three', expected a non-negative integer", 27),
    ("negative frames", SMALL.replace("Frames: 3", "Frames: -3"), "expected a non-negative integer", 27),
    ("missing frames", SMALL.replace("Frames: 3", "Framez 3"), "expected 'Frames: ...'", 27),
    ("frame time", SMALL.replace("Frame Time: 0.05", "Frame Time: 0"), "Frame Time: '0', expected a positive", 28),
    ("frame time word", SMALL.replace("Frame Time: 0.05", "Frame Time: fast"), "Frame Time: 'fast'", 28),
    ("truncated", SMALL[: SMALL.rindex("7 8 9")], "truncated: 'Frames: 3' but only 2 frame lines", None),
    ("value count", SMALL.replace("4 5 6  11", "4 5  11"), "frame 2 has 14 values, expected 15", 30),
    ("not a number", SMALL.replace("0.5 0.6 71", "0.5 abc 71"), "frame 2: value 'abc' is not a number", 30),
    ("not finite", SMALL.replace("0.5 0.6 71", "0.5 nan 71"), "frame 2 has a non-finite value", 30),
    ("too many frames", SMALL + "1 2 3 4 5 6 7 8 9 10 11 12 13 14 15\n", "'Frames: 3' but 4 frame lines follow", None),
]


@pytest.mark.parametrize("text, message, line", [case[1:] for case in BAD_INPUTS], ids=[case[0] for case in BAD_INPUTS])
def test_bad_input_names_file_line_and_value(tmp_path: Path, text: str, message: str, line: int | None) -> None:
    path = _write(tmp_path, text, "bad.bvh")
    with pytest.raises(BVHError, match=re.escape(message)) as caught:
        read_bvh(path)
    assert str(caught.value).startswith(str(path))
    if line is not None:
        assert caught.value.line == line, str(caught.value)


def test_binary_file_is_a_bvh_error(tmp_path: Path) -> None:
    with pytest.raises(BVHError, match="not a text file"):
        read_bvh(_write(tmp_path, b"HIERARCHY\n\xff\xfe\x00"))


# ------------------------------------------------------------------------------- fuzzing
JUNK = ["", "{", "}", "ROOT", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame Time:",
        "Zrotation", "Xposition", "6", "0", "-1", "1e999", "nan", "x", "1.2.3", "--", "\t", "7 8 9"]  # fmt: skip


@pytest.fixture(scope="module")
def short_xia_lines(bvh_dir: Path) -> list[str]:
    """A real Xia file cut to 4 frames, so that mutations mostly land in the hierarchy."""
    lines = (bvh_dir / "depressed_18_000.bvh").read_text().split("\n")
    start = lines.index("MOTION")
    return lines[: start + 1] + ["Frames: 4"] + lines[start + 2 : start + 7]


def _mutate(lines: list[str], kind: str, where: float, junk: str, token_where: float) -> list[str]:
    lines = list(lines)
    if not lines:
        return lines
    i = min(int(where * len(lines)), len(lines) - 1)
    tokens = lines[i].split()
    k = min(int(token_where * len(tokens)), len(tokens) - 1) if tokens else 0
    if kind == "delete line":
        del lines[i]
    elif kind == "duplicate line":
        lines.insert(i, lines[i])
    elif kind == "replace line":
        lines[i] = junk
    elif kind == "truncate":
        lines = lines[:i] + ([lines[i][: int(token_where * len(lines[i]))]] if lines[i] else [])
    elif tokens and kind == "delete token":
        lines[i] = " ".join(tokens[:k] + tokens[k + 1 :])
    elif tokens and kind == "duplicate token":
        lines[i] = " ".join(tokens[: k + 1] + tokens[k:])
    elif tokens and kind == "replace token":
        lines[i] = " ".join(tokens[:k] + [junk] + tokens[k + 1 :])
    return lines


MUTATION = st.tuples(
    st.sampled_from(["delete line", "duplicate line", "replace line", "truncate", "delete token", "duplicate token", "replace token"]),
    st.floats(0, 1, exclude_max=True),
    st.sampled_from(JUNK),
    st.floats(0, 1, exclude_max=True),
)


@settings(max_examples=150, deadline=2000, database=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutations=st.lists(MUTATION, min_size=1, max_size=3))
def test_fuzzed_files_parse_or_raise_bvh_error(short_xia_lines: list[str], tmp_path_factory, mutations) -> None:
    lines = short_xia_lines
    for mutation in mutations:
        lines = _mutate(lines, *mutation)
    path = tmp_path_factory.getbasetemp() / "fuzzed.bvh"
    path.write_text("\n".join(lines))
    try:
        motion = read_bvh(path)
    except BVHError as error:
        assert str(error).startswith(str(path))
        return
    assert np.isfinite(motion.rotations).all() and np.isfinite(motion.root_positions).all()
    assert np.allclose(np.linalg.norm(motion.rotations, axis=-1), 1.0)
