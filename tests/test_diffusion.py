"""The diffusion core against the published formulas (written out again here, in float64) and
against the exact denoiser of Gaussian and Gaussian-mixture data."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from smlib.diffusion import ClassifierFreeGuidance, Diffusion, cosine_beta_schedule, drop_labels, linear_beta_schedule
from smlib.errors import SmlibError
from smlib.toy import GaussianMixtureDenoiser
from toy_fixtures import diffusion, labelled, seeded  # noqa: F401 (fixtures)
from smlib.xia import CONTENTS, STYLES

NULL_STYLE, NULL_CONTENT = len(STYLES), len(CONTENTS)  # the labels one past the Xia ones

F64 = torch.float64


@pytest.fixture(scope="module")
def mixture_1d(diffusion):
    return GaussianMixtureDenoiser(diffusion, means=[[-2.0], [1.5]], stds=[[0.5], [0.8]], weights=[0.3, 0.7])


class FixedEps:
    """A model that always predicts the same noise (default 0), records its calls and returns heads."""

    prediction = "eps"

    def __init__(self, eps: torch.Tensor | None = None):
        self.eps, self.calls = eps, []

    def __call__(self, x_t, t, **cond):
        self.calls.append((t.clone(), cond))
        eps = torch.zeros_like(x_t) if self.eps is None else self.eps
        return {"eps": eps, "root": t.to(F64)[:, None].expand(-1, 4), "contacts": torch.zeros(len(t), 4)}


# --------------------------------------------------------------------------- schedules


def test_linear_schedule_and_posterior_match_published_formulas(diffusion):
    betas = np.linspace(1e-4, 0.02, 1000)
    alpha_bar = np.cumprod(1 - betas)
    alpha_bar_prev = np.concatenate([[1.0], alpha_bar[:-1]])
    coef1 = np.sqrt(alpha_bar_prev) * betas / (1 - alpha_bar)
    coef2 = np.sqrt(1 - betas) * (1 - alpha_bar_prev) / (1 - alpha_bar)
    variance = betas * (1 - alpha_bar_prev) / (1 - alpha_bar)
    expected = {
        "betas": betas, "alphas": 1 - betas, "alphas_cumprod": alpha_bar, "alphas_cumprod_prev": alpha_bar_prev,
        "sqrt_alphas_cumprod": np.sqrt(alpha_bar), "sqrt_one_minus_alphas_cumprod": np.sqrt(1 - alpha_bar),
        "sqrt_recip_alphas_cumprod": 1 / np.sqrt(alpha_bar), "sqrt_recipm1_alphas_cumprod": np.sqrt(1 / alpha_bar - 1),
        "posterior_mean_coef1": coef1, "posterior_mean_coef2": coef2, "posterior_variance": variance,
        "posterior_log_variance_clipped": np.log(np.concatenate([[variance[1]], variance[1:]])),
    }
    for name in Diffusion.BUFFERS:
        buffer = getattr(diffusion, name)
        assert buffer.dtype == F64 and buffer.shape == (1000,), name
        np.testing.assert_allclose(buffer.numpy(), expected[name], rtol=1e-6, atol=1e-12, err_msg=name)
    assert 0 < diffusion.alphas_cumprod[-1] < 5e-5  # the chain ends in (almost) pure noise


def test_cosine_schedule_follows_the_squared_cosine():
    d = Diffusion("cosine", 1000)
    f = np.cos((np.arange(1001) / 1000 + 0.008) / 1.008 * np.pi / 2) ** 2
    unclipped = d.betas.numpy() < 0.999
    assert unclipped[:-1].all() and not unclipped[-1]  # only the last beta hits the clip
    np.testing.assert_allclose(d.alphas_cumprod.numpy()[:-1], (f[1:] / f[0])[:-1], rtol=1e-6)
    assert d.betas.max() == pytest.approx(0.999)
    assert torch.all(d.snr()[1:] < d.snr()[:-1])  # SNR falls monotonically in both schedules
    short = linear_beta_schedule(100)
    assert short[0] == pytest.approx(1e-3) and short[-1] == pytest.approx(0.2)
    assert cosine_beta_schedule(10).shape == (10,)


# --------------------------------------------------------------------------- forward process


def test_q_sample_is_eq7_and_has_the_stated_moments(diffusion):
    x0 = torch.tensor([1.0, -2.0, 0.5], dtype=F64).repeat(20000, 1)
    for step in (0, 250, 999):
        t = torch.full((len(x0),), step)
        x_t = diffusion.q_sample(x0, t, generator=seeded(step))
        a, b = math.sqrt(diffusion.alphas_cumprod[step]), math.sqrt(1 - diffusion.alphas_cumprod[step])
        np.testing.assert_allclose(x_t.mean(0).numpy(), a * x0[0].numpy(), atol=4 * b / math.sqrt(len(x0)))
        np.testing.assert_allclose(x_t.var(0).numpy(), b**2, rtol=0.05)
    noise = torch.randn(x0.shape, generator=seeded(1), dtype=F64)
    t = torch.randint(0, 1000, (len(x0),), generator=seeded(2))
    ab = diffusion.alphas_cumprod[t][:, None]
    torch.testing.assert_close(diffusion.q_sample(x0, t, noise), ab.sqrt() * x0 + (1 - ab).sqrt() * noise)


def test_closed_form_jump_matches_step_by_step_noising(diffusion):
    x0 = torch.full((20000, 1), 1.5, dtype=F64)
    x, g = x0.clone(), seeded(3)
    for step in range(400):
        x = diffusion.alphas[step].sqrt() * x + diffusion.betas[step].sqrt() * torch.randn(x.shape, generator=g, dtype=F64)
    jump = diffusion.q_sample(x0, 399, generator=seeded(4))
    assert stats.ks_2samp(x.squeeze(1).numpy(), jump.squeeze(1).numpy()).pvalue > 0.01
    assert x.mean().item() == pytest.approx(jump.mean().item(), abs=0.02)


def test_parameterisations_convert_both_ways(diffusion):
    g = seeded(5)
    x0, eps = torch.randn(64, 3, 8, generator=g, dtype=F64), torch.randn(64, 3, 8, generator=g, dtype=F64)
    t = torch.randint(0, 1000, (64,), generator=g)
    x_t = diffusion.q_sample(x0, t, eps)
    v = diffusion.v_target(x0, t, eps)
    torch.testing.assert_close(diffusion.predict_x0(x_t, t, eps), x0)
    torch.testing.assert_close(diffusion.predict_eps(x_t, t, x0), eps)
    values = {"eps": eps, "x0": x0, "v": v}
    for source in values:
        for target in values:
            torch.testing.assert_close(diffusion.convert(values[source], x_t, t, source, target), values[target])


def test_q_posterior_matches_formula_and_bayes(diffusion):
    g = seeded(6)
    x0, x_t = torch.randn(16, 5, generator=g, dtype=F64), torch.randn(16, 5, generator=g, dtype=F64)
    t = torch.randint(1, 1000, (16,), generator=g)
    beta, ab = diffusion.betas[t][:, None], diffusion.alphas_cumprod[t][:, None]
    ab_prev = diffusion.alphas_cumprod[t - 1][:, None]
    mean, var = diffusion.q_posterior(x0, x_t, t)
    torch.testing.assert_close(mean, (ab_prev.sqrt() * beta * x0 + (1 - beta).sqrt() * (1 - ab_prev) * x_t) / (1 - ab))
    torch.testing.assert_close(var, beta * (1 - ab_prev) / (1 - ab))
    # Bayes: q(x_{t-1}|x0) q(x_t|x_{t-1}) is Gaussian in x_{t-1}; its precision and mean agree
    precision = 1 / (1 - ab_prev) + (1 - beta) / beta
    bayes_mean = (ab_prev.sqrt() * x0 / (1 - ab_prev) + (1 - beta).sqrt() * x_t / beta) / precision
    torch.testing.assert_close(var, 1 / precision)
    torch.testing.assert_close(mean, bayes_mean)


def test_sample_timesteps_uniform_and_antithetic(diffusion):
    t = diffusion.sample_timesteps(20000, seeded(7))
    assert t.dtype == torch.long and int(t.min()) >= 0 and int(t.max()) <= 999
    assert stats.kstest(t.numpy() / 1000, "uniform").pvalue > 0.001
    pairs = diffusion.sample_timesteps(9, seeded(8), antithetic=True)
    assert len(pairs) == 9 and torch.equal(pairs[:4] + pairs[5:], torch.full((4,), 999))
    torch.testing.assert_close(diffusion.sample_timesteps(9, seeded(8), antithetic=True), pairs)


# --------------------------------------------------------------------------- one step each


def test_one_ddpm_step_is_eq3(diffusion):
    g = seeded(9)
    x_T, eps = torch.randn(4, 3, 6, generator=g, dtype=F64), torch.randn(4, 3, 6, generator=g, dtype=F64)
    for variance in ("beta", "posterior"):
        after = {}  # x after the step at t, i.e. the input of the step at t - 1
        model = FixedEps(eps)
        result = diffusion.ddpm_sample(model, x_T=x_T, generator=seeded(10), variance=variance, clip_x0=None,
                                       callback=lambda t, x, x0: after.update({t: x}))
        draws = seeded(10)  # one draw per step t = 999, 998, ..., 1
        noise = {t: torch.randn(x_T.shape, generator=draws, dtype=F64) for t in range(999, 0, -1)}
        for t, x_t in ((999, x_T), (5, after[6])):  # at t = 5 the posterior variance is 22% below beta
            alpha, beta, ab = 1 - diffusion.betas[t], diffusion.betas[t], diffusion.alphas_cumprod[t]
            sigma2 = beta if variance == "beta" else beta * (1 - diffusion.alphas_cumprod[t - 1]) / (1 - ab)
            expected = (x_t - beta / (1 - ab).sqrt() * eps) / alpha.sqrt() + sigma2.sqrt() * noise[t]
            torch.testing.assert_close(after[t], expected, rtol=1e-6, atol=1e-6)
        # the last step adds no noise: the sample is Eq. 8 applied at t = 0
        ab0 = diffusion.alphas_cumprod[0]
        torch.testing.assert_close(result.x0, (after[1] - (1 - ab0).sqrt() * eps) / ab0.sqrt())
        assert len(model.calls) == 1000 and result.timesteps == list(range(999, -1, -1))


@pytest.mark.parametrize("variance", ["beta", "posterior"])
def test_the_ddpm_step_at_t0_returns_the_clean_estimate_even_when_given_noise(diffusion, variance):
    """Notebooks call ``ddpm_step`` directly, noise and all: at t = 0 Eq. 3 adds none (the sampler
    loop passes no noise there, so only a direct call can show it)."""
    g = seeded(12)
    x_t, x0_hat, z = (torch.randn(3, 5, generator=g, dtype=F64) for _ in range(3))
    assert torch.equal(diffusion.ddpm_step(x_t, 0, x0_hat, noise=z, variance=variance), x0_hat)
    assert torch.equal(diffusion.ddpm_step(x_t, 0, x0_hat, variance=variance), x0_hat)
    # at t = 1 the same call does add sigma_1 z: the noise argument is not ignored
    assert not torch.allclose(diffusion.ddpm_step(x_t, 1, x0_hat, noise=z, variance=variance),
                              diffusion.ddpm_step(x_t, 1, x0_hat, variance=variance))


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_one_ddim_step_is_song_et_al(diffusion, eta):
    g = seeded(11)
    x_T, eps = torch.randn(4, 7, generator=g, dtype=F64), torch.randn(4, 7, generator=g, dtype=F64)
    steps = []
    diffusion.ddim_sample(FixedEps(eps), x_T=x_T, timesteps=[700, 300], eta=eta, generator=seeded(12), clip_x0=None,
                          callback=lambda t, x, x0: steps.append(x))
    ab, ab_next = diffusion.alphas_cumprod[700], diffusion.alphas_cumprod[300]
    x0_hat = (x_T - (1 - ab).sqrt() * eps) / ab.sqrt()
    sigma = eta * ((1 - ab_next) / (1 - ab) * (1 - ab / ab_next)).sqrt()
    z = torch.randn(x_T.shape, generator=seeded(12), dtype=F64)
    expected = ab_next.sqrt() * x0_hat + (1 - ab_next - sigma**2).sqrt() * eps + sigma * z
    torch.testing.assert_close(steps[0], expected, rtol=1e-6, atol=1e-6)


def test_ddim_feeds_the_current_x_t_to_the_model(diffusion):
    seen = []

    def model(x_t, t):
        seen.append(x_t.clone())
        return torch.zeros_like(x_t)

    x_T = torch.randn(2, 3, generator=seeded(13), dtype=F64)
    result = diffusion.ddim_sample(model, x_T=x_T, sampling_steps=5, clip_x0=None)
    assert len(seen) == 5 and torch.equal(seen[0], x_T)
    assert all(not torch.allclose(a, b) for a, b in zip(seen, seen[1:]))  # not the initial noise (B4)
    torch.testing.assert_close(result.x0, x_T / diffusion.alphas_cumprod[999].sqrt())  # eps = 0 => x0 = x_T / a


# --------------------------------------------------------------------------- sampling the data distribution


def test_ddpm_and_ddim_reproduce_a_gaussian(diffusion):
    model = GaussianMixtureDenoiser(diffusion, means=[[1.5, -0.5]], stds=[[0.7, 0.2]])
    ddpm = diffusion.ddpm_sample(model, (3000, 2), generator=seeded(14), dtype=F64).x0
    ddim = {n: diffusion.ddim_sample(model, (3000, 2), sampling_steps=n, generator=seeded(14), dtype=F64).x0 for n in (20, 200)}
    for x in (ddpm, ddim[200]):
        np.testing.assert_allclose(x.mean(0).numpy(), [1.5, -0.5], atol=0.04)
        np.testing.assert_allclose(x.std(0).numpy(), [0.7, 0.2], rtol=0.05)
    # deterministic DDIM shrinks a narrow spread when its steps are coarse; more steps fix it
    assert abs(ddim[20].std(0)[1] - 0.2) > 2 * abs(ddim[200].std(0)[1] - 0.2)


def test_ddpm_and_ddim_reproduce_a_1d_mixture(diffusion, mixture_1d):
    def mixture_cdf(x):
        return 0.3 * stats.norm.cdf(x, -2.0, 0.5) + 0.7 * stats.norm.cdf(x, 1.5, 0.8)

    ddpm = diffusion.ddpm_sample(mixture_1d, (2500, 1), generator=seeded(16), dtype=F64).x0.squeeze(1).numpy()
    ddim = diffusion.ddim_sample(mixture_1d, (2500, 1), sampling_steps=100, generator=seeded(17), dtype=F64).x0.squeeze(1).numpy()
    for x in (ddpm, ddim, mixture_1d.sample(2500, seeded(15)).squeeze(1).numpy()):
        assert stats.kstest(x, mixture_cdf).pvalue > 1e-3
        assert np.mean(x < 0) == pytest.approx(mixture_cdf(0.0), abs=0.03)  # the mode weights survive


def test_ddim_reproduces_a_2d_mixture(diffusion):
    model = GaussianMixtureDenoiser(diffusion, means=[[-2, 0], [2, 0], [0, 2.5]], stds=0.4, weights=[1, 1, 2])
    truth = model.sample(20000, seeded(18)).numpy()
    x = diffusion.ddim_sample(model, (3000, 2), sampling_steps=100, generator=seeded(19), dtype=F64).x0.numpy()
    np.testing.assert_allclose(x.mean(0), truth.mean(0), atol=0.08)
    np.testing.assert_allclose(np.cov(x.T), np.cov(truth.T), atol=0.15)
    nearest = np.linalg.norm(x[:, None] - model.means.numpy()[None], axis=2).min(1)
    assert np.quantile(nearest, 0.99) < 1.5  # nothing lands between the modes


def test_parameterisations_give_the_same_samples():
    diffusion = Diffusion("cosine", 200)
    means, stds = [[-1.0, 1.0], [1.5, 0.0]], [[0.3, 0.6], [0.5, 0.2]]
    samples = {}
    for kind in ("eps", "x0", "v"):
        model = GaussianMixtureDenoiser(diffusion, means, stds, prediction=kind)
        x_T = torch.randn(256, 2, generator=seeded(20), dtype=F64)
        samples[kind] = (diffusion.ddim_sample(model, x_T=x_T, sampling_steps=20).x0,
                         diffusion.ddpm_sample(model, x_T=x_T, generator=seeded(21)).x0)
    for kind in ("x0", "v"):
        for a, b in zip(samples[kind], samples["eps"]):
            torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8)


def test_ddim_eta0_is_deterministic_and_inversion_reconstructs(diffusion, mixture_1d):
    x_T = torch.randn(500, 1, generator=seeded(22), dtype=F64)
    first = diffusion.ddim_sample(mixture_1d, x_T=x_T, sampling_steps=50, generator=seeded(1)).x0
    second = diffusion.ddim_sample(mixture_1d, x_T=x_T, sampling_steps=50, generator=seeded(2)).x0
    assert torch.equal(first, second)
    x0 = mixture_1d.sample(500, seeded(23))
    noise = diffusion.ddim_invert(mixture_1d, x0, sampling_steps=200)
    assert noise.std().item() == pytest.approx(1.0, abs=0.1)  # inverted data looks like N(0, 1)
    error = (diffusion.ddim_sample(mixture_1d, x_T=noise, sampling_steps=200).x0 - x0).abs()
    assert error.mean().item() < 0.02 and error.max().item() < 0.15
    refined = diffusion.ddim_invert(mixture_1d, x0, sampling_steps=100, refine=2)  # fixed-point iterations
    assert (diffusion.ddim_sample(mixture_1d, x_T=refined, sampling_steps=100).x0 - x0).abs().max().item() < 1e-3


def test_clip_x0_bounds_the_samples(diffusion, mixture_1d):
    x = diffusion.ddpm_sample(mixture_1d, (500, 1), generator=seeded(24), dtype=F64, clip_x0=1.0).x0
    assert x.abs().max().item() <= 1.0 and x.abs().max().item() > 0.9
    low, high = torch.tensor([-0.5, -3.0], dtype=F64), torch.tensor([0.5, 0.1], dtype=F64)
    model = GaussianMixtureDenoiser(diffusion, [[0.0, 0.0]], 1.0)
    x = diffusion.ddim_sample(model, (500, 2), sampling_steps=10, generator=seeded(25), dtype=F64, clip_x0=(low, high)).x0
    assert torch.all((x >= low) & (x <= high)) and x[:, 1].min() < -1.0


def test_samplers_take_any_shape_return_heads_and_reproduce(diffusion):
    first = diffusion.ddpm_sample(FixedEps(), (3, 5, 8), generator=seeded(26))
    again = diffusion.ddpm_sample(FixedEps(), (3, 5, 8), generator=seeded(26))
    assert first.x0.shape == (3, 5, 8) and torch.equal(first.x0, again.x0)
    assert first["root"].shape == (3, 4) and torch.all(first["root"] == 0)  # heads from the t = 0 step
    assert sorted(first.keys()) == ["contacts", "root", "x0"]
    model, style = FixedEps(), torch.ones(3)
    result = diffusion.ddim_sample(model, (3, 5, 8), timesteps=[900, 400, 17], style=style)
    assert torch.all(result.heads["root"] == 17) and result.timesteps == [900, 400, 17]
    assert [t.tolist() for t, _ in model.calls] == [[900] * 3, [400] * 3, [17] * 3]
    assert all(cond["style"] is style for _, cond in model.calls)  # conditioning passes through untouched


# --------------------------------------------------------------------------- guidance


def test_guidance_scale_zero_is_the_conditional_model(labelled):
    x, t = torch.randn(6, 2, generator=seeded(27), dtype=F64), torch.full((6,), 500)
    style, content = torch.tensor([0, 1, 0, 1, 0, 1]), torch.tensor([0, 0, 1, 1, 0, 0])
    guided = ClassifierFreeGuidance(labelled, 0.0, 0.0, null_style=2, null_content=2)
    assert torch.equal(guided(x, t, style=style, content=content), labelled(x, t, style=style, content=content))
    assert guided.prediction == "eps"


def test_guidance_combines_the_null_label_branches(diffusion, labelled):
    x, t = torch.randn(6, 2, generator=seeded(28), dtype=F64), torch.full((6,), 600)
    style, content = torch.tensor([0, 1, 0, 1, 0, 1]), torch.tensor([0, 0, 1, 1, 0, 0])
    p_c = labelled(x, t, style=style, content=content)
    p_ns = labelled(x, t, style=torch.full_like(style, 2), content=content)
    p_nc = labelled(x, t, style=style, content=torch.full_like(content, 2))
    guided = ClassifierFreeGuidance(labelled, 1.5, 0.5, null_style=2, null_content=2)
    torch.testing.assert_close(guided(x, t, style=style, content=content), p_c + 1.5 * (p_c - p_ns) + 0.5 * (p_c - p_nc))
    # linear, so x0-form guidance gives the same x0 as eps-form guidance
    x0_model = GaussianMixtureDenoiser(diffusion, labelled.means, 0.5, labels=labelled.labels,
                                       prediction="x0", null_style=2, null_content=2)
    x0_guided = ClassifierFreeGuidance(x0_model, 1.5, 0.5, null_style=2, null_content=2)(x, t, style=style, content=content)
    torch.testing.assert_close(diffusion.convert(x0_guided, x, t, "x0", "eps"), guided(x, t, style=style, content=content))


def test_guidance_runs_one_batch_with_null_labels_and_keeps_heads(diffusion):
    model = FixedEps()
    guided = ClassifierFreeGuidance(model, style_scale=2.0, content_scale=0.0, null_style=NULL_STYLE, null_content=NULL_CONTENT)
    out = guided(torch.zeros(3, 2), torch.full((3,), 5), style=torch.tensor([1, 2, 3]), content=torch.tensor([0, 4, 5]))
    t, cond = model.calls[-1]
    assert len(t) == 6 and cond["style"].tolist() == [1, 2, 3] + [NULL_STYLE] * 3
    assert cond["content"].tolist() == [0, 4, 5] * 2
    assert out["eps"].shape == (3, 2) and out["root"].shape == (3, 4) and out["contacts"].shape == (3, 4)
    both = ClassifierFreeGuidance(model, 1.0, 1.0, null_style=NULL_STYLE, null_content=NULL_CONTENT)
    both(torch.zeros(3, 2), torch.full((3,), 5), style=torch.tensor([1, 2, 3]), content=torch.tensor([0, 4, 5]))
    assert model.calls[-1][1]["content"].tolist()[6:] == [NULL_CONTENT] * 3
    both(torch.zeros(3, 2), torch.full((3,), 5), content=torch.tensor([0, 4, 5]))  # no style = the null style
    assert model.calls[-1][1]["style"].tolist() == [NULL_STYLE] * 6 + [NULL_STYLE] * 3


def test_guidance_sharpens_the_conditional(diffusion, labelled):
    style, content = torch.zeros(2000, dtype=torch.long), torch.zeros(2000, dtype=torch.long)
    plain = diffusion.ddim_sample(labelled, (2000, 2), sampling_steps=50, generator=seeded(29), dtype=F64, style=style, content=content).x0
    np.testing.assert_allclose(plain.mean(0).numpy(), [-2, -2], atol=0.05)  # the (0, 0) component only
    guided_model = ClassifierFreeGuidance(labelled, style_scale=3.0, null_style=2, null_content=2)
    guided = diffusion.ddim_sample(guided_model, (2000, 2), sampling_steps=50, generator=seeded(29), dtype=F64, style=style, content=content).x0
    assert guided[:, 0].mean() < plain[:, 0].mean() - 0.05  # pushed away from the other style


def test_drop_labels():
    style, content = torch.arange(8).repeat(500), torch.arange(6).repeat(500)[:4000]
    same = drop_labels(style, content, 0.0, 0.0, seeded(30), NULL_STYLE, NULL_CONTENT)
    assert torch.equal(same[0], style) and torch.equal(same[1], content)
    gone = drop_labels(style, content, 1.0, 1.0, seeded(30), NULL_STYLE, NULL_CONTENT)
    assert torch.all(gone[0] == NULL_STYLE) and torch.all(gone[1] == NULL_CONTENT)
    s, c = drop_labels(style, content, 0.1, 0.3, seeded(31), NULL_STYLE, NULL_CONTENT)
    assert np.mean((s == NULL_STYLE).numpy()) == pytest.approx(0.1, abs=0.02)
    assert np.mean((c == NULL_CONTENT).numpy()) == pytest.approx(0.3, abs=0.03)
    assert torch.all((s == style) | (s == NULL_STYLE))
    assert torch.equal(drop_labels(style, content, 0.1, 0.3, seeded(31), NULL_STYLE, NULL_CONTENT)[0], s)


# --------------------------------------------------------------------------- bad input


def test_bad_input_raises_clear_errors(diffusion, mixture_1d):
    with pytest.raises(SmlibError, match="unknown schedule"):
        Diffusion("quadratic")
    with pytest.raises(SmlibError, match="descending"):
        diffusion.ddim_sample(mixture_1d, (2, 1), timesteps=[10, 20])
    with pytest.raises(SmlibError, match=r"\[0, 999\]"):
        diffusion.q_sample(torch.zeros(2, 1), torch.tensor([0, 1000]))
    with pytest.raises(SmlibError, match="clip_x0"):
        diffusion.ddim_sample(mixture_1d, (2, 1), sampling_steps=2, clip_x0="yes")
    with pytest.raises(SmlibError, match="shape"):
        diffusion.ddim_sample(lambda x, t: torch.zeros(3), (2, 1), sampling_steps=2)
    with pytest.raises(SmlibError, match="no 'eps'"):
        diffusion.ddim_sample(lambda x, t: {"x0": x}, (2, 1), sampling_steps=2)
    bad = FixedEps()
    bad.prediction = "score"
    with pytest.raises(SmlibError, match="prediction"):
        diffusion.ddpm_sample(bad, (2, 1))
    with pytest.raises(SmlibError, match="does not match"):
        diffusion.ddpm_sample(mixture_1d, (3, 1), x_T=torch.zeros(2, 1))
    with pytest.raises(SmlibError, match="probability"):
        drop_labels(torch.zeros(2, dtype=torch.long), torch.zeros(2, dtype=torch.long), 1.2, 0.0, None, 8, 6)


# --------------------------------------------------------------------------- inpainting


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_inpainting_holds_the_known_part_and_resampling_samples_the_rest_conditionally(diffusion, sampler):
    """Two clusters at (-2, -2) and (2, 2), std 0.5: knowing x = 2 puts y in the second, y ~ N(2, 0.5^2).

    Plain replacement leaves about 2% of the samples in the wrong cluster and the mean 0.2 low
    (the unknown part never learns of the known one early enough); one RePaint resampling per
    step fixes it (measured with this exact denoiser: mean 1.75 -> 1.97, std 0.73 -> 0.49).
    """
    from smlib.diffusion import Inpainting

    model = GaussianMixtureDenoiser(diffusion, means=[[-2.0, -2.0], [2.0, 2.0]], stds=0.5)
    n = 2000
    known = torch.zeros(n, 2, dtype=F64)
    known[:, 0] = 2.0
    mask = torch.tensor([[1.0, 0.0]], dtype=F64)
    results = {}
    for resample in (0, 1):
        inpaint = Inpainting(known, mask, resample=resample)
        if sampler == "ddim":
            x = diffusion.ddim_sample(model, (n, 2), sampling_steps=50, eta=1.0, generator=seeded(40), dtype=F64,
                                      inpaint=inpaint, clip_x0=None).x0
        else:
            x = diffusion.ddpm_sample(model, (n, 2), generator=seeded(40), dtype=F64, inpaint=inpaint, clip_x0=None).x0
        assert torch.equal(x[:, 0], known[:, 0])  # exactly the known values
        results[resample] = x[:, 1]
    plain, resampled = results[0], results[1]
    assert (plain < 0).double().mean() > 0.01 and abs(plain.mean().item() - 2.0) > 0.15
    assert (resampled < 0).double().mean() < 0.005 and abs(resampled.mean().item() - 2.0) < 0.06
    assert abs(resampled.std().item() - 0.5) < 0.06
    with pytest.raises(SmlibError, match="does not broadcast"):
        Inpainting(known, torch.ones(3, 3))
    with pytest.raises(SmlibError, match="known values have shape"):
        diffusion.ddim_sample(model, (5, 2), inpaint=Inpainting(known, mask))
