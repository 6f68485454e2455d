"""From a trained model or agent to its :class:`~sb3_latent.export.graphs.PolicyGraph`, and the diffusion noise.

What can be exported:

- a loaded :class:`~sb3_latent.plas.PLASAgent` (``load_plas_agent``);
- a model acting in a :class:`~sb3_latent.plas.LatentActionWrapper` (PLAS, any variant, PLAS+P):
  the wrapper is found in the model's env, or given as ``env=``;
- a DQS / Diffusion-QL / Diffusion-BC model (or its :class:`~sb3_latent.dqs.DiffusionPolicy`);
- a BC / TD3 / DDPG / SAC model (or its policy): the deterministic actor.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent.dqs.policies import DiffusionPolicy
from sb3_latent.export.graphs import ActorGraph, DiffusionGraph, ExportError, PLASGraph, PolicyGraph
from sb3_latent.plas.agent import PLASAgent
from sb3_latent.plas.policies import LatentTD3Policy
from sb3_latent.plas.wrapper import find_latent_wrapper


def _policy_of(model_or_policy: Any) -> BasePolicy:
    if isinstance(model_or_policy, BaseAlgorithm):
        return model_or_policy.policy
    if isinstance(model_or_policy, BasePolicy):
        return model_or_policy
    raise ExportError(
        f"cannot export a {type(model_or_policy).__name__}: pass an SB3 model (or policy), "
        "or a PLASAgent (sb3_latent.plas.load_plas_agent)"
    )


def policy_graph(model_or_agent: Any, env: gym.Env | VecEnv | None = None) -> PolicyGraph:
    """The graph of ``model_or_agent`` (see the module docstring), a private CPU copy in eval mode.

    :param model_or_agent: The SB3 model or policy, or a :class:`PLASAgent`.
    :param env: For a PLAS model: its :class:`LatentActionWrapper` (or an env holding it) when the
        model's own env does not hold it (e.g. a model loaded without an env).
    :return: ``forward(observations (B, obs_dim), *noise) -> actions (B, action_dim)`` in env units.
    """
    if isinstance(model_or_agent, PLASAgent):
        policy = model_or_agent.model.policy
        graph: PolicyGraph = PLASGraph(policy, model_or_agent.decoder, model_or_agent.action_space, "PLASAgent")
    else:
        policy = _policy_of(model_or_agent)
        name = type(model_or_agent).__name__
        own_env = model_or_agent.get_env() if isinstance(model_or_agent, BaseAlgorithm) else None
        wrapper = find_latent_wrapper(env if env is not None else own_env)
        if isinstance(policy, DiffusionPolicy):
            graph = DiffusionGraph(policy, name)
        elif wrapper is not None:
            graph = PLASGraph(policy, wrapper.decoder, wrapper.env.action_space, name)  # type: ignore[arg-type]
        elif isinstance(policy, LatentTD3Policy):
            raise ExportError(
                "this PLAS model acts in a CVAE's latent space, but no LatentActionWrapper was found in its env: "
                "pass env=the wrapper, or export the run's agent/ folder (sb3_latent.plas.load_plas_agent)"
            )
        else:
            graph = ActorGraph(policy, name)
    # A private copy: moving to CPU and freezing must not touch the caller's model.
    graph = copy.deepcopy(graph).cpu().eval()
    graph.requires_grad_(False)
    return graph


def predict_noise(model_or_policy: Any, observations: np.ndarray) -> dict[str, np.ndarray]:
    """The noise ``predict(observations, deterministic=True)`` of a diffusion model acts with.

    ``DiffusionPolicy`` draws each observation's noise from a generator seeded with
    ``deterministic_seed`` and the observation's bytes (:meth:`DiffusionPolicy.deterministic_noise`),
    so the exported graph fed this noise gives ``predict``'s actions.

    :param observations: raw observations (B, obs_dim), as given to ``predict``.
    :return: ``{"noise": (B, N, T, action_dim)}``, plus ``"selection_noise": (B, N)`` with softmax
        selection and N > 1: float32 arrays, the inputs of :class:`DiffusionGraph` after ``observations``.
    """
    policy = _policy_of(model_or_policy)
    if not isinstance(policy, DiffusionPolicy):
        raise ExportError(f"{type(policy).__name__} draws no noise: only the diffusion policies take noise inputs")
    if isinstance(observations, (int, np.integer)):
        raise ExportError("predict_noise takes the observations (B, obs_dim), not a batch size: the noise depends on them")
    obs = np.asarray(observations)
    obs = obs.reshape(1, -1) if obs.ndim == 1 else obs.reshape(obs.shape[0], -1)
    noise, selection = policy.deterministic_noise(th.as_tensor(obs))
    out = {"noise": noise.numpy()}
    if policy.candidate_selection == "softmax" and policy.n_action_candidates > 1:
        out["selection_noise"] = selection.numpy()
    return out
