"""The denoiser and discriminator: shapes, conditioning, initialisation, learning, errors."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch import nn

from smlib.errors import SmlibError
from smlib.models import (
    Denoiser,
    Discriminator,
    ModelConfig,
    SelfAttention,
    count_parameters,
    model_summary,
    timestep_embedding,
)

B, C, T = 3, 104, 32


def tiny(**overrides) -> ModelConfig:
    """A small config with every feature of the cpu preset (attention at all levels included)."""
    values = dict(n_channels=12, width=16, width_mult=(1, 2, 2), attention_levels=(1,), n_heads=2,
                  cond_dim=32, time_dim=16, head_width=8, disc_width=8)
    return ModelConfig(**{**values, **overrides})


def randomise_zero_layers(model: nn.Module, seed: int = 0) -> None:
    """Zero-initialised heads make an untrained model output zeros; give every weight a value."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if not p.abs().sum():
                p.copy_(0.1 * torch.randn(p.shape, generator=generator))


def batch(cfg: ModelConfig, n: int = B, frames: int = T, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, cfg.n_channels, frames, generator=g)
    t = torch.randint(0, 1000, (n,), generator=g)
    style = torch.randint(0, cfg.n_styles, (n,), generator=g)
    content = torch.randint(0, cfg.n_contents, (n,), generator=g)
    return x, t, style, content


@pytest.mark.parametrize("prediction", ["eps", "x0", "v"])
def test_cpu_preset_outputs_every_head_with_the_right_shape(prediction):
    cfg = ModelConfig.preset("cpu", prediction=prediction)
    model = Denoiser(cfg)
    assert model.prediction == prediction
    out = model(*batch(cfg))
    assert set(out) == {prediction, "root", "contacts", "root_velocity"}
    assert out[prediction].shape == (B, C, T)
    assert out["root"].shape == (B, 4, T)
    assert out["contacts"].shape == (B, 4, T)
    assert out["root_velocity"].shape == (B, 4, T - 1)
    assert "root_velocity" not in Denoiser(dataclasses.replace(cfg, root_velocity=False))(*batch(cfg))


def test_heads_start_at_zero():
    """Zero-initialised heads: eps = 0, root = the data mean, contacts = probability 0.5."""
    cfg = tiny()
    out = Denoiser(cfg)(*batch(cfg))
    for value in out.values():
        assert torch.equal(value, torch.zeros_like(value))


def test_preset_sizes():
    cpu, gpu = Denoiser(ModelConfig.preset("cpu")), Denoiser(ModelConfig.preset("gpu"))
    assert 0.5e6 < count_parameters(cpu) <= 3e6
    assert 17e6 < count_parameters(gpu) < 22e6  # the reference's UNET2 has about 19M
    assert count_parameters(Discriminator(ModelConfig.preset("cpu"))) < count_parameters(cpu) / 10


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(SmlibError, match="cpu"):
        ModelConfig.preset("laptop")
    with pytest.raises(SmlibError, match="findlay"):
        ModelConfig.preset("cpu", baseline="mdm")


@pytest.mark.parametrize("bad", [dict(prediction="score"), dict(n_channels=0), dict(width_mult=()),
                                 dict(attention_levels=(5,)), dict(n_heads=3), dict(time_dim=7)])
def test_bad_config_is_refused(bad):
    with pytest.raises(SmlibError):
        tiny(**bad)


def test_config_round_trips_through_a_dict():
    cfg = ModelConfig.preset("gpu", n_channels=100, prediction="v")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(SmlibError, match="colour"):
        ModelConfig.from_dict({**cfg.to_dict(), "colour": 1})


@pytest.mark.parametrize("frames", [1, 5, 27, 32, 84])
def test_any_clip_length_keeps_its_length(frames):
    cfg = tiny()
    model = Denoiser(cfg)
    randomise_zero_layers(model)
    out = model(*batch(cfg, n=2, frames=frames))
    assert out["eps"].shape == (2, cfg.n_channels, frames)
    assert out["root"].shape == out["contacts"].shape == (2, 4, frames)


