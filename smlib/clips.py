"""The one clip reader: any BVH on the CMU topology -> the training skeleton's 30-fps features.

``read_clip(path_or_motion)`` gives a :class:`Clip`: raw features ``[T, 132]`` at 30 fps, the
same representation ``features.motion_to_features`` gives a Xia clip (bit for bit on the Xia
files), plus what was done to get there, so that callers can say so. The steps, in order:

1. **Joints by topology and name.** Every joint of the training skeleton
   (``skeleton.JOINT_NAMES``) is found by its name, its case ignored, or by a known alias
   (:data:`JOINT_ALIASES`: the ``LFingers``/``RFingers`` of the common CMU conversions and the
   original CMU names such as ``lfemur``). Each must hang from the joint the training skeleton
   hangs it from; the order the file lists them in does not matter, nor do its Euler orders
   (``bvh.read_bvh`` reads each joint's own). Extra leaf joints are ignored.
2. **Finite values**, frame by frame.
3. **A rest-pose first frame** (the T-pose that the CMU conversions add as frame 0) is dropped
   when frame 0 is near the skeleton's zero pose on every body joint and frame 1 jumps away
   from it (:func:`rest_pose_frames`).
4. **30 fps.** A whole multiple of 30 fps keeps every n-th frame from the first (the Xia 120-fps
   files: ``[::4]``); another rate is resampled at 30-fps times from the first frame, rotations by
   quaternion slerp between the neighbouring frames and positions linearly (:func:`resample`).
   The rate is the file's ``Frame Time``.
5. **The training skeleton's bones.** Local rotations are kept and put on the training offsets;
   the root path is scaled by the ratio of the leg lengths (hip to ankle along the bones,
   :func:`leg_length`), so that a taller subject's hips and strides come out the training
   skeleton's size (:func:`retarget`). Position channels of non-root joints are not used.
6. ``features.motion_to_features`` on the result (no further downsampling).

Bad input raises ``BVHError`` (a file) or ``DataError`` (a ``Motion``), one line naming the
file and what was expected: the joints a skeleton lacks, a rate that cannot be converted
(below :data:`MIN_FPS`), a frame with a non-finite value, a clip shorter than ``min_frames``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import skeleton
from .bvh import Motion, read_bvh
from .errors import BVHError, DataError
from .features import motion_to_features

__all__ = [
    "FPS", "MIN_FPS", "JOINT_ALIASES", "REST_MAX_ANGLE", "REST_MIN_JUMP", "REST_JUMP_RATIO",
    "Clip", "JointMatch", "read_clip", "match_joints", "rest_pose_frames", "resample", "quat_slerp",
    "leg_length", "retarget",
]

#: The frame rate of the features.
FPS = 30.0
#: The lowest source rate accepted: below it, resampling to 30 fps would invent motion.
MIN_FPS = 24.0
#: A rate within this relative distance of a whole multiple of 30 fps is that multiple
#: (a ``Frame Time`` of .0083333 s is 120.0005 fps).
_STRIDE_TOLERANCE = 5e-4

#: Other names of the training skeleton's joints: the common CMU conversions' finger leaves and
#: the original CMU (ASF) names, as the MotionBuilder-friendly conversion maps them.
JOINT_ALIASES: dict[str, tuple[str, ...]] = {
    "Hips": ("hip",), "LHipJoint": (), "LeftUpLeg": ("lfemur",), "LeftLeg": ("ltibia",),
    "LeftFoot": ("lfoot",), "LeftToeBase": ("ltoes",), "RHipJoint": (), "RightUpLeg": ("rfemur",),
    "RightLeg": ("rtibia",), "RightFoot": ("rfoot",), "RightToeBase": ("rtoes",), "LowerBack": (),
    "Spine": ("upperback",), "Spine1": ("thorax",), "Neck": ("lowerneck",), "Neck1": ("upperneck",),
    "Head": (), "LeftShoulder": ("lclavicle",), "LeftArm": ("lhumerus",), "LeftForeArm": ("lradius",),
    "LeftHand": ("lwrist",), "LeftFingerBase": ("lhand",), "LeftHandIndex1": ("LFingers",),
    "LThumb": (), "RightShoulder": ("rclavicle",), "RightArm": ("rhumerus",),
    "RightForeArm": ("rradius",), "RightHand": ("rwrist",), "RightFingerBase": ("rhand",),
    "RightHandIndex1": ("RFingers",), "RThumb": (),
}  # fmt: skip

#: Frame 0 is a rest pose only if no body joint is further than this (degrees) from the zero pose
#: (the CMU conversions' T-pose turns the thighs by 21 degrees; a Xia first frame has some body
#: joint at 63 degrees or more).
REST_MAX_ANGLE = 30.0
#: ...and frame 1 jumps away from it: the mean body-joint rotation from frame 0 to frame 1 is at
#: least this many degrees...
REST_MIN_JUMP = 5.0
#: ...and this many times the median of the same step over the next half second.
REST_JUMP_RATIO = 3.0
#: The body joints those tests look at: all but the root and the hands' finger and thumb joints
#: (CMU did not capture those, and its files carry glitches there).
_HAND_JOINTS = ("LeftFingerBase", "LeftHandIndex1", "LThumb", "RightFingerBase", "RightHandIndex1", "RThumb")
_BODY_JOINTS = np.array([j for j, name in enumerate(skeleton.JOINT_NAMES) if j > 0 and name not in _HAND_JOINTS])
#: The joints whose offsets give a leg's length: knee (thigh bone) and ankle (shin bone).
_LEG_BONES = (("LeftLeg", "LeftFoot"), ("RightLeg", "RightFoot"))


# ------------------------------------------------------------------------------- the result
@dataclass(frozen=True)
class Clip:
    """A clip read onto the training skeleton, and what it took.

    Attributes:
        features: ``[T, 132]`` raw features at 30 fps (``smlib.layout``).
        source: the file name, or the caller's name for a ``Motion``.
        source_fps: the source's frame rate (``1 / Frame Time``).
        source_frames: frames in the source.
        rest_frames: leading rest-pose frames dropped (0 or 1).
        stride: every ``stride``-th frame was kept; None when the rate was resampled by slerp.
        scale: factor applied to the root path (training leg length / the source's).
        renamed: ``(source name, training name)`` for joints found under another name.
        ignored_joints: source joints the training skeleton does not have (leaves only).
        reordered: whether the file lists the joints in another order than the training skeleton.
        ignored_channels: training joints whose position channels were not used (the training
            offsets replace them).
    """

    features: np.ndarray
    source: str
    source_fps: float
    source_frames: int
    rest_frames: int = 0
    stride: int | None = 1
    scale: float = 1.0
    renamed: tuple[tuple[str, str], ...] = ()
    ignored_joints: tuple[str, ...] = ()
    reordered: bool = False
    ignored_channels: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return len(self.features)

    def describe(self) -> str:
        """One line for a user: what was read and what was done to it."""
        done = []
        if self.renamed:
            done.append("joints found under other names (" + ", ".join(f"{a} as {b}" for a, b in self.renamed) + ")")
        if self.ignored_joints:
            done.append(f"extra joints ignored ({', '.join(self.ignored_joints)})")
        if self.ignored_channels:
            done.append(f"position channels of {', '.join(self.ignored_channels)} not used")
        if self.rest_frames:
            done.append("rest-pose first frame dropped")
        if self.stride is None:
            done.append("resampled to 30 fps")
        elif self.stride > 1:
            done.append(f"1 frame in {self.stride} kept")
        if self.scale != 1.0:
            done.append(f"retargeted onto the training skeleton (root path x{self.scale:.3f})")
        what = "; ".join(done) if done else "read as it is"
        return (f"{self.source}: {self.source_frames} frames at {self.source_fps:.4g} fps -> "
                f"{self.n_frames} at 30 fps; {what}")


@dataclass(frozen=True)
class JointMatch:
    """Where each training joint is in a source skeleton.

    Attributes:
        source: ``[31]`` the source joint index of each training joint.
        renamed: ``(source name, training name)`` for joints not named exactly as in training.
        ignored: names of source joints with no training counterpart (leaves only).
    """

    source: np.ndarray
    renamed: tuple[tuple[str, str], ...] = ()
    ignored: tuple[str, ...] = ()

    @property
    def reordered(self) -> bool:
        return not np.array_equal(self.source, np.arange(len(self.source)))


# ------------------------------------------------------------------------------- errors
def _error(path: str | Path | None, where: str, message: str) -> Exception:
    """BVHError naming the file for a path, else DataError naming the clip."""
    return BVHError(path, message) if path is not None else DataError(f"{where}: {message}")


# ------------------------------------------------------------------------------- joints
def _key(name: str) -> str:
    """A joint name without case, spaces or a ``namespace:`` prefix."""
    return re.sub(r"\s+", "", name.rsplit(":", 1)[-1]).lower()


_TRAINING_KEYS: dict[str, int] = {}
for _j, _name in enumerate(skeleton.JOINT_NAMES):
    for _alias in (_name, *JOINT_ALIASES[_name]):
        assert _key(_alias) not in _TRAINING_KEYS, _alias
        _TRAINING_KEYS[_key(_alias)] = _j


def match_joints(motion: Motion, where: str = "the clip", path: str | Path | None = None) -> JointMatch:
    """Find the training skeleton's 31 joints in ``motion`` by name and alias, checking the topology.

    Raises (one line): the joints the skeleton lacks; a joint found twice; a joint that hangs
    from another parent than in the training skeleton; an extra joint between two of them.
    """
    names, parents = list(motion.joint_names), motion.parents
    found: dict[int, int] = {}  # training joint -> source joint
    for s, name in enumerate(names):
        j = _TRAINING_KEYS.get(_key(name))
        if j is None:
            continue
        if j in found:
            raise _error(path, where, f"joints {names[found[j]]!r} and {name!r} are both the training joint "
                                      f"{skeleton.JOINT_NAMES[j]}; expected one of them")
        found[j] = s
    missing = [skeleton.JOINT_NAMES[j] for j in range(len(skeleton.JOINT_NAMES)) if j not in found]
    if missing:
        listed = ", ".join(f"{n} (or {'/'.join(JOINT_ALIASES[n])})" if JOINT_ALIASES[n] else n for n in missing)
        raise _error(path, where, f"not the CMU topology of the training skeleton: it lacks the joints {listed}")
    source = np.array([found[j] for j in range(len(skeleton.JOINT_NAMES))])
    training_of = {s: j for j, s in found.items()}
    for j, s in enumerate(source):
        expected = skeleton.PARENTS[j]
        parent = int(parents[s])
        if expected < 0:
            if parent >= 0:
                raise _error(path, where, f"joint {names[s]!r} hangs from {names[parent]!r}; the training skeleton's "
                                          f"root is {skeleton.JOINT_NAMES[0]}")
            continue
        if parent not in training_of:
            above = repr(names[parent]) if parent >= 0 else "nothing (a second root)"
            raise _error(path, where, f"joint {names[s]!r} hangs from {above}, expected from "
                                      f"{skeleton.JOINT_NAMES[expected]} (another topology)")
        if training_of[parent] != expected:
            raise _error(path, where, f"joint {names[s]!r} hangs from {names[parent]!r}, expected from "
                                      f"{skeleton.JOINT_NAMES[expected]} (another topology)")
    extra = [s for s in range(len(names)) if s not in training_of]
    for s in extra:  # only extra leaves (or subtrees of extra joints) can be ignored
        if any(int(parents[t]) == s for t in training_of):
            raise _error(path, where, f"joint {names[s]!r} sits inside the training skeleton's hierarchy, which has "
                                      "no such joint (another topology)")
    renamed = tuple((names[s], skeleton.JOINT_NAMES[j]) for j, s in enumerate(source) if names[s] != skeleton.JOINT_NAMES[j])
    return JointMatch(source, renamed, tuple(names[s] for s in extra))


# ------------------------------------------------------------------------------- rotations
def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (degrees) between unit quaternions ``a`` and ``b`` ``[..., 4]`` (q and -q alike)."""
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation from unit quaternions ``q0`` to ``q1`` ``[..., 4]`` by
    ``weight`` ``[...]`` in [0, 1], along the shorter arc (q1 or -q1, whichever is nearer q0)."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    w = np.asarray(weight, dtype=np.float64)[..., None]
    omega = np.arccos(dot)
    sin_omega = np.sin(omega)
    small = sin_omega < 1e-8  # (nearly) the same rotation: linear interpolation is exact enough
    safe = np.where(small, 1.0, sin_omega)
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * omega) / safe)
    b = np.where(small, w, np.sin(w * omega) / safe)
    out = a * q0 + b * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def rest_pose_frames(rotations: np.ndarray, fps: float) -> int:
    """1 if frame 0 of ``rotations`` ``[F, 31, 4]`` (training joint order) is a rest pose, else 0.

    A rest pose: every body joint within :data:`REST_MAX_ANGLE` of the zero pose at frame 0,
    and a jump to frame 1: the mean body-joint rotation between them at least
    :data:`REST_MIN_JUMP` degrees and :data:`REST_JUMP_RATIO` times the median of the same
    step over the next half second (``fps`` sets how many frames that is).
    """
    if len(rotations) < 2:
        return 0
    body = rotations[:, _BODY_JOINTS]
    if _angle_between(body[0], np.array([1.0, 0.0, 0.0, 0.0])).max() > REST_MAX_ANGLE:
        return 0
    n_next = max(1, int(round(fps / 2)))
    window = body[: n_next + 2]
    steps = _angle_between(window[1:], window[:-1]).mean(axis=1)  # [<= n_next + 1]
    jump, following = steps[0], steps[1:]
    typical = float(np.median(following)) if len(following) else 0.0
    return int(jump >= REST_MIN_JUMP and jump >= REST_JUMP_RATIO * typical)


