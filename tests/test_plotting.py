import gc
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PIL import Image  # noqa: E402

from smlib.bvh import read_bvh  # noqa: E402
from smlib.errors import SmlibError  # noqa: E402
from smlib.features import features_to_motion, motion_to_features  # noqa: E402
from smlib.plotting import (  # noqa: E402
    animate,
    animate_grid,
    clip_positions,
    filmstrip,
    frame_count,
    plot_pose,
    save_gif,
    save_mp4,
    to_jshtml,
)
from smlib.skeleton import PARENTS  # noqa: E402


def frames_of(build) -> int:
    """Frame count of an animation built only to be counted (never drawn: silence matplotlib's warning)."""
    anim = build()
    n = frame_count(anim)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        del anim
        gc.collect()
    return n


@pytest.fixture(scope="module")
def clip(bvh_dir):
    return motion_to_features(read_bvh(bvh_dir / "neutral_01_000.bvh"))[:12]


def test_every_clip_form_gives_the_same_positions(clip):
    from_features, parents = clip_positions(clip)
    from_motion, _ = clip_positions(features_to_motion(clip))
    from_positions, _ = clip_positions(from_motion)
    assert from_features.shape == (12, 31, 3) and np.array_equal(parents, PARENTS)
    assert np.allclose(from_features, from_motion) and np.allclose(from_positions, from_motion)
    assert np.allclose(clip_positions(clip[:, :128])[0], from_motion)
    with pytest.raises(SmlibError, match="parents"):
        clip_positions(np.zeros((5, 7, 3)))
    with pytest.raises(SmlibError, match=r"\[T, 132\|128\]"):
        clip_positions(np.zeros((5, 17)))


def test_plot_pose_draws_every_bone_with_world_y_up(clip):
    positions, parents = clip_positions(clip)
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    lines = plot_pose(ax, positions[0], parents, contacts=np.array([1, 1, 0, 0]))
    assert len(lines) == 3  # left bones, right and centre bones, planted-foot dots
    left, right = (np.stack(line.get_data_3d(), -1) for line in lines[:2])
    assert np.isnan(left[:, 0]).sum() == 12 and np.isnan(right[:, 0]).sum() == 18  # 30 bones, one break each
    head = positions[0, 16]
    assert np.isclose(right, [head[0], -head[2], head[1]]).all(-1).any()  # matplotlib z is world y (up)
    dots = np.stack(lines[2].get_data_3d(), -1)
    assert np.allclose(dots[:, 2], positions[0, [4, 5], 1])  # the two left (planted) foot joints
    ax = fig.add_subplot(projection="3d")
    lines = plot_pose(ax, positions[5], parents, floor=True, root_path=positions[:, 0])
    assert len(lines) == 2 and len(ax.collections) == 1  # bones; the floor
    path = np.stack(ax.lines[0].get_data_3d(), -1)  # drawn before the bones
    assert len(path) == 12 and np.allclose(path[:, 2], positions[5, :, 1].min())  # dashed root track on the floor
    assert ax.get_zlim()[0] == pytest.approx(positions[5, :, 1].min())
    plt.close(fig)


def test_animate_has_one_frame_per_clip_frame_and_grid_uses_the_longest(clip):
    assert frames_of(lambda: animate(clip, title="neutral walk")) == 12
    assert frames_of(lambda: animate(clip, stride=3)) == 4

    def grid():
        anim = animate_grid([clip, clip[:5], clip_positions(clip)[0][:8]], ["a", "b", "c"], ncols=2)
        assert len(anim._fig.axes) == 3
        anim._func(11)  # shorter clips hold their last pose instead of failing
        return anim

    assert frames_of(grid) == 12
    with pytest.raises(SmlibError, match="titles"):
        animate_grid([clip, clip], ["only one"])


def test_gif_is_written_with_every_frame(clip, tmp_path):
    path = save_gif(animate(clip[:6], size=1.5, dpi=40), tmp_path / "walk.gif")
    with Image.open(path) as image:
        assert image.format == "GIF" and image.n_frames == 6


