"""Reading and writing BVH motion-capture files.

A BVH file has a ``HIERARCHY`` (joints, their ``OFFSET`` from the parent, their ``CHANNELS``)
and a ``MOTION`` block (one line of channel values per frame). :class:`Motion` holds the same
content as arrays: local unit quaternions per joint and frame, plus the root translation.

Conventions kept by :func:`read_bvh`:

- Rotation channels of a joint compose in the order listed, angles in degrees:
  ``Zrotation Yrotation Xrotation`` gives ``q = qZ qY qX``. Each joint may have its own order.
- Position channels *replace* the matching component of the joint's ``OFFSET`` (the usual
  reading, and the one the reference pipeline uses; the Xia root offset is zero anyway).
- ``End Site`` offsets are kept in ``Motion.end_sites`` (they carry no channels).

The ``MOTION`` block is converted by one call to numpy's C parser; only when that fails does a
slow pass look for the offending line, so that the error can name it.
"""

from __future__ import annotations

import functools
import io
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import BVHError, DataError, SmlibError
from .files import atomic_write_text
from .kinematics import forward_kinematics
from .rotations import EULER_ORDERS, euler_to_quat, quat_to_euler

__all__ = ["CHANNEL_NAMES", "Motion", "read_bvh", "write_bvh"]

CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_BY_LOWER = {name.lower(): name for name in CHANNEL_NAMES}
_TOKEN = re.compile(r"[{}]|[^\s{}]+")
_FLOAT = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_INT = re.compile(r"[+-]?\d+$")