def test_padding_does_not_change_the_frames_that_fit():
    """Padding repeats the edge frame: a held pose of 7 frames (padded to 8) gives exactly the
    first 7 frames of the same pose held for 8."""
    cfg = tiny()
    model = Denoiser(cfg).eval()
    randomise_zero_layers(model)
    x, t, s, c = batch(cfg, n=2, frames=1)
    still = x.expand(-1, -1, 8).contiguous()  # a pose held for 8 frames (no padding needed)
    held = x.expand(-1, -1, 7).contiguous()  # 7 frames, padded to 8 by repeating the last
    assert torch.allclose(model(held, t, s, c)["eps"], model(still, t, s, c)["eps"][..., :7], atol=1e-6)


def test_clips_in_a_batch_do_not_influence_each_other():
    cfg = tiny()
    model = Denoiser(cfg).eval()
    randomise_zero_layers(model)
    x, t, s, c = batch(cfg, n=4)
    together = model(x, t, s, c)
    alone = model(x[1:2], t[1:2], s[1:2], c[1:2])
    for key in together:
        assert torch.allclose(together[key][1:2], alone[key], atol=1e-5)


def test_outputs_depend_on_step_style_content_and_input():
    cfg = tiny()
    model = Denoiser(cfg).eval()
    randomise_zero_layers(model)
    x, t, s, c = batch(cfg)
    base = model(x, t, s, c)["eps"]
    changes = [(x + 0.1, t, s, c), (x, (t + 100) % 1000, s, c), (x, t, (s + 1) % 8, c), (x, t, s, (c + 1) % 6)]
    for changed in changes:
        assert not torch.allclose(model(*changed)["eps"], base, atol=1e-4)


def test_none_labels_are_the_null_labels():
    cfg = tiny()
    model = Denoiser(cfg).eval()
    randomise_zero_layers(model)
    x, t, _, _ = batch(cfg)
    null_style, null_content = torch.full((B,), cfg.null_style), torch.full((B,), cfg.null_content)
    assert (cfg.null_style, cfg.null_content) == (8, 6)
    assert torch.equal(model(x, t)["eps"], model(x, t, null_style, null_content)["eps"])


def test_every_parameter_learns_within_three_steps():
    """Zero-init heads and branch outputs hold back the gradient of the layers before them only
    briefly: step 1 trains the heads, step 2 the last conv of each branch, step 3 the rest."""
    cfg = tiny()
    model = Denoiser(cfg)
    optimiser = torch.optim.SGD(model.parameters(), lr=0.1)
    x, t, s, c = batch(cfg)
    for _ in range(3):
        optimiser.zero_grad()
        out = model(x, t, s, c)
        loss = sum(((v - 1) ** 2).mean() for v in out.values())
        loss.backward()
        optimiser.step()
    silent = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum()]
    assert silent == []


def test_the_network_can_fit_a_batch():
    """Overfit check: eps, root and contacts losses fall well below their starting values."""
    torch.manual_seed(0)
    cfg = tiny(n_channels=8)
    model = Denoiser(cfg)
    x, t, s, c = batch(cfg, n=8, frames=16)
    eps_target = torch.sin(x.cumsum(-1) / 4)
    root_target, contacts = x[:, :4].cumsum(-1) / 4, (x[:, 4:] > 0).float()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(50):
        out = model(x, t, s, c)
        loss = ((out["eps"] - eps_target) ** 2).mean() + ((out["root"] - root_target) ** 2).mean() \
            + nn.functional.binary_cross_entropy_with_logits(out["contacts"], contacts)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.15 * losses[0], losses[::10]


