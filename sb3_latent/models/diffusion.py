"""A small conditional DDPM over actions: the policy model behind DQS, Diffusion-QL and Diffusion-BC.

Papers: Li, Zhu, Que, "Diffusion-Q Synergy (DQS)", Applied Sciences 15(18) 10141, 2025,
https://doi.org/10.3390/app151810141; Wang, Hunt, Zhou, "Diffusion Policies as an Expressive
Policy Class for Offline Reinforcement Learning" (Diffusion-QL), ICLR 2023,
https://arxiv.org/abs/2208.06193; Ho, Jain, Abbeel, "Denoising Diffusion Probabilistic Models",
NeurIPS 2020.

Plain torch, no SB3. Conventions:

- Actions live in SB3's scaled units, [-1, 1].
- ``T`` discrete noise levels ``t = 0 .. T-1``; index 0 is the least noisy. Level ``t`` is
  ``x_t = alpha_t * a + sigma_t * eps`` (variance preserving: ``alpha_t^2 + sigma_t^2 = 1``).
  Below level 0 lies the clean action (``alpha = 1, sigma = 0``), so one DDPM step from level
  ``t`` lands on level ``t - 1`` and the step from level 0 returns the clean action: a chain from
  level ``n`` makes ``n + 1`` denoiser calls, a chain from noise makes ``T`` (as Diffusion-QL).
- The denoiser ``eps_theta(x_t, t, s)`` predicts the noise; every step clips the implied
  ``x0 = (x_t - sigma_t * eps_theta) / alpha_t`` to [-1, 1] (both reference codes) and the
  final sample is clipped too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch as th
from torch import nn

SCHEDULES = ("cosine", "vp")
#: Largest sigma_0 for which level 0 counts as the clean action (one part in a hundred of the
#: action range [-1, 1]); see :attr:`GaussianDiffusion.level0_is_clean`.
LEVEL0_CLEAN_SIGMA = 0.01


# ----------------------------------------------------------------------------------------------
# Noise schedules
# ----------------------------------------------------------------------------------------------
def make_schedule(
    kind: str = "cosine",
    n_steps: int = 5,
    *,
    cosine_s: float = 0.008,
    t_min: float = 1e-3,
    t_max: float = 0.9946,
    beta_min: float = 0.1,
    beta_max: float = 10.0,
) -> tuple[th.Tensor, th.Tensor]:
    """``alpha_t, sigma_t`` (each (T,) float32) of the ``T = n_steps`` noise levels, index 0 least noisy.

    ``"cosine"`` (DQS code, via CleanDiffuser): the continuous cosine schedule
    ``alpha(u) = cos(pi/2 (u + s)/(1 + s)) / cos(pi/2 s/(1 + s))`` at ``u = linspace(t_min, 1, T)``,
    ``u`` clamped to ``t_max`` so the noisiest level keeps a little signal. T = 5 gives
    alpha = [1.0000, 0.9199, 0.7022, 0.3795, 0.0084], sigma = [0.0064, 0.3922, 0.7120, 0.9252, 1.0000].

    ``"vp"`` (Diffusion-QL): the discretised VP-SDE,
    ``beta_i = 1 - exp(-beta_min/T - (beta_max - beta_min)(2i - 1)/(2 T^2))`` for i = 1..T,
    ``alpha_t = sqrt(prod_{i <= t+1} (1 - beta_i))``.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    if kind == "cosine":
        u = th.linspace(t_min, 1.0, n_steps, dtype=th.float64).clamp(0.0, t_max)
        alpha = th.cos(math.pi / 2 * (u + cosine_s) / (1 + cosine_s)) / math.cos(
            math.pi / 2 * cosine_s / (1 + cosine_s)
        )
    elif kind == "vp":
        i = th.arange(1, n_steps + 1, dtype=th.float64)
        betas = 1.0 - th.exp(-beta_min / n_steps - 0.5 * (beta_max - beta_min) * (2 * i - 1) / n_steps**2)
        alpha = th.cumprod(1.0 - betas, dim=0).sqrt()
    else:
        raise ValueError(f"Unknown schedule {kind!r}; expected one of {SCHEDULES}")
    sigma = (1.0 - alpha**2).clamp_min(0.0).sqrt()
    return alpha.float(), sigma.float()


