"""Minari datasets as flat transition arrays (opening them by id: :mod:`sb3_latent.data.minari_io`).

A Minari episode of ``T`` steps stores ``T + 1`` observations and ``T`` actions, rewards,
terminations and truncations. :meth:`OfflineData.from_minari` turns every episode into ``T``
transitions ``(s_t, a_t, r_t, s_{t+1}, terminated_t, truncated_t)`` and concatenates them, with
one NumPy operation per episode and field (never one per transition).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_latent.data.errors import DatasetError
from sb3_latent.data.no_env import NO_ENV_HINT, SpacesOnlyEnv
from sb3_latent.data.scores import normalized_score
from sb3_latent.data.spaces import (
    bounded_box_problem,
    boxes_match,
    flat_observation_space,
    flatten_batch,
    flatten_env,
    scale_action,
)

if TYPE_CHECKING:  # pragma: no cover
    import minari

    from sb3_latent.data.buffer import OfflineReplayBuffer

# ----------------------------------------------------------------------------------------------
# The dataset
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class OfflineData:
    """Flat transitions of a dataset, ready for a replay buffer.

    Shapes: ``observations``/``next_observations`` (N, obs_dim) float32, flattened when the env
    has Dict/Tuple observations; ``actions`` (N, act_dim) float32 in env units; ``rewards``
    (N,) float32; ``terminations``/``truncations`` (N,) bool. A truncated step that is not
    terminal bootstraps from ``next_observations`` (a time limit is not a terminal state).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    observation_space: spaces.Box
    action_space: spaces.Box
    episode_lengths: np.ndarray
    dataset_id: str | None = None
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    #: the env's own observation space (e.g. a Dict) before flattening
    raw_observation_space: spaces.Space | None = None
    env_spec: Any = None
    eval_env_spec: Any = None
    #: rewards here are ``raw_reward * reward_scale + reward_shift``
    reward_scale: float = 1.0
    reward_shift: float = 0.0
    _stats: dict = field(default_factory=dict, repr=False)

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminations: np.ndarray,
        truncations: np.ndarray,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        episode_lengths: np.ndarray | None = None,
        **metadata: Any,
    ) -> OfflineData:
        """Build and validate a dataset from flat arrays (observations already flattened)."""
        check_action_space(action_space)
        obs_space = flat_observation_space(observation_space)
        n = len(rewards)
        if n == 0:
            raise DatasetError(
                f"{metadata.get('dataset_id') or 'The dataset'} holds no transitions: record or download a non-empty dataset."
            )
        if episode_lengths is None:
            ends = np.flatnonzero(np.asarray(terminations) | np.asarray(truncations))
            if n and (not len(ends) or ends[-1] != n - 1):
                ends = np.append(ends, n - 1)
            episode_lengths = np.diff(np.concatenate([[-1], ends]))
        data = cls(
            observations=np.asarray(observations, dtype=np.float32).reshape(n, -1),
            actions=np.asarray(actions, dtype=np.float32).reshape(n, -1),
            rewards=np.asarray(rewards, dtype=np.float32).reshape(n),
            next_observations=np.asarray(next_observations, dtype=np.float32).reshape(n, -1),
            terminations=np.asarray(terminations, dtype=bool).reshape(n),
            truncations=np.asarray(truncations, dtype=bool).reshape(n),
            observation_space=obs_space,
            action_space=action_space,  # type: ignore[arg-type]
            episode_lengths=np.asarray(episode_lengths, dtype=np.int64),
            **metadata,
        )
        data.validate()
        return data

    @classmethod
    def from_minari(cls, dataset: minari.MinariDataset) -> OfflineData:
        """Flatten every episode of a Minari dataset into transitions."""
        obs_space = dataset.observation_space
        action_space = dataset.action_space
        check_action_space(action_space, dataset.spec.dataset_id)
        fields: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next_obs", "act", "rew", "term", "trunc")}
        lengths = []
        storage = dataset.storage
        for ep in storage.get_episodes(dataset.episode_indices):
            obs = flatten_batch(obs_space, ep["observations"])  # (T + 1, obs_dim)
            t = len(ep["rewards"])
            if obs.shape[0] != t + 1:
                raise DatasetError(
                    f"Episode {ep['id']} of {dataset.spec.dataset_id} has {obs.shape[0]} observations "
                    f"for {t} steps; Minari episodes must hold one more observation than actions."
                )
            fields["obs"].append(obs[:-1])
            fields["next_obs"].append(obs[1:])
            fields["act"].append(np.asarray(ep["actions"], dtype=np.float32).reshape(t, -1))
            fields["rew"].append(np.asarray(ep["rewards"], dtype=np.float32))
            fields["term"].append(np.asarray(ep["terminations"], dtype=bool))
            fields["trunc"].append(np.asarray(ep["truncations"], dtype=bool))
            lengths.append(t)
        if not lengths or sum(lengths) == 0:
            raise DatasetError(f"Dataset {dataset.spec.dataset_id} holds no transitions.")
        meta = storage.metadata
        cat = np.concatenate
        return cls.from_arrays(
            cat(fields["obs"]),
            cat(fields["act"]),
            cat(fields["rew"]),
            cat(fields["next_obs"]),
            cat(fields["term"]),
            cat(fields["trunc"]),
            observation_space=obs_space,
            action_space=action_space,
            episode_lengths=np.asarray(lengths),
            dataset_id=dataset.spec.dataset_id,
            ref_min_score=meta.get("ref_min_score"),
            ref_max_score=meta.get("ref_max_score"),
            raw_observation_space=obs_space,
            env_spec=dataset.spec.env_spec,
            eval_env_spec=recorded_eval_env_spec(meta),
        )

    # -- checks ---------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`DatasetError` for empty data, NaN/inf, or actions outside the action space."""
        name = self.dataset_id or "the dataset"
        if len(self) == 0:
            raise DatasetError(f"{name} holds no transitions: record or download a non-empty dataset.")
        check_finite(name, {k: getattr(self, k) for k in ("observations", "actions", "rewards", "next_observations")})
        low, high = self.action_space.low, self.action_space.high
        tol = 1e-5 * np.maximum(1.0, np.abs(high - low))
        outside = (self.actions < low - tol) | (self.actions > high + tol)
        if outside.any():
            i = int(np.nonzero(outside.any(axis=1))[0][0])
            raise DatasetError(
                f"{name}: {int(outside.any(axis=1).sum())} actions lie outside the action space "
                f"[{low}, {high}] (first at transition {i}: {self.actions[i]}). Clip them to the space "
                "(np.clip(actions, low, high)) or declare the space the behaviour policy really used."
            )
        if self.episode_lengths.sum() != len(self):
            raise DatasetError(f"{name}: episode lengths sum to {self.episode_lengths.sum()}, not {len(self)}.")

    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space, what: str = "env") -> None:
        """Raise :class:`DatasetError` unless an env/model with these spaces can use this data."""
        _check_spaces(observation_space, action_space, self.observation_space, self.action_space, self.dataset_id, what)

    # -- views ----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(len(self.episode_lengths))

    @property
    def episode_starts(self) -> np.ndarray:
        """Index of the first transition of each episode, (n_episodes,)."""
        return np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]]).astype(np.int64)

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of each episode in the stored reward units, (n_episodes,)."""
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts) if len(self) else np.zeros(0)

    @property
    def obs_mean(self) -> np.ndarray:
        if "mean" not in self._stats:
            self._stats["mean"] = self.observations.mean(axis=0, dtype=np.float64).astype(np.float32)
        return self._stats["mean"]

    @property
    def obs_std(self) -> np.ndarray:
        """Per-dimension std of the observations, floored at 1e-3 so constant dims stay finite."""
        if "std" not in self._stats:
            std = self.observations.std(axis=0, dtype=np.float64)
            self._stats["std"] = np.maximum(std, 1e-3).astype(np.float32)
        return self._stats["std"]

    def scaled_actions(self) -> np.ndarray:
        """Actions mapped to [-1, 1] as SB3's ``policy.scale_action`` maps them, (N, act_dim)."""
        return scale_action(self.action_space, self.actions).astype(np.float32)

    @property
    def dones(self) -> np.ndarray:
        """SB3's ``dones``: the episode ended here, by termination or truncation."""
        return self.terminations | self.truncations

    @property
    def timeouts(self) -> np.ndarray:
        """SB3's ``timeouts``: ended by truncation only, so the target still bootstraps."""
        return self.truncations & ~self.terminations

    # -- derived datasets -------------------------------------------------------------------------
    def with_rewards(self, scale: float = 1.0, shift: float = 0.0) -> OfflineData:
        """A copy whose rewards are ``r * scale + shift`` (the change is recorded on the copy)."""
        return dataclasses.replace(
            self,
            rewards=(self.rewards * np.float32(scale) + np.float32(shift)).astype(np.float32),
            reward_scale=self.reward_scale * scale,
            reward_shift=self.reward_shift * scale + shift,
            _stats=dict(self._stats),
        )

    def return_span_scale(self, target_span: float = 1000.0) -> float:
        """Reward scale making episode returns span ``target_span`` (Diffusion-QL/DQS locomotion)."""
        returns = self.episode_returns()
        span = float(returns.max() - returns.min()) if len(returns) > 1 else 0.0
        return target_span / span if span > 1e-8 else 1.0

    # -- scores and envs ------------------------------------------------------------------------
    @property
    def has_ref_scores(self) -> bool:
        return self.ref_min_score is not None and self.ref_max_score is not None

    def normalized_score(self, returns: float | np.ndarray) -> np.ndarray:
        """D4RL's normalized score ``100 * (R - ref_min) / (ref_max - ref_min)`` of raw env returns."""
        if not self.has_ref_scores:
            raise ValueError(
                f"{self.dataset_id or 'This dataset'} has no ref_min_score/ref_max_score, so no normalized "
                "score exists. Record it with reference scores (sb3-latent collect --ref-min-score/--ref-max-score, "
                "or --ref-episodes to measure them) or report raw returns."
            )
        return normalized_score(returns, self.ref_min_score, self.ref_max_score)  # type: ignore[arg-type]

    @property
    def has_env(self) -> bool:
        """Whether the dataset records an env spec (one to evaluate on); False for imported logs."""
        return self.env_spec is not None or self.eval_env_spec is not None

    def spaces_env(self) -> gym.Env:
        """A :class:`~sb3_latent.data.SpacesOnlyEnv` with this data's spaces: builds any SB3 model, never steps."""
        return SpacesOnlyEnv(self.observation_space, self.action_space, self.observations[0], self.dataset_id)

    def make_env(self, eval_env: bool = True, env_id: str | None = None, **kwargs: Any) -> gym.Env:
        """The env to evaluate on: the dataset's eval env (or ``env_id``), Dict observations flattened.

        The observations of the returned env are flattened exactly as the dataset's, so a policy
        trained on this data acts in it unchanged (see :func:`dataset_env`, which builds it
        without loading the data).
        """
        spec = (self.eval_env_spec if eval_env else None) or self.env_spec
        recorded = functools.partial(gym.make, spec) if spec is not None else None
        return env_for_data(recorded, env_id, self.observation_space, self.action_space, self.dataset_id, **kwargs)

    def normalization_policy_kwargs(self, **policy_kwargs: Any) -> dict[str, Any]:
        """SB3 ``policy_kwargs`` whose features extractor z-scores observations with this data's stats."""
        from sb3_latent.data.normalization import normalization_policy_kwargs

        return normalization_policy_kwargs(self, **policy_kwargs)

    def to_replay_buffer(
        self,
        device: str = "auto",
        actions: np.ndarray | None = None,
        action_space: spaces.Box | None = None,
    ) -> OfflineReplayBuffer:
        """An SB3 replay buffer holding exactly these transitions (see :class:`OfflineReplayBuffer`).

        :param actions: replacement actions (N, k) in units of ``action_space``, e.g. CVAE latents
            for a policy acting in a latent space; by default the dataset's own actions.
        """
        from sb3_latent.data.buffer import OfflineReplayBuffer

        return OfflineReplayBuffer.from_data(self, device=device, actions=actions, action_space=action_space)


