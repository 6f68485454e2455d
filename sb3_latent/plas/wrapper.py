"""PLAS as a Gymnasium wrapper: the agent acts in the CVAE's latent space, the env gets decoded actions."""

from __future__ import annotations

import copy
import os
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import get_device

from sb3_latent.data.spaces import needs_flattening, unscale_action
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.decoding import LatentActionDecoder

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


def latent_box(latent_dim: int, max_latent_action: float, phi: float, action_dim: int) -> spaces.Box:
    """The latent action space: ``latent_dim`` components in [-max_latent_action, max_latent_action],
    then, when ``phi > 0``, ``action_dim`` residual components in [-1, 1]."""
    high = np.full(latent_dim, max_latent_action, dtype=np.float32)
    if phi > 0:
        high = np.concatenate([high, np.ones(action_dim, dtype=np.float32)])
    return spaces.Box(-high, high, dtype=np.float32)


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

    Observations: an env whose observation space is not a 1-D Box (e.g. Dict) is flattened as
    ``gymnasium.wrappers.FlattenObservation`` does (same order), which is what the data layer
    stores; an env already wrapped in ``FlattenObservation`` works as is.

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
    :param max_latent_action: Bound of the latent box (2.0 in the reference code).
    :param phi: Bound of the PLAS+P residual in scaled action units; 0 (off) by default.
    :param device: Device the decoder runs on while acting.
    """

    def __init__(
        self,
        env: gym.Env,
        cvae: str | os.PathLike | ConditionalVAE,
        max_latent_action: float = 2.0,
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
        if not isinstance(inner_action_space, spaces.Box):
            raise TypeError(f"LatentActionWrapper needs a Box action space, got {inner_action_space}")
        if not (np.all(np.isfinite(inner_action_space.low)) and np.all(np.isfinite(inner_action_space.high))):
            raise ValueError(f"LatentActionWrapper needs a bounded action space, got {inner_action_space}")
        if inner_action_space.shape != (model.action_dim,):
            raise ValueError(
                f"the CVAE decodes {model.action_dim}-d actions but the env's action space is {inner_action_space}"
            )
        inner_obs_space = env.observation_space
        self._flatten_obs = needs_flattening(inner_obs_space)
        if self._flatten_obs:
            self.observation_space = spaces.flatten_space(inner_obs_space)
        obs_dim = int(np.prod(self.observation_space.shape))
        if obs_dim != model.obs_dim:
            raise ValueError(
                f"the CVAE takes {model.obs_dim}-d observations, the (flattened) env gives {obs_dim}"
            )

        self.cvae = model
        self.cvae_path = path
        self.device = device
        self.max_latent_action = float(max_latent_action)
        self.phi = float(phi)
        self.decoder = LatentActionDecoder(model, self.max_latent_action, self.phi)
        self.action_space = latent_box(model.latent_dim, self.max_latent_action, self.phi, model.action_dim)
        self._obs: th.Tensor | None = None

    def _observe(self, obs: Any) -> Any:
        if self._flatten_obs:
            obs = spaces.flatten(self.env.observation_space, obs)
        self._obs = th.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).reshape(1, -1)
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observe(obs), info

    def decode(self, latent_action: np.ndarray) -> np.ndarray:
        """The env action (in the inner env's units) that ``step(latent_action)`` would send now."""
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        z = np.clip(
            np.asarray(latent_action, dtype=np.float32).reshape(self.action_space.shape),
            self.action_space.low,
            self.action_space.high,
        )
        with th.inference_mode():
            scaled = self.decoder(self._obs, th.as_tensor(z, device=self.device).reshape(1, -1))
        return unscale_action(self.env.action_space, scaled[0].cpu().numpy())  # type: ignore[arg-type]

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.decode(action))
        return self._observe(obs), reward, terminated, truncated, info

    def latent_buffer(
        self, data: Any, device: th.device | str = "auto", chunk_size: int = 65_536
    ) -> LatentReplayBuffer:
        """The offline buffer of ``data`` (an ``sb3_latent.data.OfflineData``) in this latent space.

        Its ``actions`` are the dataset actions' encoder means mu(s, a), clipped to the latent box
        (residual components 0 when ``phi > 0``): what a stock TD3 on this env trains on. It also
        keeps the dataset's own actions (``env_actions``), which :class:`PLAS`'s critic uses, and
        their decoded latents ``D(s, mu(s, a))`` (``decoded_actions``), computed here once, in
        chunks on ``device``, for the stock critic.
        """
        device = get_device(device)
        encoder = self.cvae if device == self.device else copy.deepcopy(self.cvae).to(device)
        obs = th.as_tensor(np.asarray(data.observations, dtype=np.float32), device=device)
        if obs.shape[1:] != (encoder.obs_dim,):
            raise ValueError(
                f"data observations have shape {tuple(obs.shape)}, the CVAE takes {encoder.obs_dim}-d"
            )
        actions = th.as_tensor(np.asarray(data.scaled_actions(), dtype=np.float32), device=device)
        with th.inference_mode():
            latents = th.cat(
                [
                    encoder.encode_mean(obs[i : i + chunk_size], actions[i : i + chunk_size])
                    for i in range(0, obs.shape[0], chunk_size)
                ]
            ).clamp(-self.max_latent_action, self.max_latent_action)
            if self.phi > 0:
                latents = th.cat([latents, th.zeros_like(actions)], dim=1)
            decoder = self.decoder if device == self.device else LatentActionDecoder(encoder, self.max_latent_action, self.phi)
            decoded = th.cat([decoder(obs[i : i + chunk_size], latents[i : i + chunk_size])
                              for i in range(0, obs.shape[0], chunk_size)])  # fmt: skip
        buffer = LatentReplayBuffer.from_latents(data, latents.cpu().numpy(), self.action_space, device=device)
        buffer.decoded_actions = decoded.cpu().numpy().reshape(len(data), 1, -1)
        buffer.refresh_tensors()
        return buffer

    def policy_kwargs(self, **kwargs: Any) -> dict[str, Any]:
        """``policy_kwargs`` for :class:`LatentTD3Policy` matching this wrapper (CVAE path and ``phi``)."""
        if self.cvae_path is None:
            raise ValueError("the CVAE has no file: save it (ConditionalVAE.save) before building the policy")
        return {"cvae": self.cvae_path, "phi": self.phi, **kwargs}

    def save_agent(self, path_dir: str | os.PathLike, model: OffPolicyAlgorithm) -> None:
        """Save ``model`` with this wrapper's CVAE and spaces as one deployable artifact (see ``save_plas_agent``)."""
        from sb3_latent.plas.agent import save_plas_agent

        # The agent takes the raw env's observations: look past a FlattenObservation
        # (data.make_env() flattens Dict observations) to the space it flattens.
        inner = self.env
        while isinstance(inner, gym.Wrapper) and not isinstance(inner, gym.wrappers.FlattenObservation):
            inner = inner.env
        raw_space = inner.env.observation_space if isinstance(inner, gym.wrappers.FlattenObservation) else self.env.observation_space
        save_plas_agent(path_dir, model, self.cvae, self.env.action_space, raw_space)
