"""Loss terms: zero when perfect, hand-computed values, gradients, switches, reduction."""

from __future__ import annotations

import math

import pytest
import torch

from smlib.errors import SmlibError
from smlib.losses import (
    foot_skate_loss,
    ABLATIONS,
    TERMS,
    LossWeights,
    acceleration_loss,
    discriminator_loss,
    foot_contact_loss,
    generator_adversarial_loss,
    noise_loss,
    root_loss,
    total_loss,
    velocity_loss,
)
from smlib.models import Denoiser, ModelConfig


def clip(seed: int = 0, shape=(2, 6, 10)) -> torch.Tensor:
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("loss", [noise_loss, root_loss])
def test_squared_errors_vanish_only_at_the_target(loss):
    target = clip()
    assert loss(target.clone(), target) == 0
    assert loss(target + 0.01, target) > 0


def test_hand_computed_values():
    pred, target = torch.tensor([[[1.0, 2.0], [0.0, -1.0]]]), torch.zeros(1, 2, 2)
    assert noise_loss(pred, target).item() == pytest.approx((1 + 4 + 0 + 1) / 4)
    assert root_loss(pred, target).item() == pytest.approx(1.5)
    steps = torch.zeros(2, 4, 3)
    assert root_loss(pred, target, steps + 2.0, steps).item() == pytest.approx(1.5 + 4.0)
    x = torch.tensor([[[0.0, 1.0, 3.0, 6.0]]])  # velocities 1, 2, 3; accelerations 1, 1
    assert velocity_loss(x).item() == pytest.approx((1 + 4 + 9) / 3)
    assert acceleration_loss(x).item() == pytest.approx(1.0)
    assert discriminator_loss(torch.tensor([0.5, 1.0]), torch.tensor([0.5])).item() == pytest.approx(0.125 + 0.25)
    assert generator_adversarial_loss(torch.tensor([0.0, 0.5])).item() == pytest.approx((1 + 0.25) / 2)


def test_noise_loss_mask_averages_over_kept_elements():
    pred, target = torch.tensor([[[1.0, 3.0]]]), torch.zeros(1, 1, 2)
    assert noise_loss(pred, target, mask=torch.tensor([[[1.0, 0.0]]])).item() == pytest.approx(1.0)
    assert noise_loss(pred, target, mask=torch.tensor([[[0.0, 1.0]]])).item() == pytest.approx(9.0)
    frame_mask = torch.tensor([1.0, 1.0])[None, None]  # broadcast over batch and channels
    assert noise_loss(pred, target, mask=frame_mask) == noise_loss(pred, target)


def test_reduction_is_independent_of_channels_and_frames():
    """A per-value error of 0.5 costs 0.25 whatever the clip's size (the paper's lambdas stay put)."""
    for shape in [(4, 104, 32), (4, 4, 64), (1, 1, 2)]:
        target = clip(shape=shape)
        assert noise_loss(target + 0.5, target).item() == pytest.approx(0.25)
        ramp = 0.5 * torch.arange(shape[-1], dtype=torch.float32).expand(shape)
        assert velocity_loss(ramp).item() == pytest.approx(0.25)


def test_foot_contact_loss_bce_and_mse():
    contacts = torch.tensor([[[1.0, 0.0, 1.0, 0.0]]])
    assert foot_contact_loss(torch.zeros(1, 1, 4), contacts).item() == pytest.approx(math.log(2))
    confident = 30 * (2 * contacts - 1)
    assert foot_contact_loss(confident, contacts).item() < 1e-12
    assert foot_contact_loss(-confident, contacts).item() == pytest.approx(30, rel=1e-6)
    assert foot_contact_loss(contacts.clone(), contacts, kind="mse") == 0
    assert foot_contact_loss(torch.zeros(1, 1, 4), contacts, kind="mse").item() == pytest.approx(0.5)
    with pytest.raises(SmlibError, match="'bce' or 'mse'"):
        foot_contact_loss(contacts, contacts, kind="l1")


