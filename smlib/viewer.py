"""An interactive 3-D skeleton player for JupyterLab (plotly), several clips side by side.

    from smlib import viewer
    viewer.player([clip_a, clip_b], titles=["neutral", "old"])   # last line of a cell

A clip is anything ``smlib.plotting`` draws: a ``Motion``, features ``[T, 132]`` or ``[T, 128]``,
or positions ``[T, J, 3]``. Each clip gets its own 3-D scene (drag to rotate, scroll to zoom),
with a checkerboard floor, the root's path dashed on it, equal units on every axis and the
same left (red) / right and spine (blue) colours as the matplotlib figures. A frame slider and
play / pause buttons run all clips together; shorter clips hold their last pose.

The figure reaches JupyterLab as plotly's own mimetype, ``application/vnd.plotly.v1+json``,
which the JupyterLab extension inside the ``plotly`` package draws: it works offline, in a
notebook that is not trusted, and plotly.js is never copied into the notebook. To keep the
notebook small, coordinates are rounded to ``decimals`` places and long clips are subsampled
to at most ``max_frames`` frames (a 3-clip player is 0.2 to 0.3 MB of JSON).

Elsewhere (VS Code, a browser: ``fig.show(renderer="browser")``, a static HTML export) the
figure is an ordinary ``plotly.graph_objects.Figure``. Without plotly's extension, use the
matplotlib players in ``smlib.plotting``: ``to_jshtml(animate_grid(clips))``, ``save_gif`` or
``save_mp4``.

The world is Y-up and plotly is Z-up: a world point ``(x, y, z)`` is drawn at ``(x, -z, y)``
(``plotting.to_z_up``), as matplotlib draws it.
"""

from __future__ import annotations

import json
from typing import Any, Sequence

import numpy as np
import plotly.graph_objects as go
import plotly.io as pio
from plotly.subplots import make_subplots

from smlib.errors import SmlibError
from smlib.layout import N_FEATURES, N_MOTION
from smlib.plotting import FLOOR_DARK, FLOOR_LIGHT, PATH_COLOR, bone_colors, clip_positions, to_z_up

__all__ = ["MIME_TYPE", "MAX_FRAMES", "CONFIG", "Player", "mimebundle", "show", "bone_polylines", "player"]

MIME_TYPE = "application/vnd.plotly.v1+json"
MAX_FRAMES = 120
CONFIG = {"displaylogo": False, "scrollZoom": True}


class Player(go.Figure):
    """A plotly ``Figure`` that JupyterLab shows through plotly's mimetype renderer only.

    Displaying it (the last expression of a cell, ``display(fig)`` or ``fig.show()`` without
    arguments) emits ``mimebundle(fig)``, whatever ``plotly.io.renderers.default`` says;
    ``fig.show(renderer="browser")`` or any other arguments go to plotly's own ``show``.
    """

    def _repr_mimebundle_(self, include: Any = None, exclude: Any = None, **kwargs: Any) -> dict[str, Any]:
        return mimebundle(self)

    def _ipython_display_(self) -> None:
        show(self)

    def show(self, *args: Any, **kwargs: Any) -> None:
        if args or kwargs:
            return super().show(*args, **kwargs)
        show(self)


def mimebundle(fig: go.Figure) -> dict[str, Any]:
    """The display data of a figure: plotly's JSON under ``MIME_TYPE``, plus a one-line text."""
    payload = json.loads(pio.to_json(fig, validate=False))
    payload["config"] = dict(CONFIG)
    scenes = sum(1 for key in fig.layout if key.startswith("scene"))
    text = f"<smlib skeleton player: {scenes} clip(s), {len(fig.frames)} frames; needs JupyterLab with plotly>"
    return {MIME_TYPE: payload, "text/plain": text}


def show(fig: go.Figure) -> None:
    """Display ``fig`` in a notebook through plotly's mimetype renderer (no plotly.js embedded)."""
    from IPython.display import display

    display(mimebundle(fig), raw=True)


