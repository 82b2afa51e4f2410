"""Trained runs: checkpoint files, loading a run for sampling, the pretrained model, ``history.csv``.

A run folder holds ``config.json``, ``history.csv`` and ``checkpoint.pt`` (``docs/design.md``
lists the checkpoint's keys). ``load_run`` turns a folder or checkpoint into a ``Run``: the EMA
denoiser in eval mode with its diffusion, normaliser and config, which is what sampling,
editing and evaluation need; none of them imports the trainer.

``Run.encode`` and ``Run.decode`` are the one place where raw features ``[T, 132]`` become the
model's diffused channels ``x0 [B, D, T]`` and back (``smlib.layout`` says which channels those are).

The pretrained CPU model ships inside the package (``pretrained_dir()``), so ``load_run()`` with
no path works from a clone and from an installed wheel alike.
"""

from __future__ import annotations

import csv
import hashlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from smlib.config import package_dir
from smlib.diffusion import Diffusion, SampleResult
from smlib.errors import CheckpointError, SmlibError
from smlib.files import atomic_write, to_numpy
from smlib.layout import N_MOTION, from_diffused, n_diffused
from smlib.models import Denoiser
from smlib.normalize import Normalizer
from smlib.recipe import TrainConfig
from smlib.windows import continuous_quaternion_signs

__all__ = [
    "CHECKPOINT_FORMAT", "CHECKPOINT_NAME", "SAMPLING_KEYS", "OPTIONAL_KEYS", "pretrained_dir",
    "pretrained_checkpoint", "parameter_digest", "save_checkpoint", "load_checkpoint", "read_history_rows",
    "read_history", "Run", "load_run", "export_for_sampling", "check_data",
]

#: Version of the checkpoint layout; 3: preconditioning, the quaternion-sign convention, the
#: validation split (a run knows whether it was trained with one).
CHECKPOINT_FORMAT = 3
CHECKPOINT_NAME = "checkpoint.pt"
#: What ``load_run`` needs; a full checkpoint adds model, disc, opt, disc_opt, rng, ... for resuming.
SAMPLING_KEYS = ("ema", "step", "config", "normalizer", "data_hash", "data_split", "quaternion_signs",
                 "format_version")
#: Kept by ``export_for_sampling`` when present: training windows per (style, content) pair.
OPTIONAL_KEYS = ("label_counts",)


def pretrained_dir() -> Path:
    """The pretrained CPU run shipped with the package: ``checkpoint.pt``, ``config.json``,
    ``history.csv`` and ``classifiers.pt`` (the classifiers it was evaluated with)."""
    return package_dir() / "pretrained" / "cpu"


def pretrained_checkpoint() -> Path:
    """``pretrained_dir() / "checkpoint.pt"``."""
    return pretrained_dir() / CHECKPOINT_NAME


# ----------------------------------------------------------------------------- checkpoint files


