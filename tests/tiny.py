"""Tiny training configs, an untrained tiny Run and helpers shared by the tests."""

from __future__ import annotations

import dataclasses

import torch

from smlib import recipe
from smlib.data import PreparedData
from smlib.diffusion import Diffusion
from smlib.models import Denoiser, ModelConfig
from smlib.normalize import Normalizer
from smlib.runs import Run

TINY = ModelConfig(width=16, width_mult=(1, 2), attention_levels=(1,), n_heads=2, cond_dim=32,
                   head_width=16, norm_groups=8, disc_width=16)


def tiny_config(**changes) -> recipe.TrainConfig:
    base = recipe.TrainConfig(model=TINY, batch_size=8, lr=1e-3, max_steps=6, checkpoint_every=3,
                         log_every=1, seed=3, device="cpu")
    return dataclasses.replace(base, **changes)


def subset(data: PreparedData, n: int) -> PreparedData:
    """The first ``n`` training windows only (a fixed batch when ``n`` = batch size)."""
    w = data.train
    first = w.subset(slice(0, n))
    return dataclasses.replace(data, train=first)


def states_equal(a: dict, b: dict) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(states_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(states_equal(x, y) for x, y in zip(a, b))
    return a == b


def tiny_run(normalizer: Normalizer, multitask: bool = True, seed: int = 0, **model_changes) -> Run:
    """A tiny untrained denoiser as a ``Run`` (for sampling and editing tests), its weights moved off
    the zero-initialised heads so that outputs depend on the inputs. ``model_changes`` go to
    ``ModelConfig`` (e.g. ``prediction="x0", preconditioning="edm"``)."""
    n_rot = len(normalizer.active)
    cfg = ModelConfig(n_channels=n_rot if multitask else n_rot + 4, multitask=multitask, width=16, width_mult=(1, 2),
                      n_heads=2, norm_groups=4, cond_dim=32, time_dim=16, head_width=16, attention_levels=(),
                      **model_changes)
    diffusion = Diffusion("linear", 1000)
    torch.manual_seed(seed)
    model = Denoiser(cfg, diffusion)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return Run(model=model.eval(), diffusion=diffusion, normalizer=normalizer, config=recipe.TrainConfig(model=cfg),
               step=0, history={}, data_hash="tiny", path=None)
