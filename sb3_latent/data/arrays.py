"""Datasets from flat arrays: logs of a plant or robot, one row per step, no Gymnasium env.

:func:`from_arrays` finds the episodes (from the termination/truncation flags, or from explicit
episode ids), derives each step's next observation, infers the spaces when not given, checks
everything, and builds the dataset with :meth:`OfflineData.from_arrays` (which validates it).

Next observations, as in d3rlpy and D4RL's ``qlearning_dataset``: within an episode the next
observation of step ``t`` is the observation of step ``t + 1``. The last step of an episode has
none recorded, so without ``next_observations``:

- a **terminated** last step is kept; its next observation is never bootstrapped from (masked by
  the termination in every TD target) and is filled with the step's own observation (d3rlpy
  fills zeros; a copy stays inside the observation space, and is what a Minari export stores as
  the episode's final observation);
- a **truncated** last step (time limit, or the log ends) is dropped, with a warning, and the
  step before it becomes the episode's last one, truncated (it bootstraps from the dropped step's
  observation). Pass ``next_observations`` to keep every step.

A log whose last step is neither terminated nor truncated (without ``episode_ids``) is an error:
set the last step's truncation flag, or pass ``truncate_last_episode=True`` (``sb3-latent import
--truncate-last-episode``) to treat the log's end as a time limit.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_latent.data.dataset import OfflineData, check_finite
from sb3_latent.data.errors import DatasetError

ArrayLike = Any  # anything np.asarray takes: arrays, lists, pandas columns


def from_arrays(
    observations: ArrayLike,
    actions: ArrayLike,
    rewards: ArrayLike,
    terminations: ArrayLike,
    truncations: ArrayLike,
    *,
    next_observations: ArrayLike | None = None,
    episode_ids: ArrayLike | None = None,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Box | None = None,
    dataset_id: str | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    truncate_last_episode: bool = False,
) -> OfflineData:
    """A dataset from ``N`` logged steps in time order (see the module docstring for next observations).

    :param observations: (N, obs_dim) or (N, *obs_shape) (flattened), or (N,) for one dimension.
    :param actions: (N, act_dim) or (N,), in the system's units (not scaled to [-1, 1]).
    :param rewards: (N,) per-step rewards.
    :param terminations: (N,) bool or 0/1: the step reached a terminal state (no bootstrapping).
    :param truncations: (N,) bool or 0/1: the episode was cut after the step (time limit, end of log).
    :param next_observations: (N, ...) like ``observations``: every step is kept.
    :param episode_ids: (N,) a label per step (ints or strings); each episode's rows must be
        contiguous. Without them, an episode ends at every terminated or truncated step, and a
        log whose last step is neither is an error (see ``truncate_last_episode``).
    :param observation_space: default: a float32 Box of the data's per-dimension min/max (warning).
    :param action_space: a bounded Box; default: the data's per-dimension min/max (warning: SB3
        policies squash their actions into that box, so pass the true bounds when they are wider).
    :param ref_min_score: with ``ref_max_score``: episode returns of a poor and an expert policy,
        for normalized scores.
    :param truncate_last_episode: A log whose last step is neither terminated nor truncated (no
        ``episode_ids``): its last episode is treated as truncated at the end of the log instead of
        raising (``--truncate-last-episode``).
    :raises DatasetError: one line saying what to change (lengths, dtypes, shapes, NaN/inf, flags,
        episode ids, a last episode with no end flag, spaces, reference scores).
    """
    name = dataset_id or "the log"
    given = {"observations": observations, "actions": actions, "rewards": rewards,
             "terminations": terminations, "truncations": truncations,
             "next_observations": next_observations, "episode_ids": episode_ids}
    arr = _checked_arrays(name, given, ref_min_score, ref_max_score)
    term, trunc = _flags(name, "terminations", arr["terminations"]), _flags(name, "truncations", arr["truncations"])
    ends = _episode_ends(name, term, trunc, arr.get("episode_ids"), truncate_last_episode)
    obs = arr["observations"]
    next_obs, keep, trunc = _next_observations(name, obs, arr.get("next_observations"), ends, term, trunc)
    episode = np.concatenate([[0], np.cumsum(ends)[:-1]])[keep]
    episode_lengths = np.bincount(episode)
    # bounds of every row: a dropped step's observation is still the next observation of the one before
    obs_space, act_space = _spaces(name, obs, arr["actions"], observation_space, action_space)
    return OfflineData.from_arrays(
        obs[keep].reshape(int(keep.sum()), -1),
        arr["actions"][keep],
        arr["rewards"][keep],
        next_obs[keep].reshape(int(keep.sum()), -1),
        term[keep],
        trunc[keep],
        observation_space=obs_space,
        action_space=act_space,
        episode_lengths=episode_lengths[episode_lengths > 0],
        dataset_id=dataset_id,
        ref_min_score=None if ref_min_score is None else float(ref_min_score),
        ref_max_score=None if ref_max_score is None else float(ref_max_score),
        raw_observation_space=obs_space,
    )


def _checked_arrays(
    name: str, given: dict[str, ArrayLike | None], ref_min_score: float | None, ref_max_score: float | None
) -> dict[str, np.ndarray]:
    """The given arrays as numpy arrays: one row per step each, real numbers (float32), finite, matching shapes."""
    arr = {k: _as_array(name, k, v) for k, v in given.items() if v is not None}
    lengths = {k: (a.shape[0] if a.ndim else 0) for k, a in arr.items()}
    if len(set(lengths.values())) > 1:
        raise DatasetError(
            f"{name}: arrays of different lengths ({', '.join(f'{k} {n}' for k, n in lengths.items())}); "
            "every array needs one row per step."
        )
    _check_ref_scores(name, ref_min_score, ref_max_score)
    if lengths["rewards"] == 0:
        raise DatasetError(f"{name} holds no steps: give at least one logged step.")
    for key in ("observations", "actions", "rewards", "next_observations"):
        if key in arr:
            arr[key] = _numeric(name, key, arr[key], vector=key != "rewards")
    if "next_observations" in arr and arr["next_observations"].shape != arr["observations"].shape:
        raise DatasetError(
            f"{name}: next_observations have shape {arr['next_observations'].shape}, observations "
            f"{arr['observations'].shape}; they must be the same."
        )
    check_finite(name, {k: arr[k] for k in ("observations", "actions", "rewards", "next_observations") if k in arr}, "row")
    return arr


def _next_observations(
    name: str, obs: np.ndarray, next_obs: np.ndarray | None, ends: np.ndarray, term: np.ndarray, trunc: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(next observations, steps kept, truncation flags)``, as the module docstring says."""
    open_end = ends & ~term  # episodes cut short: no next observation after their last step
    keep = np.ones(len(obs), dtype=bool)
    trunc = trunc | open_end
    if next_obs is not None:
        return next_obs, keep, trunc
    next_obs = np.concatenate([obs[1:], obs[-1:]])
    next_obs[ends] = obs[ends]
    keep = ~open_end
    before = np.flatnonzero(open_end) - 1
    before = before[(before >= 0) & ~ends[np.maximum(before, 0)]]
    trunc[before] = True  # the new last step of a shortened episode: cut there, it bootstraps
    if open_end.any():
        warnings.warn(
            f"{name}: dropped the last step of each of {int(open_end.sum())} truncated episode(s) (no next "
            "observation is logged after it), as d3rlpy and D4RL do; pass next_observations to keep them.",
            UserWarning,
            stacklevel=3,  # the caller of from_arrays
        )
    if not keep.any():
        raise DatasetError(f"{name}: every episode is one truncated step, so no step has a next observation; "
                           "pass next_observations.")
    return next_obs, keep, trunc


