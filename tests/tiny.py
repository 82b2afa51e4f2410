"""Tiny training configs and helpers shared by the trainer's and the runs' tests."""

from __future__ import annotations

import dataclasses

import torch

from smlib import train as T
from smlib.data import PreparedData
from smlib.models import ModelConfig

TINY = ModelConfig(width=16, width_mult=(1, 2), attention_levels=(1,), n_heads=2, cond_dim=32,
                   head_width=16, norm_groups=8, disc_width=16)


def tiny_config(**changes) -> T.TrainConfig:
    base = T.TrainConfig(model=TINY, batch_size=8, lr=1e-3, max_steps=6, checkpoint_every=3,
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

