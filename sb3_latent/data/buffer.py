"""An SB3 replay buffer that holds a whole offline dataset and samples it on the device."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecNormalize

from sb3_latent.data.scores import make_score_fn
from sb3_latent.data.spaces import scale_action

if TYPE_CHECKING:  # pragma: no cover
    from sb3_latent.data.dataset import OfflineData


class OfflineReplayBuffer(ReplayBuffer):
    """A full :class:`~stable_baselines3.common.buffers.ReplayBuffer` of exactly ``len(data)`` transitions.

    The NumPy arrays have SB3's layout ``(buffer_size, n_envs=1, dim)`` and semantics (actions
    scaled to [-1, 1]; ``dones = terminations | truncations``; ``timeouts = truncations &
    ~terminations``), so SB3 code reading them works unchanged. :meth:`sample` differs only in
    speed: it indexes torch tensors made once on the buffer's device (on CPU they share the NumPy
    memory), so no batch is rebuilt from NumPy per gradient step. The returned ``dones`` are
    ``dones * (1 - timeouts)`` as SB3 returns them: a truncated step bootstraps.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
    ):
        # optimize_memory_usage stays False: with concatenated episodes it would read the next
        # episode's first observation as the successor of a truncated last step.
        super().__init__(
            buffer_size, observation_space, action_space, device=device, n_envs=1, optimize_memory_usage=False
        )
        self._tensors: dict[str, th.Tensor] = {}
        #: raw env returns -> normalized scores, for evaluations of models trained on this buffer
        self.score_fn: Callable[[np.ndarray], np.ndarray] | None = None

    @classmethod
    def from_data(
        cls,
        data: OfflineData,
        device: th.device | str = "auto",
        actions: np.ndarray | None = None,
        action_space: spaces.Box | None = None,
    ) -> OfflineReplayBuffer:
        """Copy ``data`` in with one vectorised assignment per field.

        :param actions: replacement actions (N, k) in units of ``action_space`` (e.g. CVAE latents);
            default: the dataset's actions in units of ``data.action_space``.
        """
        if actions is None:
            actions, action_space = data.actions, data.action_space
        elif action_space is None:
            raise ValueError("Replacement actions need the action_space they live in (to scale them to [-1, 1]).")
        assert action_space is not None
        actions = np.asarray(actions, dtype=np.float32).reshape(len(data), -1)
        if actions.shape[1] != int(np.prod(action_space.shape)):
            raise ValueError(f"actions have {actions.shape[1]} dims, action_space {action_space} has {action_space.shape}")
        buffer = cls(len(data), data.observation_space, action_space, device=device)
        buffer.observations[:, 0] = data.observations
        buffer.next_observations[:, 0] = data.next_observations
        buffer.actions[:, 0] = scale_action(action_space, actions)
        buffer.rewards[:, 0] = data.rewards
        buffer.dones[:, 0] = data.dones
        buffer.timeouts[:, 0] = data.timeouts
        buffer.pos, buffer.full = 0, True
        buffer.score_fn = make_score_fn(data.ref_min_score, data.ref_max_score)
        buffer.refresh_tensors()
        return buffer

    def refresh_tensors(self) -> None:
        """(Re)build the device tensors from the NumPy arrays (call after editing the arrays).

        Their keys are the field names of the samples :meth:`sample` returns (a subclass adding a
        tensor adds a field).
        """
        n = self.buffer_size

        def tensor(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array.reshape(n, -1), device=self.device)

        self._tensors = {
            "observations": tensor(self.observations),
            "actions": tensor(self.actions),
            "next_observations": tensor(self.next_observations),
            "dones": tensor(self.dones * (1.0 - self.timeouts)).float(),
            "rewards": tensor(self.rewards),
        }

    def add(self, *args, **kwargs) -> None:  # type: ignore[override]
        raise RuntimeError(
            "An OfflineReplayBuffer is the fixed dataset: it takes no new transitions. Training with "
            "model.learn() on a live env would overwrite it; use sb3_latent.train_offline()."
        )

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:  # type: ignore[override]
        """Uniformly sample ``batch_size`` transitions; tensors of shape (B, dim) on the device."""
        return ReplayBufferSamples(**self._sample_tensors(batch_size, env))

    def _sample_tensors(self, batch_size: int, env: VecNormalize | None = None) -> dict[str, th.Tensor]:
        """Every device tensor (see :meth:`refresh_tensors`) at ``batch_size`` uniform indices, (B, dim) each."""
        if env is not None:
            raise ValueError("Offline data is normalised by the model (see sb3_latent.data.ObsNormalizer), not VecNormalize.")
        idx = th.randint(self.buffer_size, (batch_size,), device=self.device)
        return {name: tensor[idx] for name, tensor in self._tensors.items()}

    def __getstate__(self) -> dict:
        # Tensors are views of the arrays (CPU) or copies (GPU); rebuilt on unpickling.
        state = self.__dict__.copy()
        state["_tensors"] = {}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.device = get_device(self.device)
        self.refresh_tensors()