def recorded_eval_env_spec(metadata: Mapping[str, Any]) -> gym.envs.registration.EnvSpec | None:
    """The evaluation env's spec a Minari dataset records (``dataset.storage.metadata``), or None.

    Minari reads it in ``recover_environment(eval_env=True)`` but has no public property for it; this reads
    the metadata's ``eval_env_spec`` as Minari does (dropping the keys of older Gymnasium specs).
    """
    text = metadata.get("eval_env_spec")
    if text is None:
        return None
    spec = json.loads(text)
    for key in ("apply_api_compatibility", "autoreset"):  # Gymnasium < 1.0's, which Minari drops too
        spec.pop(key, None)
    return gym.envs.registration.EnvSpec.from_json(json.dumps(spec))


def check_finite(name: str, arrays: dict[str, np.ndarray], unit: str = "transition") -> None:
    """Raise :class:`DatasetError` naming the first array of ``arrays`` (first axis: ``unit``s) with NaN/inf."""
    for key, arr in arrays.items():
        bad = ~np.isfinite(arr)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            raise DatasetError(
                f"{name} has {bad.sum()} NaN/inf values in {key} (first at {unit} {rows[0]}, "
                f"{len(rows)} {unit}s affected). Clean or drop those episodes before training."
            )


def check_action_space(action_space: spaces.Space, dataset_id: str | None = None) -> None:
    """Raise :class:`DatasetError` unless ``action_space`` is a Box with finite bounds."""
    problem = bounded_box_problem(action_space)
    if problem == "not a Box":
        raise DatasetError(
            f"{dataset_id or 'The dataset'} has action space {action_space}; PLAS and DQS need continuous "
            "Box actions. Discrete-action datasets need a discrete-action offline method instead."
        )
    if problem is not None:
        raise DatasetError(
            f"{dataset_id or 'The dataset'} has an unbounded action space {action_space}; SB3 scales actions "
            "to [-1, 1] and needs finite bounds. Declare the bounds the behaviour policy used."
        )


