"""smlib.editing on a tiny randomly initialised run: what is kept is kept, bad input is one clear error.

Whether a trained model's transfers and edits are any good is measured by ``smlib evaluate
--transfer`` and ``benchmarks/bench_editing.py`` (results in docs/results.md), not here.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from smlib import editing
from smlib.bvh import read_bvh, write_bvh
from smlib.errors import DataError, SmlibError
from smlib.editing import style_transfer
from smlib.normalize import Normalizer
from smlib.windows import make_windows
from tiny import tiny_run
from toy_fixtures import diffusion, labelled, seeded  # noqa: F401 (fixtures)

SOURCE = "neutral_01_000.bvh"


@pytest.fixture(scope="module")
def run(clips):
    return tiny_run(Normalizer.fit(np.concatenate([make_windows(c) for c in clips.values()])),
                    prediction="x0", preconditioning="edm", root_frame="local")


def test_load_clip_names_a_missing_file_and_another_skeleton(tmp_path, bvh_dir):
    with pytest.raises(DataError, match="nothing.bvh: no such file"):
        editing.load_clip(tmp_path / "nothing.bvh")
    motion = read_bvh(bvh_dir / SOURCE)
    motion.joint_names[3] = "LeftKnee"
    with pytest.raises(DataError, match="the clip: not the CMU topology .* lacks the joints LeftLeg"):
        editing.load_clip(motion)
    features, style, content = editing.load_clip(bvh_dir / SOURCE)
    assert features.shape == (82, 132) and (style, content) == (3, 0)


def test_transfer_keeps_the_source_path_and_facing_of_a_whole_clip(run, bvh_dir, clips):
    source = clips["neutral_01_000"]
    out = editing.transfer(run, bvh_dir / SOURCE, "all", t0=0.5, sampling_steps=10)
    assert out.shape == (8, 82, 132) and np.isfinite(out).all()
    for channel in (124, 126, 127):  # x, z and yaw exactly; the height is the model's
        assert np.array_equal(out[:, :, channel], np.broadcast_to(source[:, channel], (8, 82)))
    free = editing.transfer(run, bvh_dir / SOURCE, "old", t0=0.5, sampling_steps=10, keep_root=False)
    assert not np.allclose(free[0, :, 124], source[:, 124])
    contacts = editing.transfer(run, bvh_dir / SOURCE, "old", t0=0.5, sampling_steps=10, keep_contacts=True)
    assert np.array_equal(contacts[0, :, 128:], source[:, 128:])
    guided = editing.transfer(run, bvh_dir / SOURCE, "old", t0=0.5, sampling_steps=10, root_guidance=1.0)
    assert guided.shape == (1, 82, 132) and not np.allclose(guided[0, :, :124], contacts[0, :, :124])


def test_root_guidance_moves_the_root_head_towards_the_target(run, clips):
    source = clips["neutral_01_000"][None]
    x0, _ = run.encode(source)
    target = editing.path_steps(run, editing.root_of(source))
    t = torch.full((1,), 300)
    x_t = run.diffusion.q_sample(x0, t, generator=torch.Generator().manual_seed(0))
    cond = dict(style=torch.tensor([3]), content=torch.tensor([0]))
    plain = run.model(x_t, t, **cond)
    guided = editing.RootGuidance(run.model, target, scale=0.5)(x_t, t, **cond)
    assert not torch.equal(plain["x0"], guided["x0"])
    moved = x_t + (guided["x0"] - plain["x0"]) * 0.01  # a small step along the guidance
    error = lambda out: (out["root_velocity"][:, [0, 2, 3]] - target[:, [0, 2, 3]]).square().sum()
    assert error(run.model(moved, t, **cond)) < error(plain)


def test_read_path_accepts_bvh_npy_and_csv_and_names_bad_paths(tmp_path, bvh_dir):
    from_bvh = editing.read_path(bvh_dir / SOURCE)
    assert from_bvh.shape == (82, 3)
    np.save(tmp_path / "path.npy", from_bvh[:, :2])
    assert editing.read_path(tmp_path / "path.npy").shape == (82, 2)
    (tmp_path / "path.csv").write_text("x,z\n" + "\n".join(f"{x},{z}" for x, z in from_bvh[:, :2]))
    np.testing.assert_allclose(editing.read_path(tmp_path / "path.csv"), from_bvh[:, :2])
    with pytest.raises(DataError, match="at least 2 frames, got 1"):
        editing.read_path(np.zeros((1, 2)))
    bad = from_bvh.copy()
    bad[5, 0] = np.nan
    with pytest.raises(DataError, match="frame 5 holds NaN"):
        editing.read_path(bad)
    bad = from_bvh.copy()
    bad[40:, 0] += 50
    with pytest.raises(DataError, match=r"jumps 49\.\d units between frames 39 and 40"):
        editing.read_path(bad)
    with pytest.raises(DataError, match="no such file"):
        editing.read_path(tmp_path / "none.csv")
    with pytest.raises(DataError, match=r"\[T, 2\]"):
        editing.read_path(np.zeros((10, 5)))


def test_path_root_faces_the_direction_of_travel():
    t = np.linspace(0, 1, 40)
    root = editing.path_root(np.stack([10 * t, np.zeros_like(t)], 1), height=17.0)  # walking +x
    np.testing.assert_allclose(root[:, 3], np.pi / 2, atol=1e-6)  # facing +x is yaw pi/2
    assert (root[:, 1] == 17.0).all()


def test_follow_path_walks_the_given_path(run, bvh_dir):
    path = editing.read_path(bvh_dir / "old_01_000.bvh")
    out = editing.follow_path(run, path, "proud", "walk", n=2, sampling_steps=5)
    assert out.shape == (2, len(path), 132)
    np.testing.assert_array_equal(out[:, :, 124], np.broadcast_to(path[:, 0], (2, len(path))))
    np.testing.assert_array_equal(out[:, :, 126], np.broadcast_to(path[:, 1], (2, len(path))))
    with pytest.raises(SmlibError, match="path has 3 frames; the network needs at least 4"):
        editing.follow_path(run, path[:3], "proud", "walk", sampling_steps=5)


def test_inbetween_keeps_the_kept_frames_exactly_and_joins_the_root(run, bvh_dir, clips):
    source = clips["neutral_01_000"]
    out = editing.inbetween(run, bvh_dir / SOURCE, 10, 12, style="old", n=2, sampling_steps=8)
    assert out.shape == (2, 82, 132)
    kept = np.r_[0:10, 70:82]
    assert np.array_equal(out[:, kept], np.broadcast_to(source[kept], (2, len(kept), 132)))
    assert not np.allclose(out[:, 30:50, :124], source[30:50, :124])
    steps = np.linalg.norm(np.diff(out[0, :, [124, 126]].T, axis=0), axis=1)
    for join in (9, 69):  # the root has no jump where generated frames meet kept ones
        assert steps[join] < 5 * np.median(steps) + 1e-6
    with pytest.raises(SmlibError, match="leave no frame to fill"):
        editing.inbetween(run, bvh_dir / SOURCE, 40, 42, sampling_steps=4)
    with pytest.raises(SmlibError, match="keep_start >= 1"):
        editing.inbetween(run, bvh_dir / SOURCE, 0, 5, sampling_steps=4)


def test_generate_long_chains_windows_without_a_root_jump(run):
    long = editing.generate_long(run, "proud", "walk", 150, window=48, overlap=12, sampling_steps=4)
    assert long.features.shape == (1, 150, 132) and long.seams == [44, 76, 108, 140]
    ground = long.features[0][:, [124, 126]]
    steps = np.linalg.norm(np.diff(ground, axis=0), axis=1)
    for seam in long.seams:
        assert steps[seam - 1] < 5 * np.median(steps) + 1e-6
    with pytest.raises(SmlibError, match="overlap=48"):
        editing.generate_long(run, "proud", "walk", 100, window=48, overlap=48)


def test_the_network_refuses_clips_it_cannot_take(run):
    with pytest.raises(SmlibError, match="has 3 frames; the network needs at least 4"):
        editing.check_length(run, 3)


def _second_difference_at(x: torch.Tensor, t: int) -> float:
    return float((x[..., t + 1] - 2 * x[..., t] + x[..., t - 1]).abs().max())


def test_smooth_joins_removes_a_jolt_and_leaves_known_frames_alone():
    T = 60
    t = torch.arange(T, dtype=torch.float64)
    smooth = torch.stack([torch.sin(t / 7), 0.05 * t])[None]  # [1, 2, T], a smooth "clip"
    mask = torch.zeros(T)
    mask[:10], mask[50:] = 1, 1
    x = smooth.clone()
    x[..., 10:50] += torch.tensor([0.4, -0.3], dtype=torch.float64)[:, None]  # generated frames jump
    x[..., 10:50] += 0.02 * (t[10:50] - 10)  # ... and run at another speed
    out = editing.smooth_joins(x, mask)
    assert torch.equal(out[..., :10], x[..., :10]) and torch.equal(out[..., 50:], x[..., 50:])
    for join in (10, 49):
        assert _second_difference_at(x, join) > 0.1
        assert _second_difference_at(out, join) < 2 * _second_difference_at(smooth, join) + 0.005
    assert torch.allclose(out[..., 28:32], x[..., 28:32])  # beyond the span the frames are the model's


def test_smooth_joins_fills_a_one_frame_gap_from_both_sides():
    x = torch.zeros(1, 1, 9, dtype=torch.float64)
    x[..., 4] = 1.0  # the only generated frame, far from its known neighbours
    mask = torch.ones(9)
    mask[4] = 0
    out = editing.smooth_joins(x, mask)
    assert abs(float(out[..., 4])) < 0.5


def test_smooth_root_joins_unwraps_the_yaw():
    T = 40
    yaw = np.linspace(3.0, 3.4, T)  # crosses +pi
    root = np.zeros((1, T, 4))
    root[..., 3] = np.arctan2(np.sin(yaw), np.cos(yaw))
    mask = np.r_[np.ones(10), np.zeros(T - 10)]
    out = editing.smooth_root_joins(root, mask)
    np.testing.assert_allclose(np.unwrap(out[0, :, 3]), yaw, atol=1e-9)


def test_follow_path_can_return_the_root_heads_own_path(run, bvh_dir):
    path = editing.read_path(bvh_dir / "old_01_000.bvh")
    free = editing.follow_path(run, path, "proud", "walk", sampling_steps=4, keep_path=False)
    assert free.shape == (1, len(path), 132)
    assert not np.allclose(free[0, :, 124], path[:, 0])


def test_smooth_joins_keeps_the_generated_speed_after_a_single_known_frame():
    t = torch.arange(20, dtype=torch.float64)
    x = t.reshape(1, 1, -1).clone()  # a steady motion, one unit per frame
    x[..., 1:] += 3.0  # the generated frames start off by 3
    mask = torch.zeros(20)
    mask[0] = 1  # one known frame: it tells a position, not a speed
    out = editing.smooth_joins(x, mask)
    steps = torch.diff(out[0, 0])
    assert torch.allclose(steps[1:6], torch.ones(5, dtype=steps.dtype), atol=0.35)  # moving, not frozen at the join
    assert abs(float(out[0, 0, 1] - 1.0)) < 0.5


def test_join_roots_turns_the_generated_path_to_the_sources_facing():
    T = 30
    source = np.zeros((T, 4))
    source[:, 2] = np.arange(T) * 0.5  # walks along +z, facing yaw 0
    generated = np.zeros((1, T, 4))
    generated[0, :, 0] = np.arange(T) * 0.5  # the model's root walks along +x, facing yaw pi/2
    generated[0, :, 3] = np.pi / 2
    out = editing._join_roots(generated, source, 5, 0)
    np.testing.assert_allclose(out[0, 5:, 2], source[5:, 2], atol=1e-9)  # continues along +z
    np.testing.assert_allclose(out[0, :, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(out[0, :, 3], 0.0, atol=1e-9)


def test_load_clip_resamples_25_fps_and_refuses_a_rate_below_24(tmp_path, bvh_dir):
    text = (bvh_dir / SOURCE).read_text()
    assert "Frame Time: 0.008333" in text
    pal, slow = tmp_path / "pal.bvh", tmp_path / "slow.bvh"
    pal.write_text(text.replace("Frame Time: 0.008333", "Frame Time: 0.04"))
    slow.write_text(text.replace("Frame Time: 0.008333", "Frame Time: 0.05"))
    frames = int(re.search(r"Frames:\s*(\d+)", text).group(1))
    features, _, _ = editing.load_clip(pal)  # 25 fps: 30-fps times over the same duration
    assert len(features) == (frames - 1) * 30 // 25 + 1
    with pytest.raises(SmlibError, match="slow.bvh: Frame Time 0.05 s is 20 fps; expected at least 24 fps"):
        editing.load_clip(slow)


def test_a_30_fps_and_a_120_fps_clip_give_the_same_frames_here_and_in_prepare(tmp_path, bvh_dir):
    motion = read_bvh(bvh_dir / SOURCE)
    at_30 = tmp_path / SOURCE
    write_bvh(at_30, motion.downsample(4))
    fast, _, _ = editing.load_clip(bvh_dir / SOURCE)
    slow, style, content = editing.load_clip(at_30)
    assert fast.shape == slow.shape == (82, 132) and (style, content) == (3, 0)
    np.testing.assert_allclose(slow, fast, atol=1e-4)


def test_read_path_reads_a_csv_without_a_header_and_names_a_nan_row(tmp_path):
    plain = tmp_path / "plain.csv"
    plain.write_text("0,0\n0,1\n0,2\n")
    assert editing.read_path(plain).shape == (3, 2)
    bad = tmp_path / "bad.csv"
    bad.write_text("nan,0\n0,1\n0,2\n")
    with pytest.raises(DataError, match="frame 0 holds NaN"):
        editing.read_path(bad)


def test_generate_long_drops_each_windows_last_frames_and_checks_trim(run):
    long = editing.generate_long(run, "proud", "walk", 100, window=48, overlap=12, trim=4, sampling_steps=3)
    assert long.features.shape == (1, 100, 132) and long.seams == [44, 76]
    with pytest.raises(SmlibError, match="trim=40"):
        editing.generate_long(run, "proud", "walk", 100, window=48, overlap=12, trim=40)


# ----------------------------------------------------------------------------------- style_transfer on a toy


def test_sdedit_moves_from_the_source_to_the_target_as_t0_grows(diffusion, labelled):
    zeros, ones = torch.zeros(1000, dtype=torch.long), torch.ones(1000, dtype=torch.long)
    source = labelled.sample(1000, seeded(32), style=zeros, content=zeros)
    kept = style_transfer(diffusion, labelled, source, 0.05, generator=seeded(33), style=zeros, content=zeros).x0
    assert (kept - source).abs().mean().item() < 0.15  # same labels, little noise: the clip survives
    x_means = [style_transfer(diffusion, labelled, source, t0, generator=seeded(33), style=ones,
                              content=zeros).x0[:, 0].mean().item() for t0 in (0.05, 0.3, 0.6, 1.0)]
    assert x_means == sorted(x_means) and x_means[0] < -1.5 and x_means[-1] == pytest.approx(2.0, abs=0.06)
    ddpm = style_transfer(diffusion, labelled, source[:300], 0.6, sampler="ddpm", generator=seeded(34),
                          style=ones[:300], content=zeros[:300])
    assert len(ddpm.timesteps) == diffusion.start_step(0.6) + 1 == 600
    assert 1.5 < ddpm.x0[:, 0].mean().item() < x_means[-1]  # some of the source survives t0 = 0.6
    half_chain = style_transfer(diffusion, labelled, source, 0.5, sampling_steps=50, style=ones, content=zeros)
    assert len(half_chain.timesteps) == 25


def test_inversion_transfer_moves_the_clip_to_the_target_style(diffusion, labelled):
    style0, content0 = torch.zeros(300, dtype=torch.long), torch.zeros(300, dtype=torch.long)
    x0 = labelled.sample(300, seeded(35), style=style0, content=content0)
    source = dict(style=style0, content=content0)
    same = style_transfer(diffusion, labelled, x0, 1.0, sampling_steps=200, source=source, **source).x0
    assert (same - x0).abs().max().item() < 0.1
    # each label pair picks one Gaussian, and DDIM moves every Gaussian's points alike, so with an
    # exact inversion (refine) the transfer is one shift by the change of mean (less a sliver: the
    # sqrt(alpha_bar_T) * mean signal left in x_T)
    target = dict(style=torch.ones(300, dtype=torch.long), content=content0)
    moved = style_transfer(diffusion, labelled, x0, 1.0, sampling_steps=100, source=source, refine=2, **target).x0
    shift = moved - x0
    assert shift.std(0).max().item() < 1e-3
    np.testing.assert_allclose(shift.mean(0).numpy(), [4.0, 0.0], atol=0.02)
    half = style_transfer(diffusion, labelled, x0, 0.5, sampling_steps=100, source=source, refine=2, **target).x0 - x0
    assert half.std(0).max().item() < 1e-3 and 2.0 < half[:, 0].mean().item() < shift[:, 0].mean().item()


def test_one_clip_is_inverted_once_and_regenerated_for_every_target_row(diffusion, labelled):
    x0 = labelled.sample(1, seeded(36), style=torch.tensor([0]), content=torch.tensor([0]))
    source = dict(style=torch.tensor([0]), content=torch.tensor([0]))
    targets = dict(style=torch.tensor([0, 1, 1]), content=torch.tensor([0, 0, 1]))
    calls = []
    counting = lambda x, t, **cond: calls.append(len(x)) or labelled(x, t, **cond)  # noqa: E731
    counting.prediction = labelled.prediction
    once = style_transfer(diffusion, counting, x0, 0.5, sampling_steps=20, source=source, **targets).x0
    inversion_calls = calls[: calls.index(3)]
    assert inversion_calls and set(inversion_calls) == {1}  # the inversion ran on the one clip
    copies = style_transfer(diffusion, labelled, x0.expand(3, -1), 0.5, sampling_steps=20,
                            source={k: v.expand(3) for k, v in source.items()}, **targets).x0
    torch.testing.assert_close(once, copies)


def test_style_transfer_names_a_bad_t0_and_sampler(diffusion, labelled):
    with pytest.raises(SmlibError, match="t0"):
        style_transfer(diffusion, labelled, torch.zeros(2, 2), 1.5)
    with pytest.raises(SmlibError, match="sampler must be 'ddim' or 'ddpm', got 'euler'"):
        style_transfer(diffusion, labelled, torch.zeros(2, 2), 0.5, sampler="euler")



# ----------------------------------------------------------------------------------- long transfers


def test_transfer_windows_cover_the_clip_with_the_overlap():
    assert editing.transfer_windows(64, 64, 16) == [(0, 64)]
    assert editing.transfer_windows(150, 64, 16) == [(0, 64), (48, 112), (96, 150)]
    assert editing.transfer_windows(118, 64, 16, shortest=32) == [(0, 64), (48, 112), (86, 118)]
    with pytest.raises(SmlibError, match="overlap=64"):
        editing.transfer_windows(100, 64, 64)


def test_a_long_clip_is_transferred_in_windows_the_model_was_built_for(run, clips, monkeypatch):
    source = np.concatenate([clips["neutral_01_000"], clips["old_13_000"], clips["angry_18_000"]])
    lengths = []
    forward = type(run.model).forward

    def recording(self, x_t, t, **cond):
        lengths.append(x_t.shape[-1])
        return forward(self, x_t, t, **cond)

    monkeypatch.setattr(type(run.model), "forward", recording)
    out = editing.transfer(run, source, ["old", "proud"], 0.5, content="walk", source_style="neutral",
                           sampling_steps=4, window=48, overlap=12)
    T = len(source)
    assert out.shape == (2, T, 132) and np.isfinite(out).all()
    spans = editing.transfer_windows(T, 48, 12, 2 * run.config.model.time_multiple)
    assert len(spans) > 3 and max(lengths) == 48 and sorted(set(lengths)) == sorted({b - a for a, b in spans})
    for channel in (124, 126, 127):  # the path and facing of the whole take are kept
        assert np.array_equal(out[:, :, channel], np.broadcast_to(source[:, channel], (2, T)))
    lengths.clear()
    whole = editing.transfer(run, source, "old", 0.5, content="walk", sampling_steps=4, window=T)
    assert set(lengths) == {T} and whole.shape == (1, T, 132)


# ----------------------------------------------------------------------------------- on the floor


def _lowest_toe(features: np.ndarray) -> float:
    from smlib.features import joint_positions

    return float(joint_positions(features)[..., [5, 10], 1].min())


def test_every_edit_stands_on_the_floor(run, bvh_dir, clips):
    from smlib.sampling import generate

    source = clips["neutral_01_000"]
    outputs = {
        "transfer": lambda **k: editing.transfer(run, bvh_dir / SOURCE, "old", sampling_steps=4, **k),
        "follow_path": lambda **k: editing.follow_path(run, source[:, [124, 126]], sampling_steps=4, **k),
        "generate_long": lambda **k: editing.generate_long(run, "old", "walk", 100, window=48, overlap=12,
                                                           sampling_steps=3, **k).features,
        "generate": lambda **k: generate(run, "old", "walk", 2, sampling_steps=4, **k),
    }
    for name, make in outputs.items():
        raw, placed = make(floor=False), make()
        assert _lowest_toe(placed) >= -1e-6, name
        assert not np.allclose(raw[..., 125], placed[..., 125]), name  # the network's own heights are not on it
        np.testing.assert_array_equal(np.delete(raw, 125, -1), np.delete(placed, 125, -1), err_msg=name)
    filled = editing.inbetween(run, bvh_dir / SOURCE, 8, 8, sampling_steps=4)
    assert np.array_equal(filled[0, :8], source[:8]) and np.array_equal(filled[0, -8:], source[-8:])
    assert _lowest_toe(filled[:, 24:-24]) >= -1e-6


# ----------------------------------------------------------------------------------- far from the data


def test_a_clip_far_from_the_training_clips_is_warned_about_and_a_xia_clip_is_not(xia, bvh_dir):
    import warnings

    from smlib.rotations import quat_mul

    run = tiny_run(xia.normalizer, prediction="x0", preconditioning="edm", root_frame="local")  # the data's z-scores
    familiarity = editing.Familiarity.fit(run, xia)
    assert 0 < familiarity.heldout_median < familiarity.threshold
    heldout = [c for c, h in zip(xia.clips, xia.clip_heldout) if h][0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert familiarity.check(run, heldout) <= familiarity.threshold
        editing.transfer(run, bvh_dir / SOURCE, "old", sampling_steps=2, familiarity=familiarity)
    pitched = heldout.copy()  # the whole body tipped 80 degrees forward: no Xia clip moves so
    tilt = np.array([np.cos(0.7), np.sin(0.7), 0.0, 0.0])
    pitched[:, :4] = quat_mul(np.broadcast_to(tilt, pitched[:, :4].shape), pitched[:, :4])
    with pytest.warns(UserWarning, match="the clip lies far from the training clips .*may not keep the clip"):
        distance = familiarity.check(run, pitched)
    assert distance > 1.5 * familiarity.threshold
