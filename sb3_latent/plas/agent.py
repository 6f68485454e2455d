"""One artifact for a trained PLAS agent: the SB3 zip, the CVAE file and a small JSON, in one folder.

The loaded agent's ``predict`` maps raw env observations to raw env actions (latent policy, then
decoder, then the env's action bounds), so deployment needs no wrapper in the loop.
"""

from __future__ import annotations

import importlib
import json
import os
from contextlib import ExitStack
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from minari.serialization import deserialize_space, serialize_space
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_latent.atomic import atomic_path
from sb3_latent.data.spaces import flatten_observations, unscale_action
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.decoding import LatentActionDecoder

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
    the CVAE's buffers). ``LatentActionWrapper.save_agent(path_dir, model)`` fills the spaces in.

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
    expected = cvae.latent_dim + (cvae.action_dim if phi > 0 else 0)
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
        with th.inference_mode():
            scaled = self.decoder(
                th.as_tensor(obs, device=self.device),
                th.as_tensor(latents, dtype=th.float32, device=self.device),
            )
        actions = unscale_action(self.action_space, scaled.cpu().numpy())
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
    """Load a model acting in a CVAE's latent space, its policy pointed at ``cvae_path``.

    A :class:`LatentTD3Policy` records the CVAE file it was built with by absolute path; a copied
    or moved run folder has its own copy, so the saved ``policy_kwargs["cvae"]`` is rewritten.
    """
    saved, _, _ = load_from_zip_file(model_path, device="cpu", print_system_info=False)
    policy_kwargs = dict((saved or {}).get("policy_kwargs") or {})
    custom_objects = {}
    if "cvae" in policy_kwargs:
        policy_kwargs["cvae"] = os.path.abspath(os.fspath(cvae_path))
        custom_objects["policy_kwargs"] = policy_kwargs
    return algorithm.load(model_path, env=env, device=device, custom_objects=custom_objects)


def load_plas_agent(path: str | os.PathLike, device: th.device | str = "cpu") -> PLASAgent:
    """Load a folder written by :func:`save_plas_agent`."""
    path = os.fspath(path)
    with open(os.path.join(path, AGENT_FILE)) as f:
        meta = json.load(f)
    if meta.get("format") != _FORMAT:
        raise ValueError(f"{path} is not a PLAS agent folder")
    cvae_path = os.path.join(path, CVAE_FILE)
    model_path = os.path.join(path, MODEL_FILE)
    cvae = ConditionalVAE.load(cvae_path, device=device)
    model = load_latent_model(_algorithm_class(meta["algorithm"]), model_path, cvae_path, device=device)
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