@dataclass
class Motion:
    """A skeleton and its animation.

    Attributes:
        joint_names: ``J`` names, in file (depth-first) order.
        parents: ``[J]`` int parent index per joint, -1 for the root; parents come first.
        offsets: ``[J, 3]`` rest offset of each joint from its parent.
        rotations: ``[F, J, 4]`` local unit quaternions (w, x, y, z).
        root_positions: ``[F, 3]`` root translation per frame.
        frame_time: seconds per frame.
        end_sites: joint index -> ``[3]`` offset of that joint's ``End Site``.
        translations: non-root joint index -> ``[F, 3]`` local position, for joints that have
            position channels (they then replace the offset frame by frame).
        channels: per joint, the channel names as read from a file (``None`` if built in code).
    """

    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    rotations: np.ndarray
    root_positions: np.ndarray
    frame_time: float = 1.0 / 30.0
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)
    translations: dict[int, np.ndarray] = field(default_factory=dict)
    channels: list[tuple[str, ...]] | None = None

    def __post_init__(self) -> None:
        self.joint_names = list(self.joint_names)
        self.parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        self.offsets = np.asarray(self.offsets, dtype=np.float64)
        self.rotations = np.asarray(self.rotations, dtype=np.float64)
        self.root_positions = np.asarray(self.root_positions, dtype=np.float64)
        self.frame_time = float(self.frame_time)
        n_joints = len(self.joint_names)
        n_frames = self.rotations.shape[0] if self.rotations.ndim else 0
        expected = {
            "parents": (self.parents.shape, (n_joints,)),
            "offsets": (self.offsets.shape, (n_joints, 3)),
            "rotations": (self.rotations.shape, (n_frames, n_joints, 4)),
            "root_positions": (self.root_positions.shape, (n_frames, 3)),
        }
        for name, (got, want) in expected.items():
            if got != want:
                raise DataError(f"Motion.{name} has shape {got}, expected {want} (J={n_joints} joints, F={n_frames} frames)")
        self.end_sites = {int(j): np.asarray(o, dtype=np.float64).reshape(3) for j, o in self.end_sites.items()}
        self.translations = {int(j): np.asarray(t, dtype=np.float64) for j, t in self.translations.items()}
        for j, t in self.translations.items():
            if t.shape != (n_frames, 3):
                raise DataError(f"Motion.translations[{j}] has shape {t.shape}, expected {(n_frames, 3)}")
        if not np.isfinite(self.frame_time) or self.frame_time <= 0:
            raise DataError(f"Motion.frame_time = {self.frame_time}, expected a positive number of seconds")

    @property
    def n_frames(self) -> int:
        return self.rotations.shape[0]

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def local_offsets(self) -> np.ndarray:
        """Bone offsets ``[J, 3]``, or ``[F, J, 3]`` when some joints carry translations."""
        if not self.translations:
            return self.offsets
        offsets = np.repeat(self.offsets[None], self.n_frames, axis=0)
        for j, t in self.translations.items():
            offsets[:, j] = t
        return offsets

    def world_positions(self, return_rotations: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """World joint positions ``[F, J, 3]`` by forward kinematics (and global rotations ``[F, J, 4]``)."""
        offsets = self.local_offsets()
        return forward_kinematics(self.rotations, self.root_positions, offsets, self.parents, return_rotations)

    def scaled(self, factor: float) -> "Motion":
        """The same motion with every length times ``factor`` (offsets, End Sites, root path,
        translations), e.g. to change units; rotations and timing are untouched."""
        if not np.isfinite(factor) or factor <= 0:
            raise DataError(f"Motion.scaled factor {factor!r}: expected a positive finite number")
        return Motion(self.joint_names, self.parents, self.offsets * factor, self.rotations, self.root_positions * factor,
                      self.frame_time, {j: o * factor for j, o in self.end_sites.items()},
                      {j: t * factor for j, t in self.translations.items()}, self.channels)

    def downsample(self, step: int) -> "Motion":
        """Every ``step``-th frame from frame 0, with the frame time scaled to match."""
        if int(step) != step or step < 1:
            raise SmlibError(f"downsample step {step!r}: expected a positive integer")
        translations = {j: t[::step] for j, t in self.translations.items()}
        return Motion(self.joint_names, self.parents, self.offsets, self.rotations[::step], self.root_positions[::step],
                      self.frame_time * step, self.end_sites, translations, self.channels)


# ------------------------------------------------------------------------------- reading
class _HierarchyError(Exception):
    """A problem in the HIERARCHY text; :func:`read_bvh` adds the file name."""

    def __init__(self, message: str, line: int):
        super().__init__(message)
        self.message, self.line = message, line


class _Tokens:
    """The hierarchy as a stream of (token, line number), with the helpers the parser needs."""

    def __init__(self, lines: list[str]):
        self.items = [(tok, n) for n, line in enumerate(lines, 1) for tok in _TOKEN.findall(line)]
        self.pos = 0
        self.last_line = len(lines)

    def more(self) -> bool:
        return self.pos < len(self.items)

    def next(self, what: str) -> tuple[str, int]:
        if not self.more():
            raise _HierarchyError(f"hierarchy ends early: expected {what} before MOTION", self.last_line)
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok != word:
            raise _HierarchyError(f"found {tok!r}, expected {word!r}", line)
        return line

    def number(self, what: str, kind: type = float) -> float:
        tok, line = self.next(what)
        pattern = _INT if kind is int else _FLOAT
        value = kind(tok) if pattern.match(tok) else None
        if value is None or not np.isfinite(value):
            raise _HierarchyError(f"{what} is {tok!r}, expected a finite {'integer' if kind is int else 'number'}", line)
        return value


def _parse_hierarchy(header: str) -> tuple[list[str], list[int], list, dict, list]:
    """Joint names, parents, offsets, End Site offsets and channel names of the HIERARCHY text."""
    tokens = _Tokens(header.split("\n"))
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float] | None] = []
    end_sites: dict[int, list[float]] = {}
    channels: list[tuple[str, ...] | None] = []
    stack: list[int] = []  # the joints whose "{" is still open
    tokens.expect("HIERARCHY")
    while True:
        if not tokens.more():
            if not names:
                raise _HierarchyError("no ROOT joint in HIERARCHY", tokens.last_line)
            if stack:
                message = f"joint {names[stack[-1]]!r} is not closed with '}}' before MOTION"
                raise _HierarchyError(message, tokens.last_line)
            return names, parents, offsets, end_sites, [c or () for c in channels]
        tok, line = tokens.next("a keyword")
        if tok in ("ROOT", "JOINT"):
            if tok == "ROOT" and (stack or names):
                raise _HierarchyError("a second ROOT: expected one skeleton per file", line)
            if tok == "JOINT" and not stack:
                raise _HierarchyError("JOINT outside the ROOT joint", line)
            name, name_line = tokens.next("a joint name")
            if name in "{}" or name_line != line:
                raise _HierarchyError(f"{tok} without a name: expected '{tok} <name>'", line)
            while tokens.more() and tokens.items[tokens.pos][1] == line and tokens.items[tokens.pos][0] != "{":
                name += " " + tokens.next("a joint name")[0]  # names with spaces
            tokens.expect("{")
            parents.append(stack[-1] if stack else -1)
            names.append(name)
            offsets.append(None)
            channels.append(None)
            stack.append(len(names) - 1)
        elif tok == "End":
            if not stack:
                raise _HierarchyError("End Site outside a joint", line)
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            offset = [tokens.number("End Site OFFSET value") for _ in range(3)]
            tokens.expect("}")
            if stack[-1] in end_sites:
                raise _HierarchyError(f"joint {names[stack[-1]]!r} has a second End Site; expected at most one", line)
            end_sites[stack[-1]] = offset
        elif tok == "OFFSET":
            if not stack:
                raise _HierarchyError("OFFSET outside a joint", line)
            if offsets[stack[-1]] is not None:
                raise _HierarchyError(f"joint {names[stack[-1]]!r} has a second OFFSET", line)
            offsets[stack[-1]] = [tokens.number("OFFSET value") for _ in range(3)]
        elif tok == "CHANNELS":
            if not stack:
                raise _HierarchyError("CHANNELS outside a joint", line)
            if channels[stack[-1]] is not None:
                raise _HierarchyError(f"joint {names[stack[-1]]!r} has a second CHANNELS line", line)
            count = int(tokens.number("CHANNELS count", int))
            if not 0 <= count <= 6:
                raise _HierarchyError(f"CHANNELS count {count}, expected 0 to 6", line)
            found = []
            for _ in range(count):
                name, name_line = tokens.next("a channel name")
                if name.lower() not in _CHANNEL_BY_LOWER:
                    expected = ", ".join(CHANNEL_NAMES)
                    raise _HierarchyError(f"unknown channel name {name!r}, expected one of {expected}", name_line)
                found.append(_CHANNEL_BY_LOWER[name.lower()])
            if len(set(found)) != len(found):
                raise _HierarchyError(f"repeated channel in {' '.join(found)}", line)
            channels[stack[-1]] = tuple(found)
        elif tok == "}":
            if not stack:
                raise _HierarchyError("unmatched '}'", line)
            joint = stack.pop()
            if offsets[joint] is None:
                raise _HierarchyError(f"joint {names[joint]!r} has no OFFSET", line)
        else:
            expected = "ROOT, JOINT, End Site, OFFSET, CHANNELS or '}'"
            raise _HierarchyError(f"unexpected {tok!r} in HIERARCHY, expected {expected}", line)


