"""The plotly skeleton player: structure, size, display path, and a real JupyterLab in Chromium."""

from __future__ import annotations

import base64
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import plotly.io as pio
import pytest

from smlib import viewer
from smlib.bvh import read_bvh
from smlib.errors import SmlibError
from smlib.features import features_to_motion, motion_to_features
from smlib.plotting import LEFT_COLOR, RIGHT_COLOR, clip_positions
from smlib.skeleton import JOINT_NAMES, OFFSETS, PARENTS, cmu_motion

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def clips(bvh_dir: Path) -> dict[str, np.ndarray]:
    names = ("neutral_01_000", "old_16_000", "proud_13_000")
    return {name: motion_to_features(read_bvh(bvh_dir / f"{name}.bvh")) for name in names}


def _coordinates(trace: dict) -> np.ndarray:
    """``[n, 3]`` points of a trace dict, NaN where plotly gets ``None`` (a break)."""
    return np.array([[np.nan if v is None else v for v in trace[axis]] for axis in "xyz"], dtype=float).T


def _rest_positions() -> np.ndarray:
    return cmu_motion(np.tile([1.0, 0, 0, 0], (1, 31, 1)), np.zeros((1, 3))).world_positions()


# ------------------------------------------------------------------------------ the figure
def test_bone_polylines_draw_each_real_bone_once_in_its_colour() -> None:
    chains = viewer.bone_polylines(_rest_positions(), PARENTS)
    assert set(chains) == {LEFT_COLOR, RIGHT_COLOR}
    drawn = []
    for color, chain in chains.items():
        for a, b in zip(chain[:-1], chain[1:]):
            if a is not None and b is not None:
                drawn.append(b)
                assert JOINT_NAMES[b].startswith(("Left", "LHip", "LThumb")) == (color == LEFT_COLOR), JOINT_NAMES[b]
    real = [j for j in range(1, 31) if np.abs(OFFSETS[j]).max() > 0]
    assert sorted(drawn) == real and len(real) == 20  # the 10 zero-length bones are skipped
    # A skipped joint's child hangs from the drawn joint above it: LeftArm from Spine1, not LeftShoulder.
    left = chains[LEFT_COLOR]
    assert left[left.index(18) - 1] == 13
    # Each chain costs one point per bone plus one per chain start: 28 points instead of 3 x 20.
    assert sum(len(chain) for chain in chains.values()) == 28


def test_player_scenes_frames_and_controls(clips) -> None:
    walk, jump = clips["neutral_01_000"], clips["old_16_000"]
    positions = clip_positions(jump)[0][:20]
    fig = viewer.player([walk, features_to_motion(jump), positions], titles=["walk", "jump", "short"], fps=30)
    layout = fig.layout
    assert isinstance(fig, viewer.Player) and [a.text for a in layout.annotations] == ["walk", "jump", "short"]
    assert len(fig.frames) == len(walk)  # 82 frames: under the cap, no subsampling
    for name in ("scene", "scene2", "scene3"):
        scene = layout[name]
        spans = np.array([np.diff(scene[axis].range)[0] for axis in ("xaxis", "yaxis", "zaxis")])
        ratio = np.array([scene.aspectratio[axis] for axis in "xyz"])
        assert scene.aspectmode == "manual" and np.allclose(ratio / ratio.max(), spans / spans.max(), atol=2e-3)
        assert scene.camera.up.z == 1 and scene.dragmode == "turntable"
    # Y-up world (x, y, z) is drawn at plotly (x, -z, y): the head of the walk at frame 10.
    head = clip_positions(walk)[0][10, 16]
    frame = fig.frames[10]
    first_bones = _coordinates(frame.data[1].to_plotly_json())  # right + spine chain of clip 1
    assert np.isclose(first_bones, np.round([head[0], -head[2], head[1]], 3)).all(-1).any()
    assert np.nanmin(first_bones[:, 2]) >= layout.scene.zaxis.range[0]  # above the floor, Z up
    # Frames update only the bone traces (2 per clip); the floor and the path stay.
    bone_traces = [i for i, trace in enumerate(fig.data) if trace.type == "scatter3d" and trace.line.dash is None]
    assert list(frame.traces) == bone_traces and len(bone_traces) == 6
    assert [trace.type for trace in fig.data[:2]] == ["mesh3d", "scatter3d"]
    # The short clip holds its last pose.
    last = _coordinates(fig.frames[-1].data[5].to_plotly_json())
    held = _coordinates(fig.frames[30].data[5].to_plotly_json())
    assert np.array_equal(last, held, equal_nan=True)
    play, pause = layout.updatemenus[0].buttons
    assert play.method == pause.method == "animate" and play.args[1]["frame"]["duration"] == pytest.approx(1000 / 30)
    assert play.args[1]["frame"]["redraw"] is True
    steps = layout.sliders[0].steps
    assert len(steps) == len(fig.frames) and list(steps[3].args[0]) == ["3"] and steps[3].label == "0.10"


