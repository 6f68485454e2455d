"""The evaluated policy as a function of observation batches: in the dataset's action units, and in the model's.

Off-policy evaluation needs ``pi(s)`` for thousands of dataset observations at once, in the
dataset's action space (FQE's critic and the action distance judge env actions), and, for the
model's own critic, in the model's action space: PLAS acts in a CVAE's latent box, so its critic
takes latents and decodes them inside (``LatentTD3Policy``), while the env gets ``D(s, z)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_latent.data import OfflineData
from sb3_latent.data.spaces import unscale_action
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.wrapper import find_latent_wrapper

#: observations (B, obs_dim) float32, flat as the dataset stores them -> env actions (B, act_dim)
PolicyFn = Callable[[np.ndarray], np.ndarray]


def is_stochastic(policy_fn: PolicyFn) -> bool:
    """Whether ``policy_fn`` draws its actions (its ``stochastic`` attribute; a plain function is deterministic).

    FQE averages several draws of a stochastic policy, each from its ``sample`` method when it has one.
    """
    return bool(getattr(policy_fn, "stochastic", False))


def samples_when_deterministic(model: Any) -> bool:
    """Whether ``predict(deterministic=True)`` is still a draw of the policy: diffusion policies (DQS,
    Diffusion-QL, Diffusion-BC) draw from noise seeded by each observation, a sample of pi at every state."""
    return hasattr(getattr(model, "policy", None), "sample_candidates")


class ModelPolicy:
    """An SB3 model's deterministic policy on observation batches; calling it gives env actions (a :data:`PolicyFn`).

    For a model acting in a latent wrapper (PLAS, PLAS+P) ``model_actions`` are latents, and
    ``__call__`` decodes them with the wrapper's decoder into the raw env's units, as
    :meth:`sb3_latent.plas.PLASAgent.predict` does. Anything else with SB3's ``predict`` (a
    ``PLASAgent`` included) acts in env units already.

    :attr:`stochastic` says whether the judged policy draws its actions: with ``deterministic=False``
    (IQL's Gaussian actor, any SB3 actor's distribution), or for a diffusion policy in either mode
    (:func:`samples_when_deterministic`); :meth:`sample` is then one fresh draw, which FQE averages.

    :param model: the evaluated model (``predict(obs, deterministic=...)``).
    :param env: the env the model acts in (PLAS: the ``LatentActionWrapper``); default the model's own env.
    :param batch_size: observations per ``predict`` call.
    :param deterministic: the acting mode judged (True: as evaluation rollouts act).
    """

    def __init__(self, model: Any, env: Any = None, batch_size: int = 4096, deterministic: bool = True):
        self.model, self.batch_size, self.deterministic = model, int(batch_size), bool(deterministic)
        self.stochastic = not self.deterministic or samples_when_deterministic(model)
        get_env = getattr(model, "get_env", None)
        self.wrapper = find_latent_wrapper(env) or (find_latent_wrapper(get_env()) if get_env is not None else None)
        if self.wrapper is None and getattr(getattr(model, "policy", None), "latent_decoder", None) is not None:
            raise ValueError(
                "This model acts in a CVAE's latent space: pass env=... (its LatentActionWrapper, e.g. "
                "sb3_latent.zoo.runs.load_run(run_dir).env) so its latents can be decoded into env actions."
            )

    def model_actions(self, observations: np.ndarray, deterministic: bool | None = None) -> np.ndarray:
        """Actions in the model's action units (PLAS: latents), (B, model_act_dim) float32, in the judged mode by default."""
        mode = self.deterministic if deterministic is None else deterministic
        obs = np.asarray(observations, dtype=np.float32).reshape(len(observations), -1)
        out = [
            np.asarray(self.model.predict(obs[i : i + self.batch_size], deterministic=mode)[0], dtype=np.float32)
            for i in range(0, len(obs), self.batch_size)
        ]
        return np.concatenate(out).reshape(len(obs), -1) if out else np.zeros((0, 0), np.float32)

    def env_actions(self, observations: np.ndarray, model_actions: np.ndarray | None = None) -> np.ndarray:
        """Env actions (B, act_dim) float32 in the dataset's units: ``model_actions`` decoded when latent."""
        actions = self.model_actions(observations) if model_actions is None else model_actions
        if self.wrapper is None:
            return np.asarray(actions, dtype=np.float32)
        env_space = self.wrapper.env.action_space
        return self.wrapper.decoder.env_actions(observations, actions, env_space, self.batch_size).astype(np.float32)  # type: ignore[arg-type]

    __call__ = env_actions

    def sample(self, observations: np.ndarray) -> np.ndarray:
        """One fresh draw of env actions (B, act_dim): ``predict(deterministic=False)`` for a stochastic policy."""
        if not self.stochastic:
            return self.env_actions(observations)
        return self.env_actions(observations, self.model_actions(observations, deterministic=False))

    def dataset_actions(self, data: OfflineData) -> np.ndarray:
        """The dataset's actions in the model's units (N, model_act_dim): PLAS's latent buffer actions, else as stored.

        For a latent model they are the CVAE encoder means clipped to the box (residuals 0), what
        :meth:`~sb3_latent.plas.LatentReplayBuffer.encode` trains it on.
        """
        if self.wrapper is None:
            return data.actions
        buffer = LatentReplayBuffer.encode(data, self.wrapper.decoder, device="cpu")
        return unscale_action(self.wrapper.action_space, buffer.actions.reshape(len(data), -1)).astype(np.float32)


def policy_fn_of(model: Any, env: Any = None, batch_size: int = 4096, deterministic: bool = True) -> ModelPolicy:
    """``pi``: observations (B, obs_dim) -> env actions (B, act_dim) of ``model``'s policy (see :class:`ModelPolicy`)."""
    return model if isinstance(model, ModelPolicy) else ModelPolicy(model, env, batch_size, deterministic)
