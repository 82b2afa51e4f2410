#!/usr/bin/env python
"""Build the foreign-clip test set: held-out Xia clips turned into what users bring.

    python data_scripts/build_foreign_clips.py                 # into $SMLIB_CACHE/foreign
    python data_scripts/build_foreign_clips.py --out DIR --data DIR_OF_XIA_BVH --seed 0

Every held-out clip of ``xia.holdout_split`` (16 on the public subset) gives five files, each
a BVH on the CMU topology as another tool would write it:

- ``<clip>__cmu.bvh``: like the MotionBuilder-friendly CMU conversion: a T-pose added as frame 0,
  the finger leaves named ``LFingers``/``RFingers``, a body with other limb lengths, 120 fps;
- ``<clip>__bones.bvh``: other limb lengths only: thigh, shin, upper arm and forearm each scaled
  by 10-15% up or down (drawn per clip), the root path by the change of the hips' height;
- ``<clip>__60fps.bvh`` and ``<clip>__30fps.bvh``: resampled by scipy's ``Slerp``;
- ``<clip>__orders.bvh``: a random Euler order per joint, the root's position channels shuffled,
  position channels on some other joints, the joints listed in another depth-first order;

and each held-out content class one ``long_<content>.bvh``: one held-out clip repeated into
20 s, each repetition continuing the last one's ground path and facing, joined by a 0.2-s
cross-fade. ``labels.csv`` (``file,style,content``, the format of ``docs/own_data.md``) gives
every file's labels and ``manifest.json`` what was done to it. The build is deterministic
(``--seed``) and writes only into ``--out`` (each file atomically). The transforms are written
with numpy and scipy, not with smlib's reader, so that the tests can check the reader against
them (``tests/test_clips.py``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runs from a checkout without installing

from smlib import config, skeleton  # noqa: E402
from smlib.bvh import Motion, read_bvh  # noqa: E402
from smlib.files import atomic_write_json, atomic_write_text  # noqa: E402
from smlib.xia import holdout_split, list_clips, parse_clip_name  # noqa: E402

#: The T-pose the MotionBuilder-friendly CMU conversion puts in frame 0 (2010 release): joint ->
#: (Z, Y, X) rotation in degrees; every other joint, and the root's rotation, zero.
CMU_TPOSE = {"LeftUpLeg": (-21, 0, 0), "RightUpLeg": (21, 0, 0), "Neck": (0, 0, -16), "Neck1": (0, 0, 21),
             "Head": (0, 0, 11), "LeftArm": (-8, 0, 0), "RightArm": (8, 0, 0)}
#: The finger leaves as that conversion names them.
CMU_NAMES = {"LeftHandIndex1": "LFingers", "RightHandIndex1": "RFingers"}
#: The limb bones that get other lengths: the joint whose offset is the bone, per limb.
LIMBS = {"thigh": ("LeftLeg", "RightLeg"), "shin": ("LeftFoot", "RightFoot"),
         "upper_arm": ("LeftForeArm", "RightForeArm"), "forearm": ("LeftHand", "RightHand")}
LONG_SECONDS = 20.0
FADE_SECONDS = 0.2
VARIANTS = ("cmu", "bones", "60fps", "30fps", "orders")


# ------------------------------------------------------------------------------- rotations (scipy)
def to_scipy(q: np.ndarray) -> Rotation:
    """scipy rotations of (w, x, y, z) quaternions ``[..., 4]`` (flattened)."""
    q = np.asarray(q, np.float64).reshape(-1, 4)
    return Rotation.from_quat(q[:, [1, 2, 3, 0]])


def from_scipy(r: Rotation, shape: tuple[int, ...]) -> np.ndarray:
    q = r.as_quat().reshape(-1, 4)[:, [3, 0, 1, 2]]
    return q.reshape(*shape, 4)


def slerp_resample(motion: Motion, fps: float) -> Motion:
    """``motion`` at ``fps`` from its first frame: each joint's rotations by ``scipy`` ``Slerp``,
    the root path by ``np.interp``; the times ``k / fps`` up to the last source frame."""
    times = np.arange(motion.n_frames) * motion.frame_time
    new_times = np.arange(int(np.floor(times[-1] * fps + 1e-9)) + 1) / fps
    rotations = np.empty((len(new_times), motion.n_joints, 4))
    for j in range(motion.n_joints):
        rotations[:, j] = from_scipy(Slerp(times, to_scipy(motion.rotations[:, j]))(new_times), (len(new_times),))
    root = np.stack([np.interp(new_times, times, motion.root_positions[:, k]) for k in range(3)], axis=1)
    return Motion(motion.joint_names, motion.parents, motion.offsets, rotations, root, 1.0 / fps, motion.end_sites)


# ------------------------------------------------------------------------------- what users bring
def with_tpose(motion: Motion) -> Motion:
    """``motion`` with the CMU conversion's T-pose added as frame 0 (at the first frame's root position)."""
    tpose = np.zeros((1, motion.n_joints, 4))
    tpose[..., 0] = 1.0
    for name, zyx in CMU_TPOSE.items():
        tpose[0, motion.joint_names.index(name)] = from_scipy(Rotation.from_euler("ZYX", zyx, degrees=True), ())
    return Motion(motion.joint_names, motion.parents, motion.offsets, np.concatenate([tpose, motion.rotations]),
                  np.concatenate([motion.root_positions[:1], motion.root_positions]), motion.frame_time,
                  motion.end_sites)


def renamed(motion: Motion, names: dict[str, str]) -> Motion:
    return Motion([names.get(n, n) for n in motion.joint_names], motion.parents, motion.offsets, motion.rotations,
                  motion.root_positions, motion.frame_time, motion.end_sites)


def limb_factors(rng: np.random.Generator) -> dict[str, float]:
    """A factor 1 +- U(0.10, 0.15) per limb (the same on both sides)."""
    return {limb: float(1 + rng.choice([-1, 1]) * rng.uniform(0.10, 0.15)) for limb in LIMBS}


def _standing_height(motion: Motion, offsets: np.ndarray) -> float:
    """Median over frames of the root's height above the lowest foot joint, with ``offsets``."""
    still = Motion(motion.joint_names, motion.parents, offsets, motion.rotations, np.zeros_like(motion.root_positions))
    feet = still.world_positions()[:, list(skeleton.FOOT_JOINTS), 1]
    return float(np.median(-feet.min(axis=1)))


