"""The 31-joint CMU skeleton of the Xia style data set, as constants.

All 56 Xia BVH files share this hierarchy byte for byte (``tests/test_bvh.py`` checks it against
:func:`smlib.bvh.read_bvh`). Y up, facing +Z at rest with the left side at +X.

Units are those of the CMU motion-capture skeleton, whose ASF files declare ``length 0.45``: one
unit is 1/0.45 inch, ``UNIT_METRES`` = 0.05644 m. Measured on these files (the ``Head`` joint is
the base of the skull: its End Site has zero length, so the top of the head is not represented):

========================================  =======  ======  =======
height                                     units    m       cm
========================================  =======  ======  =======
rest skeleton, toes to ``Head`` joint      23.88    1.348   134.8
standing, floor to ``Head`` (neutral walk) 24.81    1.400   140.0
root (``Hips``) above the floor, walking   17.24    0.973   97.3
========================================  =======  ======  =======

In metres the limbs are human-sized (thigh 0.40 m, shin 0.42 m, upper arm 0.28 m, forearm
0.20 m) and the hips stand at 0.97 m, so the unit is plausible; the spine of this retargeted
skeleton is short (hips to skull base 0.43 m), hence the 1.4 m to the ``Head`` joint. Other
readings are not: 1 unit = 1 inch gives a 0.6 m figure, 1 unit = 1 m (Blender's) a 24 m one.

The reference pipeline uses 21 of the 31 joints ("chosen") for positions only (foot contacts
and facing); the other 10 have zero offset. Rotations of all 31 joints are kept.
"""

from __future__ import annotations

import numpy as np

from .bvh import Motion
from .errors import SmlibError

__all__ = [
    "JOINT_NAMES", "PARENTS", "OFFSETS", "END_SITES", "CHOSEN_JOINTS", "CHOSEN_PARENTS", "FOOT_JOINTS", "KNEES",
    "ELBOWS", "CONSTANT_JOINTS", "UNIT_METRES", "UNIT_SCALES", "EULER_ORDER", "unit_scale", "cmu_motion",
    "MIRROR_JOINTS", "MIRROR_CONTACTS",
]

JOINT_NAMES: tuple[str, ...] = (
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
)  # fmt: skip
# N_JOINTS (31) is owned by `layout`, which sizes the feature channels from it

#: Parent index per joint (-1 for the root), in file order.
PARENTS = np.array([-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14, 15, 13, 17, 18, 19, 20, 21, 20,
                    13, 24, 25, 26, 27, 28, 27])  # fmt: skip
PARENTS.flags.writeable = False

#: Bone offset of each joint from its parent, ``[31, 3]``, as in the BVH files.
OFFSETS = np.array([
    [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.36306, -1.79463, 0.83929], [2.44811, -6.72613, 0.0],
    [2.5622, -7.03959, 0.0], [0.15764, -0.43311, 2.32255], [0.0, 0.0, 0.0], [-1.30552, -1.79463, 0.83929],
    [-2.54253, -6.98555, 0.0], [-2.56826, -7.05623, 0.0], [-0.16473, -0.45259, 2.36315], [0.0, 0.0, 0.0],
    [0.02827, 2.03559, -0.19338], [0.05672, 2.04885, -0.04275], [0.0, 0.0, 0.0], [-0.05417, 1.74624, 0.17202],
    [0.10407, 1.76136, -0.12397], [0.0, 0.0, 0.0], [3.36241, 1.20089, -0.31121], [4.983, 0.0, 0.0],
    [3.48356, 0.0, 0.0], [0.0, 0.0, 0.0], [0.71526, 0.0, 0.0], [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0], [-3.1366, 1.37405, -0.40465], [-5.2419, 0.0, 0.0], [-3.44417, 0.0, 0.0],
    [0.0, 0.0, 0.0], [-0.62253, 0.0, 0.0], [0.0, 0.0, 0.0],
])  # fmt: skip
OFFSETS.flags.writeable = False

#: Joints that end in a (zero-offset) ``End Site``: the toes, the head, the fingers and thumbs.
END_SITES: tuple[int, ...] = (5, 10, 16, 22, 23, 29, 30)

#: The 21 "chosen" joints of the reference (index among chosen -> joint index).
CHOSEN_JOINTS: tuple[int, ...] = (0, 2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 15, 16, 18, 19, 20, 22, 25, 26, 27, 29)
#: Parent of each chosen joint, as an index among the chosen joints.
CHOSEN_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 10, 13, 14, 15, 10, 17, 18, 19)

#: Foot joints in contact-channel order: left ankle, left toe, right ankle, right toe.
FOOT_JOINTS: tuple[int, int, int, int] = (4, 5, 9, 10)
#: Joints the facing direction is taken from. The reference config calls them "hips" and
#: "shoulders", but chosen indices 2, 6, 14, 18 are the knees and the elbows.
KNEES: tuple[int, int] = (3, 8)  # LeftLeg, RightLeg
ELBOWS: tuple[int, int] = (19, 26)  # LeftForeArm, RightForeArm
#: Each joint's mirror partner across the body's left/right plane (the ``Left*`` and ``Right*``
#: joints swap, the spine and head map to themselves): ``features.mirror_features`` uses it.
MIRROR_JOINTS: tuple[int, ...] = (0, 6, 7, 8, 9, 10, 1, 2, 3, 4, 5, 11, 12, 13, 14, 15, 16,
                                  24, 25, 26, 27, 28, 29, 30, 17, 18, 19, 20, 21, 22, 23)  # fmt: skip
#: Contact channels in mirror order (left ankle, left toe, right ankle, right toe swapped).
MIRROR_CONTACTS: tuple[int, int, int, int] = (2, 3, 0, 1)
#: Joints whose rotation is the identity in every Xia frame (their 20 channels never vary).
CONSTANT_JOINTS: tuple[int, ...] = (16, 22, 23, 29, 30)

#: Metres per BVH unit (1/0.45 inch, from the CMU ASF ``:units ... length 0.45``).
UNIT_METRES = 0.0254 / 0.45
#: Scale factor from BVH units to each unit ``export_bvh`` can write.
UNIT_SCALES: dict[str, float] = {"native": 1.0, "m": UNIT_METRES, "cm": 100.0 * UNIT_METRES}

#: The Euler order of every joint's channels in the Xia files (``Zrotation Yrotation Xrotation``).
EULER_ORDER = "zyx"


def unit_scale(units: str) -> float:
    """Factor from BVH units to ``units`` (``"native"`` 1, ``"m"`` 0.05644, ``"cm"`` 5.644)."""
    if units not in UNIT_SCALES:
        raise SmlibError(f"units {units!r}: expected one of {', '.join(UNIT_SCALES)}")
    return UNIT_SCALES[units]


def cmu_motion(rotations: np.ndarray, root_positions: np.ndarray, frame_time: float = 1.0 / 30.0) -> Motion:
    """A :class:`~smlib.bvh.Motion` on the CMU skeleton.

    Args:
        rotations: local unit quaternions ``[F, 31, 4]`` (root global).
        root_positions: root translation ``[F, 3]``.
        frame_time: seconds per frame (1/30 for the 30-fps features).
    """
    return Motion(
        joint_names=list(JOINT_NAMES),
        parents=PARENTS.copy(),
        offsets=OFFSETS.copy(),
        rotations=rotations,
        root_positions=root_positions,
        frame_time=frame_time,
        end_sites={j: np.zeros(3) for j in END_SITES},
    )
