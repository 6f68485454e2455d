"""Fitted Q Evaluation (Le, Voloshin and Yue, ICML 2019; Paine et al. 2020 for offline model selection).

FQE fits the Q function of a fixed policy pi on logged transitions, then reads the policy's value
off the critic at initial states: ``V(s0) = Q(s0, pi(s0))``. No env step is taken. Here (one update,
:meth:`FQE._update`, in the paper's order):

0. Start (once per :class:`FQE`): the critic regresses on the behaviour's Monte-Carlo returns
   of the dataset (:func:`returns_to_go`), so FQE moves from Q of the behaviour policy to Q^pi
   instead of from a constant: bootstrapping moves a value by ``1 - gamma^(steps * tau)`` of the
   way (26% in 6,000 steps at gamma 0.99 and tau 0.005).
1. pi(s') is computed once for every transition (pi is fixed): the target needs no policy call.
2. Target ``y = r + gamma * (1 - terminated) * agg_j Q'_j(s', pi(s'))``; a time-limit truncation
   bootstraps, as in SB3. ``Q'`` is a Polyak-averaged copy (``tau``), the "neural FQE" form of the
   paper's iterated regression; ``agg`` is the mean over the ``n_critics`` critics (``"min"``:
   TD3's clipped double Q, pessimistic: biased low by the critics' disagreement, compounded by
   bootstrapping; about -5% on the tests' toy MDP at gamma 0.9).
3. Each critic regresses on ``y`` (MSE, Adam); ``Q'`` moves by ``tau``. Estimates use ``agg`` too.

Units. Rewards are taken back to the env's units first, ``r = (r_stored - reward_shift) /
reward_scale`` (``OfflineData.with_rewards`` records both), so the estimate of data with scaled
rewards is the estimate of the raw data; this is exact for finite and terminating episodes alike,
where unscaling a value afterwards (``(V - b / (1 - gamma)) / a``) holds only for an infinite
horizon. Inside, the critic predicts mean rewards in units of ``c = RMS(r)``, O(1) whatever the
horizon: ``u = (1 - gamma) Q / c`` and ``g = Q_H / (c h)`` (below); its output biases start at
the data's mean reward.

Two heads, one fit. The normalized score is defined on *undiscounted* episode returns, which a
discounted value is not (a policy that falls after 50 of 1000 steps has ``V_0.99 ~ 0.4 * V_1000``).
Each critic has a second head, the undiscounted return of the ``h`` steps left before the time
limit ``H``: ``Q_H(s, a, h) = r + (1 - terminated) * Q_H(s', pi(s'), h - 1)``, ``Q_H(., ., 0) = 0``,
with ``h = H - t`` from the step index ``t`` of the transition in its episode (fed in as ``h / H``).
In mean-reward units the target is ``g = (r / c + (1 - terminated) * (h - 1) * g') / h``. At an
initial state (``h = H``) it estimates the episode return, which ``normalized_score`` maps to the
score. Episodes must start at ``reset()`` for ``t`` to be right. The discounted head does not
depend on ``h`` (its target bootstraps through the limit); its target reads the critic at
``max(h - 1, 1)``, never at the unseen ``h = 0``.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_latent.data import OfflineData
from sb3_latent.data.spaces import scale_action
from sb3_latent.evaluation import discounted_returns
from sb3_latent.models.normalization import ObsNormalizer
from sb3_latent.ope.policies import PolicyFn

#: how the critics' estimates are combined (targets and estimates)
AGGREGATES = ("mean", "min")


class FQECritic(nn.Module):
    """``n_critics`` MLPs ``(z-scored s, a in [-1, 1], h / H) -> (u, g)``, discounted and undiscounted mean rewards.

    Shapes: obs (B, obs_dim), actions (B, act_dim), steps_left (B,) -> (n_critics, B, 2).
    """

    def __init__(self, obs_mean: np.ndarray, obs_std: np.ndarray, action_dim: int, net_arch: list[int], n_critics: int):
        super().__init__()
        self.normalize = ObsNormalizer(obs_mean, obs_std)
        in_dim = len(obs_mean) + action_dim + 1
        self.q_nets = nn.ModuleList(nn.Sequential(*create_mlp(in_dim, 2, list(net_arch))) for _ in range(n_critics))

    def forward(self, obs: th.Tensor, actions: th.Tensor, steps_left: th.Tensor) -> th.Tensor:
        x = th.cat([self.normalize(obs), actions, steps_left[:, None]], dim=1)
        return th.stack([q(x) for q in self.q_nets])


@dataclass
class FQEResult:
    """FQE's estimate for the initial states it was asked about, in the env's reward units.

    ``value``: mean discounted value ``Q(s0, pi(s0))``; ``episode_return``: mean undiscounted
    return over the horizon; ``normalized_score``: that return's normalized score (None without
    reference scores). ``loss``: mean critic loss of the last training call (internal units).
    """

    value: float
    episode_return: float
    normalized_score: float | None
    gamma: float
    horizon: int
    n_initial_states: int
    n_steps: int
    loss: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def returns_to_go(data: OfflineData, rewards: np.ndarray, gamma: float, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The behaviour's Monte-Carlo returns of every transition: discounted ``G_t`` and undiscounted to the limit, (N,) each.

    Exact for terminated episodes and for episodes cut at the time limit (undiscounted). Beyond a
    truncation the unseen tail is taken at the episode's mean reward: ``V(s_T) ~ mean r / (1 - gamma)``,
    and the undiscounted one ``mean r`` per step left before the limit.
    """
    discounted, undiscounted = np.empty(len(data)), np.empty(len(data))
    for start, n in zip(data.episode_starts, data.episode_lengths, strict=True):
        r, end = rewards[start : start + n], start + n - 1
        terminated, mean = bool(data.terminations[end]), float(r.mean())
        left_after = horizon - n  # steps between the episode's end and the time limit
        discounted[start : end + 1] = discounted_returns(r, gamma, terminated, mean / (1.0 - gamma))
        undiscounted[start : end + 1] = discounted_returns(r, 1.0, terminated, mean * left_after)
    return discounted, undiscounted


