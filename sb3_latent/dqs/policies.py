"""The diffusion policy of DQS / Diffusion-QL / Diffusion-BC: denoiser, its EMA copy, twin critics."""

from __future__ import annotations

import copy
import hashlib
import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn
from torch.nn import functional as F

from sb3_latent.data import ObsNormalizer
from sb3_latent.models.diffusion import GaussianDiffusion, NoisePredictor

CANDIDATE_SELECTIONS = ("softmax", "argmax")
#: What ``predict(deterministic=True)``'s noise is drawn from: a seed per observation. Caches of
#: deterministic evaluations key on this label, so a new rule gets a new label.
DETERMINISTIC_NOISE_RULE = "per_observation"
#: the former name of :data:`DETERMINISTIC_NOISE_RULE` (a label, not the number ``DETERMINISTIC_NOISE_STD`` is)
DETERMINISTIC_NOISE = DETERMINISTIC_NOISE_RULE


class TwinCritic(nn.Module):
    """``n_critics`` Q-networks Q_i(s, a) with their weights stacked, evaluated in one pass.

    Per critic: ``layer_norm=True`` (DQS code): Linear -> LayerNorm -> Tanh, then (Linear ->
    LayerNorm -> Mish) for the other hidden layers, Linear -> 1. ``layer_norm=False``
    (Diffusion-QL): Linear -> Mish per hidden layer, Linear -> 1. Initialised like ``nn.Linear``.

    Weights are stored as (n_critics, out, in): one ``baddbmm`` per layer serves every critic
    (``fused=True``, fewer kernel launches: the default on CUDA), or a loop of ``F.linear``
    over the critics (``fused=False``, the CPU default: on one CPU thread both run at the same
    speed, ``benchmarks/results/compile_cpu.md``).
    Both give the same values from the same weights; Polyak updates touch a handful of tensors.

    :return: of :meth:`forward`: Q values (n_critics, B, 1).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256, 256),
        layer_norm: bool = True,
        n_critics: int = 2,
        fused: bool | None = None,
    ):
        super().__init__()
        self.layer_norm, self.n_critics, self.fused = layer_norm, n_critics, fused
        dims = [obs_dim + action_dim, *hidden_sizes, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(dims):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(th.empty(n_critics, fan_out, fan_in).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(th.empty(n_critics, 1, fan_out).uniform_(-bound, bound)))
        self.ln_weights = nn.ParameterList()
        self.ln_biases = nn.ParameterList()
        if layer_norm:
            for size in hidden_sizes:
                self.ln_weights.append(nn.Parameter(th.ones(n_critics, 1, size)))
                self.ln_biases.append(nn.Parameter(th.zeros(n_critics, 1, size)))

    def _activation(self, i: int, h: th.Tensor) -> th.Tensor:
        return th.tanh(h) if (self.layer_norm and i == 0) else F.mish(h)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        x = th.cat([obs, actions], dim=-1)
        fused = self.fused if self.fused is not None else x.device.type == "cuda"
        n_hidden = len(self.weights) - 1
        if fused:
            h = x.expand(self.n_critics, *x.shape)
            for i in range(n_hidden):
                h = th.baddbmm(self.biases[i], h, self.weights[i].transpose(1, 2))
                if self.layer_norm:
                    h = th.addcmul(self.ln_biases[i], F.layer_norm(h, h.shape[-1:]), self.ln_weights[i])
                h = self._activation(i, h)
            return th.baddbmm(self.biases[-1], h, self.weights[-1].transpose(1, 2))
        q_values = []
        for k in range(self.n_critics):
            h = x
            for i in range(n_hidden):
                h = F.linear(h, self.weights[i][k], self.biases[i][k, 0])
                if self.layer_norm:
                    h = F.layer_norm(h, h.shape[-1:], self.ln_weights[i][k, 0], self.ln_biases[i][k, 0])
                h = self._activation(i, h)
            q_values.append(F.linear(h, self.weights[-1][k], self.biases[-1][k, 0]))
        return th.stack(q_values)

    def q_min(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """min_i Q_i(s, a), (B, 1)."""
        return self(obs, actions).amin(dim=0)


class DiffusionPolicy(BasePolicy):
    """DDPM policy pi_theta(a | s) with an EMA copy, twin critics and their targets (DQS, Diffusion-QL).

    Acts in [-1, 1] (``squash_output=True``: SB3's ``predict`` unscales to the env's bounds).
    Observations are z-scored inside the policy by ``obs_normalizer`` (buffers saved in the
    state dict, set from the dataset by :meth:`DQS.set_dataset`).

    Acting (``_predict``): the EMA denoiser (the online one with ``act_with_ema=False``) draws ``n_action_candidates`` actions per observation
    in one batched chain (initial noise scaled by ``action_noise_scale``), the target critics score
    them by min(Q1', Q2'), and ``candidate_selection`` picks one: ``"softmax"`` draws from
    softmax(min Q / ``selection_temperature``) (both reference codes, temperature 1) and
    ``"argmax"`` takes the best. ``predict(..., deterministic=True)`` takes each observation's noise
    (the chain's and the softmax draw's) from a generator seeded with ``deterministic_seed`` and the
    observation's bytes (:meth:`deterministic_noise`): the same observation always gets the same
    action, and different observations get independent noise, so the policy is still a sample of
    pi_theta at every state. (One fixed noise for every state, as re-seeding once per call gives,
    is a biased policy: with one candidate it pushes every action toward the same point; a
    Diffusion-BC model scored -0.2 so on the bundled Hopper data, 7.4 with fresh noise.)
    ``deterministic=False`` uses torch's global RNG.

    :param observation_space: Observation space (flat Box).
    :param action_space: Action space (Box).
    :param lr_schedule: Learning-rate schedule of the denoiser (the algorithm sets it per step).
    :param net_arch: Hidden sizes of the denoiser body, (256, 256, 256).
    :param critic_net_arch: Hidden sizes of each critic, (256, 256, 256).
    :param critic_layer_norm: LayerNorm critics (DQS code) or plain Mish critics (Diffusion-QL).
    :param n_critics: Number of critics (2: clipped double Q).
    :param fused_critic: Evaluate the critics in one batched GEMM per layer; None: on CUDA only.
    :param time_dim: Size of the time embedding (16).
    :param time_hidden_dim: Hidden size of the time MLP (32).
    :param n_diffusion_steps: Number of denoising steps T (5).
    :param schedule: ``"cosine"`` (DQS) or ``"vp"`` (Diffusion-QL).
    :param n_action_candidates: Candidates drawn per observation when acting (50); 1 = no selection.
    :param candidate_selection: ``"softmax"`` or ``"argmax"`` over min(Q1', Q2') of the candidates.
    :param selection_temperature: Softmax temperature (in units of the scaled Q values).
    :param action_noise_scale: Scale of the initial noise when acting (DQS code 0.5, Diffusion-QL 1).
    :param act_with_ema: Act with the EMA denoiser (DQS code) or the online one (Diffusion-QL code;
        its EMA copy only draws the critic target's a').
    :param deterministic_seed: Seed of the acting noise when ``deterministic=True`` (with each observation's bytes).
    :param critic_lr_schedule: Learning-rate schedule of the critics; default ``lr_schedule``.
    :param optimizer_class: Denoiser optimizer, AdamW as in the DQS code.
    :param optimizer_kwargs: Its kwargs (default weight_decay 0.01).
    :param critic_optimizer_class: Critic optimizer, Adam.
    :param critic_optimizer_kwargs: Its kwargs.
    """

    actor: NoisePredictor
    ema_actor: NoisePredictor
    critic: TwinCritic
    critic_target: TwinCritic
    diffusion: GaussianDiffusion
    obs_normalizer: ObsNormalizer

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: Sequence[int] | None = None,
        critic_net_arch: Sequence[int] | None = None,
        critic_layer_norm: bool = True,
        n_critics: int = 2,
        fused_critic: bool | None = None,
        time_dim: int = 16,
        time_hidden_dim: int = 32,
        n_diffusion_steps: int = 5,
        schedule: str = "cosine",
        n_action_candidates: int = 50,
        candidate_selection: str = "softmax",
        selection_temperature: float = 1.0,
        action_noise_scale: float = 0.5,
        act_with_ema: bool = True,
        deterministic_seed: int = 0,
        critic_lr_schedule: Schedule | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
        critic_optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        critic_optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = False,
    ):
        if optimizer_kwargs is None:
            optimizer_kwargs = {"weight_decay": 0.01}
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=True,
        )
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"DiffusionPolicy needs a Box action space, got {action_space}")
        if candidate_selection not in CANDIDATE_SELECTIONS:
            raise ValueError(
                f"candidate_selection must be one of {CANDIDATE_SELECTIONS}, got {candidate_selection!r}"
            )
        if n_action_candidates < 1:
            raise ValueError(f"n_action_candidates must be >= 1, got {n_action_candidates}")
        self.net_arch = list(net_arch) if net_arch is not None else [256, 256, 256]
        self.critic_net_arch = list(critic_net_arch) if critic_net_arch is not None else [256, 256, 256]
        self.critic_layer_norm, self.n_critics, self.fused_critic = critic_layer_norm, n_critics, fused_critic
        self.time_dim, self.time_hidden_dim = time_dim, time_hidden_dim
        self.n_diffusion_steps, self.schedule = n_diffusion_steps, schedule
        self.n_action_candidates = n_action_candidates
        self.candidate_selection, self.selection_temperature = candidate_selection, selection_temperature
        self.action_noise_scale = action_noise_scale
        self.act_with_ema = act_with_ema
        self.deterministic_seed = deterministic_seed
        self.critic_optimizer_class = critic_optimizer_class
        self.critic_optimizer_kwargs = critic_optimizer_kwargs or {}
        self._build(lr_schedule, critic_lr_schedule or lr_schedule)

    def _build(self, lr_schedule: Schedule, critic_lr_schedule: Schedule) -> None:
        obs_dim = spaces.flatdim(self.observation_space)
        action_dim = spaces.flatdim(self.action_space)
        self.obs_normalizer = ObsNormalizer.identity(obs_dim)
        self.diffusion = GaussianDiffusion(self.n_diffusion_steps, self.schedule)
        self.actor = NoisePredictor(obs_dim, action_dim, self.net_arch, self.time_dim, self.time_hidden_dim)
        # Targets are copied before the optimizers are attached (deepcopy would copy those too).
        self.ema_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic = TwinCritic(
            obs_dim,
            action_dim,
            self.critic_net_arch,
            self.critic_layer_norm,
            self.n_critics,
            self.fused_critic,
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic.optimizer = self.critic_optimizer_class(  # type: ignore[call-arg]
            self.critic.parameters(), lr=critic_lr_schedule(1), **self.critic_optimizer_kwargs
        )
        self.ema_actor.train(False)
        self.critic_target.train(False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            {
                "net_arch": self.net_arch,
                "critic_net_arch": self.critic_net_arch,
                "critic_layer_norm": self.critic_layer_norm,
                "n_critics": self.n_critics,
                "fused_critic": self.fused_critic,
                "time_dim": self.time_dim,
                "time_hidden_dim": self.time_hidden_dim,
                "n_diffusion_steps": self.n_diffusion_steps,
                "schedule": self.schedule,
                "n_action_candidates": self.n_action_candidates,
                "candidate_selection": self.candidate_selection,
                "selection_temperature": self.selection_temperature,
                "action_noise_scale": self.action_noise_scale,
                "act_with_ema": self.act_with_ema,
                "deterministic_seed": self.deterministic_seed,
                "lr_schedule": self._dummy_schedule,
                "optimizer_class": self.optimizer_class,
                "optimizer_kwargs": self.optimizer_kwargs,
                "critic_optimizer_class": self.critic_optimizer_class,
                "critic_optimizer_kwargs": self.critic_optimizer_kwargs,
            }
        )
        return data

    def set_obs_stats(self, mean: Any, std: Any) -> None:
        """Set the observation mean/std the networks z-score their inputs with."""
        self.obs_normalizer.set_stats(mean, std)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.train(mode)
        self.critic.train(mode)
        self.training = mode

    def deterministic_noise(self, obs: th.Tensor, n_candidates: int | None = None) -> tuple[th.Tensor, th.Tensor]:
        """The noise ``predict(obs, deterministic=True)`` acts with: a function of each observation.

        Row b's noise comes from a CPU generator seeded with a hash of ``deterministic_seed`` and
        observation b's float32 bytes: first the chain's N(0, 1) noise (N, T, action_dim), then
        the softmax draw's Exp(1) variates (N,). Independent across observations, the same on any
        device and for any batch the observation comes in.

        :param obs: raw observations (B, ...).
        :param n_candidates: N; default ``n_action_candidates``.
        :return: ``(noise (B, N, T, action_dim), selection_noise (B, N))`` float32 on CPU.
        """
        n = self.n_action_candidates if n_candidates is None else n_candidates
        shape = (n, self.diffusion.n_steps, math.prod(self.action_space.shape))
        rows = obs.detach().float().reshape(obs.shape[0], -1).cpu().numpy()
        generator, noise, selection = th.Generator(device="cpu"), [], []
        seed = int(self.deterministic_seed).to_bytes(8, "little", signed=True)
        for row in rows:
            key = hashlib.blake2b(seed + row.tobytes(), digest_size=8).digest()
            generator.manual_seed(int.from_bytes(key, "little") >> 1)  # manual_seed takes < 2**63
            noise.append(th.randn(shape, generator=generator))
            selection.append(th.empty(n).exponential_(1, generator=generator))
        if not noise:
            return th.empty((0, *shape)), th.empty((0, n))
        return th.stack(noise), th.stack(selection)

    @property
    def acting_denoiser(self) -> NoisePredictor:
        """The denoiser that acts: the EMA copy, or the online one with ``act_with_ema=False``."""
        return self.ema_actor if self.act_with_ema else self.actor

    def _draw_candidates(
        self, obs: th.Tensor, n_candidates: int, deterministic: bool
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Raw observations (B, ...) -> (normalised obs (B, obs_dim), EMA-denoiser samples
        (B, n_candidates, action_dim) in [-1, 1] from :attr:`acting_denoiser`, the softmax draw's
        Exp(1) variates (B, n_candidates) when deterministic, else None: torch's global RNG)."""
        s = self.obs_normalizer(obs.float().reshape(obs.shape[0], -1))
        noise = selection_noise = None
        if deterministic:
            noise, selection_noise = (x.to(s.device) for x in self.deterministic_noise(obs, n_candidates))
        actions = self.diffusion.sample(
            self.acting_denoiser, s, n_candidates=n_candidates, noise_scale=self.action_noise_scale, noise=noise
        )
        return s, actions, selection_noise

    def sample_candidates(
        self, obs: th.Tensor, n_candidates: int | None = None, deterministic: bool = False
    ) -> th.Tensor:
        """Raw observations (B, obs_dim) -> EMA-denoiser samples (B, N, action_dim) in [-1, 1]."""
        n = self.n_action_candidates if n_candidates is None else n_candidates
        return self._draw_candidates(obs, n, deterministic)[1]

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, then clipped to the action space: an action at exactly +-1, unscaled
        to [low, high] in float32, can land one rounding step outside it."""
        actions, state = super().predict(observation, state, episode_start, deterministic)
        return np.clip(actions, self.action_space.low, self.action_space.high), state

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        n = self.n_action_candidates
        s, actions, selection_noise = self._draw_candidates(observation, n, deterministic)
        batch = s.shape[0]
        if n == 1:
            return actions[:, 0]
        q = self.critic_target.q_min(s.repeat_interleave(n, dim=0), actions.reshape(batch * n, -1))
        q = q.view(batch, n)
        if self.candidate_selection == "argmax":
            idx = q.argmax(dim=1)
        else:
            probs = F.softmax(q / self.selection_temperature, dim=1)
            if selection_noise is None:
                idx = th.multinomial(probs, 1).squeeze(1)
            else:  # one draw from probs with the given Exp(1) variates, as torch.multinomial draws
                idx = (probs / selection_noise).argmax(dim=1)
        return actions[th.arange(batch, device=s.device), idx]


MlpPolicy = DiffusionPolicy