# ------------------------------------------------------------------------------ the skeleton
def bone_polylines(positions: np.ndarray, parents: Sequence[int]) -> dict[str, list[int | None]]:
    """Joint indices per bone colour, walking the skeleton in chains; ``None`` breaks a chain.

    ``positions [T, J, 3]`` decide which bones are drawn: a joint that never leaves its parent
    (a zero-length bone, ten of them in the CMU skeleton) is skipped and its children hang
    from the nearest joint above it. Each chain is parent, child, grandchild ... as long as
    the joints follow one another in depth-first order, so a bone costs one point, not three.
    """
    parents = np.asarray(parents)
    colors = bone_colors(parents)
    length = np.zeros(len(parents))
    has_parent = parents >= 0
    length[has_parent] = np.abs(positions[:, has_parent] - positions[:, parents[has_parent]]).max(axis=(0, 2))
    tiny = 1e-9 * max(1.0, float(np.abs(positions).max()))
    anchor = np.arange(len(parents))  # the drawn joint at each joint's place: itself, or an ancestor
    lines: dict[str, list[int | None]] = {}
    for j, p in enumerate(parents):
        if p < 0:
            continue
        if length[j] <= tiny:
            anchor[j] = anchor[p]
            continue
        chain = lines.setdefault(colors[j], [])
        if not chain or chain[-1] != anchor[p]:
            chain.extend(([None] if chain else []) + [int(anchor[p])])
        chain.append(j)
    return lines


def _rounded(points: np.ndarray, decimals: int) -> list[list[float | None]]:
    """``[n, 3]`` points with NaN gaps as three rounded coordinate lists (``None`` for a gap)."""
    rounded = np.round(points, decimals)
    return [[None if np.isnan(v) else v for v in column] for column in rounded.T.tolist()]


def _chain_points(pose: np.ndarray, chain: list[int | None]) -> np.ndarray:
    """``[len(chain), 3]`` Z-up points of one pose ``[J, 3]`` along a chain (NaN at the breaks)."""
    index = np.array([-1 if j is None else j for j in chain])
    points = to_z_up(pose)[index]
    points[index < 0] = np.nan
    return points