def test_velocity_and_acceleration_vanish_for_still_and_steady_motion():
    still = torch.ones(2, 3, 8) * torch.randn(2, 3, 1)
    steady = still + 0.3 * torch.arange(8.0)
    assert velocity_loss(still) == 0 and velocity_loss(steady) > 0
    assert acceleration_loss(steady).item() == pytest.approx(0, abs=1e-10)
    jitter = steady + 0.1 * clip(shape=(2, 3, 8))
    assert acceleration_loss(jitter) > 0


def test_velocity_and_acceleration_with_a_target_compare_motions():
    target = clip()
    assert velocity_loss(target, target) == 0 and acceleration_loss(target, target) == 0
    assert velocity_loss(target + 1.0, target).item() == pytest.approx(0, abs=1e-10)  # offset: same velocities
    assert velocity_loss(2 * target, target) > 0 and acceleration_loss(2 * target, target) > 0


def test_physical_losses_reach_the_model_through_x0_hat():
    """B1: on the ground truth these losses are constants; on x0-hat (Eq. 8) they train the model."""
    torch.manual_seed(0)
    cfg = ModelConfig(n_channels=6, width=8, width_mult=(1, 2), n_heads=2, cond_dim=16, time_dim=8, head_width=4)
    model = Denoiser(cfg)
    with torch.no_grad():
        model.prediction_head.weight.normal_(0, 0.1)  # undo the zero init so the gradient reaches the trunk
    x0 = clip(shape=(2, 6, 8))
    t = torch.tensor([10, 500])
    alpha_bar = torch.tensor([0.99, 0.3])[:, None, None]
    noise = clip(1, shape=(2, 6, 8))
    x_t = alpha_bar.sqrt() * x0 + (1 - alpha_bar).sqrt() * noise
    eps_hat = model(x_t, t)["eps"]
    x0_hat = (x_t - (1 - alpha_bar).sqrt() * eps_hat) / alpha_bar.sqrt()

    reference = velocity_loss(x0) + acceleration_loss(x0)  # the reference's bug
    assert not reference.requires_grad

    (velocity_loss(x0_hat) + acceleration_loss(x0_hat)).backward()
    assert model.prediction_head.weight.grad.abs().sum() > 0
    assert model.stem.weight.grad.abs().sum() > 0


def test_generator_and_discriminator_pull_d_fake_opposite_ways():
    """B2: the generator must push D(fake) up to 1; the discriminator's own loss pushes it to 0."""
    d_fake = torch.tensor([0.2, 0.4], requires_grad=True)
    generator_adversarial_loss(d_fake).backward()
    assert (d_fake.grad < 0).all()  # gradient descent raises D(fake)
    d_fake.grad = None
    discriminator_loss(torch.ones(2), d_fake).backward()
    assert (d_fake.grad > 0).all()
    assert discriminator_loss(torch.ones(3), torch.zeros(3)) == 0
    assert generator_adversarial_loss(torch.ones(3)) == 0


def test_shape_mismatch_is_an_error():
    with pytest.raises(SmlibError, match="differ"):
        noise_loss(torch.zeros(2, 3, 4), torch.zeros(2, 3, 5))
    with pytest.raises(SmlibError, match="root_loss"):
        root_loss(torch.zeros(2, 4, 4), torch.zeros(2, 3, 4))


def all_terms() -> dict[str, torch.Tensor]:
    order = ("noise", "foot", "root", "adversarial", "velocity", "acceleration", "foot_skate")  # values 1..7
    assert set(order) == set(TERMS)
    return {name: torch.tensor(float(i + 1), requires_grad=True) for i, name in enumerate(order)}


def test_total_loss_uses_the_paper_weights():
    weights = LossWeights()
    assert (weights.noise, weights.foot, weights.root, weights.adversarial) == (1, 1, 1, 1)
    assert (weights.velocity, weights.acceleration) == (0.01, 0.01)
    terms = all_terms()  # noise 1, foot 2, root 3, adversarial 4, velocity 5, acceleration 6
    total, logged = total_loss(terms, weights)
    assert total.item() == pytest.approx(1 + 2 + 3 + 4 + 0.01 * 5 + 0.01 * 6)
    assert total.requires_grad
    assert set(logged) == set(TERMS) | {"total"}
    assert not any(v.requires_grad for v in logged.values())


