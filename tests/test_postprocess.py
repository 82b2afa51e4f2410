from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter1d

from smlib.bvh import read_bvh
from smlib.errors import SmlibError
from smlib.features import features_to_motion, motion_to_features
from smlib.metrics import foot_skating
from smlib.postprocess import (
    contact_targets, export_bvh, place_on_floor, remove_foot_skating, smooth_features, solve_leg_ik,
)
from smlib.rotations import fix_quaternion_signs
from smlib.rotations import quat_mul
from smlib.skeleton import FOOT_JOINTS

LEG_AND_HIP = set(range(1, 11))  # LHipJoint..RightToeBase


@pytest.fixture(scope="module")
def walk(bvh_dir):
    return motion_to_features(read_bvh(bvh_dir / "neutral_01_000.bvh"))


def noisy(features: np.ndarray, seed: int = 0) -> np.ndarray:
    """A generated-like clip: the real one with smooth noise on every rotation and the root."""
    rng = np.random.default_rng(seed)
    out = features.copy()
    out[:, :124] += gaussian_filter1d(rng.normal(0, 0.04, (len(out), 124)), 1.0, axis=0)
    out[:, 124:127] += gaussian_filter1d(rng.normal(0, 0.3, (len(out), 3)), 1.0, axis=0)
    return out


def test_sign_fix_makes_neighbours_agree_and_keeps_rotations():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 3, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    smooth = fix_quaternion_signs(np.cumsum(q * 0.05, axis=0) + [1, 0, 0, 0])
    smooth /= np.linalg.norm(smooth, axis=-1, keepdims=True)
    flipped = smooth * rng.choice([-1.0, 1.0], size=(50, 3, 1))
    fixed = fix_quaternion_signs(flipped)
    assert ((fixed[1:] * fixed[:-1]).sum(-1) >= 0).all()
    assert np.allclose(np.abs((fixed * flipped).sum(-1)), 1)  # same rotations, signs only
    assert np.allclose(fixed, smooth * np.sign((smooth[:1] * flipped[:1]).sum(-1, keepdims=True)))
    torch_fixed = fix_quaternion_signs(torch.as_tensor(flipped))
    assert np.allclose(torch_fixed.numpy(), fixed)


def test_sign_fix_on_real_features_removes_every_hemisphere_flip(walk):
    q = walk[:, :124].reshape(len(walk), 31, 4)
    assert ((q[1:] * q[:-1]).sum(-1) < 0).any()  # the reference features do flip (B17)
    fixed = fix_quaternion_signs(q)
    assert ((fixed[1:] * fixed[:-1]).sum(-1) >= -1e-12).all()
    assert np.allclose(features_to_motion(np.concatenate([fixed.reshape(len(q), -1), walk[:, 124:]], 1)).world_positions(),
                       features_to_motion(walk).world_positions())


def test_smoothing_reduces_jitter_and_keeps_unit_quaternions(walk):
    jittery = noisy(walk)
    smooth = smooth_features(jittery, sigma=2.0)
    assert smooth.shape == jittery.shape
    quats = smooth[:, :124].reshape(len(smooth), 31, 4)
    assert np.allclose(np.linalg.norm(quats, axis=-1), 1)
    jitter = lambda f: np.abs(np.diff(features_to_motion(f).world_positions(), 2, axis=0)).mean()
    assert jitter(smooth) < 0.5 * jitter(jittery)
    assert np.array_equal(smooth[:, 128:], jittery[:, 128:])  # contacts untouched
    assert np.array_equal(smooth_features(jittery, sigma=0), jittery)
    # A yaw that wraps across +-pi is smoothed on the circle, not through 0.
    wrapping = walk.copy()
    wrapping[:, 127] = np.angle(np.exp(1j * np.linspace(3.0, 3.4, len(walk))))
    assert np.abs(np.angle(np.exp(1j * (smooth_features(wrapping, 2.0)[:, 127] - wrapping[:, 127])))).max() < 1e-2
    batch = smooth_features(np.stack([jittery, jittery]), sigma=2.0)
    assert np.allclose(batch[0], smooth) and np.allclose(batch[1], smooth)


def test_foot_skating_metric_counts_only_planted_steps():
    positions = np.zeros((5, 31, 3))
    positions[:, 4, 0] = np.arange(5) * 1.0  # left ankle slides 1 unit per frame along x
    positions[:, 9, 1] = np.arange(5) * 5.0  # right ankle moves vertically only
    contacts = np.zeros((5, 4))
    contacts[:, 0] = contacts[:, 2] = 1
    # left ankle: 4 steps of 30 units/s; right ankle: 4 steps of 0 horizontal speed
    assert foot_skating(positions, contacts) == pytest.approx(15.0)
    contacts[:, 2] = 0.4  # below the 0.5 threshold: not a contact
    assert foot_skating(positions, contacts) == pytest.approx(30.0)
    assert foot_skating(positions, np.zeros((5, 4))) == 0.0
    with pytest.raises(SmlibError, match="contacts"):
        foot_skating(positions, np.zeros((4, 4)))


