"""Our :class:`~sb3_latent.data.OfflineData` as a d3rlpy ``MDPDataset`` with the same transitions, and d3rlpy's scalers.

d3rlpy stores no next observations: an episode is its ``T`` observations, and the next observation
of step ``t`` is the observation of step ``t + 1``. So an episode whose last step is not terminal
yields only ``T - 1`` transitions (its last step has no successor; d3rlpy's ``get_minari`` also
shifts observations by one step per episode after the first). Built here instead, from our arrays:

- the data is cut into d3rlpy episodes at every end of one of our episodes, every terminated or
  truncated step, and wherever ``next_observations[i]`` is not ``observations[i + 1]``;
- a d3rlpy episode that ends in a **terminated** step is stored as it is: d3rlpy makes that step's
  next observation zeros, which the ``1 - terminal`` of every TD target never reads;
- one that does **not** is given one extra row after its last step: its observation is that step's
  ``next_observations``, its action the step's action repeated, its reward 0, flagged ``timeouts``.
  d3rlpy never makes a transition of an episode's last row, so the extra row only serves as the
  next observation of the real last step (its action is d3rlpy's ``next_action`` there, which none
  of TD3+BC, IQL, PLAS or CQL reads).

So the ``MDPDataset``'s transitions are ours one for one, in order (:func:`to_mdp_dataset`), and
the scalers fitted from our arrays (:func:`standard_observation_scaler`, :func:`return_based_reward_scaler`)
equal those d3rlpy would fit from the ``MDPDataset`` (it only visits transitions, never the extra rows),
without d3rlpy's Python loop over every transition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_latent.data import OfflineData
from sb3_latent.zoo.config import ConfigError


def import_d3rlpy() -> Any:
    """``import d3rlpy``, or a :class:`ConfigError` saying how to install it beside our Gymnasium."""
    from sb3_latent.peers import D3RLPY_INSTALL

    try:
        import d3rlpy
    except ImportError as exc:
        raise ConfigError(f"d3rlpy peers need d3rlpy 2.8 ({exc}): {D3RLPY_INSTALL}") from None
    if not d3rlpy.__version__.startswith("2."):
        raise ConfigError(f"d3rlpy peers are written for d3rlpy 2.x, found {d3rlpy.__version__}: {D3RLPY_INSTALL}")
    return d3rlpy


@dataclass(frozen=True)
class MDPArrays:
    """The arrays of a d3rlpy ``MDPDataset`` for ``N`` transitions cut into ``E`` d3rlpy episodes.

    ``M = N + (number of episodes not ending in a terminated step)`` rows. Shapes: ``observations``
    (M, obs_dim) float32; ``actions`` (M, act_dim) float32; ``rewards`` (M,) float32;
    ``terminals``/``timeouts`` (M,) float32 0/1; ``rows`` (N,) int64, the row of each of our
    transitions; ``episode_starts`` (E,) int64, the first transition (ours) of each d3rlpy episode.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    rows: np.ndarray
    episode_starts: np.ndarray


def episode_ends(data: OfflineData) -> np.ndarray:
    """(N,) bool: transition ``i`` is the last of its d3rlpy episode (see the module docstring)."""
    n = len(data)
    ends = data.terminations | data.truncations
    ends[np.cumsum(data.episode_lengths) - 1] = True
    if n > 1:  # the chain of observations breaks: s'_i is not s_{i+1}
        ends[:-1] |= np.any(data.next_observations[:-1] != data.observations[1:], axis=1)
    ends[-1] = True
    return ends


def mdp_arrays(data: OfflineData) -> MDPArrays:
    """The ``MDPDataset`` arrays with our transitions (one vectorised pass, no loop over steps)."""
    n = len(data)
    ends = episode_ends(data)
    open_end = ends & ~data.terminations  # the episode needs the extra row holding its last next observation
    rows = np.arange(n, dtype=np.int64) + np.concatenate([[0], np.cumsum(open_end)[:-1]]).astype(np.int64)
    extra = rows[open_end] + 1
    m = n + int(open_end.sum())
    observations = np.empty((m, data.observations.shape[1]), dtype=np.float32)
    observations[rows], observations[extra] = data.observations, data.next_observations[open_end]
    actions = np.empty((m, data.actions.shape[1]), dtype=np.float32)
    actions[rows], actions[extra] = data.actions, data.actions[open_end]
    rewards = np.zeros(m, dtype=np.float32)
    rewards[rows] = data.rewards
    terminals = np.zeros(m, dtype=np.float32)
    terminals[rows] = data.terminations
    timeouts = np.zeros(m, dtype=np.float32)
    timeouts[extra] = 1.0
    starts = np.flatnonzero(np.concatenate([[True], ends[:-1]])).astype(np.int64)
    return MDPArrays(observations, actions, rewards, terminals, timeouts, rows, starts)


def to_mdp_dataset(data: OfflineData) -> Any:
    """A d3rlpy ``MDPDataset`` whose transitions are ``data``'s, one for one and in order.

    Transition ``k`` of d3rlpy episode ``e`` is our transition ``episode_starts[e] + k`` (observation,
    action, reward, next observation, terminal); only a terminal step's next observation differs
    (zeros, never read).
    """
    d3rlpy = import_d3rlpy()
    arrays = mdp_arrays(data)
    return d3rlpy.dataset.MDPDataset(
        observations=arrays.observations,
        actions=arrays.actions,
        rewards=arrays.rewards,
        terminals=arrays.terminals,
        timeouts=arrays.timeouts,
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
        action_size=int(data.actions.shape[1]),
    )