# ------------------------------------------------------------------------------- frame rate
def resample(motion: Motion, fps: float = FPS) -> tuple[Motion, int | None]:
    """``motion`` at ``fps``, from its first frame, and the stride used (None: interpolated).

    A source rate within 0.05% of a whole multiple ``n`` of ``fps`` keeps every ``n``-th frame
    (``Motion.downsample``); any other rate samples the times ``k / fps``: rotations by
    :func:`quat_slerp` between the two neighbouring source frames, root and joint translations
    linearly. The last output frame is the last time at or before the source's last frame.
    """
    ratio = motion.fps / fps
    step = int(round(ratio))
    if step >= 1 and abs(ratio - step) <= _STRIDE_TOLERANCE * step:
        return motion.downsample(step), step
    n_out = int(np.floor((motion.n_frames - 1) / ratio + 1e-9)) + 1
    position = np.arange(n_out) * ratio  # [T] in source frames
    first = np.minimum(np.floor(position).astype(np.int64), max(motion.n_frames - 2, 0))
    weight = position - first
    second = np.minimum(first + 1, motion.n_frames - 1)
    rotations = quat_slerp(motion.rotations[first], motion.rotations[second], weight[:, None])

    def linear(values: np.ndarray) -> np.ndarray:
        return values[first] + weight[:, None] * (values[second] - values[first])

    translations = {j: linear(t) for j, t in motion.translations.items()}
    resampled = Motion(motion.joint_names, motion.parents, motion.offsets, rotations, linear(motion.root_positions),
                       1.0 / fps, motion.end_sites, translations, motion.channels)
    return resampled, None


