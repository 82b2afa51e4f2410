"""The content and style classifiers every model is judged by (the FID features of Eq. 13).

The reference's classifiers are broken (B7, B8: MSE on softmax outputs, the wrong network
trained, labels fed as inputs; B10, B13: BatchNorm and a minibatch statistic make a clip's
features depend on its batch). Here both are small GroupNorm 1-D conv nets over normalised
motion ``[B, 128, T]``, trained with cross-entropy on the TRAINING windows only, once per data
split, and saved in ``classifiers.pt`` so that every model on that split is judged by the same
pair (``resolve_classifiers``). Taught in notebooks/07, section 3.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from smlib.config import DEFAULT_CACHE, budget
from smlib.errors import CheckpointError, DataError
from smlib.files import atomic_write, to_numpy, to_storable
from smlib.layout import N_MOTION, POSITION_CHANNELS, YAW_CHANNEL
from smlib.metrics import accuracy
from smlib.normalize import Normalizer
from smlib.xia import CONTENTS, STYLES

__all__ = [
    "CLASSIFIERS_FORMAT", "CLASSIFIER_STEPS", "MotionClassifier", "classifier_steps", "classifier_input",
    "Classifiers", "load_classifiers", "check_classifiers", "train_classifiers", "resolve_classifiers",
]

#: Version of ``classifiers.pt``; 3: loadable with ``weights_only=True``, trained on the
#: training windows of the data's split (without the validation clips when it has them).
CLASSIFIERS_FORMAT = 3
#: Training steps per classifier. On the 56-file data (191 training, 84 held-out windows) 200
#: steps reach 97% held-out content and 85% style accuracy (mean of 3 seeds) in ~20 s of one CPU
#: core for both; more steps only overfit the training windows.
CLASSIFIER_STEPS = 200


class _ResidualBlock(nn.Module):
    """GroupNorm -> LeakyReLU -> conv, twice, plus a 1x1 skip; then halve the time axis.

    GroupNorm normalises each clip on its own, so nothing here depends on the batch (B10/B13).
    """

    def __init__(self, c_in: int, c_out: int, groups: int = 8):
        super().__init__()
        self.body = nn.Sequential(
            nn.GroupNorm(groups, c_in), nn.LeakyReLU(0.2), nn.Conv1d(c_in, c_out, 3, padding=1),
            nn.GroupNorm(groups, c_out), nn.LeakyReLU(0.2), nn.Conv1d(c_out, c_out, 3, padding=1),
        )
        self.skip = nn.Conv1d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, c_in, T] -> [B, c_out, T // 2]``."""
        return F.avg_pool1d((self.body(x) + self.skip(x)) / math.sqrt(2.0), 2)


