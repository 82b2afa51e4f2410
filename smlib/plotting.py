"""Stick figures, animations and filmstrips of motion clips (matplotlib), saved as GIF or MP4.

Every function takes a *clip* in any of three forms:

- a ``Motion`` (drawn by forward kinematics),
- raw features ``[T, 132]`` or ``[T, 128]`` (decoded with ``features_to_motion``),
- global joint positions ``[T, J, 3]`` (drawn as they are).

The world is Y-up; matplotlib's 3-D axes are Z-up, so a world point ``(x, y, z)`` is drawn at
``(x, -z, y)``. That is a proper rotation (no mirror image), and a character facing world +Z
faces matplotlib's default camera. Left limbs are red, right limbs blue, planted feet orange.

``to_jshtml``, ``save_gif`` and ``save_mp4`` play or save these animations anywhere; for a
rotatable 3-D player in JupyterLab see ``smlib.viewer``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter
from matplotlib.figure import Figure

from smlib.errors import SmlibError
from smlib.features import features_to_motion
from smlib.skeleton import FOOT_JOINTS, JOINT_NAMES, PARENTS

LEFT_COLOR, RIGHT_COLOR, CONTACT_COLOR = "#c0392b", "#2b4c7e", "#f39c12"
PATH_COLOR, FLOOR_LIGHT, FLOOR_DARK = "#7f8c8d", "#f4f6f7", "#dde3e8"
# matplotlib >= 3.10 can hide what falls outside the view box (3-D axes do not clip otherwise).
_CLIP = {"axlim_clip": True} if tuple(int(v) for v in matplotlib.__version__.split(".")[:2]) >= (3, 10) else {}


# ------------------------------------------------------------------------------ clip inputs
def clip_positions(clip: Any, parents: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions ``[T, J, 3]`` and parent indices ``[J]`` of a clip in any form."""
    if hasattr(clip, "world_positions"):
        return np.asarray(clip.world_positions(), dtype=np.float64), np.asarray(clip.parents)
    array = clip.detach().cpu().numpy() if hasattr(clip, "detach") else np.asarray(clip)
    if array.ndim == 2 and array.shape[1] in (128, 132):
        return clip_positions(features_to_motion(array))
    if array.ndim == 3 and array.shape[2] == 3:
        if parents is None:
            if array.shape[1] != len(PARENTS):
                raise SmlibError(f"positions of {array.shape[1]} joints need `parents` "
                                 f"(only the {len(PARENTS)}-joint CMU skeleton is known)")
            parents = PARENTS
        return array.astype(np.float64), np.asarray(parents)
    raise SmlibError(f"cannot draw a clip of shape {array.shape}: expected a Motion, features "
                     "[T, 132|128] or positions [T, J, 3]")


def clip_contacts(clip: Any) -> np.ndarray | None:
    """Foot contacts ``[T, 4]`` (bool) when the clip is a ``[T, 132]`` feature array, else None."""
    if hasattr(clip, "world_positions"):
        return None
    array = clip.detach().cpu().numpy() if hasattr(clip, "detach") else np.asarray(clip)
    return array[:, 128:132] >= 0.5 if array.ndim == 2 and array.shape[1] == 132 else None


def to_z_up(points: np.ndarray) -> np.ndarray:
    """World Y-up ``[..., 3]`` -> Z-up ``[..., 3]`` (matplotlib, plotly): ``(x, y, z) -> (x, -z, y)``."""
    return np.stack([points[..., 0], -points[..., 2], points[..., 1]], axis=-1)


def bone_colors(parents: np.ndarray) -> list[str]:
    """Colour of the bone ending at each joint ``[J]``: left limbs red, right limbs and the spine blue."""
    if len(parents) != len(JOINT_NAMES):
        return [RIGHT_COLOR] * len(parents)
    left = ("Left", "LHip", "LThumb")
    return [LEFT_COLOR if name.startswith(left) else RIGHT_COLOR for name in JOINT_NAMES]


