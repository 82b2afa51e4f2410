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

from pathlib import Path
from typing import Any, Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter
from matplotlib.figure import Figure

from smlib.errors import SmlibError
from smlib.files import atomic_destination
from smlib.features import features_to_motion
from smlib.layout import CONTACT_CHANNELS, N_FEATURES, N_MOTION
from smlib.skeleton import FOOT_JOINTS, JOINT_NAMES, PARENTS

__all__ = [
    "LEFT_COLOR", "RIGHT_COLOR", "CONTACT_COLOR", "PATH_COLOR", "FLOOR_LIGHT", "FLOOR_DARK", "clip_positions",
    "clip_contacts", "to_z_up", "bone_colors", "plot_pose", "plot_root_path", "animate_grid", "animate",
    "frame_count", "to_jshtml", "save_gif", "save_mp4", "filmstrip", "plot_architecture", "MIN_TEXT_PIXELS",
    "TITLE_POINTS", "ARCHITECTURE_DPI", "text_points",
]

LEFT_COLOR, RIGHT_COLOR, CONTACT_COLOR = "#c0392b", "#2b4c7e", "#f39c12"
PATH_COLOR, FLOOR_LIGHT, FLOOR_DARK = "#7f8c8d", "#f4f6f7", "#dde3e8"
# matplotlib >= 3.10 can hide what falls outside the view box (3-D axes do not clip otherwise).
_CLIP = {"axlim_clip": True} if tuple(int(v) for v in matplotlib.__version__.split(".")[:2]) >= (3, 10) else {}
#: The smallest text height (px) of any figure here at the dpi it is drawn at, and the titles' size (pt).
MIN_TEXT_PIXELS, TITLE_POINTS = 10, 10.0
ARCHITECTURE_DPI = 90  # plot_architecture's 8 pt box text is 10 px at this dpi


def text_points(fig: Figure, points: float = TITLE_POINTS) -> float:
    """A font size (pt) of at least ``points`` that is ``MIN_TEXT_PIXELS`` or more high at ``fig``'s dpi
    (a 10 pt label is 10 px at 72 dpi but 5.6 px at 40 dpi, where it becomes 18 pt)."""
    return max(points, MIN_TEXT_PIXELS * 72 / fig.dpi)