class _Hierarchy(NamedTuple):
    """A parsed HIERARCHY plus where each joint's values sit in a frame line."""

    names: list[str]
    parents: np.ndarray  # [J]
    offsets: np.ndarray  # [J, 3]
    end_sites: dict[int, list[float]]
    channels: list[tuple[str, ...]]
    n_channels: int
    rotation_groups: list[tuple[str, np.ndarray, np.ndarray]]  # (order, joints [n], columns [n, len(order)])
    position_columns: dict[int, list[tuple[int, int]]]  # joint -> [(axis, column)]


@functools.lru_cache(maxsize=16)
def _read_hierarchy(header: str) -> _Hierarchy:
    """Parse the HIERARCHY text and lay out its channels (cached: a data set's files share it)."""
    names, parents, offsets, end_sites, channels = _parse_hierarchy(header)
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    position_columns: dict[int, list[tuple[int, int]]] = {}
    column = 0
    for j, joint_channels in enumerate(channels):
        order, rotation_columns = "", []
        for name in joint_channels:
            axis = "xyz".index(name[0].lower())
            if name.endswith("position"):
                position_columns.setdefault(j, []).append((axis, column))
            else:
                order += name[0].lower()
                rotation_columns.append(column)
            column += 1
        if order:
            joints, columns = groups.setdefault(order, ([], []))
            joints.append(j)
            columns.append(rotation_columns)
    rotation_groups = [(order, np.asarray(j), np.asarray(c)) for order, (j, c) in groups.items()]
    return _Hierarchy(names, np.asarray(parents), np.asarray(offsets, dtype=np.float64), end_sites, channels,
                      column, rotation_groups, position_columns)


def _header_line(path: object, text: str, pos: int, line_no: int, label: str) -> tuple[str, int, int, int]:
    """The text after ``label`` on the next non-blank line from ``pos``.

    Returns that text, its line number, and the position and line number after it.
    """
    while pos < len(text):
        end = text.find("\n", pos)
        end = len(text) if end < 0 else end
        line = text[pos:end].strip()
        if line:
            if not line.startswith(label):
                raise BVHError(path, f"found {line[:40]!r}, expected '{label} ...'", line_no)
            return line[len(label):].strip(), line_no, end + 1, line_no + 1
        pos, line_no = end + 1, line_no + 1
    raise BVHError(path, f"MOTION block ends early: expected '{label} ...'", line_no)


