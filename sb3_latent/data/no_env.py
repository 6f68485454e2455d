"""Datasets without an env (logs of a plant or robot): an env that only carries the dataset's spaces.

Every SB3 algorithm is built on an env, but offline training never steps it (SB3 resets it once).
:class:`SpacesOnlyEnv` is that env for a dataset that records none (``OfflineData.has_env`` is
False, e.g. one made by :func:`sb3_latent.data.from_arrays` or ``sb3-latent import``): ``reset``
returns a valid observation, ``step`` raises :class:`NoEnvError`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_latent.data.errors import DatasetError

#: what to do instead of making the env of a dataset that records none
NO_ENV_HINT = (
    "pass env_id=... (the Gymnasium id of a simulator of the system; --env at the command line), or train "
    "without one (sb3-latent train --no-env: models built on data.spaces_env(), evaluated off-policy)"
)


class NoEnvError(DatasetError):
    """An env was stepped where there is none: the dataset only gave its spaces."""


class SpacesOnlyEnv(gym.Env):
    """A Gymnasium env with a dataset's spaces that resets but never steps.

    :param observation_space: the dataset's (flat) observation space, ``data.observation_space``.
    :param action_space: the dataset's action space, a bounded Box.
    :param initial_observation: what ``reset`` returns, shape ``observation_space.shape``
        (e.g. the dataset's first observation); default: zeros clipped into the space's bounds.
    :param dataset_id: named in the error ``step`` raises.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - Gymnasium's class attribute

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        initial_observation: np.ndarray | None = None,
        dataset_id: str | None = None,
    ):
        self.observation_space = observation_space
        self.action_space = action_space
        self.dataset_id = dataset_id
        if initial_observation is None:
            if not isinstance(observation_space, spaces.Box):
                raise DatasetError(f"SpacesOnlyEnv needs initial_observation for {observation_space} (not a Box).")
            zeros = np.zeros(observation_space.shape, dtype=observation_space.dtype)
            initial_observation = np.clip(zeros, observation_space.low, observation_space.high)
        self._initial = np.asarray(initial_observation, dtype=observation_space.dtype).reshape(observation_space.shape)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """The initial observation (always the same one) and an empty info dict."""
        super().reset(seed=seed)
        return self._initial.copy(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Always raises :class:`NoEnvError`: there is no system to act on."""
        raise NoEnvError(
            f"{self.dataset_id or 'This dataset'} has no env: SpacesOnlyEnv only carries its spaces, to build "
            "models. Evaluate with off-policy evaluation (sb3-latent train --no-env), or give the Gymnasium id "
            "of a simulator of the system (--env / env_id=...)."
        )