class _Clip:
    """One clip as the player needs it: Z-up positions, bone chains, framing."""

    def __init__(self, clip: Any):
        positions, parents = clip_positions(clip)
        self.positions = positions  # [T, J, 3] world, Y-up
        self.chains = bone_polylines(positions, parents)
        points = to_z_up(positions)
        self.floor = float(points[..., 2].min())
        self.height = max(float(points[..., 2].max()) - self.floor, 1e-6)
        low, high = points[..., :2].reshape(-1, 2).min(0), points[..., :2].reshape(-1, 2).max(0)
        middle, half = (low + high) / 2, np.maximum((high - low) / 2 + 0.15 * self.height, 0.45 * self.height)
        self.low, self.high = middle - half, middle + half  # horizontal view box [2]
        self.track = points[:, 0, :2]  # [T, 2] the root's ground track

    def __len__(self) -> int:
        return len(self.positions)

    def scene(self) -> dict[str, Any]:
        """Layout of this clip's 3-D scene: fixed ranges, equal units, a side-on camera."""
        bottom, top = self.floor - 0.02 * self.height, self.floor + 1.1 * self.height  # the floor stays inside
        ranges = [[self.low[0], self.high[0]], [self.low[1], self.high[1]], [bottom, top]]
        ranges = [[round(float(v), 3) for v in r] for r in ranges]
        spans = np.array([r[1] - r[0] for r in ranges])
        ratio = spans / spans.max()
        axis = dict(visible=False, showspikes=False)
        return dict(
            xaxis=dict(axis, range=ranges[0]), yaxis=dict(axis, range=ranges[1]), zaxis=dict(axis, range=ranges[2]),
            aspectmode="manual", aspectratio=dict(zip("xyz", np.round(ratio, 3).tolist())),
            camera=dict(eye=self._eye(ratio), up=dict(x=0, y=0, z=1)), dragmode="turntable",
        )

    def _eye(self, ratio: np.ndarray) -> dict[str, float]:
        """Camera position (scene units) looking across the path, a little from above."""
        travel = self.track[-1] - self.track[0]
        if np.linalg.norm(travel) < 0.2 * self.height:
            azimuth = np.radians(-60.0)  # in front of a character facing world +Z, as matplotlib
        else:
            azimuth = np.arctan2(travel[1], travel[0]) - np.pi / 2
        distance = 1.0 * float(np.linalg.norm(ratio))  # the whole box in view, whatever its shape
        return dict(x=round(distance * np.cos(azimuth), 3), y=round(distance * np.sin(azimuth), 3),
                    z=round(0.45 * distance, 3))

    def floor_trace(self, scene: str) -> go.Mesh3d:
        """A checkerboard of tiles one fifth of the body height, two triangles per tile."""
        step = self.height / 5
        xs = np.arange(np.floor(self.low[0] / step), np.ceil(self.high[0] / step) + 1) * step
        ys = np.arange(np.floor(self.low[1] / step), np.ceil(self.high[1] / step) + 1) * step
        grid_x, grid_y = np.meshgrid(xs, ys)  # [ny, nx] vertices
        corner = np.arange(grid_x.size).reshape(grid_x.shape)[:-1, :-1].ravel()  # lower-left of each tile
        nx = len(xs)
        i = np.concatenate([corner, corner])
        j = np.concatenate([corner + 1, corner + nx + 1])
        k = np.concatenate([corner + nx + 1, corner + nx])
        rows, cols = np.divmod(np.arange(len(corner)), nx - 1)
        dark = np.tile((rows + cols) % 2, 2)
        return go.Mesh3d(
            x=np.round(grid_x.ravel(), 3).tolist(), y=np.round(grid_y.ravel(), 3).tolist(),
            z=[round(self.floor, 3)] * grid_x.size, i=i.tolist(), j=j.tolist(), k=k.tolist(),
            intensity=dark.tolist(), intensitymode="cell", cmin=0, cmax=1,
            colorscale=[[0, FLOOR_LIGHT], [1, FLOOR_DARK]],
            showscale=False, flatshading=True, hoverinfo="skip", scene=scene,
            lighting=dict(ambient=1.0, diffuse=0.0, specular=0.0, roughness=1.0, fresnel=0.0),
        )

    def path_trace(self, scene: str, frames: np.ndarray, decimals: int) -> go.Scatter3d:
        track = np.concatenate([self.track[np.minimum(frames, len(self) - 1)],
                                np.full((len(frames), 1), self.floor)], axis=1)
        x, y, z = _rounded(track, decimals)
        return go.Scatter3d(x=x, y=y, z=z, mode="lines", line=dict(color=PATH_COLOR, width=2, dash="dash"),
                            hoverinfo="skip", scene=scene)

    def bones(self, frame: int, decimals: int) -> list[dict[str, Any]]:
        """The bone lines of one frame, one ``{x, y, z}`` per colour (shorter clips hold their last pose)."""
        pose = self.positions[min(frame, len(self) - 1)]
        out = []
        for chain in self.chains.values():
            x, y, z = _rounded(_chain_points(pose, chain), decimals)
            out.append(dict(type="scatter3d", x=x, y=y, z=z))
        return out


# ------------------------------------------------------------------------------ the player
def _as_clips(clips: Any) -> list[Any]:
    if isinstance(clips, (list, tuple)):
        return list(clips)
    array = clips.detach().cpu().numpy() if hasattr(clips, "detach") else clips
    if isinstance(array, np.ndarray) and array.ndim == 3 and array.shape[-1] in (N_MOTION, N_FEATURES):
        return list(array)  # a batch of feature clips [N, T, 132]
    return [clips]