def test_input_filter_lets_the_model_output_its_input():
    """A centred unit tap passes all C channels even though the trunk is narrower than C."""
    cfg = tiny(n_channels=40, width=8, width_mult=(1, 2), attention_levels=(), prediction="x0")
    model = Denoiser(cfg)
    with torch.no_grad():
        model.input_filter.bias.view(cfg.n_channels, cfg.skip_kernel)[:, cfg.skip_kernel // 2] = 1.0
    x, t, s, c = batch(cfg)
    assert torch.allclose(model(x, t, s, c)["x0"], x)


@pytest.mark.parametrize("kernel", [1, 5])
def test_input_filter_is_a_per_channel_convolution(kernel):
    """The skip path equals torch's grouped conv1d with the same taps (edges replicated)."""
    cfg = tiny(n_channels=6, skip_kernel=kernel)
    model = Denoiser(cfg)
    x, t, s, c = batch(cfg)
    cond = torch.randn(len(x), cfg.cond_dim)
    with torch.no_grad():
        model.input_filter.weight.normal_()
        got = model.filter_input(x, cond)
        taps = model.input_filter(cond).view(len(x), cfg.n_channels, kernel)
        padded = torch.nn.functional.pad(x, (kernel // 2, kernel // 2), mode="replicate")
        want = torch.cat([torch.nn.functional.conv1d(padded[b:b + 1], taps[b, :, None, :],
                                                     groups=cfg.n_channels) for b in range(len(x))])
    assert torch.allclose(got, want, atol=1e-5)


def test_even_skip_kernel_is_rejected():
    with pytest.raises(SmlibError, match="skip_kernel"):
        ModelConfig(skip_kernel=4)


def test_same_seed_same_model():
    torch.manual_seed(3)
    a = Denoiser(tiny())
    torch.manual_seed(3)
    b = Denoiser(tiny())
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))


def test_findlay_baseline_has_no_heads_and_no_attention():
    cfg = ModelConfig.preset("cpu", baseline="findlay", n_channels=108)
    model = Denoiser(cfg)
    out = model(*batch(cfg, n=2))
    assert set(out) == {"eps"} and out["eps"].shape == (2, 108, T)
    assert not any(isinstance(m, SelfAttention) for m in model.modules())
    assert any(isinstance(m, SelfAttention) for m in Denoiser(ModelConfig.preset("cpu")).modules())
    scores = Discriminator(cfg)(out["eps"], style=torch.tensor([0, 1]), content=torch.tensor([2, 3]))
    assert scores.shape == (2, T // 4)


def test_bad_inputs_name_what_was_expected():
    cfg = tiny()
    model = Denoiser(cfg)
    x, t, s, c = batch(cfg)
    with pytest.raises(SmlibError, match=r"\[B, 12, T\]"):
        model(x[:, :5], t, s, c)
    with pytest.raises(SmlibError, match="t has shape"):
        model(x, t[:2], s, c)
    with pytest.raises(SmlibError, match=r"style labels must be in 0\.\.8"):
        model(x, t, torch.tensor([0, 9, 1]), c)
    with pytest.raises(SmlibError, match="content labels"):
        model(x, t, s, torch.tensor([0.0, 1.0, 2.0]))


def test_timestep_embedding_is_the_sinusoid():
    t = torch.tensor([0, 1, 500])
    emb = timestep_embedding(t, 8)
    assert emb.shape == (3, 8)
    assert torch.equal(emb[0], torch.tensor([0.0] * 4 + [1.0] * 4))
    freqs = [10000 ** (-k / 4) for k in range(4)]
    expected = [math.sin(500 * f) for f in freqs] + [math.cos(500 * f) for f in freqs]
    assert torch.allclose(emb[2], torch.tensor(expected), atol=1e-4)


def test_discriminator_scores_patches_and_uses_every_input():
    cfg = tiny()
    disc = Discriminator(cfg).eval()
    x, _, s, c = batch(cfg)
    root, contacts = torch.randn(B, 4, T), (torch.rand(B, 4, T) > 0.5).float()
    scores = disc(x, root, contacts, s, c)
    assert scores.shape == (B, T // 2**cfg.disc_layers)
    changes = [(x, root + 1, contacts, s, c), (x, root, 1 - contacts, s, c), (x, root, contacts, (s + 1) % 8, c),
               (x, root, contacts, s, (c + 1) % 6), (x * 2, root, contacts, s, c)]
    for changed in changes:
        assert not torch.allclose(disc(*changed), scores)
    with pytest.raises(SmlibError, match="root"):
        disc(x, None, contacts, s, c)
    with pytest.raises(SmlibError, match="contacts has shape"):
        disc(x, root, contacts[:, :2], s, c)
    with pytest.raises(SmlibError, match="frames"):
        disc(x[..., :2], root[..., :2], contacts[..., :2], s, c)


def test_discriminator_gradient_reaches_the_generator_outputs():
    cfg = tiny()
    disc = Discriminator(cfg)
    x, _, s, c = batch(cfg)
    x.requires_grad_(True)
    root = torch.randn(B, 4, T, requires_grad=True)
    logits = torch.randn(B, 4, T, requires_grad=True)
    disc(x, root, torch.sigmoid(logits), s, c).mean().backward()
    assert all(v.grad is not None and v.grad.abs().sum() > 0 for v in (x, root, logits))


def test_state_dict_round_trip_gives_the_same_outputs():
    cfg = tiny(prediction="v")
    model = Denoiser(cfg).eval()
    randomise_zero_layers(model)
    copy = Denoiser(ModelConfig.from_dict(cfg.to_dict())).eval()
    copy.load_state_dict(model.state_dict())
    inputs = batch(cfg)
    assert torch.equal(model(*inputs)["v"], copy(*inputs)["v"])


def test_summary_lists_modules_and_the_total():
    model = Denoiser(tiny())
    text = model_summary(model, depth=1)
    assert "stem" in text and "prediction_head" in text
    assert text.splitlines()[-1].split()[-1] == f"{count_parameters(model):,}"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runs_on_cuda():
    cfg = tiny()
    model, disc = Denoiser(cfg).cuda(), Discriminator(cfg).cuda()
    x, t, s, c = (v.cuda() for v in batch(cfg))
    out = model(x, t, s, c)
    disc(out["eps"], out["root"], torch.sigmoid(out["contacts"]), s, c).mean().backward()
    assert out["eps"].device.type == "cuda"


def test_edm_preconditioning_copies_a_clean_input_and_is_the_v_form_at_unit_sigma():
    from smlib.diffusion import Diffusion

    diffusion = Diffusion()
    cfg = tiny(prediction="x0", preconditioning="edm", skip_kernel=0)
    model = Denoiser(cfg, diffusion)
    randomise_zero_layers(model)
    x, _, style, content = batch(cfg)
    t = torch.tensor([0, 500, 999])
    c_skip, c_out, c_in = model.preconditioning(t)
    a, b = diffusion.sqrt_alphas_cumprod[t].float(), diffusion.sqrt_one_minus_alphas_cumprod[t].float()
    torch.testing.assert_close(c_skip.flatten(), a)  # sigma_data = 1: (c_skip, c_out, c_in) = (a, b, 1)
    torch.testing.assert_close(c_out.flatten(), b)
    torch.testing.assert_close(c_in.flatten(), torch.ones(3))
    zero = torch.zeros(3, dtype=torch.long)
    out = model(x, zero, style, content)["x0"]
    # at t = 0 the estimate is the input, up to b_0 = 0.01 times the (random) network's output ...
    network = (out - a[0] * x) / b[0]
    assert network.abs().mean() > 0.1 and (out - x).pow(2).mean().sqrt() < 0.02
    plain = Denoiser(tiny(prediction="x0", skip_kernel=0))  # ... which a plain x0 model is not
    randomise_zero_layers(plain)
    assert (plain(x, zero, style, content)["x0"] - x).pow(2).mean().sqrt() > 0.5
    torch.testing.assert_close(model.loss_weight(t).flatten(), b.pow(-2))
    half = Denoiser(tiny(prediction="x0", preconditioning="edm", sigma_data=0.5), diffusion)
    c_skip, c_out, c_in = half.preconditioning(t)
    s2 = 0.25
    torch.testing.assert_close(c_in.flatten(), (b**2 + a**2 * s2).rsqrt())
    torch.testing.assert_close(c_skip.flatten(), a * s2 / (b**2 + a**2 * s2))
    with pytest.raises(SmlibError, match="needs the noise schedule"):
        Denoiser(cfg)
    with pytest.raises(SmlibError, match="prediction='x0'"):
        tiny(preconditioning="edm", prediction="eps")