def _check_spaces(
    observation_space: spaces.Space,
    action_space: spaces.Space,
    data_observation_space: spaces.Box,
    data_action_space: spaces.Box,
    dataset_id: str | None,
    what: str = "env",
) -> None:
    """Raise :class:`DatasetError` unless an env/model with the first two spaces can use data with the last two.

    Observations must have as many dims as the data's (flat) ones; actions must be the same Box.
    """
    obs_dim = spaces.flatdim(observation_space)
    msgs = []
    if obs_dim != data_observation_space.shape[0]:
        msgs.append(
            f"observations: the {what} has {obs_dim} dims ({observation_space}), the dataset "
            f"{data_observation_space.shape[0]}"
        )
    if not isinstance(action_space, spaces.Box):
        msgs.append(f"actions: the {what} has {action_space}, sb3-latent needs a Box")
    elif not boxes_match(action_space, data_action_space):
        msgs.append(f"actions: the {what} has {action_space}, the dataset {data_action_space}")
    if msgs:
        raise DatasetError(
            f"The {what}'s spaces do not match {dataset_id or 'the dataset'}: " + "; ".join(msgs)
            + ". Build the env with data.make_env() (it flattens Dict observations) or use the env id the "
            "dataset was recorded on."
        )


def env_for_data(
    recorded: Callable[..., gym.Env] | None,
    env_id: str | None,
    data_observation_space: spaces.Box,
    data_action_space: spaces.Box,
    dataset_id: str | None,
    **kwargs: Any,
) -> gym.Env:
    """``gym.make(env_id)``, else the recorded env ``recorded(**kwargs)``; flattened and checked against the data."""
    if env_id is not None:
        env = gym.make(env_id, **kwargs)
    elif recorded is None:
        raise DatasetError(f"{dataset_id or 'This dataset'} records no environment; {NO_ENV_HINT}.")
    else:
        env = recorded(**kwargs)
    env = flatten_env(env)
    try:
        _check_spaces(env.observation_space, env.action_space, data_observation_space, data_action_space, dataset_id)
    except DatasetError:
        env.close()
        raise
    return env