def ddpm_posterior(alpha: th.Tensor, sigma: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """Coefficients of the DDPM posterior q(x_{t-1} | x_t, x0) = N(c_x0 x0 + c_xt x_t, std^2), each (T,).

    With level -1 the clean action (alpha 1, sigma 0) and ``alpha_{t|t-1} = alpha_t / alpha_{t-1}``,
    ``sigma_{t|t-1}^2 = sigma_t^2 - alpha_{t|t-1}^2 sigma_{t-1}^2`` (Kingma et al. 2021, VDM):
    ``c_x0 = alpha_{t-1} sigma_{t|t-1}^2 / sigma_t^2``, ``c_xt = alpha_{t|t-1} sigma_{t-1}^2 / sigma_t^2``,
    ``std^2 = sigma_{t|t-1}^2 sigma_{t-1}^2 / sigma_t^2``; at t = 0: c_x0 = 1, c_xt = 0, std = 0.
    """
    alpha, sigma = alpha.double(), sigma.double()
    alpha_prev = th.cat([alpha.new_ones(1), alpha[:-1]])
    sigma_prev = th.cat([sigma.new_zeros(1), sigma[:-1]])
    alpha_step = alpha / alpha_prev
    var_step = (sigma**2 - alpha_step**2 * sigma_prev**2).clamp_min(0.0)
    c_x0 = alpha_prev * var_step / sigma**2
    c_xt = alpha_step * sigma_prev**2 / sigma**2
    std = (var_step * sigma_prev**2 / sigma**2).sqrt()
    return c_x0.float(), c_xt.float(), std.float()


# ----------------------------------------------------------------------------------------------
# The noise-prediction network eps_theta(x_t, t, s)
# ----------------------------------------------------------------------------------------------
class SinusoidalTimeEmbedding(nn.Module):
    """Transformer-style embedding of integer step labels, (B,) -> (B, dim) (Diffusion-QL's).

    Frequencies ``10000^(-k/(dim/2 - 1))``, k = 0..dim/2-1, all active for integer labels. (The
    DQS code's embedding leaves one frequency active for integer t; this one does not.)
    """

    freqs: th.Tensor

    def __init__(self, dim: int = 16):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"dim must be even and >= 4, got {dim}")
        half = dim // 2
        self.register_buffer(
            "freqs", th.exp(-math.log(10000.0) * th.arange(half) / (half - 1)), persistent=False
        )

    def forward(self, t: th.Tensor) -> th.Tensor:
        angles = t.float()[:, None] * self.freqs[None, :]
        return th.cat([angles.sin(), angles.cos()], dim=-1)


def _mish_mlp(in_dim: int, hidden_sizes: Sequence[int]) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for size in hidden_sizes:
        layers += [nn.Linear(in_dim, size), nn.Mish()]
        in_dim = size
    return layers


