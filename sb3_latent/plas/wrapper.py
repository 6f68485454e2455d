"""PLAS as a Gymnasium wrapper: the agent acts in the CVAE's latent space, the env gets decoded actions."""

from __future__ import annotations

import copy
import os
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.utils import get_device

from sb3_latent.data.spaces import bounded_box_problem, needs_flattening
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.decoding import MAX_LATENT_ACTION, LatentActionDecoder

if TYPE_CHECKING:
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm


def _load_cvae(
    cvae: str | os.PathLike | ConditionalVAE, device: th.device
) -> tuple[ConditionalVAE, str | None]:
    if isinstance(cvae, ConditionalVAE):
        if next(cvae.parameters()).device != device:
            path = cvae.path
            cvae = copy.deepcopy(cvae).to(device)
            cvae.path = path
        return cvae, cvae.path
    path = os.path.abspath(os.fspath(cvae))
    return ConditionalVAE.load(path, device=device), path


def find_latent_wrapper(env: Any) -> LatentActionWrapper | None:
    """The :class:`LatentActionWrapper` in ``env`` (a gym env or a one-env SB3 ``DummyVecEnv``, wrapped
    or not, e.g. in ``Monitor``), else None."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

    while isinstance(env, VecEnvWrapper):
        env = env.venv
    if isinstance(env, DummyVecEnv):
        env = env.envs[0]
    while isinstance(env, gym.Wrapper):
        if isinstance(env, LatentActionWrapper):
            return env
        env = env.env
    return None


class LatentActionWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Replace an env's action space by the latent space of a trained :class:`ConditionalVAE` (PLAS).

    ``step(z)`` decodes ``z`` (clipped to the latent box) with the current observation,
    ``a = D(s, z)`` in SB3's scaled units, maps ``a`` from [-1, 1] to the env's Box and steps the
    inner env with it. Since every latent in the box decodes to an action the CVAE saw near ``s``,
    an agent acting here stays in the data's support (Zhou et al. 2020,
    https://arxiv.org/abs/2011.07213).

    With ``phi > 0`` (PLAS+P) the action space grows by ``action_dim`` components r in [-1, 1]
    and the env gets ``clip(D(s, z) + phi * r, -1, 1)`` (scaled): a bounded residual,
    ``|delta|_inf <= phi``. Unlike the reference, whose perturbation net sees (s, D(s, z)), the
    residual here is an output of the same actor as z (both functions of s).

    Observations pass through unchanged and must be flat (a 1-D Box), as the data layer stores
    them: wrap a Dict-observation env in ``gymnasium.wrappers.FlattenObservation`` first
    (``data.make_env()`` and :func:`sb3_latent.plas.pipeline.latent_env` do).

    The rest of PLAS lives elsewhere: the dataset in this latent space is
    :meth:`LatentReplayBuffer.encode <sb3_latent.plas.buffers.LatentReplayBuffer.encode>`, the policy's
    arguments :func:`~sb3_latent.plas.pipeline.latent_policy_kwargs`, the deployable folder
    :func:`~sb3_latent.plas.agent.save_env_agent` (:meth:`latent_buffer`, :meth:`policy_kwargs` and
    :meth:`save_agent` call them).

    Vectorised envs: wrap each sub-env, e.g. with SB3
    ``make_vec_env("Hopper-v5", n_envs=4, wrapper_class=LatentActionWrapper, wrapper_kwargs={"cvae": path})``
    or with Gymnasium
    ``gym.make_vec("Hopper-v5", 4, vectorization_mode="sync", wrappers=[functools.partial(LatentActionWrapper, cvae=path)])``
    (each sub-env loads its own copy of the CVAE file).

    ``env.spec`` records the CVAE *file path*. Given a module, the wrapper records the path it was
    last saved to / loaded from (``cvae.path``); for a module never saved that is None and
    ``env.spec`` cannot rebuild the env (save the CVAE first).

    Example:
        >>> import gymnasium as gym
        >>> from sb3_latent.models.cvae import ConditionalVAE
        >>> env = gym.make("Pendulum-v1")
        >>> env.action_space
        Box(-2.0, 2.0, (1,), float32)
        >>> env = LatentActionWrapper(env, ConditionalVAE(3, 1, hidden_sizes=(8,)), max_latent_action=2.0)
        >>> env.action_space
        Box(-2.0, 2.0, (2,), float32)

    :param env: Env with a bounded Box action space.
    :param cvae: Path of a CVAE file (:meth:`ConditionalVAE.save`) or the model itself (frozen here).
    :param max_latent_action: Bound of the latent box (default 1.0; 2.0 in the reference code).
    :param phi: Bound of the PLAS+P residual in scaled action units; 0 (off) by default.
    :param device: Device the decoder runs on while acting.
    """

    def __init__(
        self,
        env: gym.Env,
        cvae: str | os.PathLike | ConditionalVAE,
        max_latent_action: float = MAX_LATENT_ACTION,
        phi: float = 0.0,
        device: th.device | str = "cpu",
    ):
        device = get_device(device)
        model, path = _load_cvae(cvae, device)
        gym.utils.RecordConstructorArgs.__init__(
            self, cvae=path, max_latent_action=max_latent_action, phi=phi, device=str(device)
        )
        gym.Wrapper.__init__(self, env)

        inner_action_space = env.action_space
        problem = bounded_box_problem(inner_action_space)
        if problem == "not a Box":
            raise TypeError(f"LatentActionWrapper needs a Box action space, got {inner_action_space}")
        if problem is not None:
            raise ValueError(f"LatentActionWrapper needs a bounded action space, got {inner_action_space}")
        if inner_action_space.shape != (model.action_dim,):
            raise ValueError(
                f"the CVAE decodes {model.action_dim}-d actions but the env's action space is {inner_action_space}"
            )
        if needs_flattening(env.observation_space):
            raise ValueError(
                f"LatentActionWrapper takes flat observations (a 1-D Box), got {env.observation_space}: wrap the "
                "env in gymnasium.wrappers.FlattenObservation first (data.make_env() does)"
            )
        if env.observation_space.shape != (model.obs_dim,):
            raise ValueError(
                f"the CVAE takes {model.obs_dim}-d observations, the env gives {env.observation_space.shape[0]}"
            )

        self.cvae = model
        self.cvae_path = path
        self.device = device
        self.max_latent_action = float(max_latent_action)
        self.phi = float(phi)
        self.decoder = LatentActionDecoder(model, self.max_latent_action, self.phi)
        self.action_space = self.decoder.latent_space
        self._obs: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observe(obs), info

    def _observe(self, obs: Any) -> Any:
        """Keep ``obs``, which the next action is decoded with."""
        self._obs = np.asarray(obs, dtype=np.float32).reshape(1, -1)
        return obs

    def decode(self, latent_action: np.ndarray) -> np.ndarray:
        """The env action (in the inner env's units) that ``step(latent_action)`` would send now."""
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        z = np.clip(
            np.asarray(latent_action, dtype=np.float32).reshape(self.action_space.shape),
            self.action_space.low,
            self.action_space.high,
        )
        return self.decoder.env_actions(self._obs, z.reshape(1, -1), self.env.action_space)[0]  # type: ignore[arg-type]

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.decode(action))
        return self._observe(obs), reward, terminated, truncated, info

    def latent_buffer(
        self, data: Any, device: th.device | str = "auto", chunk_size: int = 65_536
    ) -> LatentReplayBuffer:
        """The offline buffer of ``data`` in this latent space: :meth:`LatentReplayBuffer.encode` with this decoder."""
        return LatentReplayBuffer.encode(data, self.decoder, device=device, chunk_size=chunk_size)

    def policy_kwargs(self, **kwargs: Any) -> dict[str, Any]:
        """``policy_kwargs`` for :class:`LatentTD3Policy` matching this wrapper (:func:`~sb3_latent.plas.pipeline.latent_policy_kwargs`)."""
        from sb3_latent.plas.pipeline import latent_policy_kwargs

        return latent_policy_kwargs(self, **kwargs)

    def save_agent(self, path_dir: str | os.PathLike, model: OffPolicyAlgorithm) -> None:
        """Save ``model`` with this wrapper's CVAE and spaces as one deployable folder (:func:`~sb3_latent.plas.agent.save_env_agent`)."""
        from sb3_latent.plas.agent import save_env_agent

        save_env_agent(path_dir, model, self)
