"""Recorded rollouts: what the agent saw, did and got, step by step.

Their Monte-Carlo returns are :func:`sb3_latent.evaluation.discounted_returns` (importable from here as before).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sb3_latent.evaluation import discounted_returns, tail_weights

__all__ = ["Episode", "TransitionRecorder", "discounted_returns", "record_rollouts", "tail_weights"]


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