def other_bones(motion: Motion, factors: dict[str, float]) -> tuple[Motion, float]:
    """The same joint rotations on a body whose limbs are ``factors`` longer; the root path scaled
    by how much higher that body carries its hips in this clip (median over frames). Returns the
    motion and that root factor."""
    offsets = motion.offsets.copy()
    for limb, joints in LIMBS.items():
        for name in joints:
            offsets[motion.joint_names.index(name)] *= factors[limb]
    root_factor = _standing_height(motion, offsets) / _standing_height(motion, motion.offsets)
    root = motion.root_positions * root_factor
    return Motion(motion.joint_names, motion.parents, offsets, motion.rotations, root, motion.frame_time,
                  motion.end_sites), root_factor


def repeated(motion: Motion, seconds: float = LONG_SECONDS, fade_seconds: float = FADE_SECONDS) -> Motion:
    """``motion`` repeated into ``seconds``: each repetition turned about the vertical and moved on
    the ground to start where and as the previous one ended, the two joined by a cross-fade of
    ``fade_seconds`` (rotations by slerp, the root linearly)."""
    n_total = int(round(seconds / motion.frame_time))
    fade = max(1, int(round(fade_seconds / motion.frame_time)))
    if motion.n_frames <= 2 * fade:
        raise ValueError(f"a clip of {motion.n_frames} frames is too short to repeat with a {fade}-frame fade")
    rotations, root = motion.rotations.copy(), motion.root_positions.copy()

    def facing(q: np.ndarray) -> float:
        """Yaw of the root rotation ``q`` [4]: where it turns +Z, on the ground."""
        forward = to_scipy(q).apply([0.0, 0.0, 1.0])[0]
        return float(np.arctan2(forward[0], forward[2]))

    while len(rotations) < n_total + fade:
        turn = facing(rotations[-fade, 0]) - facing(motion.rotations[0, 0])
        yaw = Rotation.from_euler("y", turn)
        next_root = yaw.apply(motion.root_positions - motion.root_positions[0] * [1, 0, 1])
        next_root += root[-fade] * [1, 0, 1]
        next_rotations = motion.rotations.copy()
        next_rotations[:, 0] = from_scipy(yaw * to_scipy(motion.rotations[:, 0]), (motion.n_frames,))
        w = (np.arange(fade) + 1) / (fade + 1)  # weight of the next repetition over the overlap
        tail, head = rotations[-fade:], next_rotations[:fade]
        blended = np.empty_like(tail)
        for j in range(motion.n_joints):
            a, b = to_scipy(tail[:, j]), to_scipy(head[:, j])
            blended[:, j] = from_scipy(a * Rotation.from_rotvec((a.inv() * b).as_rotvec() * w[:, None]), (fade,))
        root_blend = (1 - w[:, None]) * root[-fade:] + w[:, None] * next_root[:fade]
        rotations = np.concatenate([rotations[:-fade], blended, next_rotations[fade:]])
        root = np.concatenate([root[:-fade], root_blend, next_root[fade:]])
    return Motion(motion.joint_names, motion.parents, motion.offsets, rotations[:n_total], root[:n_total],
                  motion.frame_time, motion.end_sites)