def test_long_clips_are_subsampled_and_the_json_stays_small(clips) -> None:
    long = [np.concatenate([clip] * 3) for clip in clips.values()]  # 246, 150 and 168 frames
    fig = viewer.player(long, fps=30)
    assert len(fig.frames) == 82  # stride 3 over 246 frames
    assert fig.layout.updatemenus[0].buttons[0].args[1]["frame"]["duration"] == pytest.approx(100.0)
    bundle = viewer.mimebundle(fig)
    text = json.dumps(bundle[viewer.MIME_TYPE])
    assert len(text) < 500_000, len(text)
    values = [v for f in bundle[viewer.MIME_TYPE]["frames"] for t in f["data"] for a in "xyz" for v in t[a]]
    assert all(v is None or round(v, 3) == v for v in values)  # 3 decimals, nothing longer
    longest = max(len(str(v)) for v in values)
    assert longest <= 8, longest
    capped = viewer.player(long, max_frames=40)
    assert len(capped.frames) == 36 and len(json.dumps(viewer.mimebundle(capped)[viewer.MIME_TYPE])) < len(text) / 2


def test_display_goes_through_the_plotly_mimetype_only(clips, monkeypatch) -> None:
    pytest.importorskip("IPython", reason="IPython comes with the notebooks extra")
    import IPython.display

    shown = []
    monkeypatch.setattr(IPython.display, "display", lambda *objs, **kw: shown.append((objs, kw)))
    monkeypatch.setattr(pio.renderers, "default", "plotly_mimetype+notebook")  # would embed plotly.js
    fig = viewer.player(clips["old_16_000"][:10])
    fig._ipython_display_()  # what a cell's last expression does
    fig.show()
    viewer.show(fig)
    assert len(shown) == 3
    for objs, kwargs in shown:
        assert kwargs == {"raw": True} and len(objs) == 1
        assert set(objs[0]) == {viewer.MIME_TYPE, "text/plain"}
        assert "<script" not in json.dumps(objs[0])
    assert set(fig._repr_mimebundle_()) == {viewer.MIME_TYPE, "text/plain"}
    payload = shown[0][0][0][viewer.MIME_TYPE]
    assert set(payload) == {"data", "layout", "frames", "config"} and len(payload["frames"]) == 10


def test_player_accepts_a_batch_and_rejects_bad_input(clips) -> None:
    batch = np.stack([clips["old_16_000"][:12], clips["neutral_01_000"][:12]])
    fig = viewer.player(batch)
    assert sum(1 for key in fig.layout if key.startswith("scene")) == 2 and len(fig.frames) == 12
    assert len(viewer.player(clips["old_16_000"][:5]).frames) == 5
    with pytest.raises(SmlibError, match="got 1 titles for 2 clips"):
        viewer.player(list(batch), titles=["one"])
    with pytest.raises(SmlibError, match="at least one clip"):
        viewer.player([])
    with pytest.raises(SmlibError, match=r"shape \(5, 17\)"):
        viewer.player([np.zeros((5, 17))])
    with pytest.raises(SmlibError, match="max_frames=0"):
        viewer.player(batch, max_frames=0)


