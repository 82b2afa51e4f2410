"""A perfectly trained denoiser for toy data: the exact ``E[x0 | x_t]`` of a Gaussian mixture.

Samplers, guidance and inpainting can be checked against it (its samples must reproduce the
mixture), and notebooks/02 uses it to show what reverse diffusion does before any network is
trained. Taught in notebooks/02, section 2.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from smlib.diffusion import PREDICTIONS, Diffusion, from_x0
from smlib.errors import SmlibError

__all__ = ["GaussianMixtureDenoiser"]


class GaussianMixtureDenoiser:
    """The exact denoiser for data from a Gaussian mixture with diagonal covariances.

    ``p(x0) = sum_k w_k N(mu_k, diag(std_k^2))`` on vectors ``[D]``, with ``means [K, D]`` and
    ``stds`` broadcastable to ``[K, D]``. Under Eq. 7,
    ``x_t | k ~ N(a mu_k, a^2 std_k^2 + b^2)``, so ``E[x0 | x_t]`` is the responsibility-weighted
    sum of per-component Gaussian posteriors: a perfectly trained network, for checking samplers.

    Optional ``labels [K, 2]`` give each component a ``(style, content)``; then calls with
    ``style=`` / ``content=`` (LongTensor ``[B]``) condition on them, and a null label marginalises
    that label out, as a classifier-free-guidance model would. The null labels default to one
    past the largest label of each kind.
    """

    def __init__(self, diffusion: Diffusion, means: Any, stds: Any = 1.0, weights: Any = None,
                 labels: Any = None, prediction: str = "eps", null_style: int | None = None,
                 null_content: int | None = None):
        self.diffusion = diffusion
        self.means = torch.atleast_2d(torch.as_tensor(means, dtype=torch.float64))
        k, d = self.means.shape
        self.stds = torch.as_tensor(stds, dtype=torch.float64).broadcast_to(k, d).clone()
        w = torch.ones(k, dtype=torch.float64) if weights is None else torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (k,) or (w < 0).any() or (self.stds <= 0).any():
            raise SmlibError(f"need {k} non-negative weights and positive stds for {k} components")
        self.weights = w / w.sum()
        self.labels = None if labels is None else torch.as_tensor(labels, dtype=torch.long).reshape(k, 2)
        if prediction not in PREDICTIONS:
            raise SmlibError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        self.prediction = prediction
        highest = (0, 0) if self.labels is None else tuple(int(v) for v in self.labels.max(0).values)
        self.null_style = highest[0] + 1 if null_style is None else int(null_style)
        self.null_content = highest[1] + 1 if null_content is None else int(null_content)

    def _log_weights(self, batch: int, style: Tensor | None, content: Tensor | None) -> Tensor:
        """Per-sample log mixture weights ``[B, K]`` after conditioning on the labels."""
        log_w = self.weights.log().expand(batch, -1)
        if self.labels is None or (style is None and content is None):
            return log_w
        keep = torch.ones(batch, len(self.weights), dtype=torch.bool)
        for column, value, null in ((0, style, self.null_style), (1, content, self.null_content)):
            if value is not None:
                value = value.cpu().reshape(-1, 1)
                keep &= (value == null) | (self.labels[:, column] == value)
        if not keep.any(1).all():
            bad = int((~keep.any(1)).nonzero()[0])
            raise SmlibError(f"no mixture component has style={None if style is None else int(style[bad])}, "
                             f"content={None if content is None else int(content[bad])}")
        return log_w.masked_fill(~keep, -math.inf)

    def posterior_mean(self, x_t: Tensor, t: Tensor, style: Tensor | None = None,
                       content: Tensor | None = None) -> Tensor:
        """``E[x0 | x_t]`` ``[B, D]`` for ``x_t [B, D]``, ``t [B]``."""
        if x_t.dim() != 2 or x_t.shape[1] != self.means.shape[1]:
            raise SmlibError(f"x_t must be [B, {self.means.shape[1]}], got {tuple(x_t.shape)}")
        x = x_t.detach().to(torch.float64).cpu()
        a, b = (c.reshape(-1, 1, 1) for c in self.diffusion.signal_noise_scales(t, x[:, :1]))
        var = a**2 * self.stds**2 + b**2                                  # [B, K, D]
        diff = x[:, None, :] - a * self.means                             # [B, K, D]
        log_like = -0.5 * (diff**2 / var + torch.log(2 * math.pi * var)).sum(-1)
        resp = torch.softmax(self._log_weights(len(x), style, content) + log_like, dim=1)  # [B, K]
        component_means = self.means + a * self.stds**2 / var * diff      # E[x0 | x_t, k]
        return (resp[..., None] * component_means).sum(1).to(dtype=x_t.dtype, device=x_t.device)

    def __call__(self, x_t: Tensor, t: Tensor, style: Tensor | None = None, content: Tensor | None = None) -> Tensor:
        x0 = self.posterior_mean(x_t, t, style, content)
        return from_x0(self.prediction, x0, x_t, *self.diffusion.signal_noise_scales(t, x_t))

    def sample(self, n: int, generator: torch.Generator | None = None, style: Tensor | None = None,
               content: Tensor | None = None) -> Tensor:
        """``n`` exact draws ``[n, D]`` (float64) from the (conditioned) mixture."""
        probs = self._log_weights(n, style, content).exp()
        k = torch.multinomial(probs, 1, generator=generator).squeeze(1)
        noise = torch.randn(n, self.means.shape[1], generator=generator, dtype=torch.float64)
        return self.means[k] + self.stds[k] * noise
