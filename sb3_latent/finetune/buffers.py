"""The fine-tuning replay buffer: the dataset's transitions first, the online ones appended after them."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_latent.plas.buffers import LatentReplayBuffer, LatentReplayBufferSamples

#: ``(observations, buffer actions)`` -> the env actions they decode to, both (n, dim) and scaled to [-1, 1]
EnvActionFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class MixedReplayBuffer(ReplayBuffer):
    """An SB3 :class:`ReplayBuffer` whose first ``n_offline`` slots hold a dataset, never overwritten.

    Online transitions go to the slots after the dataset through SB3's own :meth:`add` (timeouts
    from ``infos[i]["TimeLimit.truncated"]``, ``handle_timeout_termination`` on); once the online
    part is full it is a ring of its own, so the oldest *online* transitions are replaced first.

    Sampling (:meth:`sample`): with ``offline_fraction=None`` uniformly over everything held (the
    dataset simply seeds the buffer); with ``offline_fraction=f`` every batch takes
    ``round(f * batch_size)`` transitions from the dataset and the rest from the online part
    (symmetric sampling, Ball et al. 2023, RLPD, https://arxiv.org/abs/2302.02948, uses 0.5); all
    from the dataset while nothing was collected yet.

    A PLAS buffer (:class:`~sb3_latent.plas.buffers.LatentReplayBuffer`, with the dataset's own
    actions next to the latents) keeps ``env_actions`` too: for new transitions they are
    ``env_action_fn(obs, latent)``, the action the latent decoded to, so samples carry them as the
    reference PLAS update needs.

    :param offline: the dataset as a full SB3 buffer (``data.to_replay_buffer()``, ``env.latent_buffer(data)``).
    :param online_capacity: room for this many online transitions (the fine-tuning budget).
    :param offline_fraction: share of every batch drawn from the dataset, in [0, 1]; None: uniform.
    :param reward_scale: new rewards are stored as ``reward * reward_scale + reward_shift``, the
        transform the dataset's rewards had (``OfflineData.with_rewards``).
    :param env_action_fn: decodes buffer actions into env actions (needed when ``offline`` keeps them).
    """

    def __init__(
        self,
        offline: ReplayBuffer,
        online_capacity: int,
        device: th.device | str = "auto",
        offline_fraction: float | None = None,
        reward_scale: float = 1.0,
        reward_shift: float = 0.0,
        env_action_fn: EnvActionFn | None = None,
    ):
        if online_capacity < 1:
            raise ValueError(f"online_capacity must be >= 1, got {online_capacity}")
        if offline_fraction is not None and not 0.0 <= offline_fraction <= 1.0:
            raise ValueError(f"offline_fraction must be in [0, 1] (or None: uniform), got {offline_fraction}")
        if offline.n_envs != 1:
            raise ValueError(f"the offline buffer must have n_envs=1, got {offline.n_envs}")
        n_offline = offline.buffer_size if offline.full else offline.pos
        # SB3's own constructor, add and _get_samples by name: MixedLatentReplayBuffer's MRO holds the fixed-size
        # OfflineReplayBuffer, whose add() refuses new transitions
        ReplayBuffer.__init__(
            self,
            n_offline + online_capacity, offline.observation_space, offline.action_space, device=device, n_envs=1,
            optimize_memory_usage=False, handle_timeout_termination=True,
        )  # fmt: skip
        self.n_offline, self.offline_fraction = n_offline, offline_fraction
        self.reward_scale, self.reward_shift = float(reward_scale), float(reward_shift)
        for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            getattr(self, name)[:n_offline] = getattr(offline, name)[:n_offline]
        self.env_actions: np.ndarray | None = None
        offline_env_actions = getattr(offline, "env_actions", None)
        if offline_env_actions is not None:
            if env_action_fn is None:
                raise ValueError("the offline buffer keeps env_actions: pass env_action_fn to decode the new ones")
            self.env_actions = np.zeros((self.buffer_size, 1, offline_env_actions.shape[-1]), dtype=np.float32)
            self.env_actions[:n_offline] = offline_env_actions[:n_offline]
        self.env_action_fn = env_action_fn
        self.score_fn = getattr(offline, "score_fn", None)
        self.pos = n_offline

    @property
    def online_capacity(self) -> int:
        return self.buffer_size - self.n_offline

    @property
    def n_online(self) -> int:
        """Online transitions held (at most :attr:`online_capacity`)."""
        return self.online_capacity if self.full else self.pos - self.n_offline

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``add`` (one row per env of the VecEnv), the reward transformed, wrapping inside the online part."""
        if self.env_actions is not None:
            assert self.env_action_fn is not None
            self.env_actions[self.pos] = self.env_action_fn(np.asarray(obs).reshape(1, -1), np.asarray(action).reshape(1, -1))
        reward = np.asarray(reward, dtype=np.float32) * self.reward_scale + self.reward_shift
        ReplayBuffer.add(self, obs, next_obs, action, reward, done, infos)
        if self.pos == 0:  # SB3 wrapped to the start, which is the dataset's
            self.pos = self.n_offline

    def extend(self, transitions: Mapping[str, np.ndarray], env_actions: np.ndarray | None = None) -> None:
        """Append online transitions at once (a resumed run's own, from its journal), rewards raw.

        ``transitions`` holds ``observations``, ``actions`` (buffer units), ``rewards``,
        ``next_observations``, ``terminations`` and ``truncations``, one row each. Only into an
        empty online part, with room for all of them. ``env_actions`` (scaled to [-1, 1]): the env
        actions taken, kept as they are; None: ``env_action_fn`` of the actions (a buffer keeping
        env actions), right while the decoder is the one they were taken with.
        """
        n = len(transitions["rewards"])
        if self.n_online or n > self.online_capacity:
            raise ValueError(f"extend() fills an empty online part of {self.online_capacity}; it holds {self.n_online}, got {n}")
        rows = slice(self.n_offline, self.n_offline + n)
        actions = np.asarray(transitions["actions"], dtype=np.float32).reshape(n, -1)
        self.observations[rows, 0] = np.asarray(transitions["observations"]).reshape(n, -1)
        self.next_observations[rows, 0] = np.asarray(transitions["next_observations"]).reshape(n, -1)
        self.actions[rows, 0] = actions
        self.rewards[rows, 0] = np.asarray(transitions["rewards"], dtype=np.float32) * self.reward_scale + self.reward_shift
        terminations = np.asarray(transitions["terminations"], bool)
        truncations = np.asarray(transitions["truncations"], bool)
        self.dones[rows, 0] = terminations | truncations
        self.timeouts[rows, 0] = truncations & ~terminations
        if self.env_actions is not None and n:
            if env_actions is not None:
                self.env_actions[rows, 0] = np.asarray(env_actions, dtype=np.float32).reshape(n, -1)
            else:
                assert self.env_action_fn is not None
                self.env_actions[rows, 0] = self.env_action_fn(self.observations[rows, 0], actions)
        self.pos = self.n_offline + n
        if self.pos == self.buffer_size:
            self.pos, self.full = self.n_offline, True

    def sample_indices(self, batch_size: int) -> np.ndarray:
        """Row indices of one batch (see the class docstring for the two modes)."""
        n_online = self.n_online
        if self.offline_fraction is None or n_online == 0 or self.n_offline == 0:
            high = self.n_offline + n_online
            return np.random.randint(0, high, size=batch_size)
        n_off = int(round(batch_size * self.offline_fraction))
        offline = np.random.randint(0, self.n_offline, size=n_off)
        online = self.n_offline + np.random.randint(0, n_online, size=batch_size - n_off)
        return np.concatenate([offline, online])

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:  # type: ignore[override]
        return self._get_samples(self.sample_indices(batch_size), env=env)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        samples = ReplayBuffer._get_samples(self, batch_inds, env)
        if self.env_actions is None:
            return samples
        env_actions = self.to_torch(self.env_actions[batch_inds, 0])
        return LatentReplayBufferSamples(**samples._asdict(), env_actions=env_actions)  # type: ignore[return-value]


class MixedLatentReplayBuffer(MixedReplayBuffer, LatentReplayBuffer):
    """A :class:`MixedReplayBuffer` of PLAS latents: also a ``LatentReplayBuffer``, which PLAS's reference update asks for."""


def mixed_replay_buffer(offline: ReplayBuffer, online_capacity: int, **kwargs: Any) -> MixedReplayBuffer:
    """The :class:`MixedReplayBuffer` for ``offline`` (:class:`MixedLatentReplayBuffer` when it keeps env actions)."""
    latent = getattr(offline, "env_actions", None) is not None
    return (MixedLatentReplayBuffer if latent else MixedReplayBuffer)(offline, online_capacity, **kwargs)