def _locate_bad_values(path: object, data: str, first_line: int, n_channels: int, n_frames: int) -> BVHError:
    """Slow pass over the frame lines to name the first bad one (only called after a failure)."""
    frame = 0
    for offset, line in enumerate(data.split("\n")):
        values = line.split()
        if not values:
            continue
        frame += 1
        where = f"frame {frame}"
        if len(values) != n_channels:
            message = f"{where} has {len(values)} values, expected {n_channels} (one per channel)"
            return BVHError(path, message, first_line + offset)
        for value in values:
            if not _FLOAT.match(value):
                return BVHError(path, f"{where}: value {value[:30]!r} is not a number", first_line + offset)
    if frame < n_frames:
        last_line = first_line + data.count("\n")
        return BVHError(path, f"MOTION block truncated: 'Frames: {n_frames}' but only {frame} frame lines", last_line)
    if frame > n_frames:
        return BVHError(path, f"'Frames: {n_frames}' but {frame} frame lines follow", first_line)
    return BVHError(path, "could not read the MOTION values", first_line)


def read_bvh(path: str | Path) -> Motion:
    """Read a BVH file into a :class:`Motion` (any hierarchy, per-joint channel orders).

    Raises:
        BVHError: naming the file, the line and the value at fault.
    """
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as error:
        raise BVHError(path, f"not a text file (byte {error.start} is not UTF-8)") from None
    match = re.search(r"^[ \t]*MOTION[ \t]*\r?$", text, flags=re.MULTILINE)
    if match is None:
        if not re.search(r"^\s*HIERARCHY\b", text):
            raise BVHError(path, "missing HIERARCHY section: not a BVH file", 1)
        raise BVHError(path, "missing MOTION section", text.count("\n") + 1)
    header = text[: match.start()]
    try:
        hierarchy = _read_hierarchy(header[:-1] if header.endswith("\n") else header)
    except _HierarchyError as error:
        raise BVHError(path, error.message, error.line) from None
    line_no = header.count("\n") + 2  # 1-based number of the line after "MOTION"
    pos = match.end() + 1
    frames_text, frames_line, pos, line_no = _header_line(path, text, pos, line_no, "Frames:")
    if not _INT.match(frames_text) or int(frames_text) < 0:
        raise BVHError(path, f"Frames: {frames_text!r}, expected a non-negative integer", frames_line)
    n_frames = int(frames_text)
    time_text, time_line, pos, line_no = _header_line(path, text, pos, line_no, "Frame Time:")
    frame_time = float(time_text) if _FLOAT.match(time_text) else float("nan")
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise BVHError(path, f"Frame Time: {time_text!r}, expected a positive number of seconds", time_line)
    data = text[pos:]

    values = _parse_values(path, data, line_no, hierarchy.n_channels, n_frames)
    return _motion_from_values(hierarchy, values, frame_time)