# ------------------------------------------------------------------------------ clip inputs
def clip_positions(clip: Any, parents: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions ``[T, J, 3]`` and parent indices ``[J]`` of a clip in any form."""
    if hasattr(clip, "world_positions"):
        return np.asarray(clip.world_positions(), dtype=np.float64), np.asarray(clip.parents)
    array = clip.detach().cpu().numpy() if hasattr(clip, "detach") else np.asarray(clip)
    if array.ndim == 2 and array.shape[1] in (N_MOTION, N_FEATURES):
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
    return array[:, CONTACT_CHANNELS] >= 0.5 if array.ndim == 2 and array.shape[1] == N_FEATURES else None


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

    def apply(self, ax, centre: np.ndarray | None = None, zoom: float = 1.25) -> None:
        low, high = self.window(centre)
        top = self.floor + 1.1 * self.height
        ax.set_xlim(low[0], high[0]), ax.set_ylim(low[1], high[1]), ax.set_zlim(self.floor, top)
        ax.set_box_aspect((high[0] - low[0], high[1] - low[1], top - self.floor), zoom=zoom)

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
        ax.set_title(title, fontsize=text_points(ax.figure), pad=0)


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
    points = text_points(fig)
    line = 1.5 * points / 72  # inches per line of label text, with its spacing
    lines = max([1] + [str(t).count("\n") + 1 for t in titles or []]) if titles or column_labels is not None else 0
    left = line / (size * ncols) if row_labels is not None else 0
    top = 1 - lines * line / (size * nrows)
    fig.subplots_adjust(left=left, right=1, bottom=0, top=top, wspace=0, hspace=0.05)
    if labelled:
        for col, label in enumerate(column_labels or []):
            fig.text(left + (col + 0.5) * (1 - left) / ncols, 0.985, label, ha="center", va="top", fontsize=points)
        for row, label in enumerate(row_labels or []):
            fig.text(0.005, top - (row + 0.5) * top / nrows, label, ha="left", va="center", rotation=90, fontsize=points)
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
    with atomic_destination(path) as temporary:
        anim.save(temporary, writer=writer, dpi=dpi)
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
def _spread_apart(positions: np.ndarray, frames: np.ndarray, gap: float = 0.1) -> np.ndarray:
    """The poses ``positions[frames]`` ``[n, J, 3]`` (world, Y-up), each shifted along the direction of
    travel (x if there is none) just enough to start ``gap`` body heights after the previous pose
    ends, so that no two overlap; poses already that far apart keep their place."""
    poses = np.asarray(positions, dtype=np.float64)[frames]
    travel = poses[-1, 0, [0, 2]] - poses[0, 0, [0, 2]]
    height = max(float(np.ptp(poses[..., 1])), 1e-6)
    direction = travel / np.linalg.norm(travel) if np.linalg.norm(travel) > 1e-6 else np.array([1.0, 0.0])
    along = poses[..., [0, 2]] @ direction  # [n, J]: each joint's coordinate along the travel
    shifts, end = np.zeros(len(poses)), -np.inf
    for i in range(len(poses)):  # a handful of poses, not frames of a clip
        shifts[i] = max(0.0, end + gap * height - along[i].min())
        end = along[i].max() + shifts[i]
    offsets = np.zeros((len(poses), 1, 3))
    offsets[:, 0, [0, 2]] = shifts[:, None] * direction
    return poses + offsets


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

    ``overlay=True`` draws them in one scene seen from the side, coloured from early (dark) to late
    (light), each moved along the travel just enough not to overlap the one before (``_spread_apart``;
    the spacing is for reading, not the true stride, so no root path is drawn); otherwise each pose
    gets its own panel in a row. Titles are at least ``MIN_TEXT_PIXELS`` high at any ``dpi``.
    """
    positions, parents = clip_positions(clip)
    frames = np.linspace(0, len(positions) - 1, max(1, n_frames)).round().astype(int)
    colors = plt.get_cmap(cmap)(np.linspace(0.05, 0.85, len(frames)))
    if overlay:
        poses = _spread_apart(positions, frames)
        scene = _Scene(poses)
        fig = plt.figure(figsize=(2.4 * size, size), dpi=dpi)
        ax = fig.add_subplot(projection="3d")
        _prepare_axes(ax, scene, title, True, False)
        scene.apply(ax, zoom=1.0)  # a wide row of poses: fit it whole into the (square) 3-D view
        for pose, color in zip(poses, colors):
            plot_pose(ax, pose, parents, color=color)
        ax.view_init(elev=12, azim=scene.side_azimuth())
        fig.subplots_adjust(left=0, right=1, bottom=0, top=1)
        return fig
    scene = _Scene(positions)
    fig = plt.figure(figsize=(size * len(frames), size), dpi=dpi)
    for i, frame in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), i + 1, projection="3d")
        _prepare_axes(ax, scene, f"frame {frame}", True, True)
        scene.apply(ax, scene.root[frame])
        plot_pose(ax, positions[frame], parents)
    if title:
        fig.suptitle(title, fontsize=text_points(fig))
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.85 if title else 0.92, wspace=0)
    return fig


# ------------------------------------------------------------------------------ the network
_ARCH_COLORS = {"io": "#eeeeee", "down": "#d6eaf8", "up": "#d5f5e3", "middle": "#fdebd0", "head": "#fadbd8",
                "cond": "#f9e79f", "filter": "#e8daef", "edm": "#fdfefe"}


