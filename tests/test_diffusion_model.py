"""The DDPM action model (sb3_latent.models.diffusion), plain torch, no SB3."""

import math

import pytest
import torch as th

from sb3_latent.models.diffusion import (
    GaussianDiffusion,
    NoisePredictor,
    SinusoidalTimeEmbedding,
    ddpm_posterior,
    make_schedule,
)


class Recorder(th.nn.Module):
    """Wraps a denoiser; records (label, batch rows) of every call."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.action_dim, self.calls = inner, inner.action_dim, []

    def forward(self, x_t, t, s):
        self.calls.append((t if isinstance(t, int) else "tensor", x_t.shape[0]))
        return self.inner(x_t, t, s)


def test_cosine_schedule_matches_dqs_code():
    alpha, sigma = make_schedule("cosine", 5)
    assert th.allclose(alpha, th.tensor([1.0000, 0.9199, 0.7022, 0.3795, 0.0084]), atol=1e-4)
    assert th.allclose(sigma, th.tensor([0.0064, 0.3922, 0.7120, 0.9252, 1.0000]), atol=1e-4)


@pytest.mark.parametrize("kind", ["cosine", "vp"])
@pytest.mark.parametrize("n_steps", [1, 5, 20])
def test_schedules_are_variance_preserving_and_ordered(kind, n_steps):
    alpha, sigma = make_schedule(kind, n_steps)
    assert alpha.shape == sigma.shape == (n_steps,)
    assert th.allclose(alpha**2 + sigma**2, th.ones(n_steps), atol=1e-5)
    assert (alpha[1:] < alpha[:-1]).all()  # index 0 is the least noisy


def test_vp_schedule_and_posterior_match_diffusion_ql_betas():
    T = 5
    i = th.arange(1, T + 1, dtype=th.float64)
    betas = 1 - th.exp(-0.1 / T - 0.5 * (10.0 - 0.1) * (2 * i - 1) / T**2)
    abar = th.cumprod(1 - betas, 0)
    abar_prev = th.cat([th.ones(1, dtype=th.float64), abar[:-1]])
    alpha, sigma = make_schedule("vp", T)
    assert th.allclose(alpha.double(), abar.sqrt(), atol=1e-6)
    c_x0, c_xt, std = ddpm_posterior(alpha, sigma)
    # Ho et al. (2020) eq. 7: the posterior in terms of beta_t and alphabar_t.
    assert th.allclose(c_x0.double(), betas * abar_prev.sqrt() / (1 - abar), atol=1e-5)
    assert th.allclose(c_xt.double(), (1 - abar_prev) * (1 - betas).sqrt() / (1 - abar), atol=1e-5)
    assert th.allclose(std.double(), (betas * (1 - abar_prev) / (1 - abar)).sqrt(), atol=1e-5)
    assert (c_x0[0], c_xt[0], std[0]) == (1.0, 0.0, 0.0)  # the last step returns x0


def test_time_embedding_has_every_frequency_active():
    emb = SinusoidalTimeEmbedding(16)(th.arange(5))
    assert emb.shape == (5, 16)
    sines = emb[1:, :8]  # t >= 1
    assert (sines.abs() > 0).all()
    assert (emb.std(dim=0) > 0).all()


def test_noise_predictor_shapes_and_int_labels():
    net = NoisePredictor(obs_dim=3, action_dim=2, hidden_sizes=(32, 32))
    x, s = th.randn(7, 2), th.randn(7, 3)
    out = net(x, 2, s)
    assert out.shape == (7, 2)
    assert th.allclose(out, net(x, th.full((7,), 2), s), atol=1e-6)


def test_full_chain_is_one_batched_pass_over_candidates():
    diffusion = GaussianDiffusion(5, "cosine")
    net = Recorder(NoisePredictor(3, 2, (16,)))
    s = th.randn(4, 3)
    actions = diffusion.sample(net, s, n_candidates=6)
    assert actions.shape == (4, 6, 2) and actions.abs().max() <= 1
    assert net.calls == [(t, 24) for t in (4, 3, 2, 1, 0)]
    assert diffusion.sample(net, s).shape == (4, 2)


def test_partial_chain_labels():
    diffusion = GaussianDiffusion(5, "cosine")
    net = Recorder(NoisePredictor(3, 2, (16,)))
    diffusion.denoise_from(net, th.randn(4, 2), 2, th.randn(4, 3))
    assert [t for t, _ in net.calls] == [2, 1, 0]
    net.calls.clear()
    diffusion.denoise_from(net, th.randn(4, 2), 2, th.randn(4, 3), stop_at_level0=True)
    assert [t for t, _ in net.calls] == [2, 1]
    with pytest.raises(ValueError, match="n >= 1"):
        diffusion.denoise_from(net, th.randn(4, 2), 0, th.randn(4, 3), stop_at_level0=True)


def test_level0_is_clean_only_for_the_cosine_schedule():
    assert GaussianDiffusion(5, "cosine").level0_is_clean  # sigma_0 = 0.0064
    assert not GaussianDiffusion(5, "vp").level0_is_clean  # sigma_0 = 0.44


@pytest.mark.parametrize("kind", ["cosine", "vp"])
def test_exact_denoiser_recovers_the_data_point(kind):
    """With the true noise as prediction (data = one point c), the chain from noise lands on c."""
    diffusion = GaussianDiffusion(5, kind)
    c = th.tensor([0.3, -0.5])

    class Oracle(th.nn.Module):
        action_dim = 2

        def forward(self, x_t, t, s):
            return (x_t - diffusion._alpha[t] * c) / diffusion._sigma[t]

    out = diffusion.sample(Oracle(), th.zeros(100, 1))
    assert th.allclose(out, c.expand(100, 2), atol=1e-4)
    x_t = diffusion.q_sample(c.expand(100, 2), 2, th.randn(100, 2))
    assert th.allclose(
        diffusion.denoise_from(Oracle(), x_t, 2, th.zeros(100, 1)), c.expand(100, 2), atol=1e-4
    )


def test_diffusion_bc_keeps_two_modes_that_mse_averages():
    th.manual_seed(0)
    modes = th.tensor([[0.6, 0.6], [-0.6, -0.6]])

    def batch(n=256):
        return modes[th.randint(2, (n,))] + 0.05 * th.randn(n, 2), th.zeros(n, 1)

    diffusion = GaussianDiffusion(5, "cosine")
    net = NoisePredictor(1, 2, (64, 64))
    mse = th.nn.Sequential(th.nn.Linear(1, 64), th.nn.Mish(), th.nn.Linear(64, 2))
    opt = th.optim.Adam([*net.parameters(), *mse.parameters()], lr=1e-2)
    schedule = th.optim.lr_scheduler.CosineAnnealingLR(opt, 800)
    for _ in range(800):
        a, s = batch()
        loss = diffusion.bc_loss(net, a, s) + (mse(s) - a).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    with th.no_grad():
        samples = diffusion.sample(net, th.zeros(1000, 1))
        mean_action = mse(th.zeros(1, 1))[0]
    near = [((samples - m).norm(dim=1) < 0.3).float().mean().item() for m in modes]
    between = (samples.norm(dim=1) < 0.3).float().mean().item()
    # T = 5 DDPM steps leave some mass between the modes; most of it sits on them, evenly.
    assert min(near) > 0.25 and sum(near) > 0.6 and between < 0.25, (near, between)
    # The MSE (Gaussian-mean) policy sits between the modes, far from both.
    assert all((mean_action - m).norm() > 0.6 for m in modes), mean_action
    assert math.isclose(mean_action.norm().item(), 0.0, abs_tol=0.25)