def test_mp4_is_h264_with_every_frame_and_written_atomically(clip, tmp_path, monkeypatch):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    anim = animate_grid([clip[:9], clip[:5]], ncols=2, size=1.5, dpi=41)  # 123 x 61.5 px: odd sizes
    path = save_mp4(anim, tmp_path / "out" / "walk.mp4")
    assert path.read_bytes()[4:8] == b"ftyp"  # an ISO media file
    frames = imageio_ffmpeg.read_frames(str(path))
    meta = next(frames)
    assert meta["codec"] == "h264" and meta["fps"] == pytest.approx(30.0)
    assert meta["size"][0] % 2 == 0 and meta["size"][1] % 2 == 0  # H.264 needs even sizes
    assert sum(1 for _ in frames) == 9
    assert sorted(p.name for p in path.parent.iterdir()) == ["walk.mp4"]  # no temporary file left
    # A failed write leaves the previous file in place and no temporary file behind.
    before = path.read_bytes()

    def fail(filename, *args, **kwargs):
        Path(filename).write_bytes(b"half a movie")
        raise RuntimeError("disk full")

    monkeypatch.setattr(anim, "save", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        save_mp4(anim, path)
    assert path.read_bytes() == before and sorted(p.name for p in path.parent.iterdir()) == ["walk.mp4"]
    slow = save_mp4(animate(clip[:6], size=1.5, dpi=40), tmp_path / "slow.mp4", fps=10)
    assert next(imageio_ffmpeg.read_frames(str(slow)))["fps"] == pytest.approx(10.0)


def test_jshtml_and_filmstrip(clip):
    html = to_jshtml(animate(clip[:3], size=1.5, dpi=40))
    assert "<script" in getattr(html, "data", html)
    fig = filmstrip(clip, n_frames=4)
    assert len(fig.axes) == 1 and len(fig.axes[0].lines) == 4  # 4 one-colour poses, spread apart: no root path
    fig_row = filmstrip(clip, n_frames=3, overlay=False)
    assert len(fig_row.axes) == 3
    plt.close("all")


def test_plot_architecture_draws_every_path_of_the_config():
    from smlib.models import ModelConfig
    from smlib.plotting import plot_architecture
    from smlib.recipe import TrainConfig

    def texts(fig):
        return " | ".join(t.get_text() for ax in fig.axes for t in ax.texts) + " | " + fig.axes[0].get_title()

    cfg = TrainConfig.preset("cpu").model  # EDM + filter, local root steps
    drawn = texts(plot_architecture(cfg))
    for part in ("x c_in", "c_skip x_t + c_out F", "stem", "[32, 32]", "[64, 16]", "[128, 8]", "skip (concat)",
                 "self-attention", "FiLM", f"{cfg.skip_kernel} taps per channel", "prediction head", "root head",
                 "root velocity [4, 31]", "forward, up, left, turn", "contact logits [4, 32]", "1,381,884 parameters",
                 "null = 8", "null = 6"):
        assert part in drawn, part
    plt.close("all")

    plain = ModelConfig.preset("gpu", multitask=False, skip_kernel=0, mid_attention=False, attention_levels=(1,))
    fig, ax = plt.subplots()
    assert plot_architecture(plain, ax=ax) is fig
    drawn = texts(fig)
    assert "[128, 32]" in drawn and "[512, 8]" in drawn and "2x ResBlock" in drawn and "eps-hat" in drawn
    assert "+ self-attention" in drawn and "middle: ResBlock, ResBlock" in drawn
    for absent in ("root head", "contact head", "taps", "c_in", "c_skip"):
        assert absent not in drawn, absent
    plt.close("all")


def _smallest_text_pixels(fig) -> float:
    """The height in pixels (font size in pt x dpi / 72) of the smallest visible text of ``fig``."""
    import matplotlib.text

    sizes = [t.get_fontsize() for t in fig.findobj(matplotlib.text.Text) if t.get_visible() and t.get_text().strip()]
    assert sizes, "the figure has no text"
    return min(sizes) * fig.dpi / 72


@pytest.mark.parametrize("dpi", [40, 72, 100])
def test_every_text_of_the_clip_figures_is_at_least_10_px_at_their_dpi(clip, dpi):
    from smlib.plotting import MIN_TEXT_PIXELS

    figures = [filmstrip(clip, n_frames=3, title="a walk", dpi=dpi),
               filmstrip(clip, n_frames=3, title="a walk", overlay=False, dpi=dpi)]
    for labels in ({"titles": ["a", "b"]}, {"column_labels": ["neutral", "proud"], "row_labels": ["walk"]}):
        anim = animate_grid([clip[:2], clip[:2]], ncols=2, size=1.4, dpi=dpi, **labels)
        figures.append(anim._fig)
        anim._draw_was_started = True  # never drawn: no warning when it is collected
    for fig in figures:
        assert _smallest_text_pixels(fig) >= MIN_TEXT_PIXELS
    plt.close("all")


def test_every_text_of_the_architecture_diagram_is_at_least_10_px():
    from smlib.plotting import MIN_TEXT_PIXELS, plot_architecture
    from smlib.recipe import TrainConfig

    fig = plot_architecture(TrainConfig.preset("cpu").model)
    assert _smallest_text_pixels(fig) >= MIN_TEXT_PIXELS
    plt.close(fig)


def test_filmstrip_poses_stand_apart_even_when_the_clip_barely_moves(clip):
    from smlib.plotting import _spread_apart

    positions, _ = clip_positions(clip)
    standing = np.repeat(positions[:1], 6, axis=0)  # one pose held: every copy would stand on the first
    poses = _spread_apart(standing, np.arange(0, 6, 2))
    along = poses[..., 0]  # no travel: spread along x
    assert np.all(along[1:].min(1) > along[:-1].max(1))
    assert np.allclose(poses[..., 1], standing[[0, 2, 4], :, 1])  # heights unchanged
    far = positions.copy()
    far[:, :, 0] += np.arange(len(far))[:, None] * 100.0  # strides far longer than a body
    assert np.allclose(_spread_apart(far, np.array([0, 5, 11])), far[[0, 5, 11]])  # already apart: unmoved


@pytest.mark.parametrize("dpi", [40, 72])
def test_animate_grid_labels_fit_the_figure_and_do_not_overlap(clip, dpi):
    import matplotlib.text

    for labels in ({"titles": ["source: neutral", "old\nt0 = 0.5", "proud\nt0 = 0.5"]},
                   {"column_labels": ["neutral", "proud", "strutting"], "row_labels": ["walk"]}):
        anim = animate_grid([clip[:2]] * 3, ncols=3, size=2.3, dpi=dpi, **labels)  # 92 px panels at 40 dpi
        fig = anim._fig
        fig.canvas.draw()
        anim._draw_was_started = True
        boxes = [t.get_window_extent() for t in fig.findobj(matplotlib.text.Text) if t.get_visible() and t.get_text()]
        assert len(boxes) == 3 + ("row_labels" in labels)
        for i, box in enumerate(boxes):
            assert box.x0 >= -1 and box.y0 >= -1 and box.x1 <= fig.bbox.x1 + 1 and box.y1 <= fig.bbox.y1 + 1, box
            assert not any(box.overlaps(other) for other in boxes[i + 1:]), labels
        plt.close(fig)
