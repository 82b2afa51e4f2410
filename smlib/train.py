"""The training loop of the multi-task denoiser (paper Eq. 12, Table 1), checkpoints and resume.

One step, for a batch of normalised windows ``x [B,128,T]``:

1. split off the active rotation channels ``rot [B,C,T]`` and the clean root ``[B,4,T]``
   (a model without heads, i.e. a baseline, diffuses ``cat(rot, root)`` instead);
2. draw ``t`` (uniform or antithetic) and noise, and diffuse (Eq. 7);
3. the denoiser predicts eps | x0 | v (``ModelConfig.prediction``) plus root and contact heads,
   with each label replaced by the null label 10% of the time (classifier-free guidance);
4. ``x0_hat`` is recovered from the prediction (Eq. 8) and every enabled term of Eq. 12 is
   computed: noise, root, foot, velocity and acceleration on ``x0_hat`` (reference bug B1
   fixed; each clip weighted by alpha_bar_t, see ``loss_terms``), and the generator's
   adversarial term ``(D(fake) - 1)^2`` (B2 fixed), the fake being the clamped ``x0_hat`` (B14)
   + predicted root + ``sigmoid(contacts)``;
5. the discriminator takes its own LSGAN step on real vs detached fake;
6. the EMA copy of the denoiser is updated with the reference warm-up.

Every draw of a step (batch order, timesteps, noise, label dropout, dropout) is a pure function
of ``(seed, rank, step)``, so an interrupted run resumed from its checkpoint equals the
uninterrupted run bit for bit on CPU. The same code runs under ``torchrun`` with
DistributedDataParallel (gloo on CPU, nccl on GPU); rank 0 writes the files.

Run folder: ``config.json``, ``history.csv`` (one row per ``log_every`` steps: the mean of each
loss term, lr, clips/s, wall time) and ``checkpoint.pt`` (written atomically).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import dataclasses
import hashlib
import json
import math
import os
import random
import shutil
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from smlib import losses
from smlib.config import budget
from smlib.data import Normalizer, PreparedData, load_dataset
from smlib.diffusion import Diffusion, drop_labels
from smlib.errors import CheckpointError, DataError, SmlibError
from smlib.losses import LossWeights
from smlib.models import FINDLAY_NETWORK, Denoiser, Discriminator, ModelConfig

FORMAT_VERSION = 2  # 2: input filter, root-velocity head, sign-continuous windows
CHECKPOINT_NAME = "checkpoint.pt"
PRESETS = ("cpu", "gpu")
BASELINES = ("ddpm", "findlay")
SCHEDULES = ("linear", "cosine")
TIMESTEP_SAMPLING = ("uniform", "antithetic")
PHYSICAL_WEIGHTINGS = ("alpha_bar", "none")
# Settings that may change when a run is resumed; everything else must match the checkpoint.
RESUMABLE_KEYS = ("max_steps", "checkpoint_every", "log_every", "device")


class TrainingError(SmlibError):
    """Training stopped (e.g. a non-finite loss); the message names the step and the term."""


# ----------------------------------------------------------------------------- configuration


@dataclass
class TrainConfig:
    """Everything that defines a run; saved as ``config.json`` and inside each checkpoint.

    Defaults follow the paper's Table 1 (lr 2e-4, Adam betas (0.9, 0.999), eps 1e-8,
    discriminator lr 1e-4, EMA 0.9999, 1000 diffusion steps); the reference code used
    betas (0.5, 0.999). ``batch_size`` is the global batch (split over DDP ranks).
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    losses: LossWeights = field(default_factory=LossWeights)
    schedule: str = "linear"
    diffusion_steps: int = 1000
    batch_size: int = 64
    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    disc_lr: float = 1e-4
    ema_decay: float = 0.9999
    timestep_sampling: str = "uniform"
    p_drop_style: float = 0.1  # classifier-free guidance: each label is nulled with this chance
    p_drop_content: float = 0.1
    x0_clamp: float = 5.0  # the discriminator sees x0_hat clamped to +-5 z-scores (B14)
    physical_weighting: str = "alpha_bar"  # "alpha_bar" | "none": see loss_terms
    grad_clip: float = 0.0  # max gradient norm; 0 = off (the paper clips nothing)
    max_steps: int = 1000
    checkpoint_every: int = 500
    log_every: int = 10
    seed: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:1" ...
    amp: bool = False  # bf16 autocast on CUDA

    @classmethod
    def preset(cls, name: str, baseline: str | None = None) -> TrainConfig:
        """``cpu``: the laptop-sized model (>= 400 clips/s on 2 cores); ``gpu``: the
        reference-scale network with Table 1's batch of 128. Fast mode shrinks ``max_steps``.
        ``baseline`` ("ddpm" | "findlay") gives a Table 2 comparison model (``apply_switches``)."""
        if name not in PRESETS:
            raise SmlibError(f"unknown training preset {name!r}; valid presets: {', '.join(PRESETS)}")
        if name == "cpu":
            # x0 prediction: measured better than eps after 500 steps on the 56-file data
            # (content FID 10.7 vs 24.7, style accuracy 0.30 vs 0.20); 7500 steps = 480k clips,
            # 19 minutes at the measured 430 clips/s on 2 cores.
            # Eqs. 9-10 against the clip's own derivatives, 30x the noise term: an x0 regression's
            # error is nearly white, and with the paper's form (weight 0.01) the samples shook 4.5x
            # more than real motion; this gives 1.85x (README, "Smooth samples").
            weights = LossWeights(physical_target="data", velocity=30.0, acceleration=30.0)
            cfg = cls(model=ModelConfig.preset("cpu", prediction="x0"), losses=weights, batch_size=64,
                      max_steps=budget(7_500, 20), checkpoint_every=budget(500, 10))
        else:
            cfg = cls(model=ModelConfig.preset("gpu"), batch_size=128,
                      max_steps=budget(200_000, 20), checkpoint_every=budget(5000, 10))
        return apply_switches(cfg, baseline=baseline)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (nested model and loss configs, tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        values = dict(values)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise SmlibError(f"unknown TrainConfig keys {unknown}; valid keys: {sorted(known)}")
        if "model" in values:
            values["model"] = ModelConfig.from_dict(values["model"])
        if "losses" in values:
            values["losses"] = LossWeights.from_dict(values["losses"])
        if "betas" in values:
            values["betas"] = tuple(values["betas"])
        return cls(**values)

    def validate(self) -> None:
        """Raise SmlibError naming the first setting outside its valid range."""
        for name, value, valid in [("schedule", self.schedule, SCHEDULES),
                                   ("timestep_sampling", self.timestep_sampling, TIMESTEP_SAMPLING),
                                   ("physical_weighting", self.physical_weighting, PHYSICAL_WEIGHTINGS)]:
            if value not in valid:
                raise SmlibError(f"TrainConfig.{name}={value!r}; expected one of {', '.join(valid)}")
        positive = {"batch_size": self.batch_size, "max_steps": self.max_steps, "lr": self.lr,
                    "checkpoint_every": self.checkpoint_every, "log_every": self.log_every,
                    "diffusion_steps": self.diffusion_steps, "x0_clamp": self.x0_clamp}
        for name, value in positive.items():
            if not value > 0:
                raise SmlibError(f"TrainConfig.{name}={value!r}; expected a positive number")
        if not 0.0 < self.ema_decay <= 1.0:
            raise SmlibError(f"TrainConfig.ema_decay={self.ema_decay!r}; expected 0 < decay <= 1")
        for name in ("p_drop_style", "p_drop_content"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise SmlibError(f"TrainConfig.{name}={getattr(self, name)!r}; expected 0 <= p < 1")


def apply_switches(cfg: TrainConfig, *, no_foot: bool = False, no_root: bool = False,
                   no_physical: bool = False, no_disc: bool = False,
                   baseline: str | None = None) -> TrainConfig:
    """The ablation switches of Table 3 and the baselines of Table 2, as a new config.

    ``baseline="ddpm"`` (Ho et al. 2020): the same U-Net without heads, noise loss only.
    ``baseline="findlay"`` (Findlay et al. 2022): a simpler network (no heads, no attention,
    as ``ModelConfig.preset(..., baseline="findlay")``) trained with noise + adversarial loss.
    Models without heads diffuse the root with the rotations (``diffused_channels``).
    """
    model, switches = cfg.model, {}
    if baseline is not None:
        if baseline not in BASELINES:
            raise SmlibError(f"unknown baseline {baseline!r}; valid baselines: {', '.join(BASELINES)}")
        switches.update(losses.ABLATIONS[baseline])
        model = dataclasses.replace(model, **(FINDLAY_NETWORK if baseline == "findlay" else {"multitask": False}))
    off = {"use_foot": no_foot, "use_root": no_root, "use_physical": no_physical,
           "use_discriminator": no_disc}
    switches.update({name: False for name, is_off in off.items() if is_off})
    return dataclasses.replace(cfg, model=model, losses=dataclasses.replace(cfg.losses, **switches))


# ----------------------------------------------------------------------------- data order


def _seed_of(*parts: int) -> int:
    """A 63-bit seed that is a hash of the integers ``parts`` (independent streams)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint64)[0] >> 1)


class EpochBatches:
    """Batch indices as a pure function of the step, so the data order survives a resume.

    Epoch ``e`` shuffles all ``n`` windows with a permutation seeded by ``(seed, e)``
    (reshuffled every epoch: reference bug B12 fixed); rank ``r`` of ``world`` takes every
    ``world``-th index like DistributedSampler; incomplete batches are dropped.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1):
        self.n, self.batch_size, self.seed, self.rank, self.world = n, batch_size, seed, rank, world
        self.per_rank = n // world
        self.batches_per_epoch = self.per_rank // batch_size
        if self.batches_per_epoch == 0:
            raise DataError(f"the training data has {n} windows, fewer than one batch of "
                            f"{batch_size * world} ({world} rank(s) x {batch_size}); add clips or "
                            f"lower the batch size")
        self._epoch, self._shard = -1, torch.empty(0, dtype=torch.long)

    def position(self, step: int) -> tuple[int, int]:
        """(epoch, batch within the epoch) of ``step``."""
        return divmod(step, self.batches_per_epoch)

    def __call__(self, step: int) -> torch.Tensor:
        epoch, batch = self.position(step)
        if epoch != self._epoch:
            generator = torch.Generator().manual_seed(_seed_of(self.seed, epoch))
            order = torch.randperm(self.n, generator=generator)
            self._epoch, self._shard = epoch, order[self.rank : self.per_rank * self.world : self.world]
        return self._shard[batch * self.batch_size : (batch + 1) * self.batch_size]


def _training_tensors(data: PreparedData) -> dict[str, torch.Tensor]:
    """All training windows, stacked: ``x [N,128,T]``, ``contacts [N,4,T]``, ``style/content [N]``."""
    dataset = data.dataset("train")
    return {"x": dataset.x, "contacts": dataset.contacts, "style": dataset.styles,
            "content": dataset.contents}


def diffused_channels(normalizer: Normalizer, x: torch.Tensor, multitask: bool
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x0 [B,D,T], root [B,4,T])`` from normalised ``x [B,128,T]``: what the diffusion acts on.

    A multi-task model diffuses the active rotations only (``D = C``; a head regresses the
    root); a model without heads (the DDPM / Findlay baselines) diffuses rotations and root
    together (``D = C + 4``, root last).
    """
    rot, root = normalizer.split(x)
    return (rot if multitask else torch.cat([rot, root], dim=1)), root


# ----------------------------------------------------------------------------- EMA


class EMA:
    """Exponential moving average of a model's weights, with the reference's warm-up
    ``decay_n = min(decay, (1 + n) / (10 + n))`` after ``n`` updates. Sampling uses these weights."""

    def __init__(self, model: nn.Module, decay: float):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.decay = decay

    @torch.no_grad()
    def update(self, model: nn.Module, n: int) -> None:
        decay = min(self.decay, (1 + n) / (10 + n))
        for averaged, current in zip(self.model.parameters(), model.parameters()):
            averaged.lerp_(current.detach(), 1.0 - decay)
        for averaged, current in zip(self.model.buffers(), model.buffers()):
            averaged.copy_(current)


# ----------------------------------------------------------------------------- the step


@dataclass
class _Parts:
    """Everything a training step touches: networks (plain, and DDP-wrapped when
    distributed), their optimisers, the EMA copy, the diffusion and the normaliser."""

    cfg: TrainConfig
    model: nn.Module  # DDP-wrapped when distributed
    core: Denoiser  # the plain denoiser
    disc: nn.Module | None  # DDP-wrapped when distributed; None without adversarial loss
    disc_core: Discriminator | None
    opt: torch.optim.Optimizer
    disc_opt: torch.optim.Optimizer | None
    ema: EMA
    diffusion: Diffusion
    normalizer: Normalizer
    device: torch.device
    amp: bool


def _autocast(parts: _Parts) -> contextlib.AbstractContextManager:
    if parts.amp:
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _target(diffusion: Diffusion, kind: str, x0: torch.Tensor, noise: torch.Tensor,
            t: torch.Tensor) -> torch.Tensor:
    """What the network's main output is trained to match (Eq. 4 for eps)."""
    if kind == "eps":
        return noise
    return x0 if kind == "x0" else diffusion.v_target(x0, t, noise)


def active_terms(cfg: TrainConfig) -> list[str]:
    """The generator's loss terms this config computes: those with a nonzero weight (the
    root and foot terms need a multi-task model). These are the history's loss columns."""
    w, order = cfg.losses, ("noise", "root", "foot", "velocity", "acceleration", "adversarial")
    needs_heads = {"root", "foot"}
    return [name for name in order if name == "noise" or (
        w.enabled(name) and getattr(w, name) > 0 and (cfg.model.multitask or name not in needs_heads))]


def loss_terms(parts: _Parts, batch: dict[str, torch.Tensor], generator: torch.Generator
               ) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
    """The generator's loss terms (those with a nonzero weight) and the discriminator's loss.

    ``batch``: ``x [B,128,T]`` normalised, ``contacts [B,4,T]`` 0/1, ``style``, ``content [B]``.
    Every draw comes from the CPU ``generator``, so a step is reproducible on any device.
    """
    cfg, core, names = parts.cfg, parts.core, active_terms(parts.cfg)
    multitask = core.cfg.multitask
    x0, root = diffused_channels(parts.normalizer, batch["x"], multitask)  # [B,D,T], [B,4,T]
    contacts, style, content = batch["contacts"], batch["style"], batch["content"]
    t = parts.diffusion.sample_timesteps(len(x0), generator=generator,
                                         antithetic=cfg.timestep_sampling == "antithetic")
    noise = torch.randn(x0.shape, generator=generator)
    style_in, content_in = drop_labels(style.cpu(), content.cpu(), cfg.p_drop_style,
                                       cfg.p_drop_content, generator, core.cfg.null_style,
                                       core.cfg.null_content)
    t, noise, style_in, content_in = (v.to(parts.device) for v in (t, noise, style_in, content_in))

    x_t = parts.diffusion.q_sample(x0, t, noise)
    with _autocast(parts):
        out = parts.model(x_t, t, style_in, content_in)
    out = {k: v.float() for k, v in out.items()}
    pred = out[core.prediction]
    x0_hat = parts.diffusion.convert(pred, x_t, t, core.prediction, "x0")  # Eq. 8

    terms = {"noise": losses.noise_loss(pred, _target(parts.diffusion, core.prediction, x0, noise, t))}
    if "root" in names:
        steps = (out["root_velocity"], parts.normalizer.root_velocity(root)) if "root_velocity" in out else ()
        terms["root"] = losses.root_loss(out["root"], root, *steps)
    if "foot" in names:
        terms["foot"] = losses.foot_contact_loss(out["contacts"], contacts, kind=cfg.losses.foot_kind)
    # Eqs. 9-10 on x0_hat (B1 fixed). Eq. 8 amplifies eps errors by 1/sqrt(alpha_bar_t) (~160
    # at t=999): for the untrained cpu model on real windows the unweighted terms are ~3500
    # (vel) and ~10500 (acc) against 1.0 for the noise term (real clips: 0.06, 0.10), almost
    # all from the noisiest steps. "alpha_bar" weights each clip by alpha_bar_t, i.e. uses
    # sqrt(alpha_bar_t) x0_hat: Eqs. 9-10 at small t, O(1) at large t (1.5, 4.6 at init).
    # "none" is the literal paper formula.
    if "velocity" in names or "acceleration" in names:
        physical, target = x0_hat, (x0 if cfg.losses.physical_target == "data" else None)
        if cfg.physical_weighting == "alpha_bar":
            scale = parts.diffusion.gather("sqrt_alphas_cumprod", t, x0_hat)
            physical, target = scale * x0_hat, None if target is None else scale * target
        if "velocity" in names:
            terms["velocity"] = losses.velocity_loss(physical, target)
        if "acceleration" in names:
            terms["acceleration"] = losses.acceleration_loss(physical, target)
    if "adversarial" not in names:
        return terms, None

    # The discriminator judges (x0_hat, root, contacts) together (Eq. 11) under the clip's true
    # labels (the fake estimates that clip even when the denoiser's labels were dropped). Early
    # in the chain Eq. 8 divides by sqrt(alpha_bar_t) ~ 0.006: x0_hat is clamped (B14).
    clamped = x0_hat.clamp(-cfg.x0_clamp, cfg.x0_clamp)
    if multitask:
        fake, real = (clamped, out["root"], torch.sigmoid(out["contacts"])), (x0, root, contacts)
    else:  # a model without heads is judged on its diffused channels alone
        fake, real = (clamped, None, None), (x0, None, None)
    parts.disc_core.requires_grad_(False)  # the generator's term must not train D
    with _autocast(parts):
        d_fake = parts.disc_core(*fake, style, content)
    parts.disc_core.requires_grad_(True)
    terms["adversarial"] = losses.generator_adversarial_loss(d_fake.float())  # (D(fake)-1)^2, B2

    both = [None if r is None else torch.cat([r, f.detach()]) for r, f in zip(real, fake)]
    with _autocast(parts):
        d_both = parts.disc(*both, torch.cat([style, style]), torch.cat([content, content]))
    d_real, d_fake_detached = d_both.float().chunk(2)
    return terms, losses.discriminator_loss(d_real, d_fake_detached)


# ----------------------------------------------------------------------------- checkpoints


def _to_storable(value: Any) -> Any:
    """numpy arrays -> torch tensors (recursively), so checkpoints load with weights_only=True."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())  # a contiguous copy (keeps 0-d arrays 0-d)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _to_storable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_storable(v) for v in value)
    return value


def _to_numpy(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.numpy()
    if isinstance(value, dict):
        return {k: _to_numpy(v) for k, v in value.items()}
    return value


def _rng_states() -> dict[str, Any]:
    """The global RNG states, saved with each checkpoint for the record."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    states = {"torch": torch.get_rng_state(), "python": random.getstate(),
              "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": pos,
                        "has_gauss": has_gauss, "gauss": gauss}}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def _set_torch_rng_states(states: dict[str, Any]) -> None:
    """Restore torch's states (the loop runs inside ``fork_rng``, so the caller's are kept).
    numpy's and python's are not touched: the trainer draws nothing from them."""
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def parameter_digest(model: nn.Module) -> str:
    """sha256 of all parameters' bytes, in order: equal digests mean bit-identical weights."""
    digest = hashlib.sha256()
    for p in model.state_dict().values():
        digest.update(p.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` to a temporary file in the same folder, then rename it over ``path``: a
    crash at any moment leaves either the old or the new checkpoint, never a partial one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# What load_run needs; a full checkpoint adds model, disc, opt, disc_opt, rng, ... for resuming.
SAMPLING_KEYS = ("ema", "step", "config", "normalizer", "data_hash", "format_version")


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint dict (see docs/design.md); CheckpointError if missing or corrupt."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file (train one with `python -m smlib train`)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many kinds for a truncated or foreign file
        raise CheckpointError(f"{path}: not a readable smlib checkpoint ({type(error).__name__}: "
                              f"{error})") from error
    missing = [k for k in SAMPLING_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not an smlib checkpoint, missing keys {missing}")
    if state["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {state['format_version']}, this smlib "
                              f"reads format {FORMAT_VERSION}")
    return state


def _config_differences(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    keys = sorted((set(saved) | set(current)) - set(RESUMABLE_KEYS))
    return [f"{k}: checkpoint {saved.get(k)!r} vs now {current.get(k)!r}"
            for k in keys if saved.get(k) != current.get(k)]


# ----------------------------------------------------------------------------- history


class _History:
    """Running means of the loss terms, written to ``history.csv`` every ``log_every`` steps."""

    def __init__(self, path: Path | None, columns: list[str]):
        self.path, self.columns = path, ["step", *columns, "lr", "clips_per_s", "wall_s"]
        self.rows: list[dict[str, float]] = []
        self._sums = np.zeros(len(columns))
        self._count = 0

    def restore(self, upto_step: int) -> float:
        """Keep the rows up to ``upto_step`` (a resumed run drops rows logged after its
        checkpoint); returns the wall time already spent."""
        if self.path is None or not self.path.exists():
            self.rows = []
        else:
            self.rows = [r for r in read_history_rows(self.path) if r["step"] <= upto_step]
        self._rewrite()
        return self.rows[-1]["wall_s"] if self.rows else 0.0

    def add(self, values: list[float]) -> None:
        self._sums += values
        self._count += 1

    @property
    def pending(self) -> int:
        """Steps added since the last flush."""
        return self._count

    def flush(self, step: int, lr: float, clips_per_s: float, wall_s: float) -> dict[str, float]:
        means = self._sums / max(self._count, 1)
        row = {"step": step, **dict(zip(self.columns[1:-3], means.tolist())), "lr": lr,
               "clips_per_s": clips_per_s, "wall_s": wall_s}
        self.rows.append(row)
        self._sums[:], self._count = 0.0, 0
        if self.path is not None:
            with open(self.path, "a", newline="") as f:
                csv.DictWriter(f, self.columns).writerow(row)
        return row

    def _rewrite(self) -> None:
        if self.path is None:
            return
        with open(self.path, "w", newline="") as f:
            writer = csv.DictWriter(f, self.columns)
            writer.writeheader()
            writer.writerows(self.rows)

    def as_columns(self) -> dict[str, list[float]]:
        return {c: [row[c] for row in self.rows] for c in self.columns}


def read_history_rows(path: Path) -> list[dict[str, float]]:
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


# ----------------------------------------------------------------------------- the loop


def _distributed_setup(cfg: TrainConfig) -> tuple[int, int, torch.device, bool]:
    """(rank, world size, device, whether we started the process group). torchrun sets the env."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    wants_cuda = cfg.device.startswith("cuda") or (cfg.device == "auto" and torch.cuda.is_available())
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise SmlibError(f"device {cfg.device!r} requested but CUDA is not available; use cpu or auto")
    if wants_cuda:
        index = local_rank if world > 1 or cfg.device == "auto" else torch.device(cfg.device).index
        device = torch.device("cuda", index or 0)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    started = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        started = True
    return rank, world, device, started


def _prepare_out_dir(out_dir: Path, resume: bool, overwrite: bool) -> bool:
    """Check the run folder before any work; returns whether a checkpoint exists to resume."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / f".write_test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise CheckpointError(f"run folder {out_dir} is not writable: {error}") from error
    exists = (out_dir / CHECKPOINT_NAME).exists()
    if exists and not (resume or overwrite):
        raise CheckpointError(f"{out_dir} already holds a run ({CHECKPOINT_NAME}); pass "
                              f"resume=True (--resume) to continue it or choose another folder")
    return exists and resume


def _check_labels(tensors: dict[str, torch.Tensor], model_cfg: ModelConfig) -> None:
    for key, limit in (("style", model_cfg.n_styles), ("content", model_cfg.n_contents)):
        bad = tensors[key][(tensors[key] < 0) | (tensors[key] >= limit)]
        if len(bad):
            raise DataError(f"training {key} label {int(bad[0])} outside 0..{limit - 1} "
                            f"(the model has {limit} {key} classes)")


def train(cfg: TrainConfig, data: PreparedData | str | os.PathLike, out_dir: str | os.PathLike,
          resume: bool = False, progress: bool = True, overwrite: bool = False
          ) -> dict[str, list[float]]:
    """Train the denoiser (and discriminator) described by ``cfg`` on ``data``'s train windows.

    Writes ``config.json``, ``history.csv`` and ``checkpoint.pt`` into ``out_dir`` (rank 0 only)
    and returns the history as columns. ``resume=True`` continues from ``out_dir``'s checkpoint
    (bit-exact on CPU) and starts fresh if there is none; ``overwrite=True`` replaces an existing
    run. A non-finite loss raises TrainingError and leaves the last good checkpoint in place.
    """
    cfg.validate()
    if not isinstance(data, PreparedData):
        data = load_dataset(data, progress=progress)
    out_dir = Path(out_dir)
    tensors = _training_tensors(data)
    n_channels = len(data.normalizer.active) + (0 if cfg.model.multitask else 4)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_channels=n_channels))
    _check_labels(tensors, cfg.model)

    rank, world, device, started_group = _distributed_setup(cfg)
    try:
        if cfg.batch_size % world:
            raise SmlibError(f"batch_size {cfg.batch_size} is not divisible by the {world} ranks")
        batches = EpochBatches(len(tensors["x"]), cfg.batch_size // world, cfg.seed, rank, world)
        can_resume = _prepare_out_dir(out_dir, resume, overwrite) if rank == 0 else False
        if world > 1:  # every rank must agree on whether to resume
            flag = [can_resume]
            dist.broadcast_object_list(flag, src=0)
            can_resume = flag[0]
        ckpt = _load_for_resume(out_dir, cfg, data) if can_resume else None
        # the caller's global RNG state is left as it was (model init and dropout use it)
        with torch.random.fork_rng(devices=[device.index] if device.type == "cuda" else []):
            return _run(cfg, data, tensors, batches, out_dir, ckpt, rank, world, device, progress)
    finally:
        if started_group:
            dist.destroy_process_group()


def _load_for_resume(out_dir: Path, cfg: TrainConfig, data: PreparedData) -> dict[str, Any]:
    ckpt = load_checkpoint(out_dir / CHECKPOINT_NAME)
    if ckpt.get("model") is None or "opt" not in ckpt:
        raise CheckpointError(f"{out_dir / CHECKPOINT_NAME} is a slim checkpoint for sampling "
                              f"(export_for_sampling); resume from the full run folder instead")
    differences = _config_differences(ckpt["config"], cfg.to_dict())
    if differences:
        raise CheckpointError(f"{out_dir / CHECKPOINT_NAME} was trained with another config; "
                              f"differences: {'; '.join(differences)}")
    if ckpt["data_hash"] != data.data_hash:
        raise CheckpointError(f"{out_dir / CHECKPOINT_NAME} was trained on other data (hash "
                              f"{ckpt['data_hash'][:12]} vs {data.data_hash[:12]})")
    return ckpt


def _build(cfg: TrainConfig, normalizer: Normalizer, device: torch.device, world: int,
           ckpt: dict[str, Any] | None, rank: int) -> tuple[_Parts, int]:
    """Networks, optimisers and EMA, restored from ``ckpt`` if given; returns the start step."""
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank (inside fork_rng)
    core = Denoiser(cfg.model).to(device)
    use_disc = "adversarial" in active_terms(cfg)
    disc_core = Discriminator(cfg.model).to(device) if use_disc else None
    opt = torch.optim.Adam(core.parameters(), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps)
    disc_opt = (torch.optim.Adam(disc_core.parameters(), lr=cfg.disc_lr, betas=cfg.betas,
                                 eps=cfg.eps) if use_disc else None)
    ema = EMA(core, cfg.ema_decay)
    start = 0
    if ckpt is not None:
        core.load_state_dict(ckpt["model"])
        ema.model.load_state_dict(ckpt["ema"])
        opt.load_state_dict(ckpt["opt"])
        if use_disc:
            disc_core.load_state_dict(ckpt["disc"])
            disc_opt.load_state_dict(ckpt["disc_opt"])
        states = ckpt["rng"]  # one entry per rank of the run that wrote it
        _set_torch_rng_states(states[rank] if rank < len(states) else states[0])
        start = ckpt["step"]

    model, disc = core, disc_core
    if world > 1:
        ids = [device.index] if device.type == "cuda" else None
        # a head that no loss reaches (e.g. --no-root without D) gets no gradient
        unused = cfg.model.multitask and not use_disc and not {"root", "foot"} <= set(active_terms(cfg))
        model = nn.parallel.DistributedDataParallel(core, device_ids=ids, find_unused_parameters=unused)
        if use_disc:
            disc = nn.parallel.DistributedDataParallel(disc_core, device_ids=ids)
    parts = _Parts(cfg, model, core, disc, disc_core, opt, disc_opt, ema,
                   Diffusion(cfg.schedule, cfg.diffusion_steps), normalizer, device,
                   cfg.amp and device.type == "cuda")
    return parts, start


def _update(parts: _Parts, total: torch.Tensor, d_loss: torch.Tensor | None, step: int) -> None:
    """One optimiser step of the denoiser and of the discriminator, then the EMA."""
    parts.opt.zero_grad(set_to_none=True)
    total.backward()
    if parts.cfg.grad_clip:
        nn.utils.clip_grad_norm_(parts.core.parameters(), parts.cfg.grad_clip)
    parts.opt.step()
    if d_loss is not None:
        parts.disc_opt.zero_grad(set_to_none=True)
        d_loss.backward()
        parts.disc_opt.step()
    parts.ema.update(parts.core, step)


def _checkpoint_state(parts: _Parts, step: int, data: PreparedData, batches: EpochBatches,
                      world: int) -> dict[str, Any]:
    """The checkpoint dict (docs/design.md); under DDP it gathers every rank's RNG states and
    parameter digest (so it must be called on all ranks)."""
    states, digests = [_rng_states()], [parameter_digest(parts.core)]
    if world > 1:
        gathered = [None] * world
        dist.all_gather_object(gathered, (states[0], digests[0]))
        states, digests = [g[0] for g in gathered], [g[1] for g in gathered]
        if len(set(digests)) > 1:
            warnings.warn(f"step {step}: DDP ranks hold different parameters: {digests}")
    epoch, batch = batches.position(step)
    has_disc = parts.disc_core is not None
    return {
        "format_version": FORMAT_VERSION, "step": step, "model": parts.core.state_dict(),
        "ema": parts.ema.model.state_dict(),
        "disc": parts.disc_core.state_dict() if has_disc else None,
        "opt": parts.opt.state_dict(), "disc_opt": parts.disc_opt.state_dict() if has_disc else None,
        "rng": states, "data_position": {"seed": parts.cfg.seed, "epoch": epoch, "batch": batch,
                                         "world_size": world},
        "config": parts.cfg.to_dict(), "normalizer": _to_storable(data.normalizer.to_dict()),
        "data_hash": data.data_hash, "param_digests": digests,
    }


def _run(cfg: TrainConfig, data: PreparedData, tensors: dict[str, torch.Tensor],
         batches: EpochBatches, out_dir: Path, ckpt: dict[str, Any] | None, rank: int, world: int,
         device: torch.device, progress: bool) -> dict[str, list[float]]:
    parts, start = _build(cfg, data.normalizer, device, world, ckpt, rank)
    tensors = {k: v.to(device) for k, v in tensors.items()}
    columns = [*active_terms(cfg), "total"] + (["disc"] if parts.disc is not None else [])
    is_writer = rank == 0
    history = _History(out_dir / "history.csv" if is_writer else None, columns)
    wall_offset = history.restore(start) if is_writer else 0.0
    if is_writer:
        _write_json(out_dir / "config.json", cfg.to_dict())
    ckpt_path = out_dir / CHECKPOINT_NAME
    saved_step = start if ckpt is not None else None

    bar = tqdm(total=cfg.max_steps, initial=start, desc="train", dynamic_ncols=True,
               disable=not progress or not is_writer)
    generator = torch.Generator()
    t0 = window_start = time.perf_counter()
    parts.core.train()
    try:
        for step in range(start, cfg.max_steps):
            batch = {k: v[batches(step).to(device)] for k, v in tensors.items()}
            generator.manual_seed(_seed_of(cfg.seed, rank, step, 1))  # t, noise, label dropout
            torch.manual_seed(_seed_of(cfg.seed, rank, step, 2))  # the model's own dropout
            terms, d_loss = loss_terms(parts, batch, generator)
            total, _ = losses.total_loss(terms, cfg.losses)

            logged = {**terms, "total": total, "disc": d_loss}
            values = torch.stack([logged[c].detach().float() for c in columns])
            if world > 1:  # every rank sees the same values, so all stop together on a NaN
                dist.all_reduce(values)
                values /= world
            values = values.tolist()
            bad = [f"{name}={v}" for name, v in zip(columns, values) if not math.isfinite(v)]
            if bad:  # checked before any update, so nothing of this step is kept
                kept = (f"the last good checkpoint (step {saved_step}) is kept in {ckpt_path}"
                        if saved_step is not None else "no checkpoint was written")
                raise TrainingError(f"step {step + 1}: non-finite loss term(s) {', '.join(bad)}; "
                                    f"training stopped; {kept}")
            _update(parts, total, d_loss, step)

            history.add(values)
            done = step + 1
            bar.update(1)
            if done % cfg.log_every == 0 or done == cfg.max_steps:
                now = time.perf_counter()
                clips_per_s = history.pending * cfg.batch_size / max(now - window_start, 1e-9)
                row = history.flush(done, parts.opt.param_groups[0]["lr"], clips_per_s,
                                    wall_offset + now - t0)
                window_start = now
                bar.set_postfix({k: f"{row[k]:.3g}" for k in ("total", "noise", "disc") if k in row})
            if done % cfg.checkpoint_every == 0 or done == cfg.max_steps:
                state = _checkpoint_state(parts, done, data, batches, world)
                if is_writer:
                    save_checkpoint(ckpt_path, state)
                saved_step = done
    finally:
        bar.close()
    return history.as_columns() if is_writer else {}


def _write_json(path: Path, values: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(values, indent=2) + "\n")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- loading a run


@dataclass
class Run:
    """A trained run ready for sampling and evaluation: ``model`` holds the EMA weights in eval
    mode; ``history`` is ``history.csv`` as columns (empty if absent)."""

    model: Denoiser
    diffusion: Diffusion
    normalizer: Normalizer
    config: TrainConfig
    step: int
    history: dict[str, np.ndarray]
    data_hash: str
    path: Path

    def features(self, x0: torch.Tensor, root: torch.Tensor | None = None,
                 contacts: torch.Tensor | None = None, root_velocity: torch.Tensor | None = None
                 ) -> torch.Tensor:
        """Raw features ``[B, T, 132]`` of a sample: ``x0 [B, D, T]`` the diffused channels, and
        for a multi-task model its ``root [B,4,T]`` and ``contacts [B,4,T]`` (logits) heads, and
        ``root_velocity [B,4,T-1]`` if it has one (the root is then ``Normalizer.integrate_root``).
        A model without heads carries the root in ``x0``'s last 4 channels (no contacts: 0)."""
        if not self.config.model.multitask:
            x0, root = x0[:, :-4], x0[:, -4:]
        elif root is None:
            raise SmlibError("a multi-task model's root comes from its root head: pass root=")
        elif root_velocity is not None:
            root = self.normalizer.integrate_root(root, root_velocity)
        return self.normalizer.merge(x0, root, contacts)


def load_run(path: str | os.PathLike, device: str | torch.device = "cpu") -> Run:
    """Load ``RUN_DIR`` or ``RUN_DIR/checkpoint.pt``; CheckpointError if missing or corrupt."""
    path = Path(path)
    ckpt_path = path / CHECKPOINT_NAME if path.is_dir() else path
    state = load_checkpoint(ckpt_path)
    try:
        cfg = TrainConfig.from_dict(state["config"])
        model = Denoiser(cfg.model)
        model.load_state_dict(state["ema"])
        normalizer = Normalizer.from_dict(_to_numpy(state["normalizer"]))
    except (SmlibError, RuntimeError, KeyError, TypeError) as error:
        raise CheckpointError(f"{ckpt_path}: checkpoint does not match this smlib's model or "
                              f"config ({error})") from error
    model = model.to(device).eval().requires_grad_(False)
    return Run(model=model, diffusion=Diffusion(cfg.schedule, cfg.diffusion_steps),
               normalizer=normalizer, config=cfg, step=int(state["step"]),
               history=read_history(ckpt_path.parent / "history.csv"),
               data_hash=str(state["data_hash"]), path=ckpt_path)


def export_for_sampling(run_dir: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Write a slim checkpoint to ``dst`` (a ``.pt`` path or a folder): the EMA weights and what
    ``load_run`` needs, about a quarter of the full checkpoint (no raw weights, discriminator,
    optimiser state or RNG states, so it cannot be resumed). ``config.json`` and
    ``history.csv`` are copied beside it."""
    state = load_checkpoint(run_dir)
    dst = Path(dst)
    dst = dst / CHECKPOINT_NAME if dst.suffix != ".pt" else dst
    source = Path(run_dir) if Path(run_dir).is_dir() else Path(run_dir).parent
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dst, {key: state[key] for key in SAMPLING_KEYS})
    for name in ("config.json", "history.csv"):
        if (source / name).exists() and (source / name).resolve() != (dst.parent / name).resolve():
            shutil.copyfile(source / name, dst.parent / name)
    return dst


def check_data(run: Run, data: PreparedData) -> None:
    """CheckpointError unless ``data`` is what ``run`` was trained on (hash and channel count)."""
    # Baselines without heads diffuse the 4 root channels too (C + 4).
    channels = len(data.normalizer.active) + (0 if run.config.model.multitask else 4)
    if channels != run.config.model.n_channels:
        raise CheckpointError(f"{run.path}: model takes {run.config.model.n_channels} diffused "
                              f"channels, the data gives {channels}")
    if run.data_hash != data.data_hash:
        raise CheckpointError(f"{run.path}: trained on data with hash {run.data_hash[:12]}, "
                              f"given data has hash {data.data_hash[:12]}")


# ----------------------------------------------------------------------------- CLI


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``python -m smlib train``."""
    parser.add_argument("--preset", choices=PRESETS, default="cpu", help="model/optimiser preset")
    parser.add_argument("--config", type=Path, help="a config.json to use instead of the preset")
    parser.add_argument("--data", help="BVH folder, mocap_xia.zip or prepared .npz "
                                       "(default: $SMLIB_DATA or the downloaded 56-file subset)")
    parser.add_argument("--out", required=True, type=Path, help="run folder")
    parser.add_argument("--max-steps", type=int)
    parser.add_argument("--batch-size", type=int, help="global batch (split over DDP ranks)")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--device", help="auto (default), cpu or cuda[:N]")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast on CUDA")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    parser.add_argument("--no-foot", action="store_true", help="drop the foot-contact loss")
    parser.add_argument("--no-root", action="store_true", help="drop the root loss")
    parser.add_argument("--no-physical", action="store_true", help="drop velocity/acceleration")
    parser.add_argument("--no-disc", action="store_true", help="drop the discriminator")
    parser.add_argument("--baseline", choices=BASELINES, help="train a Table 2 baseline instead")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--export", type=Path, metavar="PATH",
                        help="also write a slim checkpoint for sampling (EMA weights only) to PATH")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The preset (or ``--config`` file), then the command-line overrides and switches."""
    if args.config is not None:
        try:
            cfg = TrainConfig.from_dict(json.loads(Path(args.config).read_text()))
        except (OSError, json.JSONDecodeError) as error:
            raise SmlibError(f"{args.config}: cannot read the config ({error})") from error
    else:
        cfg = TrainConfig.preset(args.preset)
    overrides = {"max_steps": args.max_steps, "batch_size": args.batch_size, "seed": args.seed,
                 "device": args.device, "amp": True if args.amp else None}
    cfg = dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    return apply_switches(cfg, no_foot=args.no_foot, no_root=args.no_root,
                          no_physical=args.no_physical, no_disc=args.no_disc, baseline=args.baseline)


def cli_main(args: argparse.Namespace) -> int:
    """Run ``python -m smlib train``; 1 with a one-line message on bad input."""
    try:
        cfg = config_from_args(args)
        data = load_dataset(args.data, progress=not args.quiet)  # None: SMLIB_DATA or download
        history = train(cfg, data, args.out, resume=args.resume, progress=not args.quiet,
                        overwrite=args.overwrite)
        if args.export is not None and int(os.environ.get("RANK", "0")) == 0:
            print(f"slim checkpoint for sampling: {export_for_sampling(args.out, args.export)}")
    except SmlibError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    if history.get("step"):
        last = {k: v[-1] for k, v in history.items()}
        summary = ", ".join(f"{k} {v:.4g}" for k, v in last.items() if k not in ("step", "lr"))
        print(f"trained to step {last['step']}: {summary}; run folder {args.out}")
    return 0