def player(
    clips: Any,
    titles: Sequence[str] | None = None,
    fps: float = 30,
    *,
    ncols: int = 4,
    max_frames: int = MAX_FRAMES,
    height: int = 320,
    floor: bool = True,
    root_path: bool = True,
    linewidth: float = 6.0,
    decimals: int = 3,
) -> Player:
    """An interactive player of one or several clips, one rotatable 3-D scene each.

    Args:
        clips: a clip, a list of clips (``Motion``, features ``[T, 132|128]``, positions
            ``[T, J, 3]``, mixed freely) or a batch of features ``[N, T, 132]``.
        titles: one title per clip.
        fps: frame rate of the clips (30 for features; ``Motion.fps`` for a BVH file).
        ncols: scenes per row.
        max_frames: clips are subsampled by a whole stride to at most this many frames.
        height: pixels per row of scenes.
        floor, root_path: draw the checkerboard floor and the root's dashed ground track.
        decimals: rounding of every coordinate written to the figure.

    Returns:
        A :class:`Player` (a ``plotly.graph_objects.Figure``); leave it as the last line of a
        cell, or call ``viewer.show(fig)``. Where plotly's JupyterLab extension is missing, the
        matplotlib players are the fallback: ``plotting.to_jshtml(plotting.animate_grid(clips))``,
        ``plotting.save_gif`` / ``save_mp4``.
    """
    clips = _as_clips(clips)
    if not clips:
        raise SmlibError("player needs at least one clip, got none")
    if titles is not None and len(titles) != len(clips):
        raise SmlibError(f"got {len(titles)} titles for {len(clips)} clips")
    if max_frames < 1 or fps <= 0:
        raise SmlibError(f"max_frames={max_frames}, fps={fps}: expected a positive frame cap and frame rate")
    shown = [_Clip(clip) for clip in clips]
    n_frames = max(len(c) for c in shown)
    stride = -(-n_frames // max_frames)
    frames = np.arange(0, n_frames, stride)
    ncols = max(1, min(ncols, len(shown)))
    nrows = -(-len(shown) // ncols)
    fig = Player(make_subplots(rows=nrows, cols=ncols, specs=[[{"type": "scene"}] * ncols] * nrows,
                               subplot_titles=list(titles) if titles else None,
                               horizontal_spacing=0.01, vertical_spacing=0.06 if titles else 0.02))
    animated: list[int] = []  # indices of the bone traces, in the order frames list them
    for c, clip in enumerate(shown):
        scene = "scene" if c == 0 else f"scene{c + 1}"
        if floor:
            fig.add_trace(clip.floor_trace(scene))
        if root_path:
            fig.add_trace(clip.path_trace(scene, frames, decimals))
        for color, lines in zip(clip.chains, clip.bones(0, decimals)):
            animated.append(len(fig.data))
            fig.add_trace(go.Scatter3d(**{k: v for k, v in lines.items() if k != "type"}, mode="lines", line=dict(color=color, width=linewidth),
                                       connectgaps=False, hoverinfo="skip", scene=scene))
        fig.layout[scene].update(clip.scene())
    fig.frames = [go.Frame(name=str(k), traces=animated,
                           data=[lines for clip in shown for lines in clip.bones(int(f), decimals)])
                  for k, f in enumerate(frames)]
    _add_controls(fig, frames / fps, 1000.0 * stride / fps)
    fig.update_layout(height=height * nrows + 70, showlegend=False, template="none",
                      margin=dict(l=0, r=0, t=30 if titles else 10, b=70))
    return fig


def _add_controls(fig: go.Figure, times: np.ndarray, frame_ms: float) -> None:
    """Play / pause buttons and a frame slider under the scenes (3-D frames need ``redraw``)."""
    play = dict(frame=dict(duration=frame_ms, redraw=True), fromcurrent=True, mode="immediate",
                transition=dict(duration=0))
    pause = dict(frame=dict(duration=0, redraw=False), mode="immediate", transition=dict(duration=0))
    fig.update_layout(
        updatemenus=[dict(type="buttons", direction="left", x=0.0, y=0.0, xanchor="left", yanchor="top",
                          pad=dict(t=8, r=8), showactive=False,
                          buttons=[dict(label="\u25b6 Play", method="animate", args=[None, play]),
                                   dict(label="\u275a\u275a Pause", method="animate", args=[[None], pause])])],
        sliders=[dict(active=0, x=0.16, len=0.84, y=0.0, yanchor="top", pad=dict(t=8),
                      currentvalue=dict(prefix="t = ", suffix=" s", font=dict(size=12, color="#444")),
                      font=dict(color="rgba(0,0,0,0)"), ticklen=0, minorticklen=0,  # no 120 crowded labels
                      steps=[dict(label=f"{t:.2f}", method="animate",
                                  args=[[str(k)], dict(frame=dict(duration=0, redraw=True), mode="immediate",
                                                       transition=dict(duration=0))])
                             for k, t in enumerate(times)])],
    )
