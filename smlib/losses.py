"""Every training loss of the multi-task DDPM, one small function each (paper Eqs. 4-6, 9-12).

Reduction: every term is a **mean over all its elements** (batch, channels, time). The reference
sums over channels and time and averages over the batch, which makes a term's size grow with the
number of channels and frames: the 104-channel noise term outweighs the 4-channel root term 26x
before any lambda is applied, and a 64-frame clip counts twice a 32-frame one. With means, each
term is a per-value error of order 1 whatever C and T are, so the paper's weights
(lambda_1..4 = 1, lambda_5 = lambda_6 = 0.01) compare like with like.

Shapes follow the network: ``[B, C, T]``, channels first, time last.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from smlib.config import dataclass_from_dict
from smlib.errors import SmlibError

__all__ = [
    "TERMS", "HEAD_TERMS", "noise_loss", "foot_contact_loss", "root_loss", "velocity_loss", "acceleration_loss",
    "foot_skate_loss", "discriminator_loss", "generator_adversarial_loss", "ABLATIONS", "LossWeights", "total_loss",
]

#: Eq. 12's terms, in the order the trainer logs them.
TERMS = ("noise", "root", "foot", "velocity", "acceleration", "foot_skate", "adversarial")
#: Terms that need the multi-task heads.
HEAD_TERMS = ("root", "foot", "foot_skate")


def _same_shape(pred: Tensor, target: Tensor, name: str) -> None:
    if pred.shape != target.shape:
        raise SmlibError(f"{name}: prediction {tuple(pred.shape)} and target {tuple(target.shape)} differ")


def noise_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None, weight: Tensor | None = None) -> Tensor:
    """Eq. 4: ``mean ||target - pred||^2``, the DDPM objective.

    The same function serves every parameterisation: ``target`` is eps, x0 or v. ``weight``
    (broadcastable, e.g. ``[B, 1, 1]``) scales each clip's squared error: a preconditioned model's
    ``1 / c_out^2`` (``Denoiser.loss_weight``) turns its x0 error into the error of the network's
    own output. ``mask`` (broadcastable to ``pred``, e.g. ``[B, 1, T]`` for padded frames) keeps
    the elements where it is nonzero; the mean is over the kept elements only.
    Taught in notebooks/04, section 7.
    """
    _same_shape(pred, target, "noise_loss")
    squared = (pred - target).square()
    if weight is not None:
        squared = squared * weight
    if mask is None:
        return squared.mean()
    weight = torch.broadcast_to(mask.to(squared.dtype), squared.shape)
    return (squared * weight).sum() / weight.sum().clamp_min(1.0)


def foot_contact_loss(logits: Tensor, contacts: Tensor, kind: str = "bce") -> Tensor:
    """Eq. 5: the contact head against the 0/1 foot contacts ``[B, 4, T]``.

    ``kind="bce"`` (default): binary cross-entropy on the logits, the natural loss for binary
    targets. ``kind="mse"``: the paper's ``mean ||f - f_hat||^2`` on the raw head outputs. Either
    way the head's output is a logit: use ``sigmoid(logits) > 0.5`` for contacts.
    """
    _same_shape(logits, contacts, "foot_contact_loss")
    if kind == "bce":
        return F.binary_cross_entropy_with_logits(logits, contacts.to(logits.dtype))
    if kind == "mse":
        return (logits - contacts).square().mean()
    raise SmlibError(f"foot_contact_loss kind={kind!r}; expected 'bce' or 'mse'")


def root_loss(pred: Tensor, target: Tensor, velocity: Tensor | None = None,
              target_velocity: Tensor | None = None) -> Tensor:
    """Eq. 6: ``mean ||r - r_hat||^2`` between the root head and the normalised clean root ``[B, 4, T]``.

    Given the head's per-frame steps ``velocity [B, 4, T-1]`` and the true ones
    (``Normalizer.root_velocity``), their mean squared error is added: the steps are what
    makes the decoded trajectory smooth (``Normalizer.integrate_root``).
    """
    _same_shape(pred, target, "root_loss")
    loss = (pred - target).square().mean()
    if velocity is not None:
        _same_shape(velocity, target_velocity, "root_loss (velocity)")
        loss = loss + (velocity - target_velocity).square().mean()
    return loss


def velocity_loss(x0_hat: Tensor, target: Tensor | None = None) -> Tensor:
    """Eq. 9: ``mean ||x_t - x_{t-1}||^2`` over consecutive frames of the estimate ``x0_hat [B, C, T]``.

    ``x0_hat`` must be the network's estimate (Eq. 8), so the loss reaches the network; the
    reference computed it on the ground truth, where it is a constant (B1). As in the paper it
    pulls every velocity towards zero, real motion included, hence its small weight (0.01).
    Given ``target``, the velocities of ``x0_hat`` are matched to those of ``target`` instead.
    """
    velocity = x0_hat.diff(dim=-1)
    if target is not None:
        _same_shape(x0_hat, target, "velocity_loss")
        velocity = velocity - target.diff(dim=-1)
    return velocity.square().mean()


def acceleration_loss(x0_hat: Tensor, target: Tensor | None = None) -> Tensor:
    """Eq. 10: ``mean ||x_t - 2 x_{t-1} + x_{t-2}||^2`` over the frames of ``x0_hat [B, C, T]``.

    Zero for motion at constant velocity; penalises jitter. ``target`` as in ``velocity_loss``.
    """
    acceleration = x0_hat.diff(n=2, dim=-1)
    if target is not None:
        _same_shape(x0_hat, target, "acceleration_loss")
        acceleration = acceleration - target.diff(n=2, dim=-1)
    return acceleration.square().mean()


def foot_skate_loss(feet: Tensor, contacts: Tensor, weight: Tensor | None = None) -> Tensor:
    """How far planted feet slide: mean squared horizontal step of the contact joints while in contact.

    ``feet [B, T, 4, 3]``: world positions of the four contact joints (left ankle, left toe, right
    ankle, right toe) of the estimate (rotations from x0_hat, root from the root head; see
    ``features.joint_positions``); ``contacts [B, 4, T]``: the clip's own 0/1 contacts. A step
    from frame t-1 to t counts where the clip has the foot down at both frames; the mean is over
    those steps (BVH units^2 per frame^2). ``weight [B]`` scales each clip (the trainer's
    alpha_bar_t). Not in the paper: it ties the legs to the root head's path, which Eqs. 5-6
    train apart (decision D10). Taught in notebooks/04, section 4.
    """
    if feet.shape[-2:] != (4, 3) or contacts.shape != (feet.shape[0], 4, feet.shape[1]):
        raise SmlibError(f"foot_skate_loss: feet {tuple(feet.shape)} must be [B, T, 4, 3] and contacts "
                         f"{tuple(contacts.shape)} [B, 4, T]")
    step = feet[:, 1:, :, 0::2] - feet[:, :-1, :, 0::2]  # [B, T-1, 4, 2]: x and z
    planted = (contacts[:, :, 1:] * contacts[:, :, :-1]).transpose(1, 2).to(step.dtype)  # [B, T-1, 4]
    squared = step.square().sum(-1) * planted
    if weight is not None:
        squared = squared * weight.reshape(-1, 1, 1)
    return squared.sum() / planted.sum().clamp_min(1.0)


def discriminator_loss(d_real: Tensor, d_fake: Tensor) -> Tensor:
    """Eq. 11 (LSGAN): ``mean (D(real) - 1)^2 + mean D(fake)^2``; what the discriminator minimises.

    The caller builds ``d_fake`` from detached generator outputs so this step leaves the
    denoiser alone.
    """
    return (d_real - 1).square().mean() + d_fake.square().mean()


def generator_adversarial_loss(d_fake: Tensor) -> Tensor:
    """``mean (D(fake) - 1)^2``: what the denoiser minimises to make its clips look real.

    The reference added the discriminator's own objective (which pushes D(fake) to 0) to the
    generator's loss instead, rewarding the denoiser for looking fake (B2).
    """
    return (d_fake - 1).square().mean()


#: The paper's ablation (Table 3) and baselines (Table 2) as switches turned off.
ABLATIONS: dict[str, dict[str, bool]] = {
    "full": {},
    "no_foot": dict(use_foot=False),
    "no_root": dict(use_root=False),
    "no_physical": dict(use_physical=False),
    "no_disc": dict(use_discriminator=False),
    "ddpm": dict(use_foot=False, use_root=False, use_physical=False, use_discriminator=False),
    "findlay": dict(use_foot=False, use_root=False, use_physical=False),
}


@dataclass
class LossWeights:
    """Eq. 12's lambdas (paper defaults) and switches for the ablation.

    ``noise`` = lambda_1, ``foot`` = lambda_2, ``root`` = lambda_3, ``adversarial`` = lambda_4,
    ``velocity`` = lambda_5, ``acceleration`` = lambda_6. The switches turn terms off:
    ``use_foot``, ``use_root``, ``use_physical`` (velocity, acceleration and foot skating) and
    ``use_discriminator`` (when off, the trainer need not run the discriminator at all).
    ``physical_target="zero"`` is Eqs. 9-10 as printed (every velocity pulled to zero);
    ``"data"`` compares the estimate's velocities and accelerations with the clip's, which
    penalises the high-frequency part of the error without slowing real motion down.
    ``LossWeights.ablation(name)`` builds the paper's variants.
    """

    noise: float = 1.0
    foot: float = 1.0
    root: float = 1.0
    adversarial: float = 1.0
    velocity: float = 0.01
    acceleration: float = 0.01
    foot_skate: float = 0.0  # not in the paper (0 = off); see foot_skate_loss
    use_foot: bool = True
    use_root: bool = True
    use_physical: bool = True
    use_discriminator: bool = True
    foot_kind: str = "bce"  # "bce" | "mse", see foot_contact_loss
    physical_target: str = "zero"  # "zero" (Eqs. 9-10) | "data": see velocity_loss

    def __post_init__(self) -> None:
        if self.foot_kind not in ("bce", "mse"):
            raise SmlibError(f"LossWeights.foot_kind={self.foot_kind!r}; expected 'bce' or 'mse'")
        if self.physical_target not in ("zero", "data"):
            raise SmlibError(f"LossWeights.physical_target={self.physical_target!r}; expected 'zero' or 'data'")
        for name in TERMS:
            if getattr(self, name) < 0:
                raise SmlibError(f"LossWeights.{name}={getattr(self, name)}; weights must be >= 0")

    @classmethod
    def ablation(cls, name: str, **overrides) -> "LossWeights":
        """``full``, ``no_foot``, ``no_root``, ``no_physical``, ``no_disc``, ``ddpm`` (noise loss
        only, Ho et al. 2020) or ``findlay`` (noise + adversarial, Findlay et al. 2022)."""
        if name not in ABLATIONS:
            raise SmlibError(f"unknown ablation {name!r}; choose from {list(ABLATIONS)}")
        return cls(**{**ABLATIONS[name], **overrides})

    def enabled(self, term: str) -> bool:
        """Whether ``term`` (one of ``TERMS``) is part of the total."""
        switch = {"foot": self.use_foot, "root": self.use_root, "velocity": self.use_physical,
                  "acceleration": self.use_physical, "foot_skate": self.use_physical,
                  "adversarial": self.use_discriminator}
        if term not in TERMS:
            raise SmlibError(f"unknown loss term {term!r}; expected one of {TERMS}")
        return switch.get(term, True)

    def active_terms(self, multitask: bool = True) -> tuple[str, ...]:
        """The terms a trainer computes, in ``TERMS`` order: the noise term, and every other term
        that is switched on with a nonzero weight (the root and foot terms need the heads)."""
        return tuple(term for term in TERMS if term == "noise" or (
            self.enabled(term) and getattr(self, term) > 0 and (multitask or term not in HEAD_TERMS)))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "LossWeights":
        return dataclass_from_dict(cls, values)


def total_loss(terms: dict[str, Tensor], weights: LossWeights) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 12: ``sum_i lambda_i L_i`` over the enabled terms present in ``terms``.

    ``terms`` maps names in ``TERMS`` to scalar losses; a term that is absent (not computed this
    step) or switched off adds nothing. Returns ``(total, detached)`` where ``detached`` holds
    every given term and ``"total"``, detached for logging (switched-off terms are still logged).
    """
    unknown = sorted(set(terms) - set(TERMS))
    if unknown:
        raise SmlibError(f"unknown loss terms {unknown}; expected names from {TERMS}")
    weighted = [getattr(weights, name) * terms[name].reshape(()) for name in TERMS
                if name in terms and weights.enabled(name)]
    if not weighted:
        raise SmlibError(f"no enabled loss term among {sorted(terms)} (enabled: {weights.active_terms()})")
    total = torch.stack(weighted).sum()
    detached = {name: value.detach() for name, value in terms.items()}
    detached["total"] = total.detach()
    return total, detached
