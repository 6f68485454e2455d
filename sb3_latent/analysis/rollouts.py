"""Monte-Carlo returns and recorded rollouts: what the agent saw, did and got, step by step."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np


def discounted_returns(
    rewards: Sequence[float] | np.ndarray, gamma: float, terminated: bool = True, tail_value: float = 0.0
) -> np.ndarray:
    """Monte-Carlo returns ``G_t = sum_{k>=t} gamma^(k-t) r_k`` of one episode of T rewards.

    An episode that ``terminated`` has nothing after its last step (G_T = 0). One cut by a time
    limit (``terminated=False``) would have gone on: ``tail_value`` stands for the value of its
    final state, ``G_T = tail_value`` (0 by default: then G_t is biased low by
    ``gamma^(T-t) V(s_T)``, see :func:`tail_weights`).
    """
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    out = np.empty_like(r)
    g = 0.0 if terminated else float(tail_value)
    for t in range(len(r) - 1, -1, -1):
        g = r[t] + gamma * g
        out[t] = g
    return out


def tail_weights(length: int, gamma: float) -> np.ndarray:
    """``gamma^(T-t)`` for t = 0..T-1: the weight in G_t of what a truncated episode did not see."""
    return gamma ** (length - np.arange(length, dtype=np.float64))


@dataclass
class Episode:
    """One recorded episode: what the agent saw, did (in the model's action units) and got."""

    observations: np.ndarray  # (T, obs_dim)
    actions: np.ndarray  # (T, action_dim), the actions given to env.step (PLAS: latents)
    rewards: np.ndarray  # (T,)
    terminated: bool
    truncated: bool

    def __len__(self) -> int:
        return len(self.rewards)


class TransitionRecorder(gym.Wrapper):
    """Records every (observation, action, reward) and how each episode ended; changes nothing.

    Put it outermost (around PLAS's :class:`~sb3_latent.plas.LatentActionWrapper`) to record the
    actions in the model's own units, the ones its critic judges.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episodes: list[Episode] = []
        self._obs: Any = None
        self._current: tuple[list, list, list] = ([], [], [])

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._obs, self._current = obs, ([], [], [])
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        observations, actions, rewards = self._current
        observations.append(np.asarray(self._obs, dtype=np.float32).reshape(-1))
        actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        rewards.append(float(reward))
        self._obs = obs
        if terminated or truncated:
            self.episodes.append(
                Episode(
                    np.stack(observations), np.stack(actions), np.asarray(rewards), bool(terminated), bool(truncated)
                )
            )
            self._current = ([], [], [])
        return obs, reward, terminated, truncated, info


def record_rollouts(
    model: Any, env: gym.Env, n_episodes: int, deterministic: bool = True, seed: int = 0, score_fn: Any = None
) -> tuple[list[Episode], Any]:
    """Roll ``model`` out for ``n_episodes`` with :func:`sb3_latent.evaluation.evaluate`, recording each step.

    :return: the recorded episodes and the :class:`~sb3_latent.evaluation.EvalResult`.
    """
    from sb3_latent.evaluation import evaluate

    recorder = TransitionRecorder(env)
    result = evaluate(model, recorder, n_episodes, deterministic, score_fn, seed=seed)
    episodes = recorder.episodes[:n_episodes]
    assert len(episodes) == n_episodes, "every evaluated episode is recorded"
    return episodes, result