def _parse_values(path: object, data: str, first_line: int, n_channels: int, n_frames: int) -> np.ndarray:
    """The frame lines as ``[F, C]`` float64, checked against the hierarchy and ``Frames:``."""
    if not data.strip():
        if n_frames:
            raise BVHError(path, f"MOTION block truncated: 'Frames: {n_frames}' but no frame lines", first_line)
        return np.zeros((0, n_channels))
    if n_channels == 0:
        raise BVHError(path, "frame values given but the hierarchy has no CHANNELS", first_line)
    try:
        values = np.loadtxt(io.StringIO(data), dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        values = None
    if values is None or values.shape != (n_frames, n_channels):
        raise _locate_bad_values(path, data, first_line, n_channels, n_frames)
    if not np.isfinite(values.sum()) and not np.isfinite(values).all():  # the sum is the quick test
        frame = int(np.argwhere(~np.isfinite(values))[0, 0])
        line = first_line + _nonblank_line_offsets(data)[frame]
        raise BVHError(path, f"frame {frame + 1} has a non-finite value ('nan' or 'inf'), expected finite numbers", line)
    return values


def _nonblank_line_offsets(data: str) -> list[int]:
    return [k for k, line in enumerate(data.split("\n")) if line.strip()]


def _motion_from_values(hierarchy: _Hierarchy, values: np.ndarray, frame_time: float) -> Motion:
    """Build the :class:`Motion` from the parsed hierarchy and the ``[F, C]`` value table."""
    n_frames, n_joints = len(values), len(hierarchy.names)
    groups = hierarchy.rotation_groups
    if len(groups) == 1 and len(groups[0][1]) == n_joints:  # the usual case: one order for all
        rotations = euler_to_quat(values[:, groups[0][2]], groups[0][0])
    else:
        rotations = np.zeros((n_frames, n_joints, 4))
        rotations[..., 0] = 1.0
        for order, joints, columns in groups:  # one vectorised conversion per channel order
            rotations[:, joints] = euler_to_quat(values[:, columns], order)
    positions = {}  # local [F, 3] positions of joints with position channels
    for j, axis_columns in hierarchy.position_columns.items():
        positions[j] = np.repeat(hierarchy.offsets[j][None], n_frames, axis=0)
        for axis, column in axis_columns:
            positions[j][:, axis] = values[:, column]
    root_positions = positions.pop(0) if 0 in positions else np.repeat(hierarchy.offsets[:1], n_frames, axis=0)
    return Motion(
        joint_names=hierarchy.names,
        parents=hierarchy.parents.copy(),
        offsets=hierarchy.offsets.copy(),
        rotations=rotations,
        root_positions=root_positions,
        frame_time=frame_time,
        end_sites=hierarchy.end_sites,
        translations=positions,
        channels=list(hierarchy.channels),
    )


# ------------------------------------------------------------------------------- writing
def _depth_first_order(parents: np.ndarray) -> list[int]:
    children: dict[int, list[int]] = {}
    for j, p in enumerate(parents):
        children.setdefault(int(p), []).append(j)
    order, todo = [], list(reversed(children.get(-1, [])))
    while todo:
        j = todo.pop()
        order.append(j)
        todo.extend(reversed(children.get(j, [])))
    return order


def _hierarchy_lines(motion: Motion, rotation_channels: list[str], fmt: str) -> list[str]:
    """The HIERARCHY section, one tab of indent per depth."""
    children: dict[int, list[int]] = {j: [] for j in range(motion.n_joints)}
    for j, p in enumerate(motion.parents[1:], start=1):
        children[int(p)].append(j)
    lines = ["HIERARCHY"]

    def offset(values: np.ndarray) -> str:
        return "OFFSET " + " ".join(fmt % v for v in values)

    def add_joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        channels = rotation_channels
        if depth == 0 or j in motion.translations:
            channels = ["Xposition", "Yposition", "Zposition"] + channels
        lines.extend([f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {motion.joint_names[j]}", f"{pad}{{",
                      f"{pad}\t{offset(motion.offsets[j])}", f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}"])
        for child in children[j]:
            add_joint(child, depth + 1)
        if j in motion.end_sites:
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\t{offset(motion.end_sites[j])}", f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    add_joint(0, 0)
    return lines


def write_bvh(path: str | Path, motion: Motion, order: str = "zyx", decimals: int = 6, scale: float = 1.0) -> None:
    """Write ``motion`` as a BVH file with Euler channels in ``order`` (``"zyx"``: Z Y X rotation).

    The root gets 6 channels (X/Y/Z position, then rotation), other joints 3 rotation channels,
    or 6 when they carry translations. Angles come from the quaternions by :func:`quat_to_euler`;
    ``decimals`` digits after the point keep a round trip within about 1e-6. ``scale``
    multiplies every length written (offsets, End Sites, positions; :meth:`Motion.scaled`),
    e.g. ``skeleton.UNIT_METRES`` to write metres; angles are never scaled.
    """
    if scale != 1.0:
        motion = motion.scaled(scale)
    order = order.lower()
    if order not in EULER_ORDERS:
        raise SmlibError(f"write_bvh order {order!r}: expected one of {', '.join(EULER_ORDERS)}")
    single_root = motion.n_joints > 0 and motion.parents[0] == -1 and (motion.parents < 0).sum() == 1
    if not single_root or _depth_first_order(motion.parents) != list(range(motion.n_joints)):
        raise DataError("write_bvh: joints must be listed depth-first from a single root (each parent before its subtree)")
    fmt = f"%.{decimals}f"
    lines = _hierarchy_lines(motion, [f"{axis.upper()}rotation" for axis in order], fmt)

    angles = quat_to_euler(motion.rotations, order)  # [F, J, 3]
    columns = []  # per joint, in file order: [positions,] angles
    for j in range(motion.n_joints):
        if j == 0:
            columns.append(motion.root_positions)
        elif j in motion.translations:
            columns.append(motion.translations[j])
        columns.append(angles[:, j])
    values = np.concatenate(columns, axis=1)
    values = np.where(np.abs(values) < 0.5 * 10.0**-decimals, 0.0, values)  # no "-0.000000"
    lines += ["MOTION", f"Frames: {motion.n_frames}", f"Frame Time: {motion.frame_time:.8g}"]
    row = " ".join([fmt] * values.shape[1])
    # One %-format over all values at once (no Python loop per frame or per value).
    body = "\n".join([row] * motion.n_frames) % tuple(values.ravel())
    atomic_write_text(path, "\n".join(lines) + "\n" + body + ("\n" if body else ""))