def test_contact_targets_pin_runs_and_ease_in_and_out():
    T = 30
    path = np.zeros((T, 1, 3))
    path[:, 0, 0] = np.arange(T) * 0.5  # sliding along x
    path[:, 0, 1] = 1.0 + 0.1 * np.sin(np.arange(T))
    contact = np.zeros((T, 1), bool)
    contact[10:16] = True
    targets = contact_targets(path, contact, blend=5)
    run = targets[10:16, 0]
    assert np.allclose(run, run[0])  # pinned: one position for the whole run
    assert run[0, 0] == pytest.approx(path[10:16, 0, 0].mean())
    assert run[0, 1] == pytest.approx(np.median(path[10:16, 0, 1]))
    assert np.allclose(targets[:4], path[:4]) and np.allclose(targets[22:], path[22:])  # far frames unchanged
    step = np.abs(np.diff(targets[:, 0, 0]))
    assert step.max() <= 1.0  # no jumps when easing in and out (the raw path moves 0.5 per frame)


def test_leg_ik_reaches_reachable_targets(walk):
    """Targets taken from the same clip with bent legs are reachable: DLS must find them."""
    motion = features_to_motion(walk[:20])
    rng = np.random.default_rng(1)
    bent = motion.rotations.copy()
    turn = rng.normal(0, 0.15, (20, 6, 3))  # up to ~20 degrees at hips, knees and ankles
    half = np.linalg.norm(turn, axis=-1, keepdims=True) / 2
    bent[:, [2, 3, 4, 7, 8, 9]] = quat_mul(bent[:, [2, 3, 4, 7, 8, 9]],
                                           np.concatenate([np.cos(half), np.sin(half) * turn / (2 * half)], -1))
    targets = replace(motion, rotations=bent).world_positions()[:, list(FOOT_JOINTS)]
    solved = solve_leg_ik(motion, targets)
    reached = replace(motion, rotations=solved).world_positions()[:, list(FOOT_JOINTS)]
    before = np.abs(motion.world_positions()[:, list(FOOT_JOINTS)] - targets).max()
    assert before > 1.0 and np.abs(reached - targets).max() < 0.02, (before, np.abs(reached - targets).max())
    assert np.array_equal(solve_leg_ik(motion, motion.world_positions()[:, list(FOOT_JOINTS)]), motion.rotations)


def test_cleanup_removes_most_skating_and_keeps_the_upper_body(walk):
    contacts = walk[:, 128:]
    generated = noisy(walk)
    before = features_to_motion(generated).world_positions()
    cleaned = remove_foot_skating(generated)
    after = cleaned.world_positions()
    skate_before, skate_after = foot_skating(before, contacts), foot_skating(after, contacts)
    assert skate_before > 10 and skate_after < 0.1 * skate_before, (skate_before, skate_after)
    others = [j for j in range(31) if j not in LEG_AND_HIP]
    assert np.abs(after[:, others] - before[:, others]).max() < 1e-9
    assert np.allclose(cleaned.root_positions, before[:, 0])
    unchanged = [j for j in range(31) if j not in (2, 3, 4, 7, 8, 9)]
    same = np.abs(np.abs((cleaned.rotations[:, unchanged] * features_to_motion(generated).rotations[:, unchanged]).sum(-1)) - 1)
    assert same.max() < 1e-9
    # The legs stay legs: bone lengths are untouched by construction, knees stay near the input.
    assert np.abs(after[:, [3, 8]] - before[:, [3, 8]]).max() < 5.0
    # On the real clip it also helps, and moves the feet only a little.
    real = features_to_motion(walk).world_positions()
    cleaned_real = remove_foot_skating(walk).world_positions()
    assert foot_skating(cleaned_real, contacts) < 0.5 * foot_skating(real, contacts)
    assert np.abs(cleaned_real[:, list(FOOT_JOINTS)] - real[:, list(FOOT_JOINTS)]).max() < 2.0


def test_cleanup_keeps_feet_at_their_own_height_not_the_floor(walk):
    """Bug B11 pinned every foot joint to y=0; ankles stand ~0.7 above the toes' floor."""
    cleaned = remove_foot_skating(walk).world_positions()
    ankles, toes = cleaned[:, [4, 9], 1], cleaned[:, [5, 10], 1]
    planted = walk[:, [128, 130]] > 0.5
    assert (ankles[planted] - toes[planted].min()).mean() > 0.3
    assert toes.max() > 1.0  # swinging feet still lift


def test_cleanup_input_checks(walk):
    with pytest.raises(SmlibError, match="contacts"):
        remove_foot_skating(walk[:, :128])
    with pytest.raises(SmlibError, match="contacts"):
        remove_foot_skating(features_to_motion(walk))
    with pytest.raises(SmlibError, match=r"\[T=82, 4\]"):
        remove_foot_skating(walk, contacts=np.ones((10, 4)))
    motion = remove_foot_skating(features_to_motion(walk), contacts=walk[:, 128:])
    assert motion.n_frames == len(walk)


