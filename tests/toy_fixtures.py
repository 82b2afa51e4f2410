"""The exact toy denoisers the diffusion and editing tests share: a seeded generator, the linear
1000-step diffusion and a four-component mixture labelled (style, content)."""

from __future__ import annotations

import pytest
import torch

from smlib.diffusion import Diffusion
from smlib.toy import GaussianMixtureDenoiser


def seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def diffusion() -> Diffusion:
    return Diffusion("linear", 1000)


@pytest.fixture(scope="module")
def labelled(diffusion):
    """Four components labelled (style, content); style moves along x, content along y."""
    return GaussianMixtureDenoiser(diffusion, means=[[-2, -2], [2, -2], [-2, 2], [2, 2]], stds=0.5,
                                   labels=[[0, 0], [1, 0], [0, 1], [1, 1]], null_style=2, null_content=2)
