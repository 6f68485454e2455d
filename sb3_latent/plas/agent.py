"""One artifact for a trained PLAS agent: the SB3 zip, the CVAE file and a small JSON, in one folder.

The loaded agent's ``predict`` maps raw env observations to raw env actions (latent policy, then
decoder, then the env's action bounds), so deployment needs no wrapper in the loop. The model in
the folder is loaded by :func:`sb3_latent.plas.load_plas`, the one loader of PLAS models.
"""

from __future__ import annotations

import importlib
import json
import os
import warnings
from contextlib import ExitStack
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from minari.serialization import deserialize_space, serialize_space
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_latent.atomic import atomic_path
from sb3_latent.data.spaces import flatten_observations
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.decoding import LatentActionDecoder, latent_action_dim
from sb3_latent.plas.wrapper import find_latent_wrapper

AGENT_FILE = "agent.json"
MODEL_FILE = "model.zip"
CVAE_FILE = "cvae.safetensors"
_FORMAT = "sb3_latent.PLASAgent"


def save_plas_agent(
    path_dir: str | os.PathLike,
    model: OffPolicyAlgorithm,
    cvae: ConditionalVAE,
    action_space: spaces.Box,
    observation_space: spaces.Space | None = None,
    phi: float | None = None,
) -> None:
    """Save a PLAS agent to the folder ``path_dir``: ``model.zip``, ``cvae.safetensors``, ``agent.json``.

    Crash-safe as every file the package writes: all three are written under temporary names and
    renamed into place only when all are whole, so an interrupted save leaves the previous agent.

    Observation normalisation statistics travel inside both (the policy's features extractor and
    the CVAE's buffers). :func:`save_env_agent` fills the CVAE and the spaces in from the model's env.

    :param path_dir: Folder to write (created if needed).
    :param model: The trained TD3 / PLAS acting in the latent space.
    :param cvae: The CVAE whose latent space the model acts in.
    :param action_space: The raw env's action space (where decoded actions are mapped).
    :param observation_space: The raw env's observation space; when not a 1-D Box (e.g. Dict),
        ``predict`` flattens observations from it as ``FlattenObservation`` does.
    :param phi: PLAS+P residual bound; read from the policy (``LatentTD3Policy.phi``) when None.
    """
    os.makedirs(path_dir, exist_ok=True)
    if phi is None:
        phi = float(getattr(model.policy, "phi", 0.0))
    latent_space = model.action_space
    assert isinstance(latent_space, spaces.Box)
    expected = latent_action_dim(cvae.latent_dim, cvae.action_dim, phi)
    if latent_space.shape != (expected,):
        raise ValueError(
            f"the model acts in {latent_space}, the CVAE (with phi={phi}) expects {expected} components"
        )
    if (
        observation_space is not None
        and isinstance(observation_space, spaces.Box)
        and len(observation_space.shape) == 1
    ):
        observation_space = None

    algorithm = type(model)
    meta = {
        "format": _FORMAT,
        "format_version": 1,
        "algorithm": f"{algorithm.__module__}:{algorithm.__qualname__}",
        "max_latent_action": float(latent_space.high[0]),
        "phi": float(phi),
        "action_space": json.loads(serialize_space(action_space)),
        "observation_space": json.loads(serialize_space(observation_space))
        if observation_space is not None
        else None,
    }
    # Every file goes to a temporary name first; only once all three are written are they renamed
    # into place (agent.json last). A save that fails or is killed while writing leaves the
    # previous agent as it was (and no half file); only a kill between the three renames mixes them.
    with ExitStack() as stack:
        agent_tmp, model_tmp, cvae_tmp = (
            stack.enter_context(atomic_path(os.path.join(path_dir, name))) for name in (AGENT_FILE, MODEL_FILE, CVAE_FILE)
        )
        path = cvae.path
        try:
            cvae.save(cvae_tmp)
        finally:
            cvae.path = path  # keep pointing at the user's own file
        with open(model_tmp, "wb") as f:
            model.save(f)
        agent_tmp.write_text(json.dumps(meta, indent=2))


