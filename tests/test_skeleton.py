"""The CMU skeleton's unit: 1/0.45 inch, and a figure of plausible human size in metres."""

import numpy as np
import pytest

from smlib import layout, skeleton
from smlib.bvh import read_bvh
from smlib.errors import SmlibError


def test_unit_is_one_over_0_45_inch() -> None:
    assert skeleton.UNIT_METRES == pytest.approx(0.05644, abs=1e-5)
    assert skeleton.unit_scale("native") == 1.0
    assert skeleton.unit_scale("m") == skeleton.UNIT_METRES
    assert skeleton.unit_scale("cm") == pytest.approx(100 * skeleton.UNIT_METRES)
    with pytest.raises(SmlibError, match="units 'inch': expected one of native, m, cm"):
        skeleton.unit_scale("inch")


def test_heights_in_the_docstring_are_measured(bvh_dir) -> None:
    rest = skeleton.cmu_motion(np.tile([1.0, 0, 0, 0], (1, 31, 1)), np.zeros((1, 3))).world_positions()[0]
    toes_to_head = rest[16, 1] - rest[[5, 10], 1].min()
    assert toes_to_head == pytest.approx(23.88, abs=0.01)
    assert toes_to_head * skeleton.UNIT_METRES == pytest.approx(1.348, abs=1e-3)
    walk = read_bvh(bvh_dir / "neutral_01_000.bvh").world_positions()
    floor = walk[:, list(skeleton.FOOT_JOINTS), 1].min()
    assert np.median(walk[:, 16, 1]) - floor == pytest.approx(24.81, abs=0.01)
    assert (np.median(walk[:, 0, 1]) - floor) * skeleton.UNIT_METRES == pytest.approx(0.973, abs=1e-3)
    thigh, shin = np.linalg.norm(skeleton.OFFSETS[[3, 4]], axis=1) * skeleton.UNIT_METRES
    assert (round(thigh, 2), round(shin, 2)) == (0.40, 0.42)  # human-sized limbs in metres


def test_the_joint_table_has_the_layouts_joint_count():
    from smlib import layout
    assert len(skeleton.JOINT_NAMES) == len(skeleton.PARENTS) == layout.N_JOINTS


def _other_side(name: str) -> str:
    for left, right in (("Left", "Right"), ("LHip", "RHip"), ("LThumb", "RThumb")):
        if name.startswith(left):
            return right + name[len(left):]
        if name.startswith(right):
            return left + name[len(right):]
    return name


def test_mirror_partners_swap_left_and_right_and_keep_the_spine() -> None:
    partner = np.array(skeleton.MIRROR_JOINTS)
    np.testing.assert_array_equal(partner[partner], np.arange(layout.N_JOINTS))  # an involution
    for joint, other in enumerate(partner):
        assert skeleton.JOINT_NAMES[other] == _other_side(skeleton.JOINT_NAMES[joint])
        parent = skeleton.PARENTS[joint]
        assert skeleton.PARENTS[other] == (-1 if parent < 0 else partner[parent])  # the same chain on the other side
    assert (partner != np.arange(layout.N_JOINTS)).sum() == 24  # 12 pairs; the hips, spine and head stay
    feet = [skeleton.FOOT_JOINTS[k] for k in skeleton.MIRROR_CONTACTS]
    assert feet == [partner[j] for j in skeleton.FOOT_JOINTS]