class MotionClassifier(nn.Module):
    """A 1-D conv net over normalised motion ``[B, 128, T]`` (124 rotation + 4 root channels).

    ``features(x) -> [B, feature_dim]`` is the penultimate layer used for FID (Eq. 13);
    ``forward(x) -> logits [B, n_classes]``. Always evaluate it in ``eval()`` mode (dropout off).
    """

    def __init__(self, n_classes: int, in_channels: int = 128, width: int = 32, feature_dim: int = 256,
                 depth: int = 2, dropout: float = 0.2):
        super().__init__()
        self.config = dict(n_classes=n_classes, in_channels=in_channels, width=width,
                           feature_dim=feature_dim, depth=depth, dropout=dropout)
        widths = [width * 2 ** i for i in range(depth + 1)]
        self.stem = nn.Conv1d(in_channels, widths[0], 3, padding=1)
        self.blocks = nn.Sequential(*[_ResidualBlock(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.to_features = nn.Sequential(nn.GroupNorm(8, widths[-1]), nn.LeakyReLU(0.2))
        self.project = nn.Linear(widths[-1], feature_dim)
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(feature_dim, n_classes)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, C, T] -> [B, feature_dim]``: conv stack, mean over time, linear + LeakyReLU."""
        h = self.to_features(self.blocks(self.stem(x))).mean(-1)
        return F.leaky_relu(self.project(h), 0.2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, C, T] -> logits [B, n_classes]``."""
        return self.head(self.dropout(self.features(x)))


def classifier_steps() -> int:
    """``CLASSIFIER_STEPS``, or 40 in fast mode."""
    return budget(CLASSIFIER_STEPS, 40)


def classifier_input(normalizer: Normalizer, raw: Any) -> torch.Tensor:
    """Raw features ``[N, T, 132|128]`` -> the classifiers' input, z-scores ``[N, 128, T]`` float32."""
    raw = torch.as_tensor(np.asarray(raw) if not isinstance(raw, torch.Tensor) else raw)
    return normalizer.normalize(raw[..., :N_MOTION].transpose(-1, -2).double()).float()


def _random_world_move(raw: torch.Tensor, generator: torch.Generator, shift: float) -> torch.Tensor:
    """Turn each raw window ``[B, T, 128]`` about the vertical axis and slide it on the floor.

    The labels do not depend on where the actor stands or faces, so this is a label-preserving
    augmentation: rotation channels are facing-relative and stay; root x, z rotate and shift,
    and the yaw turns with them (wrapped to (-pi, pi]).
    """
    angle = (torch.rand(len(raw), 1, generator=generator, dtype=raw.dtype) * 2 - 1) * math.pi
    offset = (torch.rand(len(raw), 1, 2, generator=generator, dtype=raw.dtype) * 2 - 1) * shift
    x_channel, z_channel = POSITION_CHANNELS.start, POSITION_CHANNELS.start + 2
    x, z, yaw = raw[..., x_channel], raw[..., z_channel], raw[..., YAW_CHANNEL]
    cos, sin = torch.cos(angle), torch.sin(angle)
    moved = raw.clone()
    moved[..., x_channel] = cos * x + sin * z + offset[..., 0]
    moved[..., z_channel] = -sin * x + cos * z + offset[..., 1]
    moved[..., YAW_CHANNEL] = torch.remainder(yaw + angle + math.pi, 2 * math.pi) - math.pi
    return moved


@dataclass
class Classifiers:
    """The content and style classifiers that every model on one data split is judged by."""

    content: MotionClassifier
    style: MotionClassifier
    normalizer: Normalizer
    data_hash: str
    report: dict[str, Any] = field(default_factory=dict)
    data_split: str = ""  # PreparedData.split_name of the windows they were trained on  # held-out accuracies, steps, seed, time

    @torch.no_grad()
    def features(self, raw: Any, batch_size: int = 512) -> tuple[np.ndarray, np.ndarray]:
        """Raw windows ``[N, T, 132]`` -> (content features ``[N, D]``, style features ``[N, D]``)."""
        content, style = self.content.eval(), self.style.eval()
        x = classifier_input(self.normalizer, raw)
        parts = [(content.features(b), style.features(b)) for b in x.split(batch_size)]
        return (torch.cat([p[0] for p in parts]).double().numpy(),
                torch.cat([p[1] for p in parts]).double().numpy())

    @torch.no_grad()
    def predict(self, raw: Any) -> tuple[np.ndarray, np.ndarray]:
        """Raw windows ``[N, T, 132]`` -> (content labels ``[N]``, style labels ``[N]``)."""
        x = classifier_input(self.normalizer, raw)
        return (self.content.eval()(x).argmax(-1).numpy(), self.style.eval()(x).argmax(-1).numpy())

    def save(self, path: str | Path) -> Path:
        """Write ``classifiers.pt`` atomically; it loads with ``torch.load(weights_only=True)``."""
        state = {
            "format_version": CLASSIFIERS_FORMAT,
            "content": {"config": self.content.config, "state": self.content.state_dict()},
            "style": {"config": self.style.config, "state": self.style.state_dict()},
            "normalizer": to_storable(self.normalizer.to_dict()),
            "data_hash": self.data_hash,
            "data_split": self.data_split,
            "report": self.report,
        }
        return atomic_write(path, lambda handle: torch.save(state, handle))


def load_classifiers(path: str | Path, data: Any = None) -> Classifiers:
    """Read ``classifiers.pt``; CheckpointError if missing, corrupt or trained on other data."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such classifiers file; train them with train_classifiers(data)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if state.get("format_version") != CLASSIFIERS_FORMAT:
            raise KeyError(f"format_version {state.get('format_version')} (expected {CLASSIFIERS_FORMAT})")
        nets = []
        for key in ("content", "style"):
            net = MotionClassifier(**state[key]["config"])
            net.load_state_dict(state[key]["state"])
            nets.append(net.eval().requires_grad_(False))
        bundle = Classifiers(*nets, Normalizer.from_dict(to_numpy(state["normalizer"])), str(state["data_hash"]),
                             dict(state.get("report", {})), str(state.get("data_split", "")))
    except CheckpointError:
        raise
    except Exception as error:  # a truncated or foreign file: name it and say why
        why = f"{type(error).__name__}: {error}"
        raise CheckpointError(f"{path}: not a readable classifiers file ({why})") from None
    if data is not None:
        check_classifiers(bundle, data, f"{path}: ")
    return bundle


def check_classifiers(bundle: Classifiers, data: Any, where: str = "") -> None:
    """CheckpointError unless ``bundle`` was trained on ``data`` (its hash) and its split's training windows."""
    if data.data_hash and bundle.data_hash and bundle.data_hash != data.data_hash:
        raise CheckpointError(
            f"{where}classifiers were trained on data {bundle.data_hash[:12]}, the data given is "
            f"{data.data_hash[:12]}; train new ones with train_classifiers(data)")
    if bundle.data_split and bundle.data_split != data.split_name:
        raise CheckpointError(
            f"{where}classifiers were trained on the {bundle.data_split!r} split's training windows, the "
            f"data given is split {data.split_name!r}; train new ones with train_classifiers(data)")


def _fit(net: MotionClassifier, raw: torch.Tensor, labels: torch.Tensor, normalizer: Normalizer,
         steps: int, batch_size: int, lr: float, generator: torch.Generator, augment: bool) -> list[float]:
    """Cross-entropy training on random minibatches of raw windows ``[N, T, 128]`` (fix B7/B8)."""
    optimizer = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    shift = float(normalizer.std[[POSITION_CHANNELS.start, POSITION_CHANNELS.start + 2]].mean())  # ~1 std on the floor
    losses = []
    net.train()
    for _ in range(steps):
        index = torch.randint(len(raw), (min(batch_size, len(raw)),), generator=generator)
        batch = _random_world_move(raw[index], generator, shift) if augment else raw[index]
        loss = F.cross_entropy(net(classifier_input(normalizer, batch)), labels[index])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


def train_classifiers(data: Any, steps: int | None = None, seed: int = 0,
                      path: str | Path | None = None, batch_size: int = 64, lr: float = 2e-3,
                      augment: bool = True, width: int = 32, depth: int = 2,
                      feature_dim: int = 256) -> Classifiers:
    """Train the content and the style classifier on the TRAIN windows only (never on validation or
    held-out windows); report their accuracy on every split.

    ``steps`` defaults to ``CLASSIFIER_STEPS`` per classifier (fast mode: 40). ``augment``
    turns and slides each window on the floor (``_random_world_move``): it made no measurable
    difference to held-out accuracy (3 seeds: content 0.97 vs 0.98, style 0.85 vs 0.84 without)
    but makes the features ignore where the actor stands and faces, which no label depends on.
    Randomness (initialisation, minibatches, augmentation, dropout) comes from ``seed`` alone;
    the global RNG is left as it was. Saved to ``path`` (``classifiers.pt``) when given.
    """
    steps = classifier_steps() if steps is None else int(steps)
    if len(data.train) < 2:
        raise DataError(f"train_classifiers needs training windows; the data has {len(data.train)}")
    raw = torch.from_numpy(np.ascontiguousarray(data.train.windows[..., :N_MOTION]))
    start = time.perf_counter()
    nets, curves = {}, {}
    with torch.random.fork_rng(devices=[]):
        for offset, (name, labels, n_classes) in enumerate(
                (("content", data.train.contents, len(CONTENTS)), ("style", data.train.styles, len(STYLES)))):
            torch.manual_seed(seed * 2 + offset)
            generator = torch.Generator().manual_seed(seed * 2 + offset)
            net = MotionClassifier(n_classes, N_MOTION, width, feature_dim, depth)
            curves[name] = _fit(net, raw, torch.from_numpy(labels.astype(np.int64)), data.normalizer, steps,
                                batch_size, lr, generator, augment)
            nets[name] = net.eval().requires_grad_(False)
    bundle = Classifiers(nets["content"], nets["style"], data.normalizer, data.data_hash, data_split=data.split_name)
    report: dict[str, Any] = {
        "steps": steps, "seed": seed, "augment": augment, "train_seconds": time.perf_counter() - start,
        "final_loss_content": float(np.mean(curves["content"][-10:])),
        "final_loss_style": float(np.mean(curves["style"][-10:])),
    }
    for split in ("train", "validation", "heldout"):
        windows = getattr(data, split)
        if len(windows):
            content, style = bundle.predict(windows.windows)
            report[f"{split}_content_accuracy"] = accuracy(content, windows.contents)
            report[f"{split}_style_accuracy"] = accuracy(style, windows.styles)
    bundle.report = report
    if path is not None:
        bundle.save(path)
    return bundle


def resolve_classifiers(data: Any, classifiers: Classifiers | str | Path | None = None,
                        run_dir: str | Path | None = None, seed: int = 0,
                        say: Callable[[str], None] = print) -> Classifiers:
    """The classifiers to judge models on ``data`` by, trained once per data split.

    ``classifiers`` may be a ``Classifiers`` (checked against ``data``), or a path: loaded if it
    exists, else trained and saved there. With None: ``run_dir/classifiers.pt`` if present, else the cache file
    ``~/.cache/smlib/classifiers/<data hash>-<steps>-<seed>.pt``, trained on first use. Training
    is announced through ``say``.
    """
    if isinstance(classifiers, Classifiers):
        if data is not None:
            check_classifiers(classifiers, data)
        return classifiers
    steps = classifier_steps()
    if classifiers is not None:
        path = Path(classifiers)
    elif run_dir is not None and (Path(run_dir) / "classifiers.pt").is_file():
        path = Path(run_dir) / "classifiers.pt"
    else:
        signs = "" if data.quaternion_signs == "continuous" else f"-{data.quaternion_signs}"
        name = f"{data.data_hash[:16] or 'nohash'}-{data.split_name}{signs}-{steps}-{seed}-v{CLASSIFIERS_FORMAT}.pt"
        path = DEFAULT_CACHE / "classifiers" / name
    if path.is_file():
        return load_classifiers(path, data)
    say(f"no classifiers for this data at {path}; training them ({steps} steps each, seed {seed})")
    return train_classifiers(data, steps=steps, seed=seed, path=path)