# ------------------------------------------------------------------------------- writing
def bvh_text(motion: Motion, orders: list[str] | None = None, root_position_order: str = "xyz",
             position_joints: tuple[int, ...] = (), child_order: str = "file", decimals: int = 6) -> str:
    """BVH text of ``motion`` written independently of ``smlib.bvh.write_bvh``: per-joint Euler
    ``orders`` (e.g. ``"zxy"``: ``Zrotation Xrotation Yrotation``, angles from scipy's intrinsic
    Euler decomposition), the root's position channels in ``root_position_order``, 3 position
    channels (the offset) on the joints ``position_joints``, and children listed in file order or
    ``"reversed"``."""
    n = motion.n_joints
    orders = orders or ["zyx"] * n
    children: dict[int, list[int]] = {j: [] for j in range(-1, n)}
    for j, p in enumerate(motion.parents):
        children[int(p)].append(j)
    if child_order == "reversed":
        children = {j: c[::-1] for j, c in children.items()}
    fmt = f"%.{decimals}f"
    lines, columns = ["HIERARCHY"], []
    angles = [to_scipy(motion.rotations[:, j]).as_euler(orders[j].upper(), degrees=True) for j in range(n)]

    def joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        channels, values = [], []
        if j == 0:
            channels += [f"{a.upper()}position" for a in root_position_order]
            values += [motion.root_positions[:, "xyz".index(a)] for a in root_position_order]
        elif j in position_joints:
            channels += ["Xposition", "Yposition", "Zposition"]
            values += [np.full(motion.n_frames, motion.offsets[j, k]) for k in range(3)]
        channels += [f"{a.upper()}rotation" for a in orders[j]]
        values += [angles[j][:, k] for k in range(3)]
        columns.extend(values)
        lines.extend([f"{pad}{'ROOT' if j == 0 else 'JOINT'} {motion.joint_names[j]}", f"{pad}{{",
                      f"{pad}\tOFFSET " + " ".join(fmt % v for v in motion.offsets[j]),
                      f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}"])
        for child in children[j]:
            joint(child, depth + 1)
        if not children[j]:
            end = motion.end_sites.get(j, np.zeros(3))
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET " + " ".join(fmt % v for v in end),
                          f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    joint(0, 0)
    table = np.stack(columns, axis=1)
    lines += ["MOTION", f"Frames: {motion.n_frames}", f"Frame Time: {motion.frame_time:.8f}"]
    lines += [" ".join(fmt % v for v in row) for row in table]
    return "\n".join(lines) + "\n"


def shuffled_channels(motion: Motion, rng: np.random.Generator) -> dict:
    """Random writing choices for ``bvh_text``: an Euler order per joint, the root position order,
    position channels on three non-root joints, children reversed."""
    orders = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"]
    return {"orders": [str(rng.choice(orders)) for _ in range(motion.n_joints)],
            "root_position_order": "".join(rng.permutation(list("xyz"))),
            "position_joints": tuple(int(j) for j in rng.choice(np.arange(1, motion.n_joints), 3, replace=False)),
            "child_order": "reversed"}


# ------------------------------------------------------------------------------- the set
def foreign_variants(motion: Motion, rng: np.random.Generator) -> dict[str, tuple[str, dict]]:
    """variant -> (BVH text, what was done) for one Xia clip (120 fps)."""
    out = {}
    factors = limb_factors(rng)
    bodied, root_factor = other_bones(motion, factors)
    cmu = renamed(with_tpose(bodied), CMU_NAMES)
    out["cmu"] = (bvh_text(cmu), {"t_pose": True, "renamed": CMU_NAMES, "limbs": factors, "root_factor": root_factor,
                                  "fps": 120})
    factors = limb_factors(rng)
    bodied, root_factor = other_bones(motion, factors)
    out["bones"] = (bvh_text(bodied), {"limbs": factors, "root_factor": root_factor, "fps": 120})
    out["60fps"] = (bvh_text(slerp_resample(motion, 60.0)), {"fps": 60})
    out["30fps"] = (bvh_text(slerp_resample(motion, 30.0)), {"fps": 30})
    choices = shuffled_channels(motion, rng)
    out["orders"] = (bvh_text(motion, **choices), {**choices, "position_joints": [motion.joint_names[j] for j in
                                                                                    choices["position_joints"]]})
    return out


def build(src: Path, out: Path, seed: int = 0, say=print) -> list[dict]:
    """Write the foreign set for the held-out clips of ``src`` into ``out``; returns the manifest."""
    paths = list_clips(src)
    heldout, _ = holdout_split([p.name for p in paths])
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    manifest = []
    for name in heldout:
        motion = read_bvh(src / name)
        label = parse_clip_name(name)
        for variant, (text, changes) in foreign_variants(motion, rng).items():
            file = f"{Path(name).stem}__{variant}.bvh"
            atomic_write_text(out / file, text)
            manifest.append({"file": file, "style": label.style, "content": label.content, "variant": variant,
                             "sources": [name], "changes": changes})
    by_content: dict[str, str] = {}
    for name in heldout:  # the first held-out clip of each content (sorted names)
        by_content.setdefault(parse_clip_name(name).content, name)
    for content, name in sorted(by_content.items()):
        long = repeated(read_bvh(src / name))
        file = f"long_{content}.bvh"
        atomic_write_text(out / file, bvh_text(long))
        manifest.append({"file": file, "style": parse_clip_name(name).style, "content": content, "variant": "long",
                         "sources": [name], "changes": {"seconds": LONG_SECONDS, "fade_seconds": FADE_SECONDS}})
    atomic_write_text(out / "labels.csv", "file,style,content\n" + "".join(
        f"{m['file']},{m['style']},{m['content']}\n" for m in manifest))
    atomic_write_json(out / "manifest.json", {"seed": seed, "source": str(src), "clips": manifest})
    say(f"wrote {len(manifest)} foreign clips ({len(heldout)} held-out clips x {len(VARIANTS)} variants, "
        f"{len(by_content)} long clips) to {out}")
    return manifest


def default_dir() -> Path:
    """Where the set is built by default: ``$SMLIB_CACHE/foreign`` (``~/.cache/smlib/foreign``)."""
    return config.DEFAULT_CACHE / "foreign"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="folder of Xia BVH files (default: SMLIB_DATA)")
    parser.add_argument("--out", type=Path, default=None, help=f"output folder (default: {default_dir()})")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from smlib.xia import ensure_xia

    build(args.data or ensure_xia(), args.out or default_dir(), args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