# ------------------------------------------------------------------------------- bones
def leg_length(offsets: np.ndarray, joint_names: tuple[str, ...] | list[str] = skeleton.JOINT_NAMES) -> float:
    """Mean length of the two legs, hip joint to ankle along the bones: ``|knee offset| + |ankle offset|``."""
    index = {name: j for j, name in enumerate(joint_names)}
    lengths = [sum(float(np.linalg.norm(offsets[index[bone]])) for bone in leg) for leg in _LEG_BONES]
    return float(np.mean(lengths))


_TRAINING_LEG_LENGTH = leg_length(skeleton.OFFSETS)


def retarget(motion: Motion) -> tuple[Motion, float]:
    """``motion`` (31 joints in training order) on the training skeleton, and the root-path scale.

    Local rotations are kept; the offsets become ``skeleton.OFFSETS``; the root path is scaled by
    training leg length / the source's (exactly 1 on the training skeleton itself).
    """
    source_length = leg_length(motion.offsets)
    if not np.isfinite(source_length) or source_length <= 0:
        raise DataError(f"the skeleton's legs have length {source_length}: expected a positive hip-to-ankle length")
    scale = _TRAINING_LEG_LENGTH / source_length
    root = motion.root_positions if scale == 1.0 else motion.root_positions * scale
    return skeleton.cmu_motion(motion.rotations, root, motion.frame_time), scale


