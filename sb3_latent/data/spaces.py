"""Observation flattening, action (un)scaling and the action-space checks, the one home of each.

Flattening is identical to ``gymnasium.spaces.flatten`` (and so to
``gymnasium.wrappers.FlattenObservation``): Dict and Tuple sub-spaces are concatenated in the
space's own key order, Discrete and MultiDiscrete become one-hot vectors, Box and MultiBinary
are raveled. Scaling maps a bounded Box to [-1, 1] as SB3's ``policy.scale_action`` does, so the
checks are :func:`bounded_box_problem` (can it be scaled?) and :func:`boxes_match` (the same Box?);
callers raise their own error type with their own advice.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_latent.data.errors import DatasetError


def bounded_box_problem(space: spaces.Space) -> str | None:
    """Why actions of ``space`` cannot be scaled to [-1, 1]: ``"not a Box"``, ``"unbounded"``, or None when they can."""
    if not isinstance(space, spaces.Box):
        return "not a Box"
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        return "unbounded"
    return None


def boxes_match(a: spaces.Space, b: spaces.Space) -> bool:
    """Whether ``a`` and ``b`` are Boxes of one shape with the same bounds (up to ``np.allclose``)."""
    return (
        isinstance(a, spaces.Box)
        and isinstance(b, spaces.Box)
        and a.shape == b.shape
        and bool(np.allclose(a.low, b.low) and np.allclose(a.high, b.high))
    )


def needs_flattening(space: spaces.Space) -> bool:
    """Whether observations of ``space`` must be flattened to be vectors (anything but a 1-D Box)."""
    return not (isinstance(space, spaces.Box) and len(space.shape) == 1)


def flat_observation_space(space: spaces.Space) -> spaces.Box:
    """The float32 Box of shape (flatdim,) that :func:`flatten_batch` maps ``space`` into."""
    flat = spaces.flatten_space(space) if needs_flattening(space) else space
    assert isinstance(flat, spaces.Box)
    return spaces.Box(flat.low.astype(np.float32), flat.high.astype(np.float32), dtype=np.float32)


def flatten_batch(space: spaces.Space, batch: Any) -> np.ndarray:
    """Flatten a batch of ``n`` observations of ``space`` to (n, flatdim) float32.

    Equal element by element to stacking ``gymnasium.spaces.flatten`` of each observation, with
    one NumPy operation per sub-space instead of one per observation.
    """
    if isinstance(space, (spaces.Box, spaces.MultiBinary)):
        arr = np.asarray(batch)
        return arr.reshape(arr.shape[0], -1).astype(np.float32, copy=False)
    if isinstance(space, spaces.Discrete):
        idx = np.asarray(batch, dtype=np.int64).reshape(-1) - int(space.start)
        out = np.zeros((idx.shape[0], int(space.n)), dtype=np.float32)
        out[np.arange(idx.shape[0]), idx] = 1.0
        return out
    if isinstance(space, spaces.MultiDiscrete):
        arr = np.asarray(batch, dtype=np.int64).reshape(np.asarray(batch).shape[0], -1)
        nvec, start = space.nvec.reshape(-1), space.start.reshape(-1)
        offsets = np.concatenate([[0], np.cumsum(nvec)[:-1]])
        out = np.zeros((arr.shape[0], int(nvec.sum())), dtype=np.float32)
        rows = np.repeat(np.arange(arr.shape[0]), arr.shape[1])
        out[rows, (arr - start + offsets).reshape(-1)] = 1.0
        return out
    if isinstance(space, spaces.Dict):
        return np.concatenate([flatten_batch(sub, batch[key]) for key, sub in space.spaces.items()], axis=1)
    if isinstance(space, spaces.Tuple):
        return np.concatenate([flatten_batch(sub, part) for sub, part in zip(space.spaces, batch, strict=False)], axis=1)
    raise DatasetError(
        f"Observation space {space} cannot be flattened into a vector; sb3-latent supports Box, "
        "Discrete, MultiDiscrete, MultiBinary and Dict/Tuple of those."
    )


def flatten_observations(space: spaces.Space, observation: Any) -> tuple[np.ndarray, bool]:
    """One observation of ``space`` or a batch of them -> ((n, flatdim) float32, whether it was one).

    A 1-D Box observation is one when it is 1-D; a Dict one is a batch when it is a dict outside
    the space (one leading batch dimension on every entry).
    """
    if not needs_flattening(space):
        obs = np.asarray(observation, dtype=np.float32)
        return obs.reshape(-1, spaces.flatdim(space)), obs.ndim == 1
    if space.contains(observation) or not isinstance(observation, dict):
        return spaces.flatten(space, observation).astype(np.float32).reshape(1, -1), True
    return flatten_batch(space, observation), False


def flatten_env(env: gym.Env) -> gym.Env:
    """``env`` with ``FlattenObservation`` around it unless its observations are already vectors."""
    return gym.wrappers.FlattenObservation(env) if needs_flattening(env.observation_space) else env


def scale_action(space: spaces.Box, action: np.ndarray) -> np.ndarray:
    """Actions (..., act_dim) in ``space``'s units -> [-1, 1], computed in the dtype of the inputs."""
    low, high = space.low, space.high
    return 2.0 * (np.asarray(action) - low) / (high - low) - 1.0


def unscale_action(space: spaces.Box, scaled: np.ndarray) -> np.ndarray:
    """Actions (..., act_dim) in [-1, 1] -> ``space``'s units, clipped to its bounds, in its dtype.

    Computed in float64, so the bounds are hit exactly before the cast.
    """
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    action = low + 0.5 * (np.asarray(scaled, dtype=np.float64) + 1.0) * (high - low)
    return np.clip(action, low, high).astype(space.dtype)