def parameter_digest(model: torch.nn.Module) -> str:
    """sha256 of all parameters' bytes, in order: equal digests mean bit-identical weights."""
    digest = hashlib.sha256()
    for p in model.state_dict().values():
        digest.update(p.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Write ``state`` atomically (``files.atomic_write``): a crash at any moment leaves either the
    old or the new checkpoint, never a partial one."""
    return atomic_write(path, lambda handle: torch.save(state, handle))


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint dict (see docs/design.md); CheckpointError if missing or corrupt."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file (train one with `smlib train`, or leave "
                              f"--checkpoint out to use the pretrained model)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many kinds for a truncated or foreign file
        raise CheckpointError(f"{path}: not a readable smlib checkpoint ({type(error).__name__}: "
                              f"{error})") from error
    if isinstance(state, dict) and state.get("format_version", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {state['format_version']}, this smlib "
                              f"reads format {CHECKPOINT_FORMAT}; retrain or re-export it")
    missing = [k for k in SAMPLING_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not an smlib checkpoint, missing keys {missing}")
    return state


# ----------------------------------------------------------------------------- history.csv


def read_history_rows(path: str | os.PathLike) -> list[dict[str, float]]:
    """The rows of a ``history.csv`` as dicts (``step`` an int, the rest floats)."""
    with open(path, newline="") as f:
        return [{k: (int(v) if k == "step" else float(v)) for k, v in row.items()}
                for row in csv.DictReader(f)]


def read_history(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``history.csv`` (a file or a run folder) as columns: ``{"step": [...], "noise": [...]}``."""
    path = Path(path)
    path = path / "history.csv" if path.is_dir() else path
    rows = read_history_rows(path) if path.exists() else []
    columns = list(rows[0]) if rows else []
    return {c: np.array([row[c] for row in rows]) for c in columns}


# ----------------------------------------------------------------------------- a loaded run


@dataclass
class Run:
    """A trained run ready for sampling and evaluation: ``model`` holds the EMA weights in eval
    mode; ``history`` is ``history.csv`` as columns (empty if absent); ``quaternion_signs`` is the
    sign convention of the windows it was trained on (``encode`` applies it to new clips)."""

    model: Denoiser
    diffusion: Diffusion
    normalizer: Normalizer
    config: TrainConfig
    step: int
    history: dict[str, np.ndarray]
    data_hash: str
    path: Path
    quaternion_signs: str = "continuous"
    data_split: str = ""  # PreparedData.split_name of the data it was trained on
    label_counts: np.ndarray | None = None  # [n_styles, n_contents] training windows per label pair

    def unseen_pairs(self, styles: Any, contents: Any) -> list[tuple[int, int]]:
        """The (style, content) pairs among ``zip(styles, contents)`` with no training window."""
        if self.label_counts is None:
            return []
        pairs = sorted({(int(s), int(c)) for s, c in zip(np.atleast_1d(styles), np.atleast_1d(contents))})
        return [(s, c) for s, c in pairs if self.label_counts[s, c] == 0]

    def trained_contents(self) -> list[int]:
        """The content labels with at least one training window (all of them when unknown)."""
        if self.label_counts is None:
            return list(range(self.config.model.n_contents))
        return [int(c) for c in np.flatnonzero(self.label_counts.sum(axis=0) > 0)]

    @property
    def multitask(self) -> bool:
        return self.config.model.multitask

    @property
    def n_diffused(self) -> int:
        """Channels the diffusion acts on (``layout.n_diffused``)."""
        return n_diffused(len(self.normalizer.active), self.multitask)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def encode(self, features: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw features ``[T, 132]`` or ``[B, T, 132]`` -> (diffused ``x0 [B, D, T]``, root ``[B, 4, T]``).

        Both are z-scores, float32 on the run's device. The quaternion signs are chosen the way
        the training windows' were (``quaternion_signs``), so a real clip looks to the model like
        the clips it learned from. Taught in notebooks/06, section 5.
        """
        raw = np.asarray(features.detach().cpu() if isinstance(features, torch.Tensor) else features, np.float64)
        if raw.ndim == 2:
            raw = raw[None]
        if raw.ndim != 3 or raw.shape[-1] < N_MOTION:
            raise SmlibError(f"encode takes features [T, 132] or [B, T, 132]; got shape {raw.shape}")
        if self.quaternion_signs == "continuous":
            raw = continuous_quaternion_signs(raw[..., :N_MOTION])
        x = self.normalizer.normalize(torch.as_tensor(raw[..., :N_MOTION].transpose(0, 2, 1).copy()))
        x0, root = self.normalizer.diffused_channels(x, self.multitask)
        return x0.float().to(self.device), root.float().to(self.device)

    def decode(self, result: SampleResult) -> np.ndarray:
        """Raw features ``[B, T, 132]`` (numpy float64) of a sampler's result.

        ``result.x0 [B, D, T]`` holds the diffused channels; a multi-task model's ``root [B,4,T]``
        and ``contacts [B,4,T]`` (logits) heads are in ``result.heads``, with ``root_velocity
        [B,4,T-1]`` if it has one (the root is then ``Normalizer.integrate_root``). A model without
        heads carries the root in ``x0`` (no contacts: 0). An edit that keeps a given path puts it
        in afterwards (``editing.with_root``). Contacts are the contact head's logits > 0.
        """
        heads = {key: value.double() if isinstance(value, torch.Tensor) else value
                 for key, value in result.heads.items()}
        rot, root = from_diffused(result.x0.double(), self.multitask)
        if root is None:
            if heads.get("root") is None:
                raise SmlibError("a multi-task model's root comes from its root head: the result has no 'root'")
            root = self.normalizer.root_from_head(heads["root"], heads.get("root_velocity"),
                                                  self.config.model.root_frame)
        return self.normalizer.merge(rot, root, heads.get("contacts")).cpu().numpy()

def load_run(path: str | os.PathLike | None = None, device: str | torch.device = "cpu") -> Run:
    """Load ``RUN_DIR`` or ``RUN_DIR/checkpoint.pt`` (default: the pretrained model,
    ``pretrained_dir()``); CheckpointError if missing or corrupt."""
    path = Path(path) if path is not None else pretrained_dir()
    ckpt_path = path / CHECKPOINT_NAME if path.is_dir() else path
    state = load_checkpoint(ckpt_path)
    try:
        cfg = TrainConfig.from_dict(state["config"])
        diffusion = Diffusion(cfg.schedule, cfg.num_timesteps)
        model = Denoiser(cfg.model, diffusion)
        model.load_state_dict(state["ema"])
        normalizer = Normalizer.from_dict(to_numpy(state["normalizer"]))
    except (SmlibError, RuntimeError, KeyError, TypeError) as error:
        raise CheckpointError(f"{ckpt_path}: checkpoint does not match this smlib's model or "
                              f"config ({error})") from error
    model = model.to(device).eval().requires_grad_(False)
    return Run(model=model, diffusion=diffusion, normalizer=normalizer, config=cfg, step=int(state["step"]),
               history=read_history(ckpt_path.parent / "history.csv"), data_hash=str(state["data_hash"]),
               path=ckpt_path, quaternion_signs=str(state["quaternion_signs"]), data_split=str(state["data_split"]),
               label_counts=state["label_counts"].numpy() if state.get("label_counts") is not None else None)


def export_for_sampling(run_dir: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Write a slim checkpoint to ``dst`` (a ``.pt`` path or a folder): the EMA weights and what
    ``load_run`` needs, about a quarter of the full checkpoint (no raw weights, discriminator,
    optimiser state or RNG states, so it cannot be resumed). ``config.json`` and
    ``history.csv`` are copied beside it."""
    state = load_checkpoint(run_dir)
    dst = Path(dst)
    dst = dst / CHECKPOINT_NAME if dst.suffix != ".pt" else dst
    source = Path(run_dir) if Path(run_dir).is_dir() else Path(run_dir).parent
    save_checkpoint(dst, {key: state[key] for key in (*SAMPLING_KEYS, *OPTIONAL_KEYS) if key in state})
    for name in ("config.json", "history.csv"):
        if (source / name).exists() and (source / name).resolve() != (dst.parent / name).resolve():
            shutil.copyfile(source / name, dst.parent / name)
    return dst


def check_data(run: Run, data: Any) -> None:
    """CheckpointError unless ``data`` (``PreparedData``) is what ``run`` was trained on."""
    channels = n_diffused(len(data.normalizer.active), run.multitask)
    if channels != run.config.model.n_channels:
        raise CheckpointError(f"{run.path}: model takes {run.config.model.n_channels} diffused "
                              f"channels, the data gives {channels}")
    if run.data_hash != data.data_hash:
        raise CheckpointError(f"{run.path}: trained on data with hash {run.data_hash[:12]}, "
                              f"given data has hash {data.data_hash[:12]}")
    if run.data_split and run.data_split != data.split_name:
        hint = "load_dataset(..., validation=True)" if "validation" in run.data_split else "load_dataset(...)"
        raise CheckpointError(f"{run.path}: trained on the {run.data_split!r} split, the data given is split "
                              f"{data.split_name!r}; load it with {hint}")
