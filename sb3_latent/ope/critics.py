"""A model's own critic as OPE and the analyses read it: Q(s, a) of every algorithm, in the units it learned.

:func:`critic_values` knows every algorithm's critic (SB3's ``ContinuousCritic``, which TD3, TD3+BC and
IQL train, PLAS's, which takes latents and decodes them inside, DQS's ``TwinCritic`` on z-scored
observations); :func:`reward_units` is the change of reward units inside the update;
:func:`require_critic` refuses a model without one.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_latent.errors import ConfigError

#: the registry's algorithms with twin critics trained offline (BC has none, Diffusion-BC trains none)
CRITIC_ALGOS = ("td3", "td3bc", "iql", "plas", "plas_p", "dqs", "diffusion_ql")


class NoCriticError(ConfigError):
    """The run's model has no (trained) critic to compare with Monte-Carlo returns."""


def require_critic(model: Any, algo: str = "") -> Any:
    """``model``, if it has a trained critic; else :class:`NoCriticError` naming ``algo``."""
    name = algo or type(model).__name__
    if getattr(model, "critic", None) is None:
        raise NoCriticError(
            f"{name} has no critic (behaviour cloning): the Q-estimation error needs an algorithm with twin "
            f"critics ({', '.join(CRITIC_ALGOS)})."
        )
    if getattr(model, "train_critic", True) is False:
        raise NoCriticError(
            f"{name} trained no critic (q_guidance='none' with n_action_candidates=1: Diffusion-BC), so there "
            f"is no Q to compare; the Q-estimation error needs {', '.join(CRITIC_ALGOS[:-1])} or {CRITIC_ALGOS[-1]}."
        )
    return model


def critic_values(
    model: Any, observations: np.ndarray, actions: np.ndarray, target: bool = False, batch_size: int = 4096
) -> np.ndarray:
    """Every critic's Q(s, a), shape (n_critics, N), for raw observations and actions in the model's units.

    ``actions`` are what ``model.predict`` returns (env units; PLAS: latents in the wrapper's box);
    they are scaled to [-1, 1] as SB3 stores them. SB3 critics (TD3, PLAS's decoding critic) take
    the raw observations (their features extractor z-scores them); DQS's twin critic takes them
    z-scored by the policy's ``obs_normalizer``. ``target=True`` uses the target critics.
    """
    import torch as th

    require_critic(model)
    critic = model.critic_target if target else model.critic
    policy = model.policy
    policy.set_training_mode(False)
    obs = np.asarray(observations, dtype=np.float32).reshape(len(observations), -1)
    scaled = np.asarray(policy.scale_action(np.asarray(actions, dtype=np.float32)), dtype=np.float32)
    normalizer = getattr(policy, "obs_normalizer", None)
    out = []
    with th.no_grad():
        for i in range(0, len(obs), batch_size):
            s = th.as_tensor(obs[i : i + batch_size], device=model.device)
            a = th.as_tensor(scaled[i : i + batch_size], device=model.device)
            if normalizer is not None:  # DQS / Diffusion-QL: TwinCritic on z-scored observations, (n, B, 1)
                q = critic(normalizer(s), a)[..., 0]
            else:  # SB3 ContinuousCritic: a tuple of (B, 1)
                q = th.cat(critic(s, a), dim=1).T
            out.append(q.float().cpu().numpy())
    return np.concatenate(out, axis=1) if out else np.zeros((2, 0), dtype=np.float32)


def reward_units(model: Any, hyperparams: dict[str, Any] | None = None) -> tuple[float, float]:
    """(scale, shift) of the rewards the critic learned from: ``r * scale + shift``.

    DQS and its presets keep the scale resolved from the dataset in the model (``reward_scale_``,
    e.g. ``"auto"``: 1000 / return span); the other algorithms take ``reward_scale`` /
    ``reward_shift`` from the run's config (the runner's data keys, 1 and 0 by default).
    """
    if hasattr(model, "reward_scale_"):
        return float(model.reward_scale_), float(getattr(model, "reward_shift", 0.0))
    hp = hyperparams or {}
    return float(hp.get("reward_scale", 1.0)), float(hp.get("reward_shift", 0.0))
