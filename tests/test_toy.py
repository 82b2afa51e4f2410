"""The exact Gaussian-mixture denoiser (smlib.toy), checked by numerical integration."""

import numpy as np
import pytest
import torch

from smlib.diffusion import Diffusion
from smlib.errors import SmlibError
from smlib.toy import GaussianMixtureDenoiser

MEANS, STDS, WEIGHTS = [[-2.0], [1.5]], [[0.5], [0.8]], [0.3, 0.7]


def _posterior_mean_by_quadrature(x_t: float, a: float, b: float) -> float:
    """E[x0 | x_t] = int x0 p(x0) p(x_t | x0) dx0 / int p(x0) p(x_t | x0) dx0 on a fine grid."""
    x0 = np.linspace(-8, 8, 200_001)
    prior = sum(w * np.exp(-0.5 * ((x0 - m[0]) / s[0]) ** 2) / s[0] for m, s, w in zip(MEANS, STDS, WEIGHTS))
    likelihood = np.exp(-0.5 * ((x_t - a * x0) / b) ** 2)
    return float((x0 * prior * likelihood).sum() / (prior * likelihood).sum())


@pytest.mark.parametrize("t", [10, 250, 700])
def test_posterior_mean_matches_quadrature(t):
    diffusion = Diffusion("linear", 1000)
    model = GaussianMixtureDenoiser(diffusion, MEANS, STDS, WEIGHTS)
    x_t = torch.tensor([[-2.5], [-0.3], [0.4], [2.2]], dtype=torch.float64)
    tt = torch.full((4,), t)
    a, b = (float(v.flatten()[0]) for v in diffusion.signal_noise_scales(tt, x_t))
    got = model.posterior_mean(x_t, tt).flatten().tolist()
    want = [_posterior_mean_by_quadrature(float(x), a, b) for x in x_t.flatten()]
    assert got == pytest.approx(want, abs=1e-6)


def test_conditioning_on_labels_keeps_only_matching_components_and_null_marginalises():
    diffusion = Diffusion("linear", 1000)
    model = GaussianMixtureDenoiser(diffusion, [[-3.0], [3.0]], 0.3, labels=[[0, 0], [1, 1]])
    x_t, t = torch.zeros(1, 1, dtype=torch.float64), torch.tensor([500])
    left = model.posterior_mean(x_t, t, style=torch.tensor([0]))
    right = model.posterior_mean(x_t, t, style=torch.tensor([1]))
    either = model.posterior_mean(x_t, t, style=torch.tensor([model.null_style]))
    assert float(left) < -1 and float(right) > 1 and abs(float(either)) < 1e-9
    with pytest.raises(SmlibError, match="no mixture component has style=1, content=0"):
        model.posterior_mean(x_t, t, style=torch.tensor([1]), content=torch.tensor([0]))


def test_bad_arguments_are_named():
    diffusion = Diffusion("linear", 1000)
    with pytest.raises(SmlibError, match="non-negative weights and positive stds"):
        GaussianMixtureDenoiser(diffusion, MEANS, [[0.5], [0.0]])
    with pytest.raises(SmlibError, match="prediction must be one of"):
        GaussianMixtureDenoiser(diffusion, MEANS, prediction="score")
    with pytest.raises(SmlibError, match=r"x_t must be \[B, 1\]"):
        GaussianMixtureDenoiser(diffusion, MEANS)(torch.zeros(2, 3), torch.tensor([1, 1]))