def test_export_bvh_round_trips_through_bvhio(walk, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    path = export_bvh(walk[:20], tmp_path / "clip.bvh")
    expected = features_to_motion(walk[:20]).world_positions()
    root = bvhio.readAsHierarchy(str(path))
    joints = [joint for joint, _, _ in root.layout()]
    assert [j.Name for j in joints][:3] == ["Hips", "LHipJoint", "LeftUpLeg"] and len(joints) == 31
    for frame in (0, 7, 19):
        root.loadPose(frame)
        got = np.array([tuple(j.PositionWorld) for j in joints])
        assert np.abs(got - expected[frame]).max() < 1e-3, frame
    assert read_bvh(path).frame_time == pytest.approx(1 / 30, abs=1e-6)
    cleaned = export_bvh(walk[:20], tmp_path / "clean.bvh", cleanup=True)
    assert np.allclose(read_bvh(cleaned).world_positions(), remove_foot_skating(walk[:20]).world_positions(), atol=1e-3)


@pytest.mark.parametrize("units, factor", [("m", 0.0254 / 0.45), ("cm", 2.54 / 0.45)])
def test_export_in_metres_or_cm_scales_lengths_only(walk, tmp_path, units, factor):
    bvhio = pytest.importorskip("bvhio")
    native = export_bvh(walk[:15], tmp_path / "native.bvh")
    scaled = export_bvh(walk[:15], tmp_path / f"{units}.bvh", units=units)
    ours_native, ours_scaled = read_bvh(native), read_bvh(scaled)
    assert np.allclose(ours_scaled.offsets, factor * ours_native.offsets, atol=1e-6)
    assert np.array_equal(ours_scaled.rotations, ours_native.rotations)  # the same angle text
    assert np.abs(ours_scaled.world_positions() - factor * ours_native.world_positions()).max() < 1e-5
    angle_columns = lambda path: [line.split()[3:] for line in path.read_text().split("MOTION")[1].splitlines()[3:]]
    assert angle_columns(scaled) == angle_columns(native)  # root position columns first, then only angles

    def bvhio_positions(path):
        root = bvhio.readAsHierarchy(str(path))
        joints = [joint for joint, _, _ in root.layout()]
        frames = []
        for frame in range(15):
            root.loadPose(frame)
            frames.append([tuple(j.PositionWorld) for j in joints])
        return np.array(frames)

    theirs_native, theirs_scaled = bvhio_positions(native), bvhio_positions(scaled)
    assert np.abs(theirs_native - features_to_motion(walk[:15]).world_positions()).max() < 1e-3
    assert np.abs(theirs_scaled / factor - theirs_native).max() < 1e-4  # in native units: float32 and 6 decimals
    height = theirs_scaled[..., 1].max(-1) - theirs_scaled[..., 1].min(-1)
    assert np.allclose(height, factor * (theirs_native[..., 1].max(-1) - theirs_native[..., 1].min(-1)), rtol=1e-5)
    if units == "m":
        assert 1.2 < height.max() < 1.6  # a person, floor to head joint, in metres


def test_export_rejects_unknown_units(walk, tmp_path):
    with pytest.raises(SmlibError, match="units 'ft': expected one of native, m, cm"):
        export_bvh(walk[:5], tmp_path / "x.bvh", units="ft")
    assert not (tmp_path / "x.bvh").exists()


# ------------------------------------------------------------------------------------ the floor
def _toes(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Toe heights ``[..., T, 2]`` and whether each toe is in contact."""
    from smlib.features import joint_positions

    return joint_positions(features)[..., [5, 10], 1], features[..., [129, 131]] > 0.5


def test_place_on_floor_stands_a_sunk_drifting_clip_on_the_floor(walk):
    sunk = walk.copy()
    sunk[:, 125] += np.linspace(-20.0, 15.0, len(walk))  # under the floor, then drifting up through it
    toes, down = _toes(sunk)
    assert toes.min() < -15 and np.abs(toes[down]).mean() > 5
    placed = place_on_floor(sunk)
    toes, down = _toes(placed)
    assert toes.min() >= -1e-9 and np.abs(toes[down]).mean() < 0.5
    height = placed[:, 125] - walk[:, 125]  # of the 35 units of drift, a small smooth offset is left
    assert np.ptp(height) < 1.5
    untouched = [c for c in range(132) if c != 125]
    assert np.array_equal(placed[:, untouched], sunk[:, untouched])


def test_place_on_floor_is_per_clip_and_keeps_fixed_frames(walk):
    lifted = walk.copy()
    lifted[:, 125] += 7.0
    both = place_on_floor(np.stack([walk, lifted]))
    np.testing.assert_allclose(both[0], place_on_floor(walk), atol=1e-12)
    np.testing.assert_allclose(both[1], place_on_floor(lifted), atol=1e-12)
    fixed = np.zeros(len(walk), bool)
    fixed[:10] = True
    held = place_on_floor(lifted, fixed=fixed)
    assert np.array_equal(held[:10], lifted[:10]) and np.abs(_toes(held[40:])[0].min()) < 0.5
    with pytest.raises(SmlibError, match="fixed has 3 frames, the clip"):
        place_on_floor(walk, fixed=[True, False, True])