def save_env_agent(path_dir: str | os.PathLike, model: OffPolicyAlgorithm, env: Any) -> None:
    """:func:`save_plas_agent` with the CVAE and spaces of the :class:`LatentActionWrapper` in ``env``.

    The agent takes the raw env's observations: under a ``FlattenObservation`` (``data.make_env()``
    flattens Dict observations) that is the space it flattens.
    """
    wrapper = find_latent_wrapper(env)
    if wrapper is None:
        raise ValueError("save_env_agent saves a model acting in a LatentActionWrapper; env holds none")
    inner = wrapper.env
    while isinstance(inner, gym.Wrapper) and not isinstance(inner, gym.wrappers.FlattenObservation):
        inner = inner.env
    flattened = isinstance(inner, gym.wrappers.FlattenObservation)
    raw_space = inner.env.observation_space if flattened else wrapper.env.observation_space
    save_plas_agent(path_dir, model, wrapper.cvae, wrapper.env.action_space, raw_space)  # type: ignore[arg-type]


class PLASAgent:
    """A loaded PLAS agent: raw observations in, raw env actions out.

    :param model: The SB3 model acting in the latent space.
    :param decoder: Latent action -> scaled env action.
    :param action_space: The raw env's action space.
    :param observation_space: The raw env's observation space when it has to be flattened, else None.
    """

    def __init__(
        self,
        model: OffPolicyAlgorithm,
        decoder: LatentActionDecoder,
        action_space: spaces.Box,
        observation_space: spaces.Space | None = None,
    ):
        self.model = model
        self.decoder = decoder
        self.action_space = action_space
        self.observation_space = observation_space
        # None means flat observations: the CVAE's own input space
        self._flat_space = (
            observation_space
            if observation_space is not None
            else spaces.Box(-np.inf, np.inf, (decoder.cvae.obs_dim,), np.float32)
        )

    @property
    def device(self) -> th.device:
        return self.model.device

    def _flatten(self, observation: Any) -> tuple[np.ndarray, bool]:
        """Observation(s) -> ((n, obs_dim) float32, whether it was a single one)."""
        return flatten_observations(self._flat_space, observation)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """Raw env action(s) for raw observation(s), as ``(actions, None)`` like SB3's ``predict``."""
        obs, single = self._flatten(observation)
        latents, _ = self.model.predict(obs, deterministic=deterministic)
        actions = self.decoder.env_actions(obs, latents, self.action_space)
        return (actions[0] if single else actions), None


def _algorithm_class(name: str) -> type[OffPolicyAlgorithm]:
    module, _, qualname = name.partition(":")
    cls = importlib.import_module(module)
    for part in qualname.split("."):
        cls = getattr(cls, part)
    if not (isinstance(cls, type) and issubclass(cls, OffPolicyAlgorithm)):
        raise TypeError(f"{name} is not an SB3 off-policy algorithm")
    return cls


def load_latent_model(
    algorithm: type[OffPolicyAlgorithm],
    model_path: str | os.PathLike,
    cvae_path: str | os.PathLike,
    env: Any = None,
    device: th.device | str = "auto",
) -> OffPolicyAlgorithm:
    """Deprecated: ``load_plas(model_path, env, cvae_path, algorithm=algorithm)[0]`` (:func:`sb3_latent.plas.load_plas`)."""
    from sb3_latent.plas.pipeline import load_plas

    warnings.warn("load_latent_model is deprecated: use sb3_latent.plas.load_plas", DeprecationWarning, stacklevel=2)
    return load_plas(model_path, env, cvae_path, algorithm=algorithm, device=device)[0]


def load_plas_agent(path: str | os.PathLike, device: th.device | str = "cpu") -> PLASAgent:
    """Load a folder written by :func:`save_plas_agent` as a :class:`PLASAgent` (its model by :func:`~sb3_latent.plas.load_plas`)."""
    path = os.fspath(path)
    with open(os.path.join(path, AGENT_FILE)) as f:
        meta = json.load(f)
    if meta.get("format") != _FORMAT:
        raise ValueError(f"{path} is not a PLAS agent folder")
    from sb3_latent.plas.pipeline import load_plas

    cvae_path = os.path.join(path, CVAE_FILE)
    cvae = ConditionalVAE.load(cvae_path, device=device)
    model, _ = load_plas(
        os.path.join(path, MODEL_FILE), None, cvae_path, algorithm=_algorithm_class(meta["algorithm"]), device=device
    )
    model.policy.set_training_mode(False)

    decoder = LatentActionDecoder(cvae, meta["max_latent_action"], meta["phi"])
    action_space = deserialize_space(json.dumps(meta["action_space"]))
    observation_space = (
        deserialize_space(json.dumps(meta["observation_space"]))
        if meta["observation_space"] is not None
        else None
    )
    assert isinstance(action_space, spaces.Box)
    return PLASAgent(model, decoder, action_space, observation_space)