class NoisePredictor(nn.Module):
    """``eps_theta(x_t, t, s)``: the noise-prediction MLP of DQS and Diffusion-QL.

    Time: sinusoidal(t) (time_dim) -> Linear(time_dim -> time_hidden_dim) Mish -> Linear(-> time_dim).
    Body: cat(x_t, t_emb, s) -> Linear(-> 256) Mish x 3 -> Linear(-> action_dim).

    :param obs_dim: Size of the (normalised) observation s.
    :param action_dim: Size of the action x_t.
    :param hidden_sizes: Body hidden sizes, (256, 256, 256) in both papers.
    :param time_dim: Size of the time embedding, 16.
    :param time_hidden_dim: Hidden size of the time MLP, 32.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256, 256),
        time_dim: int = 16,
        time_hidden_dim: int = 32,
    ):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.time_mlp = nn.Sequential(
            SinusoidalTimeEmbedding(time_dim),
            nn.Linear(time_dim, time_hidden_dim),
            nn.Mish(),
            nn.Linear(time_hidden_dim, time_dim),
        )
        body = _mish_mlp(action_dim + time_dim + obs_dim, hidden_sizes)
        body.append(
            nn.Linear(hidden_sizes[-1] if hidden_sizes else action_dim + time_dim + obs_dim, action_dim)
        )
        self.body = nn.Sequential(*body)

    def forward(self, x_t: th.Tensor, t: th.Tensor | int, s: th.Tensor) -> th.Tensor:
        """``x_t`` (B, action_dim), ``t`` (B,) integer labels or one int for the whole batch, ``s`` (B, obs_dim)."""
        if isinstance(t, int):
            # One label for the batch (every sampling step): embed it once, not B times.
            t_emb = self.time_mlp(th.full((1,), t, device=x_t.device)).expand(x_t.shape[0], -1)
        else:
            t_emb = self.time_mlp(t)
        return self.body(th.cat([x_t, t_emb, s], dim=-1))


# ----------------------------------------------------------------------------------------------
# Forward noising and DDPM sampling
# ----------------------------------------------------------------------------------------------
class GaussianDiffusion(nn.Module):
    """The schedule of T levels and the DDPM operations on it; the denoiser is passed in.

    Holds no weights (the schedule is rebuilt from ``n_steps`` and ``schedule``), so the same
    object serves the trained denoiser and its EMA copy.

    :param n_steps: Number of noise levels T (5 in DQS and Diffusion-QL).
    :param schedule: ``"cosine"`` (DQS) or ``"vp"`` (Diffusion-QL), see :func:`make_schedule`.
    """

    alpha: th.Tensor
    sigma: th.Tensor

    def __init__(self, n_steps: int = 5, schedule: str = "cosine"):
        super().__init__()
        self.n_steps, self.schedule = n_steps, schedule
        alpha, sigma = make_schedule(schedule, n_steps)
        self.register_buffer("alpha", alpha, persistent=False)
        self.register_buffer("sigma", sigma, persistent=False)
        # Python floats for the per-step constants: a chain step multiplies by scalars, no indexing.
        c_x0, c_xt, std = ddpm_posterior(alpha, sigma)
        self._alpha, self._sigma = alpha.tolist(), sigma.tolist()
        self._c_x0, self._c_xt, self._std = c_x0.tolist(), c_xt.tolist(), std.tolist()

    def q_sample(self, a: th.Tensor, t: th.Tensor | int, eps: th.Tensor) -> th.Tensor:
        """Noise clean actions to level t: ``x_t = alpha_t a + sigma_t eps``; t (B,) or an int."""
        if isinstance(t, int):
            return self._alpha[t] * a + self._sigma[t] * eps
        return self.alpha[t, None] * a + self.sigma[t, None] * eps

    def bc_loss(self, eps_model: nn.Module, a: th.Tensor, s: th.Tensor) -> th.Tensor:
        """L_bc = E_{t ~ U{0..T-1}, eps ~ N(0, I)} || eps - eps_theta(alpha_t a + sigma_t eps, t, s) ||^2."""
        t = th.randint(self.n_steps, (a.shape[0],), device=a.device)
        eps = th.randn_like(a)
        x_t = self.q_sample(a, t, eps)
        return (eps_model(x_t, t, s) - eps).pow(2).mean()

    def p_step(
        self,
        eps_model: nn.Module,
        x_t: th.Tensor,
        t: int,
        s: th.Tensor,
        generator: th.Generator | None = None,
        z: th.Tensor | None = None,
    ) -> th.Tensor:
        """One DDPM step from level t to level t - 1 (the clean action when t = 0).

        ``x0 = clip((x_t - sigma_t eps_theta(x_t, t, s)) / alpha_t, -1, 1)``,
        ``x_{t-1} = c_x0[t] x0 + c_xt[t] x_t + std[t] z``, z ~ N(0, I) (no noise at t = 0).
        ``z``: this noise (shaped like x_t) instead of a draw; ``generator``: draw z from it
        instead of the global RNG.
        """
        eps = eps_model(x_t, t, s)
        x0 = ((x_t - self._sigma[t] * eps) / self._alpha[t]).clamp(-1.0, 1.0)
        mean = self._c_x0[t] * x0 + self._c_xt[t] * x_t
        if t == 0:
            return mean
        return mean + self._std[t] * (_randn(x_t.shape, x_t, generator) if z is None else z)

    def denoise_from(
        self,
        eps_model: nn.Module,
        x_n: th.Tensor,
        n: int,
        s: th.Tensor,
        generator: th.Generator | None = None,
        stop_at_level0: bool = False,
        step_noise: th.Tensor | None = None,
    ) -> th.Tensor:
        """The partial chain: x_n at level n, denoised n -> n-1 -> ... -> 0 -> clean (n + 1 calls).

        ``stop_at_level0``: end on the level-0 sample instead (n calls, n >= 1), for schedules whose
        level 0 is the data up to ``sigma_0`` (:attr:`level0_is_clean`): the 0 -> clean step then
        moves x by ``sigma_0 * eps_theta`` only. ``step_noise`` (rows, n, action_dim): the steps'
        noise instead of draws, ``step_noise[:, n - t]`` for the step from level t (t = n .. 1).
        """
        if stop_at_level0 and n < 1:
            raise ValueError("stop_at_level0 needs n >= 1: from level 0 there would be no step left")
        x = x_n
        for t in range(n, 0 if stop_at_level0 else -1, -1):
            z = step_noise[:, n - t] if step_noise is not None and t > 0 else None
            x = self.p_step(eps_model, x, t, s, generator, z)
        return x.clamp(-1.0, 1.0)

    @property
    def level0_is_clean(self) -> bool:
        """Whether level 0 is the data up to float-sized noise: ``sigma_0 <= LEVEL0_CLEAN_SIGMA``.

        True for the cosine schedule (sigma_0 = 0.0064 at T = 5: its grid starts at t_min = 1e-3,
        kept only to avoid dividing by sigma = 0), False for ``"vp"`` (sigma_0 = 0.44 at T = 5).
        """
        return self._sigma[0] <= LEVEL0_CLEAN_SIGMA

    def sample(
        self,
        eps_model: nn.Module,
        s: th.Tensor,
        n_candidates: int | None = None,
        noise_scale: float = 1.0,
        generator: th.Generator | None = None,
        noise: th.Tensor | None = None,
    ) -> th.Tensor:
        """The full chain from noise: ``x_{T-1} = noise_scale * N(0, I)``, then T DDPM steps.

        :param s: observations (B, obs_dim).
        :param n_candidates: None: one action per observation, (B, action_dim). N: N candidates
            per observation in one batched chain over B * N rows, (B, N, action_dim).
        :param noise_scale: scale of the initial noise (DQS acts with 0.5; training uses 1).
        :param generator: draw all noise from it instead of the global RNG.
        :param noise: all the chain's noise instead of draws, (B, N, T, action_dim) (N = 1 without
            ``n_candidates``): ``noise[:, :, 0]`` the initial noise, ``noise[:, :, T - t]`` the step's from level t.
        """
        batch = s.shape[0]
        if n_candidates is not None:
            s = s.repeat_interleave(n_candidates, dim=0)
        rows, action_dim = s.shape[0], eps_model.action_dim
        if noise is None:
            x, step_noise = _randn((rows, action_dim), s, generator), None
        else:
            noise = noise.reshape(rows, self.n_steps, action_dim)  # rows b * N + k: repeat_interleave's order
            x, step_noise = noise[:, 0], noise[:, 1:]
        x = self.denoise_from(eps_model, noise_scale * x, self.n_steps - 1, s, generator, step_noise=step_noise)
        return x if n_candidates is None else x.view(batch, n_candidates, -1)


def _randn(shape: Sequence[int] | th.Size, like: th.Tensor, generator: th.Generator | None) -> th.Tensor:
    return th.randn(tuple(shape), generator=generator, device=like.device, dtype=like.dtype)
