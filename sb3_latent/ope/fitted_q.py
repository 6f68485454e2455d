"""Fitted Q Evaluation (Le, Voloshin and Yue, ICML 2019; Paine et al. 2020 for offline model selection).

FQE fits the Q function of a fixed policy pi on logged transitions, then reads the policy's value
off the critic at the episode starts: ``V(s0) = E_a~pi(s0) Q(s0, a)``. No env step is taken.
Here, for K policies at once (one batched network, :class:`FQECritic`), in the paper's order:

0. Start, the same for every policy (:meth:`FQE.start`, computed once per :class:`FQE`): each
   ensemble member regresses on the behaviour's Monte-Carlo returns (:func:`returns_to_go`), so
   FQE moves from Q of the behaviour policy to Q^pi instead of from a constant. Every fit starts
   from this state with a fresh optimizer and the same minibatch sequence: no warm start from
   another policy, so no candidate is more converged than another.
1. ``a' ~ pi(s')`` is drawn once for every transition, ``n_action_samples`` times for a stochastic
   policy (diffusion policies, IQL's Gaussian actor when judged stochastically): the target
   averages ``Q'`` over them, the value averages ``Q`` over as many draws at ``s0``.
2. Target ``y = clip(r + gamma * (1 - terminated) * Q'(s', a'))`` into the values the data can
   reach, ``[r_min, r_max] / (1 - gamma)`` (with 0 when episodes terminate): without the clip a
   policy that leaves the data extrapolates without bound (DOPE's reference FQE clips too). A
   time-limit truncation bootstraps, as in SB3.
3. Each critic regresses on ``y`` (MSE, Adam); every ``target_update_interval`` steps ``Q' <- Q``.

Budget. One hard target update is one Bellman backup: the distance to Q^pi shrinks by ``gamma``
per update, ``exp(-n (1 - gamma))`` after n, so ``5 / (1 - gamma)`` target updates (500 at gamma
0.99) leave ``e^-5 < 1%`` of the start's error, the contraction of ``5 / (tau (1 - gamma))``
Polyak steps (100k at tau 0.005) for ``tau`` = one update per ``target_update_interval`` steps.
Each backup only has to move the critic by ``(1 - gamma)`` of the remaining distance, which a few
Adam steps do: 10 steps per update (5,000 in all at gamma 0.99) came within 5% of the analytic
value of a gamma-0.99 MDP (``tests/test_ope_convergence.py``) where 20 steps per update gave the same
value at 2x the cost (5 steps per update was noisier, 2 unstable). Stopping early: after
``2 / (1 - gamma)`` updates, a policy is done when its value has settled: the slope of V(s0) over
the last ``1 / (1 - gamma)`` updates, times the ``gamma / (1 - gamma)`` updates' worth of
distance a geometric approach has left, is below ``tolerance`` of the value range. (An earlier
check, after ``1 / (1 - gamma)`` updates over half the window, stopped 10% short on that MDP.)
The curve of V(s0) at every update is returned, and logged at INFO level.

Uncertainty. The ``n_critics`` members are an episode bootstrap: member j fits on a resample (with
replacement) of whole episodes and reads its value at a resample of the episode starts, its own
target network (``aggregate="mean"``). The interval is ``value +- t_{0.975, n-1} * sd`` of the
members' values. ``aggregate="min"``: targets and value take the members' minimum at the same
(s', a') (every member's target network evaluated at each member's minibatch; the bootstrap stays
in which transitions a member trains on): TD3's clipped double Q, pessimistic, biased low by the
members' disagreement, compounded by bootstrapping.

Units. Rewards are taken back to the env's units first, ``r = (r_stored - reward_shift) /
reward_scale`` (``OfflineData.with_rewards`` records both), so the estimate of data with scaled
rewards is the estimate of the raw data. Inside, the critic predicts ``u = (1 - gamma) Q / c``,
mean rewards in units of ``c = RMS(r)``, O(1) whatever the horizon.

Only the discounted value is estimated: an undiscounted return over a 1,000-step limit needs
about 1,000 backups and is not what a gamma-discounted fit converges to; select by the value.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_latent.data import OfflineData
from sb3_latent.data.spaces import scale_action
from sb3_latent.evaluation import discounted_returns
from sb3_latent.models.normalization import ObsNormalizer
from sb3_latent.ope.policies import PolicyFn, is_stochastic

logger = logging.getLogger(__name__)

#: how the members' estimates are combined (targets and estimates)
AGGREGATES = ("mean", "min")


def default_n_target_updates(gamma: float) -> int:
    """``ceil(5 / (1 - gamma))`` hard target updates: ``gamma^n < e^-5`` of the start's error is left (500 at 0.99)."""
    return math.ceil(5.0 / (1.0 - gamma) - 1e-9)