def standard_observation_scaler(data: OfflineData) -> Any:
    """d3rlpy's ``StandardObservationScaler`` with the mean and (population) std of our transitions' observations.

    What d3rlpy's own ``fit`` computes from :func:`to_mdp_dataset` (float64 sums over transitions),
    in one NumPy pass; d3rlpy divides by ``std + 1e-3``.
    """
    d3rlpy = import_d3rlpy()
    obs = data.observations.astype(np.float64)
    return d3rlpy.preprocessing.StandardObservationScaler(mean=obs.mean(axis=0), std=obs.std(axis=0))


def return_based_reward_scaler(data: OfflineData, multiplier: float = 1000.0) -> Any:
    """d3rlpy's ``ReturnBasedRewardScaler``: rewards times ``multiplier / (max - min episode return)``.

    The returns of the d3rlpy episodes of :func:`to_mdp_dataset` (our episodes unless cut by a
    broken observation chain), as d3rlpy's ``fit`` sums them; the scaling of IQL's paper (returns
    spanning 1000) and of our ``iql`` with ``normalize_reward``.
    """
    d3rlpy = import_d3rlpy()
    returns = np.add.reduceat(data.rewards.astype(np.float64), mdp_arrays(data).episode_starts)
    return d3rlpy.preprocessing.ReturnBasedRewardScaler(
        multiplier=float(multiplier), return_max=float(returns.max()), return_min=float(returns.min())
    )


def min_max_action_scaler(data: OfflineData) -> Any:
    """d3rlpy's ``MinMaxActionScaler`` to the action space's bounds, or None when they are [-1, 1].

    d3rlpy's actors output [-1, 1] (tanh); without this scaler d3rlpy trains and acts in env
    units, which is right only for a [-1, 1] box (the MuJoCo tasks). The declared bounds, not the
    data's min/max, so a policy can use the whole box.
    """
    low, high = data.action_space.low, data.action_space.high
    if np.all(low == -1.0) and np.all(high == 1.0):
        return None
    d3rlpy = import_d3rlpy()
    return d3rlpy.preprocessing.MinMaxActionScaler(minimum=low.astype(np.float64), maximum=high.astype(np.float64))


class TransitionTable:
    """Every transition of a d3rlpy replay buffer (an ``MDPDataset``) as stacked arrays, for vectorised sampling.

    d3rlpy's ``sample_transition_batch`` builds each mini-batch transition by transition in Python
    (``batch_size`` calls of its transition picker, then ``np.stack``): 2.1-2.5 ms of a 10.6-11.6 ms
    TD3+BC gradient step at batch 256 on one CPU thread (bundled Hopper data), against 0.07 ms here,
    so 1.2-1.35x the steps/s. Here the picker runs once per transition, when the table is built (0.5 s
    for 60k transitions), and
    :meth:`sample` gathers rows: the same uniform distribution over transitions (an index drawn
    from NumPy's global RNG, which ``d3rlpy.seed`` seeds) and the same fields, dtypes and shapes
    (``tests/test_peers.py`` compares them with d3rlpy's own batch of the same transitions). It
    carries no ``transitions`` list, so it serves algorithms that read no returns-to-go
    (d3rlpy's ``need_returns_to_go``; Cal-QL does): TD3+BC, IQL, PLAS and CQL.
    """

    def __init__(self, mdp: Any):
        picker, buffer = mdp.transition_picker, mdp.buffer
        picks = [picker(*buffer[i]) for i in range(mdp.transition_count)]
        self.observations = np.stack([t.observation for t in picks]).astype(np.float32)
        self.actions = np.stack([t.action for t in picks]).astype(np.float32)
        self.rewards = np.stack([t.reward for t in picks]).astype(np.float32)  # (N, 1)
        self.next_observations = np.stack([t.next_observation for t in picks]).astype(np.float32)
        self.next_actions = np.stack([t.next_action for t in picks]).astype(np.float32)
        self.terminals = np.array([t.terminal for t in picks], dtype=np.float32).reshape(-1, 1)
        self.intervals = np.array([t.interval for t in picks], dtype=np.float32).reshape(-1, 1)

    def __len__(self) -> int:
        return len(self.actions)

    def batch(self, indices: np.ndarray) -> Any:
        """The ``TransitionMiniBatch`` of the transitions at ``indices`` (d3rlpy's buffer order)."""
        d3rlpy = import_d3rlpy()
        return d3rlpy.dataset.TransitionMiniBatch(
            observations=self.observations[indices],
            actions=self.actions[indices],
            rewards=self.rewards[indices],
            next_observations=self.next_observations[indices],
            next_actions=self.next_actions[indices],
            terminals=self.terminals[indices],
            intervals=self.intervals[indices],
            transitions=[],
        )

    def sample(self, batch_size: int) -> Any:
        """A uniform mini-batch of ``batch_size`` transitions (with replacement, as d3rlpy samples)."""
        return self.batch(np.random.randint(len(self), size=batch_size))
