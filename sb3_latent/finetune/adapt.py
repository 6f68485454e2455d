"""Offline models made ready to act online: PLAS's decoded actions, BC as a TD3's actor, a critic warm-up."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent.data.spaces import unscale_action
from sb3_latent.offline import OFFLINE_DEFAULTS
from sb3_latent.plas.wrapper import LatentActionWrapper, find_latent_wrapper


def scaled_decoder(wrapper: LatentActionWrapper) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``(obs, latent in [-1, 1]) -> the env action in [-1, 1]`` it decodes to, as ``wrapper.step`` decodes it."""

    def decode(obs: np.ndarray, scaled_latents: np.ndarray) -> np.ndarray:
        z = np.clip(np.asarray(scaled_latents, dtype=np.float32), -1.0, 1.0)
        return wrapper.decoder.decode_batch(obs, z, scaled=True)

    return decode


def env_action_space(env: gym.Env | VecEnv) -> spaces.Box:
    """The action space of the env under a PLAS wrapper (the actions a recording keeps), else ``env``'s."""
    wrapper = find_latent_wrapper(env)
    space = wrapper.env.action_space if wrapper is not None else env.action_space
    assert isinstance(space, spaces.Box)
    return space


def env_action_recorder(env: gym.Env | VecEnv) -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
    """``(obs, buffer actions) -> env actions in the env's units`` for a PLAS env; None where they are the same."""
    wrapper = find_latent_wrapper(env)
    if wrapper is None:
        return None
    decode, box = scaled_decoder(wrapper), env_action_space(env)
    return lambda obs, scaled: unscale_action(box, decode(obs, scaled))


def bc_as_td3(bc: Any, env: gym.Env | VecEnv, seed: int | None = None, **td3_kwargs: Any) -> TD3:
    """A TD3 whose actor (and target actor) are ``bc``'s, with a fresh critic of the same architecture.

    BC's policy is SB3's TD3 ``Actor`` (same features extractor, so the same observation
    statistics), so the weights load one to one. The TD3 keeps BC's batch size and learning rate.
    """
    policy = bc.policy
    policy_kwargs = {**(bc.policy_kwargs or {}), "net_arch": list(policy.net_arch), "activation_fn": policy.activation_fn}
    kwargs = {"learning_rate": bc.learning_rate, "batch_size": bc.batch_size, **td3_kwargs}
    td3 = TD3("MlpPolicy", env, **OFFLINE_DEFAULTS, policy_kwargs=policy_kwargs, seed=seed, device=bc.device,
              verbose=bc.verbose, **kwargs)  # fmt: skip
    state = policy.actor.state_dict()
    td3.actor.load_state_dict(state)
    td3.actor_target.load_state_dict(state)
    if getattr(bc, "_custom_logger", False):
        td3.set_logger(bc.logger)
    return td3


def warm_up_critic(model: OffPolicyAlgorithm, gradient_steps: int) -> None:
    """``gradient_steps`` of the model's own ``train()`` with the actor frozen: only the critic (and its target) learn."""
    if gradient_steps <= 0:
        return
    actor = model.actor  # type: ignore[attr-defined]
    actor.requires_grad_(False)
    try:
        model.train(gradient_steps=gradient_steps, batch_size=model.batch_size)
    finally:
        actor.requires_grad_(True)