@pytest.mark.parametrize("name, expected", [
    ("full", 1 + 2 + 3 + 4 + 0.11),
    ("no_foot", 1 + 3 + 4 + 0.11),
    ("no_root", 1 + 2 + 4 + 0.11),
    ("no_physical", 1 + 2 + 3 + 4),
    ("no_disc", 1 + 2 + 3 + 0.11),
    ("ddpm", 1),
    ("findlay", 1 + 4),
])
def test_ablation_switches_remove_their_terms(name, expected):
    weights = LossWeights.ablation(name)
    total, logged = total_loss(all_terms(), weights)
    assert total.item() == pytest.approx(expected)
    assert logged["foot"].item() == 2  # switched-off terms are still logged
    assert set(weights.active_terms()) <= set(TERMS)


def test_switched_off_terms_carry_no_gradient():
    terms = all_terms()
    total, _ = total_loss(terms, LossWeights.ablation("ddpm"))
    total.backward()
    assert terms["noise"].grad == 1
    assert all(terms[name].grad is None for name in TERMS if name != "noise")


def test_absent_terms_add_nothing_and_unknown_terms_are_refused():
    total, logged = total_loss({"noise": torch.tensor(2.0), "root": torch.tensor(1.0)}, LossWeights())
    assert total.item() == 3 and set(logged) == {"noise", "root", "total"}
    with pytest.raises(SmlibError, match="velocty"):
        total_loss({"noise": torch.tensor(1.0), "velocty": torch.tensor(1.0)}, LossWeights())
    with pytest.raises(SmlibError, match="no enabled loss term"):
        total_loss({"foot": torch.tensor(1.0)}, LossWeights(use_foot=False))


def test_loss_weights_validate_and_round_trip():
    weights = LossWeights.ablation("no_disc", velocity=0.1, foot_kind="mse", physical_target="data")
    assert LossWeights.from_dict(weights.to_dict()) == weights
    assert not weights.enabled("adversarial") and weights.enabled("velocity")
    assert set(ABLATIONS) == {"full", "no_foot", "no_root", "no_physical", "no_disc", "ddpm", "findlay"}
    with pytest.raises(SmlibError, match="unknown ablation"):
        LossWeights.ablation("no_noise")
    with pytest.raises(SmlibError, match=">= 0"):
        LossWeights(root=-1)
    with pytest.raises(SmlibError, match="foot_kind"):
        LossWeights(foot_kind="hinge")
    with pytest.raises(SmlibError, match="physical_target='clip'; expected 'zero' or 'data'"):
        LossWeights(physical_target="clip")
    with pytest.raises(SmlibError, match="unknown loss term"):
        LossWeights().enabled("style")


def test_foot_skate_loss_counts_only_planted_steps():
    feet = torch.zeros(2, 5, 4, 3, dtype=torch.float64)
    feet[:, :, 0, 0] = torch.arange(5.0)  # the left ankle slides 1 unit per frame in x
    feet[:, :, 1, 1] = torch.arange(5.0)  # the left toe lifts (y): vertical, not a slide
    contacts = torch.zeros(2, 4, 5, dtype=torch.float64)
    assert foot_skate_loss(feet, contacts).item() == 0.0  # nothing planted
    contacts[:, 0, 1:4] = 1  # the ankle is down at frames 1..3: steps 1->2 and 2->3 count
    contacts[:, 1] = 1
    # 4 planted steps of the ankle (2 per clip) slide 1^2, 8 of the toe slide 0: mean 4 / 12
    assert foot_skate_loss(feet, contacts).item() == pytest.approx(4 / 12)
    weighted = foot_skate_loss(feet, contacts, torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert weighted.item() == pytest.approx(2 / 12)
    with pytest.raises(SmlibError, match=r"\[B, T, 4, 3\]"):
        foot_skate_loss(feet[..., :2], contacts)