def _as_array(name: str, key: str, value: ArrayLike) -> np.ndarray:
    try:
        return np.asarray(value)
    except ValueError as exc:  # ragged nested lists
        raise DatasetError(f"{name}: {key} is not a rectangular array ({exc}); every row needs as many values.") from None


def _numeric(name: str, key: str, arr: np.ndarray, vector: bool) -> np.ndarray:
    """``arr`` as float32: (N, ...) with a 1-D array made (N, 1) when ``vector``, else (N,)."""
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool) or np.iscomplexobj(arr):
        raise DatasetError(
            f"{name}: {key} has dtype {arr.dtype}; it must hold real numbers (one float per value)."
        )
    if vector:
        return (arr.reshape(-1, 1) if arr.ndim == 1 else arr).astype(np.float32)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DatasetError(f"{name}: {key} has shape {arr.shape}; it must be one number per step, shape (N,).")
    return arr.astype(np.float32)


def _flags(name: str, key: str, arr: np.ndarray) -> np.ndarray:
    """A flag array as bool (N,); its values must be booleans or 0/1."""
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DatasetError(f"{name}: {key} has shape {arr.shape}; it must be one flag per step, shape (N,).")
    if arr.dtype == bool:
        return arr
    ok = np.issubdtype(arr.dtype, np.number) and not np.iscomplexobj(arr)
    bad = np.flatnonzero(~np.isin(arr, (0, 1))) if ok else np.array([0])
    if len(bad):
        raise DatasetError(
            f"{name}: {key} must be True/False or 0/1, found {arr[bad[0]].item()!r} ({arr.dtype}) at row {bad[0]}."
        )
    return arr.astype(bool)