# ------------------------------------------------------------------------------ the scene
class _Scene:
    """Framing of one clip in matplotlib coordinates: floor height, body height, path bounds."""

    def __init__(self, positions: np.ndarray):
        points = to_z_up(positions)  # [T, J, 3]
        self.floor = float(points[..., 2].min())
        self.height = max(float(points[..., 2].max()) - self.floor, 1e-6)
        self.root = points[:, 0, :2]  # [T, 2] ground track
        self.low, self.high = points[..., :2].reshape(-1, 2).min(0), points[..., :2].reshape(-1, 2).max(0)

    def window(self, centre: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal (low, high) limits: the whole clip, or a body-sized window around ``centre``."""
        if centre is None:
            middle, half = (self.low + self.high) / 2, (self.high - self.low) / 2
            half = np.maximum(half + 0.15 * self.height, 0.45 * self.height)
        else:
            middle, half = centre, np.full(2, 0.6 * self.height)
        return middle - half, middle + half

    def apply(self, ax, centre: np.ndarray | None = None) -> None:
        low, high = self.window(centre)
        top = self.floor + 1.1 * self.height
        ax.set_xlim(low[0], high[0]), ax.set_ylim(low[1], high[1]), ax.set_zlim(self.floor, top)
        ax.set_box_aspect((high[0] - low[0], high[1] - low[1], top - self.floor), zoom=1.25)

    def draw_floor(self, ax, follow: bool) -> None:
        """A checkerboard floor under the whole path (tiles outside the view are hidden), so motion shows."""
        low, high = self.window()
        if follow:
            low, high = low - 0.6 * self.height, high + 0.6 * self.height
        step = self.height / 5
        xs = np.arange(np.ceil(low[0] / step), np.floor(high[0] / step) + 1) * step
        ys = np.arange(np.ceil(low[1] / step), np.floor(high[1] / step) + 1) * step
        grid_x, grid_y = np.meshgrid(xs, ys)
        checker = (np.add.outer(np.arange(len(ys) - 1), np.arange(len(xs) - 1)) % 2).astype(bool)
        colors = np.where(checker[..., None], matplotlib.colors.to_rgba(FLOOR_DARK), matplotlib.colors.to_rgba(FLOOR_LIGHT))
        ax.plot_surface(grid_x, grid_y, np.full_like(grid_x, self.floor), facecolors=colors, shade=False,
                        linewidth=0, antialiased=False, zorder=0, **_CLIP)

    def side_azimuth(self) -> float:
        """Camera azimuth (degrees) looking at the path from its side, so a walk crosses the picture."""
        travel = self.root[-1] - self.root[0]
        if np.linalg.norm(travel) < 0.2 * self.height:
            return -60.0
        return float(np.degrees(np.arctan2(travel[1], travel[0]))) - 90.0


def _prepare_axes(ax, scene: _Scene, title: str | None, floor: bool, follow: bool) -> None:
    ax.set_axis_off()
    ax.computed_zorder = False  # draw in zorder: the floor first, the figure on top
    if floor:
        scene.draw_floor(ax, follow)
    scene.apply(ax, scene.root[0] if follow else None)
    if title:
        ax.set_title(title, fontsize=9, pad=0)


# ------------------------------------------------------------------------------ drawing
def _bone_groups(parents: np.ndarray) -> dict[str, np.ndarray]:
    """Bones ``[n, 2]`` (parent, child) per colour: each colour is drawn as one broken polyline."""
    colors = bone_colors(parents)
    groups: dict[str, list[tuple[int, int]]] = {}
    for j, p in enumerate(parents):
        if p >= 0:
            groups.setdefault(colors[j], []).append((int(p), j))
    return {color: np.array(bones) for color, bones in groups.items()}


def _polyline(pose: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """``[3 n, 3]`` matplotlib points: parent, child, NaN (a break) for each bone."""
    points = to_z_up(pose)[bones]  # [n, 2, 3]
    gaps = np.full((len(bones), 1, 3), np.nan)
    return np.concatenate([points, gaps], axis=1).reshape(-1, 3)


def plot_pose(
    ax,
    positions: np.ndarray,
    parents: Sequence[int],
    *,
    color: Any = None,
    alpha: float = 1.0,
    contacts: np.ndarray | None = None,
    linewidth: float = 2.0,
    floor: bool = False,
    root_path: np.ndarray | None = None,
) -> list:
    """Draw one pose ``[J, 3]`` (world, Y-up) as a stick figure on a 3-D axis; returns the bone artists.

    Bones are drawn as one line per colour (left limbs red, right blue, unless ``color`` is
    given; few artists keep animations fast). With ``contacts [4]`` the planted feet get an
    orange dot (the last artist). ``floor=True`` frames the axis around the pose (and
    ``root_path``) and draws the floor under it; ``root_path [T, 3]`` (e.g. ``positions[:, 0]``
    of the whole clip) is drawn dashed on the floor.
    """
    pose = np.asarray(positions, dtype=np.float64)
    if floor or root_path is not None:
        points = pose if root_path is None else np.concatenate([pose, np.asarray(root_path, dtype=np.float64)])
        scene = _Scene(points[None])
        scene.floor = float(to_z_up(pose)[:, 2].min())
        if floor:
            _prepare_axes(ax, scene, None, True, False)
        if root_path is not None:
            track = to_z_up(np.asarray(root_path, dtype=np.float64))
            ax.plot(track[:, 0], track[:, 1], np.full(len(track), scene.floor), "--", color=PATH_COLOR, lw=1,
                    zorder=1, **_CLIP)
    groups = list(_bone_groups(np.asarray(parents)).items())
    if color is not None:
        groups = [(color, np.concatenate([bones for _, bones in groups]))]
    lines = []
    for group_color, bones in groups:
        (line,) = ax.plot(*_polyline(pose, bones).T, color=group_color, alpha=alpha, lw=linewidth,
                          solid_capstyle="round", zorder=3)
        lines.append(line)
    if contacts is not None:
        feet = to_z_up(pose[list(FOOT_JOINTS)])[np.asarray(contacts) >= 0.5]
        (dots,) = ax.plot(*feet.T, "o", color=CONTACT_COLOR, ms=4, alpha=alpha, zorder=4)
        lines.append(dots)
    return lines


def plot_root_path(ax, positions: np.ndarray) -> None:
    """The root's ground track, dashed on the floor (the lowest point of the clip)."""
    path = to_z_up(np.asarray(positions)[:, 0])
    ax.plot(path[:, 0], path[:, 1], np.full(len(path), to_z_up(positions)[..., 2].min()), "--",
            color=PATH_COLOR, lw=1, zorder=1, **_CLIP)


class _Panel:
    """The artists of one animated clip on one axis."""

    def __init__(self, ax, clip: Any, title: str | None, floor: bool, root_path: bool, follow: bool | None,
                 linewidth: float):
        self.ax = ax
        self.positions, self.parents = clip_positions(clip)
        self.contacts = clip_contacts(clip)
        self.scene = _Scene(self.positions)
        if follow is None:  # follow the character when its path is much wider than it is tall
            follow = bool(((self.scene.high - self.scene.low) > 1.5 * self.scene.height).any())
        self.follow = follow
        _prepare_axes(ax, self.scene, title, floor, follow)
        if root_path:
            plot_root_path(ax, self.positions)
        self.groups = list(_bone_groups(self.parents).values())
        self.lines = plot_pose(ax, self.positions[0], self.parents, linewidth=linewidth,
                               contacts=None if self.contacts is None else self.contacts[0])

    def __len__(self) -> int:
        return len(self.positions)

    def update(self, frame: int) -> list:
        frame = min(frame, len(self) - 1)  # shorter clips hold their last pose
        for line, bones in zip(self.lines, self.groups):
            line.set_data_3d(*_polyline(self.positions[frame], bones).T)
        if self.contacts is not None:
            feet = to_z_up(self.positions[frame][list(FOOT_JOINTS)])[self.contacts[frame]]
            self.lines[-1].set_data_3d(*feet.T)
        if self.follow:
            self.scene.apply(self.ax, self.scene.root[frame])
        return self.lines


# ------------------------------------------------------------------------------ animations
def animate_grid(
    clips: Sequence[Any],
    titles: Sequence[str] | None = None,
    ncols: int = 4,
    *,
    fps: int = 30,
    stride: int = 1,
    size: float = 2.2,
    dpi: int = 72,
    floor: bool = True,
    root_path: bool = True,
    follow: bool | None = None,
    linewidth: float = 1.5,
    row_labels: Sequence[str] | None = None,
    column_labels: Sequence[str] | None = None,
) -> FuncAnimation:
    """Animate several clips side by side (e.g. the 8 styles of one content), ``ncols`` per row.

    Every ``stride``-th frame is drawn; clips shorter than the longest hold their last pose.
    ``follow`` moves the camera with the character (default: when its path is wide).
    ``row_labels`` / ``column_labels`` name each row and column once (e.g. styles down the side,
    contents along the top) instead of a title per panel. The figure is closed, so a notebook
    shows only the player (``to_jshtml``).
    """
    if len(clips) == 0:
        raise SmlibError("animate_grid needs at least one clip")
    if titles is not None and len(titles) != len(clips):
        raise SmlibError(f"got {len(titles)} titles for {len(clips)} clips")
    ncols = max(1, min(ncols, len(clips)))
    nrows = -(-len(clips) // ncols)
    for name, labels, count in (("row_labels", row_labels, nrows), ("column_labels", column_labels, ncols)):
        if labels is not None and len(labels) != count:
            raise SmlibError(f"got {len(labels)} {name} for a grid of {nrows} rows and {ncols} columns")
    fig = plt.figure(figsize=(size * ncols, size * nrows), dpi=dpi)
    panels = []
    for i, clip in enumerate(clips):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        panels.append(_Panel(ax, clip, None if titles is None else titles[i], floor, root_path, follow, linewidth))
    labelled = row_labels is not None or column_labels is not None
    left = 0.06 if row_labels is not None else 0
    top = 0.95 if titles or column_labels is not None else 1
    fig.subplots_adjust(left=left, right=1, bottom=0, top=top, wspace=0, hspace=0.05)
    if labelled:
        for col, label in enumerate(column_labels or []):
            fig.text(left + (col + 0.5) * (1 - left) / ncols, 0.985, label, ha="center", va="top", fontsize=10)
        for row, label in enumerate(row_labels or []):
            fig.text(0.005, top - (row + 0.5) * top / nrows, label, ha="left", va="center", rotation=90, fontsize=10)
    frames = range(0, max(len(p) for p in panels), max(1, stride))

    def update(frame: int) -> list:
        return [line for panel in panels for line in panel.update(frame)]

    anim = FuncAnimation(fig, update, frames=frames, interval=1000 * max(1, stride) / fps, blit=False)
    anim.fps = fps / max(1, stride)  # frames per second of the drawn frames, for save_gif
    plt.close(fig)
    return anim


def animate(clip: Any, title: str | None = None, **kwargs: Any) -> FuncAnimation:
    """Animate one clip; keyword arguments as for ``animate_grid`` (``fps``, ``stride``, ``size``, ``follow`` ...)."""
    kwargs.setdefault("size", 3.5)
    return animate_grid([clip], None if title is None else [title], ncols=1, **kwargs)


def frame_count(anim: FuncAnimation) -> int:
    """How many frames an animation will draw."""
    return len(list(anim.new_frame_seq()))


def to_jshtml(anim: FuncAnimation, embed_limit_mb: float = 20.0) -> Any:
    """The animation as an inline JavaScript player: ``IPython.display.HTML`` (or the HTML text without IPython)."""
    matplotlib.rcParams["animation.embed_limit"] = embed_limit_mb
    html = anim.to_jshtml(default_mode="loop")
    try:
        from IPython.display import HTML
    except ImportError:  # pragma: no cover - IPython ships with Jupyter
        return html
    return HTML(html)


def _save_atomically(anim: FuncAnimation, path: Path, writer: Any, dpi: int | None) -> Path:
    """Write the animation to a temporary file beside ``path``, then move it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(handle)
    try:
        anim.save(temporary, writer=writer, dpi=dpi)
        os.replace(temporary, path)
    finally:
        Path(temporary).unlink(missing_ok=True)
    return path


def save_gif(anim: FuncAnimation, path: str | Path, fps: float | None = None, dpi: int | None = None) -> Path:
    """Write the animation as a GIF with Pillow (no ffmpeg needed); returns the path.

    ``fps`` defaults to the animation's own playback rate (30 fps / stride for ``animate``).
    The file appears only once complete (written to a temporary file, then renamed).
    """
    fps = fps if fps is not None else getattr(anim, "fps", 10)
    return _save_atomically(anim, Path(path), PillowWriter(fps=fps), dpi)


def save_mp4(anim: FuncAnimation, path: str | Path, fps: float | None = None, dpi: int | None = None) -> Path:
    """Write the animation as an H.264 MP4 (yuv420p, plays in browsers and editors); returns the path.

    Uses the ffmpeg binary that the ``imageio-ffmpeg`` package ships, so no system ffmpeg is
    needed. ``fps`` defaults to the animation's own playback rate, as for ``save_gif``; the
    frame size is rounded to even pixels (H.264 needs it). The file appears only once complete.
    """
    import imageio_ffmpeg

    fps = fps if fps is not None else getattr(anim, "fps", 10)
    with matplotlib.rc_context({"animation.ffmpeg_path": imageio_ffmpeg.get_ffmpeg_exe()}):
        writer = FFMpegWriter(fps=fps, codec="h264", extra_args=["-pix_fmt", "yuv420p"])
        return _save_atomically(anim, Path(path), writer, dpi)


# ------------------------------------------------------------------------------ static figures
def filmstrip(
    clip: Any,
    n_frames: int = 6,
    *,
    title: str | None = None,
    overlay: bool = True,
    size: float = 2.5,
    dpi: int = 100,
    cmap: str = "viridis",
) -> Figure:
    """A static figure of ``n_frames`` evenly spaced poses of one clip, for papers and READMEs.

    ``overlay=True`` draws them in one scene along the root path, seen from the side and
    coloured from early (dark) to late (light); otherwise each pose gets its own panel in a row.
    """
    positions, parents = clip_positions(clip)
    frames = np.linspace(0, len(positions) - 1, max(1, n_frames)).round().astype(int)
    colors = plt.get_cmap(cmap)(np.linspace(0.05, 0.85, len(frames)))
    scene = _Scene(positions)
    if overlay:
        fig = plt.figure(figsize=(2.4 * size, size), dpi=dpi)
        ax = fig.add_subplot(projection="3d")
        _prepare_axes(ax, scene, title, True, False)
        plot_root_path(ax, positions)
        for frame, color in zip(frames, colors):
            plot_pose(ax, positions[frame], parents, color=color)
        ax.view_init(elev=12, azim=scene.side_azimuth())
        fig.subplots_adjust(left=0, right=1, bottom=0, top=1)
        return fig
    fig = plt.figure(figsize=(size * len(frames), size), dpi=dpi)
    for i, frame in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), i + 1, projection="3d")
        _prepare_axes(ax, scene, f"frame {frame}", True, True)
        scene.apply(ax, scene.root[frame])
        plot_pose(ax, positions[frame], parents)
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.85 if title else 0.92, wspace=0)
    return fig