# ------------------------------------------------------------------------------- the reader
def _first_bad_frame(motion: Motion) -> int | None:
    bad = ~np.isfinite(motion.rotations).all(axis=(1, 2)) | ~np.isfinite(motion.root_positions).all(axis=1)
    for t in motion.translations.values():
        bad |= ~np.isfinite(t).all(axis=1)
    return int(np.argmax(bad)) if bad.any() else None


def read_clip(clip: str | Path | Motion, *, min_frames: int = 1, where: str | None = None) -> Clip:
    """Read a BVH file (or a ``Motion``) on the CMU topology onto the training skeleton at 30 fps.

    Args:
        clip: a BVH path or a ``Motion`` (any joint order and Euler orders, any rate from
            :data:`MIN_FPS` fps, any bone lengths).
        min_frames: the fewest 30-fps frames accepted (e.g. a network's shortest input).
        where: the name a ``Motion`` goes by in errors (default ``"the clip"``).

    Returns a :class:`Clip`; see the module docstring for the steps.
    """
    path = Path(clip) if isinstance(clip, (str, Path)) else None
    if path is not None:
        if not path.is_file():
            raise DataError(f"{path}: no such file (expected a BVH file on the 31-joint CMU skeleton)")
        motion = read_bvh(path)  # names the frame and line of a non-finite value
        where = str(path)
    elif isinstance(clip, Motion):
        motion, where = clip, where or "the clip"
    else:
        raise DataError(f"read_clip takes a BVH path or a Motion, got {type(clip).__name__}")
    if motion.n_frames == 0:
        raise _error(path, where, "the clip has no frames")
    bad = _first_bad_frame(motion)
    if bad is not None:
        raise _error(path, where, f"frame {bad + 1} has a non-finite value ('nan' or 'inf'), expected finite numbers")
    if motion.fps < MIN_FPS * (1 - _STRIDE_TOLERANCE):
        raise _error(path, where, f"Frame Time {motion.frame_time:.6g} s is {motion.fps:.4g} fps; expected at least "
                                  f"{MIN_FPS:g} fps (resampling to 30 fps would invent motion)")
    match = match_joints(motion, where, path)
    order = match.source
    ordered = Motion(list(skeleton.JOINT_NAMES), skeleton.PARENTS.copy(), motion.offsets[order],
                     motion.rotations[:, order], motion.root_positions, motion.frame_time)
    rest = rest_pose_frames(ordered.rotations, ordered.fps)
    if rest:
        ordered = Motion(ordered.joint_names, ordered.parents, ordered.offsets, ordered.rotations[rest:],
                         ordered.root_positions[rest:], ordered.frame_time)
    at_30, stride = resample(ordered)
    on_training, scale = retarget(at_30)
    if on_training.n_frames < min_frames:
        raise _error(path, where, f"{on_training.n_frames} frames at 30 fps ({on_training.n_frames / FPS:.2f} s, from "
                                  f"{motion.n_frames} at {motion.fps:.4g} fps); expected at least {min_frames}")
    features = motion_to_features(on_training, downsample=1)
    ignored_channels = tuple(skeleton.JOINT_NAMES[j] for j, s in enumerate(order) if s in motion.translations)
    return Clip(features, where, motion.fps, motion.n_frames, rest, stride, scale, match.renamed, match.ignored,
                match.reordered, ignored_channels)