def plot_architecture(cfg: Any, ax: Any = None) -> Figure:
    """A diagram of the denoiser that ``smlib.models.Denoiser(cfg)`` builds, every path drawn.

    The input ``x_t [C, T]`` (scaled by ``c_in`` under EDM preconditioning), the stem, each U-Net
    level with its width and length (``[channels, frames]`` for ``cfg.window`` frames), the
    strided convolutions down and nearest-neighbour upsampling up, the concatenated skip
    connections, self-attention where ``cfg`` puts it, the conditioning vector from the step and
    the labels (FiLM in every residual block, and the taps of the per-channel filter skip), the
    prediction head with the filter added and, under EDM, ``c_skip x_t + c_out F``, and the root
    (with root velocity) and contact heads when ``cfg.multitask``. Returns the figure (``ax``'s,
    when given). Taught in notebooks/03, section 2.
    """
    from matplotlib.patches import FancyBboxPatch

    from smlib.diffusion import Diffusion
    from smlib.layout import N_CONTACT, N_ROOT
    from smlib.models import Denoiser, count_parameters

    if ax is None:
        fig, ax = plt.subplots(figsize=(15, 6.6), dpi=ARCHITECTURE_DPI)
        fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.95)
    fig = ax.figure
    levels = len(cfg.width_mult)
    widths = [cfg.width * m for m in cfg.width_mult]
    frames = -(-cfg.window // cfg.time_multiple) * cfg.time_multiple  # padded to a multiple internally
    lengths = [frames // 2**i for i in range(levels)]
    edm = cfg.preconditioning != "none"
    gold, purple = "#b7950b", "#8e44ad"

    def box(x: float, y: float, text: str, kind: str, w: float = 2.2, h: float = 0.72, film: bool = False) -> None:
        ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.03",
                                    fc=_ARCH_COLORS[kind], ec="0.35", lw=0.8))
        ax.text(x, y, text, ha="center", va="center", fontsize=8)
        if film:
            ax.text(x - w / 2, y - h / 2 - 0.06, "FiLM", ha="left", va="top", fontsize=8, color=gold,
                    fontweight="bold")

    def arrow(a: tuple[float, float], b: tuple[float, float], color: str = "0.3", style: str = "-",
              label: str | None = None, lw: float = 1.0, **text: Any) -> None:
        ax.annotate("", xy=b, xytext=a, arrowprops=dict(arrowstyle="->", color=color, lw=lw, ls=style,
                                                        shrinkA=0, shrinkB=0))
        if label:
            ax.text((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, label, fontsize=8, color=color,
                    **{"ha": "center", "va": "bottom", **text})

    def line(points: list[tuple[float, float]], color: str, style: str = "-") -> None:
        xs, ys = zip(*points)
        ax.plot(xs, ys, color=color, lw=1.0, ls=style)

    top, dy = 7.7, 1.45
    level_y = [top - 1.55 - dy * i for i in range(levels)]
    enc_x = [4.8 + 1.7 * i for i in range(levels)]
    dec_x = [15.2 - 1.7 * i for i in range(levels)]
    mid_x, mid_y = (enc_x[-1] + dec_x[-1]) / 2, level_y[-1] - dy

    # input, c_in, stem
    box(0.9, top, f"x_t\n[{cfg.n_channels}, {cfg.window}]", "io", w=1.3)
    x_in = 0.9
    if edm:
        box(2.5, top, "x c_in\n(EDM)", "edm", w=1.2)
        arrow((1.55, top), (1.9, top))
        x_in = 2.5
    box(enc_x[0], top, f"stem: conv3\n{cfg.n_channels} -> {widths[0]} channels", "io")
    arrow((x_in + 0.6, top), (enc_x[0] - 1.1, top))
    arrow((enc_x[0], top - 0.36), (enc_x[0], level_y[0] + 0.36))

    # encoder, middle, decoder
    blocks = f"{cfg.blocks_per_level}x ResBlock"
    for i in range(levels):
        attention = "\n+ self-attention" if i in cfg.attention_levels else ""
        h = 0.95 if attention else 0.72
        box(enc_x[i], level_y[i], f"level {i}: {blocks}{attention}\n[{widths[i]}, {lengths[i]}]", "down", h=h,
            film=True)
        box(dec_x[i], level_y[i], f"level {i}: concat skip,\n{blocks}{attention} [{widths[i]}, {lengths[i]}]",
            "up", h=h, film=True)
        arrow((enc_x[i] + 1.1, level_y[i] + 0.1), (dec_x[i] - 1.1, level_y[i] + 0.1), color="#7f8c8d",
              style="--", label="skip (concat)" if i == 0 else "skip")
        if i + 1 < levels:
            arrow((enc_x[i], level_y[i] - h / 2), (enc_x[i + 1], level_y[i + 1] + 0.36),
                  label="conv, stride 2 ", ha="right", va="center")
            arrow((dec_x[i + 1], level_y[i + 1] + 0.36), (dec_x[i], level_y[i] - h / 2),
                  label=" nearest x2", ha="left", va="center")
    middle = "ResBlock, self-attention, ResBlock" if cfg.mid_attention else "ResBlock, ResBlock"
    box(mid_x, mid_y, f"middle: {middle}\n[{widths[-1]}, {lengths[-1]}]", "middle", w=3.9, film=True)
    arrow((enc_x[-1], level_y[-1] - 0.36), (mid_x - 1.2, mid_y + 0.36), label="conv, stride 2 " if levels > 1 else None,
          ha="right", va="center")
    arrow((mid_x + 1.2, mid_y + 0.36), (dec_x[-1], level_y[-1] - 0.36))

    # the trunk's output and the prediction path
    head_x, plus_x, out_x = 17.8, 19.35, 20.9
    box(dec_x[0], top, f"GroupNorm, SiLU\nh [{widths[0]}, {cfg.window}]", "up", w=2.0)
    arrow((dec_x[0], level_y[0] + 0.36), (dec_x[0], top - 0.36))
    box(head_x, top, f"prediction head\nconv3 -> {cfg.n_channels}", "head", w=2.0)
    arrow((dec_x[0] + 1.0, top), (head_x - 1.0, top))
    final = "x0-hat =\nc_skip x_t + c_out F" if edm else f"{cfg.prediction}-hat\n[{cfg.n_channels}, {cfg.window}]"
    node = head_x + 1.0
    if cfg.skip_kernel:
        ax.text(plus_x, top, "+", ha="center", va="center", fontsize=13, fontweight="bold")
        arrow((head_x + 1.0, top), (plus_x - 0.2, top))
        filter_y, filter_x = top + 1.05, mid_x
        box(filter_x, filter_y, f"per-channel temporal filter of the input: {cfg.skip_kernel} taps per channel,\n"
            "set by cond (a different filter for every step and label)", "filter", w=6.0)
        line([(x_in, top + 0.36), (x_in, filter_y), (filter_x - 3.0, filter_y)], purple)
        line([(filter_x + 3.0, filter_y), (plus_x, filter_y)], purple)
        arrow((plus_x, filter_y), (plus_x, top + 0.22), color=purple)
        node = plus_x + 0.2
        if edm:
            ax.text(plus_x, top - 0.25, "F", ha="center", va="top", fontsize=8, style="italic")
    box(out_x, top, final, "edm" if edm else "io", w=2.2 if edm else 1.6)
    arrow((node, top), (out_x - (1.1 if edm else 0.8), top))
    if edm:  # c_skip x_t: the input itself, straight to the output
        skip_y = top + 1.85
        line([(0.9, top + 0.36), (0.9, skip_y), (out_x, skip_y)], "0.45", "-.")
        arrow((out_x, skip_y), (out_x, top + 0.36), color="0.45", style="-.")
        ax.text(mid_x, skip_y + 0.08, "c_skip x_t: the input goes straight to the estimate (EDM preconditioning)",
                fontsize=8, color="0.35", ha="center", va="bottom")

    # the other heads
    if cfg.multitask:
        root_y, contact_y = top - 1.55, top - 3.0
        n_root = N_ROOT * (2 if cfg.root_velocity else 1)
        branch = dec_x[0] + 1.35
        for y, name, n in ((root_y, "root head", n_root), (contact_y, "contact head", N_CONTACT)):
            box(head_x, y, f"{name}\nconv3, SiLU, conv3\n-> {n} channels", "head", w=2.0, h=0.95)
            line([(dec_x[0] + 1.0, top - 0.2), (branch, top - 0.2), (branch, y)], "0.3")
            arrow((branch, y), (head_x - 1.0, y))
        up = 0.45 if cfg.root_velocity else 0.0
        box(out_x + 0.3, root_y + up, f"root x, y, z, yaw [{N_ROOT}, {cfg.window}]", "io", w=3.2, h=0.5)
        arrow((head_x + 1.0, root_y), (out_x - 1.3, root_y + up))
        if cfg.root_velocity:
            steps = "forward, up, left, turn" if cfg.root_frame == "local" else "x, y, z, yaw"
            box(out_x + 0.3, root_y - 0.42, f"root velocity [{N_ROOT}, {cfg.window - 1}]\n"
                f"{cfg.root_frame} steps: {steps}", "io", w=3.2, h=0.62)
            arrow((head_x + 1.0, root_y), (out_x - 1.3, root_y - 0.42))
        box(out_x + 0.3, contact_y, f"contact logits [{N_CONTACT}, {cfg.window}]", "io", w=3.2, h=0.5)
        arrow((head_x + 1.0, contact_y), (out_x - 1.3, contact_y))

    # the conditioning vector: FiLM in every residual block, and the filter's taps
    cond_x, cond_y = 2.0, mid_y
    box(cond_x, cond_y, f"t -> sin/cos ({cfg.time_dim}) -> MLP\n+ style embedding (null = {cfg.null_style})\n"
        f"+ content embedding (null = {cfg.null_content})\n-> SiLU -> cond [{cfg.cond_dim}]", "cond", w=3.2, h=1.2)
    arrow((cond_x + 1.6, cond_y), (mid_x - 1.95, mid_y), color=gold, lw=1.2,
          label="cond: the scale and shift of\nevery block marked FiLM", va="bottom")
    if cfg.skip_kernel:
        taps_y = top + 1.05 + 0.22
        line([(cond_x - 1.6, cond_y), (-0.3, cond_y), (-0.3, taps_y), (mid_x - 3.6, taps_y)], gold, ":")
        arrow((mid_x - 3.6, taps_y), (mid_x - 3.0, taps_y), color=gold, style=":")
        ax.text(-0.25, (cond_y + top) / 2, "cond -> the filter's taps", rotation=90, fontsize=8, color=gold,
                ha="left", va="center")

    try:
        model = Denoiser(cfg, Diffusion() if edm else None)
        title = f"Denoiser: {count_parameters(model):,} parameters"
    except Exception:  # noqa: BLE001 - a diagram needs no weights
        title = "Denoiser"
    ax.set_title(f"{title}; boxes show [channels, frames] for a {cfg.window}-frame window", fontsize=10)
    ax.set_xlim(-0.6, 23.4)
    ax.set_ylim(min(mid_y, cond_y) - 0.75, top + 2.2)
    ax.axis("off")
    return fig