def default_horizon(data: OfflineData) -> int:
    """The env's time limit (``env_spec.max_episode_steps``) or, when longer or unknown, the longest episode."""
    limit = getattr(data.env_spec, "max_episode_steps", None)
    return int(max(limit or 0, data.episode_lengths.max()))


class FQE:
    """Fitted Q Evaluation of deterministic policies on ``data``'s transitions (see the module docstring).

    Keep one instance to evaluate a sequence of policies (checkpoints of one training run):
    :meth:`set_policy` swaps the policy and keeps the critic, so the next :meth:`train` starts from
    the previous policy's Q, close to the new one's (warm start).

    :param data: transitions to fit on (rewards in any units recorded by ``with_rewards``).
    :param gamma: discount of ``value`` (in (0, 1)).
    :param horizon: time limit H of ``episode_return``; default :func:`default_horizon`.
    :param net_arch: hidden sizes of each critic (SB3's ``ContinuousCritic`` default is [400, 300] for TD3).
    :param max_transitions: fit on a random subset of at most this many transitions (bounds the
        one-off cost of pi(s') per policy); None: all of them.
    :param monte_carlo_steps: regression steps on the behaviour's Monte-Carlo returns
        (:func:`returns_to_go`) before the first FQE step: FQE then starts from Q of the
        behaviour policy, not from a constant (0: no such start).
    """

    def __init__(
        self,
        data: OfflineData,
        gamma: float = 0.99,
        horizon: int | None = None,
        net_arch: tuple[int, ...] | list[int] = (256, 256),
        n_critics: int = 2,
        aggregate: str = "mean",
        learning_rate: float = 3e-4,
        tau: float = 0.005,
        batch_size: int = 256,
        max_transitions: int | None = None,
        monte_carlo_steps: int = 1_000,
        device: th.device | str = "auto",
        seed: int = 0,
    ):
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"FQE's gamma must be in (0, 1), got {gamma}.")
        if aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {', '.join(AGGREGATES)}, got {aggregate!r}.")
        self.aggregate = aggregate
        self.data, self.gamma, self.tau, self.batch_size = data, float(gamma), float(tau), int(batch_size)
        self.horizon = int(horizon or default_horizon(data))
        if self.horizon < data.episode_lengths.max():
            raise ValueError(f"horizon {self.horizon} is shorter than the longest episode ({data.episode_lengths.max()}).")
        self.device, self.n_steps, self.last_loss = get_device(device), 0, float("nan")
        self.generator = th.Generator(device=self.device).manual_seed(seed)
        rows = np.arange(len(data))
        if max_transitions is not None and max_transitions < len(data):
            rows = np.sort(np.random.default_rng(seed).choice(len(data), max_transitions, replace=False))
        self.rows = rows
        rewards = (data.rewards.astype(np.float64) - data.reward_shift) / data.reward_scale  # env units
        self.reward_unit = float(max(np.sqrt(np.mean(rewards**2)), 1e-8))
        steps_left = self.horizon - (np.arange(len(data)) - np.repeat(data.episode_starts, data.episode_lengths))
        t = lambda x: th.as_tensor(np.asarray(x)[rows], dtype=th.float32, device=self.device)  # noqa: E731
        self.obs, self.next_obs = t(data.observations), t(data.next_observations)
        self.actions = t(data.scaled_actions())
        self.rewards = t(rewards / self.reward_unit)
        self.not_terminated = t(~data.terminations)
        self.h, self.next_h = t(steps_left / self.horizon), t(np.maximum(steps_left - 1, 1) / self.horizon)
        self.inv_steps_left, self.steps_after = t(1.0 / steps_left), t(steps_left - 1)
        discounted, undiscounted = returns_to_go(data, rewards, self.gamma, self.horizon)
        self.monte_carlo = t(np.stack([(1 - self.gamma) * discounted, undiscounted / steps_left], 1) / self.reward_unit)
        self.monte_carlo_steps = int(monte_carlo_steps)
        self.next_actions: th.Tensor | None = None
        self.initial_obs: th.Tensor | None = None
        self.initial_actions: th.Tensor | None = None
        with th.random.fork_rng(devices=[]):
            th.manual_seed(seed)
            self.critic = FQECritic(data.obs_mean, data.obs_std, data.actions.shape[1], list(net_arch), n_critics)
            for q_net in self.critic.q_nets:  # start at the data's mean reward (see the module docstring)
                q_net[-1].bias.data.fill_(float(rewards[rows].mean()) / self.reward_unit)
        self.critic = self.critic.to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self._params, self._target_params = list(self.critic.parameters()), list(self.critic_target.parameters())
        self.optimizer = th.optim.Adam(self._params, lr=learning_rate, foreach=True)

    def _scaled(self, policy_fn: PolicyFn, obs: np.ndarray) -> th.Tensor:
        actions = np.asarray(policy_fn(obs), dtype=np.float32).reshape(len(obs), -1)
        if actions.shape[1] != self.data.actions.shape[1]:
            raise ValueError(
                f"the policy returns {actions.shape[1]}-d actions, the dataset's are {self.data.actions.shape[1]}-d: "
                "policy_fn must return env actions (for a latent model use sb3_latent.ope.policy_fn_of(model, env))."
            )
        scaled = np.clip(scale_action(self.data.action_space, actions), -1.0, 1.0)
        return th.as_tensor(scaled, dtype=th.float32, device=self.device)

    def set_policy(self, policy_fn: PolicyFn, initial_observations: np.ndarray | None = None) -> None:
        """Evaluate ``policy_fn`` from now on: pi(s') of every fitted transition and pi(s0) computed once.

        :param initial_observations: (M, obs_dim) states whose value :meth:`estimate` reports
            (the held-out episodes' first observations); default: the fitted data's own.
        """
        obs0 = self.data.observations[self.data.episode_starts] if initial_observations is None else initial_observations
        self.next_actions = self._scaled(policy_fn, self.next_obs.cpu().numpy())
        self.initial_obs = th.as_tensor(np.asarray(obs0, dtype=np.float32), device=self.device)
        self.initial_actions = self._scaled(policy_fn, np.asarray(obs0, dtype=np.float32))

    def _agg(self, q: th.Tensor) -> th.Tensor:
        """(n_critics, B, 2) -> (B, 2): the mean, or the min, over the critics."""
        return q.min(dim=0).values if self.aggregate == "min" else q.mean(dim=0)

    def _step(self, i: th.Tensor, y: th.Tensor) -> th.Tensor:
        """Regress every critic on ``y`` (B, 2) at batch ``i`` (MSE, Adam); returns the detached loss."""
        q = self.critic(self.obs[i], self.actions[i], self.h[i])
        loss = ((q - y) ** 2).mean(dim=(1, 2)).sum()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return loss.detach()

    def _update(self) -> th.Tensor:
        """One FQE step on a uniform batch; returns the critic loss (internal units, a detached scalar tensor)."""
        assert self.next_actions is not None, "call set_policy() first"
        i = th.randint(len(self.rows), (self.batch_size,), device=self.device, generator=self.generator)
        # 2. targets from the Polyak copy, at pi(s') precomputed
        with th.no_grad():
            next_q = self._agg(self.critic_target(self.next_obs[i], self.next_actions[i], self.next_h[i]))
            discounted = (1.0 - self.gamma) * self.rewards[i] + self.gamma * self.not_terminated[i] * next_q[:, 0]
            carried = self.not_terminated[i] * self.steps_after[i] * next_q[:, 1]
            undiscounted = (self.rewards[i] + carried) * self.inv_steps_left[i]
        # 3. regression of every critic on y, then the Polyak step
        loss = self._step(i, th.stack([discounted, undiscounted], dim=1))
        th._foreach_lerp_(self._target_params, self._params, self.tau)  # Polyak: p' <- (1 - tau) p' + tau p
        return loss

    def _fit_monte_carlo(self) -> None:
        """The start: ``monte_carlo_steps`` regressions on the behaviour's returns, copied into the target."""
        for _ in range(self.monte_carlo_steps):
            i = th.randint(len(self.rows), (self.batch_size,), device=self.device, generator=self.generator)
            self._step(i, self.monte_carlo[i])
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.monte_carlo_steps = 0

    def train(self, n_steps: int) -> float:
        """``n_steps`` FQE gradient steps (after the Monte-Carlo start, the first time); returns their mean loss."""
        if n_steps > 0 and self.monte_carlo_steps > 0:
            self._fit_monte_carlo()
        losses = [self._update() for _ in range(int(n_steps))]  # one device sync at the end, not one per step
        self.n_steps += int(n_steps)
        if losses:
            self.last_loss = float(th.stack(losses).mean())
        return self.last_loss

    def estimate(self) -> FQEResult:
        """The value of the initial states given to :meth:`set_policy`, in env reward units."""
        assert self.initial_obs is not None and self.initial_actions is not None, "call set_policy() first"
        h0 = th.ones(len(self.initial_obs), device=self.device)
        with th.no_grad():
            q = self._agg(self.critic(self.initial_obs, self.initial_actions, h0)).double().cpu().numpy()
        value = float(q[:, 0].mean()) * self.reward_unit / (1.0 - self.gamma)  # internal -> env units
        episode_return = float(q[:, 1].mean()) * self.reward_unit * self.horizon  # g at h = H
        score = float(self.data.normalized_score(episode_return)) if self.data.has_ref_scores else None
        return FQEResult(value, episode_return, score, self.gamma, self.horizon, len(q), self.n_steps, self.last_loss)


def fqe(
    policy_fn: PolicyFn,
    data: OfflineData,
    n_steps: int = 20_000,
    gamma: float = 0.99,
    eval_data: OfflineData | None = None,
    **kwargs: Any,
) -> FQEResult:
    """Fit Q^pi of ``policy_fn`` on ``data`` for ``n_steps`` steps; value of ``eval_data``'s initial states.

    :param policy_fn: observations (B, obs_dim) float32 -> env actions (B, act_dim), deterministic
        (:func:`~sb3_latent.ope.policy_fn_of` for SB3 and PLAS models).
    :param data: transitions FQE fits on (the whole dataset or the training split).
    :param eval_data: held-out episodes whose first observations are evaluated; default ``data``'s.
    :param kwargs: the other :class:`FQE` arguments (``horizon``, ``net_arch``, ``n_critics``, ``device``, ``seed``...).
    """
    estimator = FQE(data, gamma=gamma, **kwargs)
    initial = None if eval_data is None else eval_data.observations[eval_data.episode_starts]
    estimator.set_policy(policy_fn, initial)
    estimator.train(n_steps)
    return estimator.estimate()