def t_quantile_975(df: int) -> float:
    """Student's t 97.5% quantile (two-sided 95%) for ``df`` degrees of freedom (Cornish-Fisher beyond the table)."""
    table = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
    if df in table:
        return table[df]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


class BatchedLinear(nn.Module):
    """M independent linear layers in one batched matmul: (M, B, in) -> (M, B, out), ``baddbmm``."""

    def __init__(self, n_models: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(th.empty(n_models, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n_models, 1, out_features))

    def reset_parameters(self, generator: th.Generator) -> None:
        """``nn.Linear``'s default init (uniform in +-1/sqrt(in)), drawn for each model from ``generator``."""
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        with th.no_grad():
            self.weight.uniform_(-bound, bound, generator=generator)
            self.bias.uniform_(-bound, bound, generator=generator)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return th.baddbmm(self.bias, x, self.weight)


class FQECritic(nn.Module):
    """``n_models`` MLPs ``(z-scored s, a in [-1, 1]) -> u`` (mean reward, see the module docstring), stacked.

    Shapes: obs (M or 1, B, obs_dim), actions (M or 1, B, act_dim) -> (M, B). ReLU hidden layers.
    """

    def __init__(self, obs_mean: np.ndarray, obs_std: np.ndarray, action_dim: int, net_arch: Sequence[int], n_models: int):
        super().__init__()
        self.normalize = ObsNormalizer(obs_mean, obs_std)
        sizes = [len(obs_mean) + action_dim, *net_arch, 1]
        self.layers = nn.ModuleList(BatchedLinear(n_models, i, o) for i, o in zip(sizes[:-1], sizes[1:], strict=True))
        self.n_models = n_models

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        x = th.cat([self.normalize(obs), actions], dim=-1)
        x = x.expand(self.n_models, *x.shape[1:]) if x.shape[0] == 1 else x
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = th.relu(x)
        return x[..., 0]


@dataclass
class FQEResult:
    """FQE's estimate of one policy at the initial states it was asked about, in the env's reward units.

    ``value``: mean discounted value ``V(s0)``; ``value_low`` / ``value_high``: its 95% interval
    (episode bootstrap over the ``n_critics`` members, NaN with one member); ``member_values``: each
    member's estimate. ``n_steps`` / ``n_target_updates``: gradient steps and target updates when it
    stopped; ``converged``: whether V(s0) settled before the budget ran out. ``curve``: V(s0) after
    each target update (``curve[0]`` at the start). ``loss``: mean critic loss of the fit's last
    target update (internal units).
    """

    value: float
    value_low: float
    value_high: float
    gamma: float
    n_initial_states: int
    n_steps: int
    n_target_updates: int
    converged: bool
    loss: float
    member_values: list[float] = field(default_factory=list)
    curve: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def returns_to_go(data: OfflineData, rewards: np.ndarray, gamma: float) -> np.ndarray:
    """The behaviour's discounted Monte-Carlo return ``G_t`` of every transition, (N,).

    Exact for terminated episodes. Beyond a truncation the unseen tail is taken at the episode's
    mean reward: ``V(s_T) ~ mean r / (1 - gamma)``.
    """
    out = np.empty(len(data))
    for start, n in zip(data.episode_starts, data.episode_lengths, strict=True):
        r, end = rewards[start : start + n], start + n - 1
        out[start : end + 1] = discounted_returns(r, gamma, bool(data.terminations[end]), float(r.mean()) / (1.0 - gamma))
    return out


def value_range(data: OfflineData, rewards: np.ndarray, gamma: float) -> tuple[float, float]:
    """The discounted values the data can reach, ``[r_min, r_max] / (1 - gamma)``, widened to 0 when episodes terminate."""
    low, high = float(rewards.min()) / (1.0 - gamma), float(rewards.max()) / (1.0 - gamma)
    if data.terminations.any():
        low, high = min(low, 0.0), max(high, 0.0)
    return low, high


def _episode_bootstrap(lengths: np.ndarray, n_members: int, seed: int) -> np.ndarray:
    """(n_members, n_episodes) counts: member j's resample with replacement of the episodes (seeded by ``seed`` and j)."""
    n = len(lengths)
    return np.stack([np.bincount(np.random.default_rng([seed, j]).integers(0, n, n), minlength=n) for j in range(n_members)])


class FQE:
    """Fitted Q Evaluation of policies on ``data``'s transitions, many at once (see the module docstring).

    One instance holds the data on the device and the start (the Monte-Carlo pre-fit, computed on
    first use); each :meth:`fit` judges a list of policies with one batched network from that start.

    :param data: transitions to fit on (rewards in any units recorded by ``with_rewards``).
    :param gamma: discount of ``value`` (in (0, 1)).
    :param net_arch: hidden sizes of each critic.
    :param n_critics: members of the bootstrap ensemble per policy (the 95% interval needs at least 2).
    :param aggregate: ``"mean"`` or ``"min"`` over the members (:data:`AGGREGATES`).
    :param target_update_interval: gradient steps per hard target update.
    :param n_target_updates: the budget in target updates; default :func:`default_n_target_updates` (500 at gamma 0.99).
    :param n_steps: the budget in gradient steps, instead (a cap; tests and quick looks); None: from ``n_target_updates``.
    :param tolerance: early stop once the value's projected remaining change is below this share of
        the value range (:func:`value_range`); 0: run the whole budget.
    :param n_action_samples: draws of a stochastic policy averaged at every s' and s0 (1 for a deterministic one).
    :param max_transitions: fit on a random subset of at most this many transitions (bounds the
        one-off cost of pi(s') per policy); None: all of them.
    :param monte_carlo_steps: regression steps on the behaviour's Monte-Carlo returns, the shared start (0: none).
    :param bootstrap: resample episodes per member (False: members differ by their initialisation only).
    """

    def __init__(
        self,
        data: OfflineData,
        gamma: float = 0.99,
        net_arch: Sequence[int] = (64, 64),
        n_critics: int = 5,
        aggregate: str = "mean",
        learning_rate: float = 1e-3,
        target_update_interval: int = 10,
        n_target_updates: int | None = None,
        n_steps: int | None = None,
        tolerance: float = 0.01,
        batch_size: int = 256,
        n_action_samples: int = 5,
        max_transitions: int | None = None,
        monte_carlo_steps: int = 1_000,
        bootstrap: bool = True,
        device: th.device | str = "auto",
        seed: int = 0,
    ):
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"FQE's gamma must be in (0, 1), got {gamma}.")
        if aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {', '.join(AGGREGATES)}, got {aggregate!r}.")
        if n_critics < 1 or target_update_interval < 1 or n_action_samples < 1:
            raise ValueError("n_critics, target_update_interval and n_action_samples must be >= 1.")
        self.data, self.gamma, self.aggregate, self.seed = data, float(gamma), aggregate, int(seed)
        self.net_arch, self.n_critics, self.learning_rate = tuple(net_arch), int(n_critics), float(learning_rate)
        self.batch_size, self.n_action_samples, self.tolerance = int(batch_size), int(n_action_samples), float(tolerance)
        self.target_update_interval = int(target_update_interval)
        self.n_target_updates = int(n_target_updates or default_n_target_updates(self.gamma))
        self.n_steps = int(n_steps) if n_steps is not None else self.n_target_updates * self.target_update_interval
        self.monte_carlo_steps, self.device = int(monte_carlo_steps), get_device(device)
        rows = np.arange(len(data))
        if max_transitions is not None and max_transitions < len(data):
            rows = np.sort(np.random.default_rng(seed).choice(len(data), max_transitions, replace=False))
        self.rows = rows
        rewards = (data.rewards.astype(np.float64) - data.reward_shift) / data.reward_scale  # env units
        self.reward_unit = float(max(np.sqrt(np.mean(rewards**2)), 1e-8))
        low, high = value_range(data, rewards, self.gamma)
        self.value_low, self.value_high = low, high
        self.clip = ((1 - self.gamma) * low / self.reward_unit, (1 - self.gamma) * high / self.reward_unit)
        t = lambda x: th.as_tensor(np.asarray(x)[rows], dtype=th.float32, device=self.device)  # noqa: E731
        self.obs, self.next_obs = t(data.observations), t(data.next_observations)
        self.actions, self.rewards = t(data.scaled_actions()), t((1 - self.gamma) * rewards / self.reward_unit)
        self.not_terminated = t(~data.terminations)
        self.monte_carlo = t((1 - self.gamma) * returns_to_go(data, rewards, self.gamma) / self.reward_unit).clamp(*self.clip)
        # the episode bootstrap: member j samples transition table[j, :length[j]] uniformly
        episode = np.repeat(np.arange(data.n_episodes), data.episode_lengths)[rows]
        counts = _episode_bootstrap(data.episode_lengths, self.n_critics, self.seed)
        if not bootstrap:
            counts = np.ones_like(counts)
        tables = [np.repeat(np.arange(len(rows)), c[episode]) for c in counts]
        self.table_lengths = th.as_tensor([len(x) for x in tables], device=self.device)
        table = np.zeros((self.n_critics, max(len(x) for x in tables)), np.int64)
        for j, x in enumerate(tables):
            table[j, : len(x)] = x
        self.table = th.as_tensor(table, device=self.device)
        self.bootstrap = bool(bootstrap)
        self._start: dict[str, th.Tensor] | None = None

    # -- pieces ---------------------------------------------------------------------------------------
    def _critic(self, n_policies: int) -> FQECritic:
        return FQECritic(self.data.obs_mean, self.data.obs_std, self.actions.shape[1], self.net_arch, n_policies * self.n_critics)

    def _batch(self, generator: th.Generator) -> th.Tensor:
        """(n_critics, B) transition rows: each member's uniform draw from its bootstrap resample."""
        u = th.rand((self.n_critics, self.batch_size), generator=generator, device=self.device)
        return self.table.gather(1, (u * self.table_lengths[:, None]).long())

    def _agg(self, q: th.Tensor, n_policies: int) -> th.Tensor:
        """(K * n_critics, ...) -> (K, n_critics, ...), the members replaced by their minimum with ``aggregate="min"``.

        Only for values of every member at the same inputs (the same states and actions in each row).
        """
        q = q.view(n_policies, self.n_critics, *q.shape[1:])
        return q.min(dim=1, keepdim=True).values.expand_as(q) if self.aggregate == "min" else q

    def _target_q(self, target: nn.Module, i: th.Tensor, next_actions: th.Tensor) -> th.Tensor:
        """(K, n_critics, B) ``Q'(s', a')`` at each member's rows ``i`` (n_critics, B); next_actions (K, S, N, a).

        ``"mean"``: member j's own target network at its rows. ``"min"``: the minimum over every
        member's target network at member j's rows, the same (s', a') for all of them; the
        bootstrap then stays in which transitions each member trains on.
        """
        k, n = next_actions.shape[0], self.n_critics
        if self.aggregate != "min":
            actions = next_actions[:, :, i].transpose(1, 2)  # (K, n_critics, S, B, a)
            return self._q(target, self.next_obs[i], actions).view(k, n, -1)
        rows = i.reshape(-1)  # every member's rows, evaluated by every member
        obs = self.next_obs[rows][None].expand(n, -1, -1)
        actions = next_actions[:, :, rows][:, None].expand(-1, n, -1, -1, -1)  # (K, n_critics, S, n_critics * B, a)
        q = self._q(target, obs, actions).view(k, n, n, -1)  # (K, evaluating member, row owner, B)
        return q.min(dim=1).values

    def _scaled(self, policy_fn: PolicyFn, obs: np.ndarray) -> np.ndarray:
        """(S, B, act_dim) draws of ``pi(obs)`` scaled to [-1, 1]: S = ``n_action_samples`` for a stochastic policy, else 1."""
        n = self.n_action_samples if is_stochastic(policy_fn) else 1
        draw = getattr(policy_fn, "sample", policy_fn)
        out = []
        for j in range(n):
            with th.random.fork_rng(devices=[]):  # reproducible draws (SB3 policies sample from torch's RNG)
                th.manual_seed(self.seed + j)
                actions = np.asarray(draw(obs), dtype=np.float32).reshape(len(obs), -1)
            if actions.shape[1] != self.actions.shape[1]:
                raise ValueError(
                    f"the policy returns {actions.shape[1]}-d actions, the dataset's are {self.actions.shape[1]}-d: "
                    "policy_fn must return env actions (for a latent model use sb3_latent.ope.policy_fn_of(model, env))."
                )
            out.append(np.clip(scale_action(self.data.action_space, actions), -1.0, 1.0))
        return np.stack(out).astype(np.float32)

    def _q(self, critic: nn.Module, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q averaged over action draws: obs (n_critics, B, d), actions (K, n_critics, S, B, a) -> (K * n_critics, B)."""
        k, n, s, b, a = actions.shape
        obs = obs[:, None].expand(n, s, b, obs.shape[-1]).reshape(1, n, s * b, -1).expand(k, -1, -1, -1)
        return critic(obs.reshape(k * n, s * b, -1), actions.reshape(k * n, s * b, a)).view(k * n, s, b).mean(dim=1)

    def start(self) -> dict[str, th.Tensor]:
        """The state every fit starts from (one policy's members): seeded init, then the Monte-Carlo regression."""
        if self._start is None:
            generator = th.Generator(device="cpu").manual_seed(self.seed)
            critic = self._critic(1)
            for layer in critic.layers:
                layer.reset_parameters(generator)
            critic = critic.to(self.device)
            with th.no_grad():  # start at the data's mean reward, u = mean r / c
                critic.layers[-1].bias.fill_(float(self.rewards.mean()) / (1.0 - self.gamma))
            if self.monte_carlo_steps > 0:
                optimizer = th.optim.Adam(critic.parameters(), lr=self.learning_rate)
                batches = th.Generator(device=self.device).manual_seed(self.seed + 1)
                for _ in range(self.monte_carlo_steps):
                    i = self._batch(batches)
                    loss = ((critic(self.obs[i], self.actions[i]) - self.monte_carlo[i]) ** 2).mean(dim=1).sum()
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
            self._start = {k: v.detach().clone() for k, v in critic.state_dict().items()}
        return self._start

    def _settled(self, curve: list[float]) -> bool:
        """Whether V(s0)'s projected remaining change (slope over the last window, times gamma / (1 - gamma)) is within tolerance."""
        window = max(3, math.ceil(1.0 / (1.0 - self.gamma)))
        if self.tolerance <= 0 or len(curve) <= 2 * window:
            return False
        y = np.asarray(curve[-window:])
        x = np.arange(window) - (window - 1) / 2
        slope = float((x * (y - y.mean())).sum() / (x**2).sum())
        left = abs(slope) * self.gamma / (1.0 - self.gamma)
        return left <= self.tolerance * (self.value_high - self.value_low)

    # -- the fit --------------------------------------------------------------------------------------
    def _draws(self, policy_fns: Sequence[PolicyFn], obs0: np.ndarray) -> tuple[th.Tensor, th.Tensor]:
        """pi(s') (K, S, N, a) and pi(s0) (K, n_critics, S, M, a), once per fit: a deterministic policy's one draw
        is repeated to the stochastic ones' S."""
        next_obs = self.next_obs.cpu().numpy()
        draws = [(self._scaled(fn, next_obs), self._scaled(fn, obs0)) for fn in policy_fns]
        n_samples = max(d[0].shape[0] for d in draws)
        rep = lambda x: np.concatenate([x] * (n_samples // x.shape[0]))  # noqa: E731
        next_actions = th.as_tensor(np.stack([rep(d[0]) for d in draws]), device=self.device)
        actions0 = th.as_tensor(np.stack([rep(d[1]) for d in draws]), device=self.device)
        return next_actions, actions0[:, None].expand(-1, self.n_critics, -1, -1, -1)

    def _start_weights(self, n_initial: int, own_starts: bool) -> th.Tensor:
        """(n_critics, M) each member's weights on the initial states: its resample of the fit's own episodes,
        or of the given states (uniform without the bootstrap)."""
        if own_starts:
            counts = _episode_bootstrap(self.data.episode_lengths, self.n_critics, self.seed)
        else:
            counts = _episode_bootstrap(np.ones(n_initial, int), self.n_critics, self.seed + 7)
        if not self.bootstrap:
            counts = np.ones_like(counts)
        return th.as_tensor(counts / counts.sum(axis=1, keepdims=True), dtype=th.float32, device=self.device)

    def _networks(self, k: int) -> tuple[FQECritic, FQECritic]:
        """K policies' critics, each member from the shared start, and their frozen target copy."""
        start = self.start()
        critic = self._critic(k).to(self.device)
        critic.load_state_dict({n: v.repeat(k, *([1] * (v.dim() - 1))) if n.startswith("layers") else v for n, v in start.items()})
        target = self._critic(k).to(self.device).requires_grad_(False)
        target.load_state_dict(critic.state_dict())
        return critic, target

    def _values(self, critic: nn.Module, obs0: th.Tensor, actions0: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """(K, n_critics + 1): each member's value at its resample of the states, then the aggregate's mean over all of them."""
        k = actions0.shape[0]
        with th.no_grad():
            q = self._q(critic, obs0, actions0).clamp(*self.clip).view(k, self.n_critics, -1)  # (K, n_critics, M)
        members = (q * weights[None]).sum(dim=2)
        point = self._agg(q.view(k * self.n_critics, -1), k).mean(dim=1).mean(dim=1)
        return th.cat([members, point[:, None]], dim=1)

    def _td_step(
        self, critic: nn.Module, target: nn.Module, optimizer: th.optim.Optimizer, i: th.Tensor, next_actions: th.Tensor
    ) -> th.Tensor:
        """One Adam step on every policy's loss sum_j ||Q_j(s, a) - clip(r + gamma (1 - d) Q'(s', pi(s')))||^2 at the
        members' rows ``i`` (the same rows for every policy); the (K,) losses."""
        k = next_actions.shape[0]
        with th.no_grad():
            next_q = self._target_q(target, i, next_actions)  # (K, n_critics, B)
            y = (self.rewards[i] + self.gamma * self.not_terminated[i] * next_q).clamp(*self.clip)
        q = critic(self.obs[i].repeat(k, 1, 1), self.actions[i].repeat(k, 1, 1)).view(k, self.n_critics, -1)
        per_policy = ((q - y) ** 2).mean(dim=2).sum(dim=1)  # (K,)
        optimizer.zero_grad()
        per_policy.sum().backward()
        optimizer.step()
        return per_policy.detach()

    def _curve(self, curves: list[th.Tensor]) -> np.ndarray:
        """(T, K) the aggregate's V(s0) in env units, one row per target update (and the start)."""
        return th.stack(curves)[:, :, -1].cpu().numpy() * self.reward_unit / (1 - self.gamma)

    def _regress(
        self, critic: nn.Module, target: nn.Module, next_actions: th.Tensor, values: Callable[[], th.Tensor]
    ) -> tuple[list[th.Tensor], list[int], list[th.Tensor], list[float]]:
        """TD steps with a hard target update every ``target_update_interval``; a policy stops once its value has
        settled, or at the budget. The values at each target update, and per policy its stopping step, values, loss."""
        k = next_actions.shape[0]
        optimizer = th.optim.Adam(critic.parameters(), lr=self.learning_rate, foreach=True)
        generator = th.Generator(device=self.device).manual_seed(self.seed + 2)
        curves, losses = [values()], []
        stopped: list[int | None] = [None] * k
        final: list[th.Tensor | None] = [None] * k
        final_loss = [float("nan")] * k
        for step in range(1, self.n_steps + 1):
            losses.append(self._td_step(critic, target, optimizer, self._batch(generator), next_actions))
            if step % self.target_update_interval != 0 and step != self.n_steps:
                continue
            target.load_state_dict(critic.state_dict())
            curves.append(values())
            loss = th.stack(losses).mean(dim=0).cpu().numpy() / self.n_critics
            losses = []
            curve = self._curve(curves)
            for j in range(k):
                if stopped[j] is None and (self._settled(list(curve[:, j])) or step == self.n_steps):
                    stopped[j], final[j], final_loss[j] = step, curves[-1][j], float(loss[j])
            if all(s is not None for s in stopped):
                break
        for j in range(k):  # a budget of 0 steps: the start's value (the behaviour's fit alone)
            if stopped[j] is None:
                stopped[j], final[j] = 0, curves[-1][j]
        return curves, stopped, final, final_loss  # type: ignore[return-value]

    def _result(self, values: th.Tensor, stopped: int, loss: float, curve: np.ndarray, n_initial: int) -> FQEResult:
        """One policy's result: the aggregate's value with the members' t interval, and its curve up to ``stopped``."""
        v = values.cpu().numpy().astype(np.float64) * self.reward_unit / (1 - self.gamma)
        members, point = v[:-1], float(v[-1])
        n_curve = 1 + stopped // self.target_update_interval + int(stopped % self.target_update_interval > 0)
        half = t_quantile_975(len(members) - 1) * float(np.std(members, ddof=1)) if len(members) > 1 else float("nan")
        return FQEResult(
            value=point, value_low=point - half, value_high=point + half, gamma=self.gamma,
            n_initial_states=n_initial, n_steps=int(stopped), n_target_updates=n_curve - 1,
            converged=bool(0 < stopped < self.n_steps or self._settled(list(curve[:n_curve]))),
            loss=loss, member_values=[float(x) for x in members], curve=[float(x) for x in curve[:n_curve]],
        )  # fmt: skip

    def fit(self, policy_fns: Sequence[PolicyFn], initial_observations: np.ndarray | None = None) -> list[FQEResult]:
        """Judge ``policy_fns`` (K of them, one batched network) from the shared start; one :class:`FQEResult` each.

        :param initial_observations: (M, obs_dim) states whose value is reported (the held-out
            episodes' first observations); default every episode start of the fitted data.
            Each member reads its value at its own bootstrap resample of them.
        """
        k = len(policy_fns)
        if k == 0:
            return []
        began = time.perf_counter()
        obs0_np = self.data.observations[self.data.episode_starts] if initial_observations is None else initial_observations
        obs0_np = np.asarray(obs0_np, dtype=np.float32).reshape(len(obs0_np), -1)
        # pi(s') and pi(s0) are drawn once: the policies are fixed, only the critics move
        next_actions, actions0 = self._draws(policy_fns, obs0_np)
        obs0 = th.as_tensor(obs0_np, device=self.device)[None].expand(self.n_critics, -1, -1)
        weights = self._start_weights(len(obs0_np), own_starts=initial_observations is None)
        critic, target = self._networks(k)
        values = lambda: self._values(critic, obs0, actions0, weights)  # noqa: E731
        curves, stopped, final, final_loss = self._regress(critic, target, next_actions, values)
        curve = self._curve(curves).T  # (K, T)
        results = [self._result(final[j], stopped[j], final_loss[j], curve[j], len(obs0_np)) for j in range(k)]
        logger.info("FQE of %d policies: %d steps, %.1f s", k, max(s or 0 for s in stopped), time.perf_counter() - began)
        for j, r in enumerate(results):
            every = max(1, len(r.curve) // 10)
            logger.info("FQE policy %d: value %.4g [%.4g, %.4g], %s after %d target updates; V(s0) every %d updates: %s",
                        j, r.value, r.value_low, r.value_high, "converged" if r.converged else "budget spent",
                        r.n_target_updates, every, " ".join(f"{v:.4g}" for v in r.curve[::every]))  # fmt: skip
        return results


def fqe(
    policy_fn: PolicyFn,
    data: OfflineData,
    n_steps: int | None = None,
    gamma: float = 0.99,
    eval_data: OfflineData | None = None,
    **kwargs: Any,
) -> FQEResult:
    """Fit Q^pi of ``policy_fn`` on ``data`` (the default budget, or ``n_steps``); value of ``eval_data``'s episode starts.

    :param policy_fn: observations (B, obs_dim) float32 -> env actions (B, act_dim)
        (:func:`~sb3_latent.ope.policy_fn_of` for SB3 and PLAS models; a ``stochastic`` one is drawn several times).
    :param data: transitions FQE fits on (the whole dataset or the training split).
    :param eval_data: held-out episodes whose first observations are evaluated; default ``data``'s.
    :param kwargs: the other :class:`FQE` arguments (``net_arch``, ``n_critics``, ``device``, ``seed``...).
    """
    return fqe_batched([policy_fn], data, n_steps, gamma, eval_data, **kwargs)[0]


def fqe_batched(
    policy_fns: Sequence[PolicyFn],
    data: OfflineData,
    n_steps: int | None = None,
    gamma: float = 0.99,
    eval_data: OfflineData | None = None,
    **kwargs: Any,
) -> list[FQEResult]:
    """:func:`fqe` of many policies in one batched fit: the same results as one fit each, at a fraction of the cost."""
    initial = None if eval_data is None else eval_data.observations[eval_data.episode_starts]
    return FQE(data, gamma=gamma, n_steps=n_steps, **kwargs).fit(list(policy_fns), initial)


def measure_batched_speedup(
    n_policies: int = 20, n_steps: int = 500, n_transitions: int = 20_000, obs_dim: int = 11, action_dim: int = 3,
    seed: int = 0, **kwargs: Any,
) -> dict[str, float]:
    """Wall time of one batched FQE fit of ``n_policies`` against as many separate fits, on the same device.

    Synthetic data of Hopper's shapes (a time-limited random walk, 100-step episodes) and linear
    tanh policies; both sides share one :class:`FQE` (its start computed before the clocks run) and
    run exactly ``n_steps`` steps (no early stop). Returns both times and their ratio ``speedup``.
    """
    from gymnasium import spaces

    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n_transitions, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (n_transitions, action_dim)).astype(np.float32)
    next_obs = (obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32)
    ends = np.zeros(n_transitions, bool)
    ends[99::100] = True
    data = OfflineData.from_arrays(
        obs, actions, -np.abs(obs[:, 0]), next_obs, np.zeros(n_transitions, bool), ends,
        spaces.Box(-np.inf, np.inf, (obs_dim,)), spaces.Box(-1, 1, (action_dim,)),
    )  # fmt: skip
    weights = [rng.normal(size=(obs_dim, action_dim)) / np.sqrt(obs_dim) for _ in range(n_policies)]
    policies = [lambda o, w=w: np.tanh(o @ w).astype(np.float32) for w in weights]
    estimator = FQE(data, n_steps=n_steps, tolerance=0.0, seed=seed, **{"device": "cpu", **kwargs})
    estimator.start()
    began = time.perf_counter()
    estimator.fit(policies)
    batched = time.perf_counter() - began
    began = time.perf_counter()
    for policy in policies:
        estimator.fit([policy])
    separate = time.perf_counter() - began
    return {"n_policies": n_policies, "n_steps": n_steps, "batched_s": batched, "separate_s": separate,
            "speedup": separate / batched}  # fmt: skip