def _episode_ends(
    name: str, term: np.ndarray, trunc: np.ndarray, ids: np.ndarray | None, truncate_last: bool = False
) -> np.ndarray:
    """(N,) bool: the step is the last of its episode."""
    flagged = term | trunc
    if ids is None:
        ends = flagged.copy()
        if not ends[-1]:
            if not truncate_last:
                start = int(np.flatnonzero(ends)[-1]) + 1 if ends.any() else 0
                raise DatasetError(
                    f"{name}: the last episode (rows {start} to {len(ends) - 1}) is neither terminated nor truncated, "
                    "so the log may stop mid-episode; set the last step's truncation flag, or pass "
                    "truncate_last_episode=True (sb3-latent import: --truncate-last-episode) to treat it as truncated."
                )
            ends[-1] = True  # asked for: the log's end is a time limit
        return ends
    if ids.ndim != 1:
        raise DatasetError(f"{name}: episode_ids has shape {ids.shape}; it must be one label per step, shape (N,).")
    ends = np.append(ids[1:] != ids[:-1], True)
    starts = np.flatnonzero(np.concatenate([[True], ends[:-1]]))
    if len(starts) != len(np.unique(ids)):
        first = {}
        for s in starts:
            if ids[s] in first:
                raise DatasetError(
                    f"{name}: episode id {ids[s].item()!r} appears in two separate runs of rows (from rows {first[ids[s]]} "
                    f"and {s}); sort the rows by episode, then time."
                )
            first[ids[s]] = s
    mid = np.flatnonzero(flagged & ~ends)
    if len(mid):
        raise DatasetError(
            f"{name}: row {mid[0]} is terminated or truncated but episode {ids[mid[0]].item()!r} goes on at row "
            f"{mid[0] + 1}; fix the flags or the episode ids."
        )
    return ends


def _box(values: np.ndarray) -> spaces.Box:
    return spaces.Box(values.min(axis=0), values.max(axis=0), dtype=np.float32)


def _spaces(
    name: str, obs: np.ndarray, act: np.ndarray, observation_space: spaces.Space | None, action_space: spaces.Box | None
) -> tuple[spaces.Space, spaces.Box]:
    """The given spaces checked against the data's shapes, or Boxes of the data's bounds (with a warning)."""
    inferred = []
    if observation_space is None:
        observation_space = _box(obs)
        inferred.append("observation_space")
    elif spaces.flatdim(observation_space) != int(np.prod(obs.shape[1:])):
        raise DatasetError(
            f"{name}: observations have {int(np.prod(obs.shape[1:]))} values per step, observation_space "
            f"{observation_space} flattens to {spaces.flatdim(observation_space)}."
        )
    if action_space is None:
        if act.ndim != 2:
            raise DatasetError(f"{name}: actions have shape {act.shape}; they must be (N, act_dim) or (N,).")
        action_space = _box(act)
        constant = np.flatnonzero(action_space.low == action_space.high)
        if len(constant):
            raise DatasetError(
                f"{name}: action dimension {constant[0]} is constant ({action_space.low[constant[0]]}) in the data, "
                "so its bounds cannot be inferred; pass action_space with the true bounds."
            )
        inferred.append("action_space")
    elif isinstance(action_space, spaces.Box) and action_space.shape != act.shape[1:]:
        raise DatasetError(f"{name}: actions have shape {act.shape[1:]} per step, action_space {action_space.shape}.")
    if inferred:
        squash = (
            " SB3 policies squash their actions into that box: pass action_space (sb3-latent import: --action-low, "
            "--action-high) if the true bounds are wider." if "action_space" in inferred else ""
        )
        warnings.warn(
            f"{name}: {' and '.join(inferred)} inferred as the data's per-dimension min/max.{squash}",
            UserWarning,
            stacklevel=3,
        )
    return observation_space, action_space


def _check_ref_scores(name: str, ref_min_score: float | None, ref_max_score: float | None) -> None:
    if (ref_min_score is None) != (ref_max_score is None):
        raise DatasetError(
            f"{name}: give both ref_min_score and ref_max_score (a poor and an expert policy's return) or neither; "
            "without an env neither can be measured."
        )
    if ref_min_score is not None and float(ref_min_score) == float(ref_max_score):  # type: ignore[arg-type]
        raise DatasetError(f"{name}: ref_min_score and ref_max_score are both {ref_min_score}; they must differ.")
