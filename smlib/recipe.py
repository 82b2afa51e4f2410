"""The training recipe: ``TrainConfig`` (everything that defines a run), its presets and variants.

``TrainConfig.preset("cpu")`` is the laptop-sized recipe the pretrained model was trained with;
``TrainConfig.preset("gpu")`` the reference-scale one (paper Table 1). A preset is a plain value;
whoever trains it applies fast mode (``SMLIB_FAST=1``) with ``apply_fast_mode``. ``apply_variant``
turns a recipe into one row of the paper's ablation (Table 3) or comparison (Table 2): which loss
terms are off comes from ``smlib.losses.ABLATIONS``, which network a baseline uses from
``BASELINE_NETWORKS``; those two tables are the only place the variants are defined.

This module is what the trainer (``smlib.train``) and the run loader (``smlib.runs``) share, so
that loading a run never needs the training loop.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from smlib import losses
from smlib.config import dataclass_from_dict, fast_mode
from smlib.diffusion import SCHEDULES
from smlib.errors import SmlibError
from smlib.losses import LossWeights
from smlib.models import FINDLAY_NETWORK, ModelConfig

__all__ = [
    "PRESETS", "FINAL_TIMESTEP", "BASELINE_NETWORKS", "BASELINES", "VARIANT_NAMES", "TIMESTEP_SAMPLING",
    "PHYSICAL_WEIGHTINGS", "RESUMABLE_KEYS", "TrainConfig", "apply_variant", "apply_switches", "config_differences",
    "FAST_MAX_STEPS", "FAST_CHECKPOINT_EVERY", "apply_fast_mode",
]

PRESETS = ("cpu", "gpu")
#: The last timestep smlib's DDIM sampling visits: the sample is the model's clean estimate there
#: (``Diffusion.ddim_sample(final_timestep=...)``; decision D15, chosen on the validation clips).
FINAL_TIMESTEP = 40
#: The comparison models of Table 2 and the network each uses instead of the multi-task U-Net.
BASELINE_NETWORKS: dict[str, dict[str, Any]] = {"ddpm": {"multitask": False}, "findlay": FINDLAY_NETWORK}
BASELINES = tuple(BASELINE_NETWORKS)
#: Every variant by name: ``full``, the four ablations of Table 3 and the two baselines.
VARIANT_NAMES = tuple(losses.ABLATIONS)
TIMESTEP_SAMPLING = ("uniform", "antithetic")
PHYSICAL_WEIGHTINGS = ("alpha_bar", "snr", "none")
#: Settings that may change when a run is resumed; everything else must match the checkpoint.
RESUMABLE_KEYS = ("max_steps", "checkpoint_every", "log_every", "device", "compile")
#: Fast mode's training budget (``apply_fast_mode``): enough steps to run every part of the loop.
FAST_MAX_STEPS = 20
FAST_CHECKPOINT_EVERY = 10


@dataclass
class TrainConfig:
    """Everything that defines a run; saved as ``config.json`` and inside each checkpoint.

    Defaults follow the paper's Table 1 (lr 2e-4, Adam betas (0.9, 0.999), eps 1e-8,
    discriminator lr 1e-4, EMA 0.9999, 1000 diffusion timesteps); the reference code used
    betas (0.5, 0.999). ``batch_size`` is the global batch (split over DDP ranks).
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    losses: LossWeights = field(default_factory=LossWeights)
    schedule: str = "linear"
    num_timesteps: int = 1000  # diffusion timesteps of the chain
    batch_size: int = 64
    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    disc_lr: float = 1e-4
    ema_decay: float = 0.9999
    timestep_sampling: str = "uniform"
    p_drop_style: float = 0.1  # classifier-free guidance: each label is nulled with this chance
    p_drop_content: float = 0.1
    clip_x0: float = 5.0  # the discriminator sees real and estimated x0 clamped to +-5 z-scores (B14)
    physical_weighting: str = "alpha_bar"  # "alpha_bar" | "snr" | "none": see train.loss_terms
    grad_clip: float = 0.0  # max gradient norm; 0 = off (the paper clips nothing)
    # data augmentation and D regularisation (windows.augmented_windows, train.r1_penalty); all off
    # by default, which is the stride-8 window set of the reference
    random_crops: bool = False  # a window at every start frame of a clip, not every 8th
    mirror: bool = False  # each window's left/right mirror image too (features.mirror_features)
    r1_gamma: float = 0.0  # R1 penalty on D's gradient at real clips, gamma / 2 * E|grad|^2; 0 = off
    max_steps: int = 1000  # optimiser steps
    checkpoint_every: int = 500
    log_every: int = 10
    seed: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:1" ...
    amp: bool = False  # bf16 autocast on CUDA
    compile: bool = False  # torch.compile the denoiser's training forward (decision D11)

    @classmethod
    def preset(cls, name: str, baseline: str | None = None) -> TrainConfig:
        """``cpu``: the laptop-sized model; ``gpu``: the reference-scale network with Table 1's batch
        of 128. The same value whatever the environment (``apply_fast_mode`` shrinks it for fast mode).
        ``baseline`` ("ddpm" | "findlay") gives a Table 2 comparison model (``apply_variant``)."""
        if name not in PRESETS:
            raise SmlibError(f"unknown training preset {name!r}; valid presets: {', '.join(PRESETS)}")
        if name == "cpu":
            # docs/decisions.md: EDM preconditioning on the filter skip (D6, D7), local root steps
            # (D13), the physical terms against the clip at weight 30 (D9), the foot-skate term at
            # 30 (D10); windows at every start frame and R1 at gamma 10 on D (D18); 7500 steps of
            # batch 64.
            model = ModelConfig.preset("cpu", prediction="x0", preconditioning="edm", root_frame="local")
            weights = LossWeights(physical_target="data", velocity=30.0, acceleration=30.0, foot_skate=30.0)
            cfg = cls(model=model, losses=weights, batch_size=64, max_steps=7_500, checkpoint_every=500,
                      random_crops=True, r1_gamma=10.0)
        else:
            cfg = cls(model=ModelConfig.preset("gpu"), batch_size=128, max_steps=200_000, checkpoint_every=5000)
        return apply_variant(cfg, baseline) if baseline is not None else cfg

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (nested model and loss configs, tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        """The config of ``to_dict``'s output; SmlibError naming any unknown key."""
        values = dict(values)
        if isinstance(values.get("model"), dict):
            values["model"] = ModelConfig.from_dict(values["model"])
        if isinstance(values.get("losses"), dict):
            values["losses"] = LossWeights.from_dict(values["losses"])
        if "betas" in values:
            values["betas"] = tuple(values["betas"])
        return dataclass_from_dict(cls, values)

    def validate(self) -> None:
        """Raise SmlibError naming the first setting outside its valid range."""
        for name, value, valid in [("schedule", self.schedule, tuple(SCHEDULES)),
                                   ("timestep_sampling", self.timestep_sampling, TIMESTEP_SAMPLING),
                                   ("physical_weighting", self.physical_weighting, PHYSICAL_WEIGHTINGS)]:
            if value not in valid:
                raise SmlibError(f"TrainConfig.{name}={value!r}; expected one of {', '.join(valid)}")
        positive = {"batch_size": self.batch_size, "max_steps": self.max_steps, "lr": self.lr,
                    "checkpoint_every": self.checkpoint_every, "log_every": self.log_every,
                    "num_timesteps": self.num_timesteps, "clip_x0": self.clip_x0}
        for name, value in positive.items():
            if not value > 0:
                raise SmlibError(f"TrainConfig.{name}={value!r}; expected a positive number")
        if not self.r1_gamma >= 0.0:
            raise SmlibError(f"TrainConfig.r1_gamma={self.r1_gamma!r}; expected a number >= 0 (0 = off)")
        if not 0.0 < self.ema_decay <= 1.0:
            raise SmlibError(f"TrainConfig.ema_decay={self.ema_decay!r}; expected 0 < decay <= 1")
        for name in ("p_drop_style", "p_drop_content"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise SmlibError(f"TrainConfig.{name}={getattr(self, name)!r}; expected 0 <= p < 1")

    def active_terms(self) -> list[str]:
        """The generator's loss terms this recipe computes (``LossWeights.active_terms`` for its
        network); they are the history's loss columns."""
        return list(self.losses.active_terms(self.model.multitask))


def apply_fast_mode(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with fast mode's budget (``FAST_MAX_STEPS`` steps, a checkpoint every
    ``FAST_CHECKPOINT_EVERY``) when ``SMLIB_FAST=1``; ``cfg`` itself otherwise."""
    if not fast_mode():
        return cfg
    return dataclasses.replace(cfg, max_steps=FAST_MAX_STEPS, checkpoint_every=FAST_CHECKPOINT_EVERY)


def apply_variant(cfg: TrainConfig, variant: str) -> TrainConfig:
    """``cfg`` turned into the paper's variant ``variant`` (one of ``VARIANT_NAMES``), as a new config.

    ``"ddpm"`` (Ho et al. 2020): the same U-Net without heads, noise loss only. ``"findlay"``
    (Findlay et al. 2022): a simpler network (no heads, no attention) trained with noise and
    adversarial loss. Models without heads diffuse the root with the rotations (``smlib.layout``).
    """
    if variant not in losses.ABLATIONS:
        raise SmlibError(f"unknown variant {variant!r}; valid variants: {', '.join(VARIANT_NAMES)}")
    model = dataclasses.replace(cfg.model, **BASELINE_NETWORKS.get(variant, {}))
    weights = dataclasses.replace(cfg.losses, **losses.ABLATIONS[variant])
    return dataclasses.replace(cfg, model=model, losses=weights)


def apply_switches(cfg: TrainConfig, *, no_foot: bool = False, no_root: bool = False,
                   no_physical: bool = False, no_disc: bool = False,
                   baseline: str | None = None) -> TrainConfig:
    """The command line's switches (``--no-foot`` ... ``--baseline``) as variants (``apply_variant``)."""
    if baseline is not None and baseline not in BASELINES:
        raise SmlibError(f"unknown baseline {baseline!r}; valid baselines: {', '.join(BASELINES)}")
    flags = {"no_foot": no_foot, "no_root": no_root, "no_physical": no_physical, "no_disc": no_disc}
    for variant in [name for name, on in flags.items() if on] + ([baseline] if baseline else []):
        cfg = apply_variant(cfg, variant)
    return cfg


def config_differences(saved: dict[str, Any], current: dict[str, Any],
                       ignore: tuple[str, ...] = RESUMABLE_KEYS) -> list[str]:
    """``"key: saved vs current"`` for every top-level key of two ``to_dict()`` configs that differs.

    A key the saved config lacks (it predates the setting) counts as that setting's default."""
    defaults = {f.name: getattr(TrainConfig(), f.name) for f in dataclasses.fields(TrainConfig)
                if f.name not in ("model", "losses")}
    saved = {**{k: v for k, v in defaults.items() if k not in saved}, **saved}
    keys = sorted((set(saved) | set(current)) - set(ignore))
    return [f"{k}: checkpoint {saved.get(k)!r} vs now {current.get(k)!r}" for k in keys if saved.get(k) != current.get(k)]