# ------------------------------------------------------------------------------ in a browser
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(what: str, probe, timeout: float):
    """Call ``probe()`` until it returns something truthy (exceptions count as not yet)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            value = probe()
            if value:
                return value
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.3)
    pytest.fail(f"{what} did not happen within {timeout:.0f} s")


class _DevTools:
    """The smallest Chrome DevTools Protocol client: one page, one request at a time."""

    def __init__(self, url: str):
        import websocket  # websocket-client, a dependency of jupyter_server

        self.socket = websocket.create_connection(url, timeout=30, suppress_origin=True)
        self.calls = 0

    def call(self, method: str, **params) -> dict:
        self.calls += 1
        self.socket.send(json.dumps({"id": self.calls, "method": method, "params": params}))
        while True:
            reply = json.loads(self.socket.recv())
            if reply.get("id") == self.calls:
                if "error" in reply:
                    raise ValueError(f"{method}: {reply['error']}")
                return reply["result"]

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")


PLOT_STATE = """(() => {
  const plot = document.querySelector('.jp-OutputArea .js-plotly-plot');
  if (!plot || !plot._fullLayout || !plot._transitionData) return null;
  const box = plot.getBoundingClientRect();
  return {frames: (plot._transitionData._frames || []).length, canvases: plot.querySelectorAll('canvas').length,
          active: plot._fullLayout.sliders[0].active, box: [box.left, box.top, box.width, box.height],
          webglError: plot.innerText.includes('WebGL')};
})()"""


def _player_notebook(path: Path, bvh_dir: Path) -> None:
    import nbformat
    from nbclient import NotebookClient

    paths = [str(bvh_dir / f"{name}.bvh") for name in ("neutral_01_000", "old_16_000")]
    code = (
        "from smlib import viewer\nfrom smlib.bvh import read_bvh\n"
        f"clips = [read_bvh(path).downsample(4) for path in {paths!r}]\n"
        "viewer.player(clips, titles=['neutral walk', 'old jump'])"
    )
    notebook = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("# Player"), nbformat.v4.new_code_cell(code)])
    notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    NotebookClient(notebook, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    nbformat.write(notebook, path)


def _count_colour(pixels: np.ndarray, hex_color: str, tolerance: int = 40) -> int:
    rgb = np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(pixels.astype(int) - rgb).max(-1) <= tolerance).sum())


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's Chromium at /usr/bin/chromium (apt-get install chromium)")
def test_player_renders_in_jupyterlab_in_headless_chromium(bvh_dir: Path, tmp_path: Path) -> None:
    for module in ("nbclient", "nbformat", "jupyterlab", "websocket"):
        pytest.importorskip(module, reason="JupyterLab and nbclient come with the notebooks extra")
    from PIL import Image

    served = tmp_path / "served"
    served.mkdir()
    notebook = served / "player.ipynb"
    _player_notebook(notebook, bvh_dir)
    (output,) = json.loads(notebook.read_text())["cells"][1]["outputs"]
    assert set(output["data"]) == {viewer.MIME_TYPE, "text/plain"}  # no HTML, no embedded plotly.js
    assert notebook.stat().st_size < 1_000_000

    lab_port = _free_port()
    env = dict(os.environ, JUPYTER_RUNTIME_DIR=str(tmp_path / "runtime"), JUPYTER_CONFIG_DIR=str(tmp_path / "config"))
    lab = subprocess.Popen([sys.executable, "-m", "jupyter", "lab", "--no-browser", "--allow-root", "--ip=127.0.0.1",
                            f"--port={lab_port}", "--ServerApp.token=", "--ServerApp.password=",
                            f"--ServerApp.root_dir={served}"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    profile = tmp_path / "chromium-profile"
    browser = None
    try:
        _wait_for("JupyterLab start", lambda: urllib.request.urlopen(
            f"http://127.0.0.1:{lab_port}/api/contents/player.ipynb?content=0", timeout=2).status == 200, 60)
        browser = subprocess.Popen(
            [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={profile}", "--window-size=1400,1000", "--remote-debugging-port=0",
             f"http://127.0.0.1:{lab_port}/lab/tree/player.ipynb"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        port = _wait_for("Chromium's DevTools port", lambda: (profile / "DevToolsActivePort").read_text().split()[0], 30)
        targets = _wait_for("a page in Chromium", lambda: [t for t in json.load(urllib.request.urlopen(
            f"http://127.0.0.1:{port}/json/list", timeout=2)) if t["type"] == "page"], 30)
        page = _DevTools(targets[0]["webSocketDebuggerUrl"])
        state = _wait_for("the player in the notebook", lambda: (lambda s: s if s and s["canvases"] else None)(
            page.evaluate(PLOT_STATE)), 60)
        assert state["frames"] == 82 and not state["webglError"], state
        time.sleep(1.0)  # let WebGL finish its first draw
        shot = base64.b64decode(page.call("Page.captureScreenshot", format="png")["data"])
        (tmp_path / "player.png").write_bytes(shot)
        pixels = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"))
        left, top, width, height = (int(v) for v in state["box"])
        assert width > 600 and height > 300, state["box"]
        plot = pixels[top : top + height, left : left + width]
        for half in (plot[:, : width // 2], plot[:, width // 2 :]):  # both clips drawn, in bone colours
            assert _count_colour(half, LEFT_COLOR) > 100 and _count_colour(half, RIGHT_COLOR) > 100
        assert (plot < 235).any(-1).mean() > 0.03  # floor, figures and controls: not an empty cell
        page.evaluate("document.querySelector('.js-plotly-plot .updatemenu-button')"
                      ".dispatchEvent(new MouseEvent('click', {bubbles: true}))")  # Play
        _wait_for("frames advancing after Play", lambda: page.evaluate(PLOT_STATE)["active"] > 3, 20)
    finally:
        for process in (browser, lab):
            if process is not None and process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
                process.wait(timeout=20)
