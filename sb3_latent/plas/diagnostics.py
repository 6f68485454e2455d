"""What TD3 does in PLAS's latent box, recorded in the model's logger while it trains.

PLAS keeps its TD3 in the data's support only as long as the decoder maps the whole latent box
there (Zhou et al. 2020, https://arxiv.org/abs/2011.07213). These figures show a policy leaving
it before the score does: latents pinned to the box's edge, a latent norm far above the prior's
``sqrt(L)``, a critic rating its own decoded actions far above the data's, and a mean Q beyond
anything the data's rewards can pay.

Keys (``plas/`` prefix, one row per log interval in progress.csv and tensorboard):

- ``plas/latent_edge_share``: share of the actor's latent components with ``|tanh| > 0.95``
  (SB3's actor ends in ``tanh``, scaled to the box: at the edge, ``|z| > 0.95 * max_latent_action``);
- ``plas/latent_norm``: mean L2 norm of the actor's latent ``z`` (latent units);
- ``plas/q_pi_minus_data``: mean of ``Q1(s, D(s, pi(s))) - Q1(s, a)`` over the batch, ``a`` the
  dataset's action (a latent critic: ``Q1(s, pi(s)) - Q1(s, z_data)``);
- ``plas/q_mean``: the critic's mean ``Q1(s, a)`` on the batch;
- ``plas/q_bound``: ``r_max / (1 - gamma)``, ``r_max`` the largest reward in the buffer (in the
  units the critic learns): no return of the data exceeds it.

SB3's own ``TD3.train()`` (the stock variant) has no hook of ours, so the policy runs these at the
start of every ``train()`` call (``set_training_mode(True)`` is its first statement) on a fresh
batch drawn with a private generator: the training's random stream is untouched. A row logged
at step t so describes the weights at the start of the last ``train()`` call before it, at most
``chunk_size`` (100) gradient steps earlier.
"""

from __future__ import annotations

import weakref

import numpy as np
import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.decoding import latent_action_dim
from sb3_latent.plas.policies import DecodingCritic, LatentTD3Policy

#: transitions per measurement
DIAGNOSTIC_BATCH = 1024
#: |tanh| above which a latent component counts as at the box's edge
EDGE = 0.95


@th.no_grad()
def latent_diagnostics(
    policy: LatentTD3Policy,
    observations: th.Tensor,
    latents: th.Tensor,
    env_actions: th.Tensor | None,
    latent_dim: int,
) -> dict[str, float]:
    """The ``plas/`` figures (module docstring, but ``q_bound``) on one batch.

    :param observations: (B, obs_dim) raw observations.
    :param latents: (B, k) the dataset actions' latents as the buffer keeps them, scaled to [-1, 1].
    :param env_actions: (B, act_dim) the dataset's actions scaled to [-1, 1] (None: latent critic).
    :param latent_dim: components of the action that are latents (the rest: PLAS+P's residual).
    """
    pi = policy.actor(observations)
    z = pi[:, :latent_dim]
    max_latent_action = float(policy.action_space.high[0])
    critic = policy.critic
    q_pi = critic.q1_forward(observations, pi)
    if isinstance(critic, DecodingCritic) and env_actions is not None:
        q_data = critic.q1_forward_env_actions(observations, env_actions)
    else:
        q_data = critic.q1_forward(observations, latents)
    return {
        "plas/latent_edge_share": float((z.abs() > EDGE).float().mean()),
        "plas/latent_norm": float((z * max_latent_action).norm(dim=1).mean()),
        "plas/q_pi_minus_data": float((q_pi - q_data).mean()),
        "plas/q_mean": float(q_data.mean()),
    }


class LatentDiagnostics:
    """Record :func:`latent_diagnostics` in ``model.logger``; called by the policy as ``train()`` starts.

    Holds the model by weak reference (the policy belongs to the model) and is not saved with it.
    """

    def __init__(self, model: OffPolicyAlgorithm, batch_size: int = DIAGNOSTIC_BATCH, seed: int = 0):
        self._model = weakref.ref(model)
        self.batch_size = batch_size
        self._rng = np.random.default_rng(seed)
        self._q_bound: tuple[int, float] | None = None  # (id of the buffer, its bound)

    def __call__(self) -> None:
        model = self._model()
        buffer = None if model is None else model.replay_buffer
        if model is None or getattr(model, "_logger", None) is None or not isinstance(buffer, LatentReplayBuffer):
            return
        policy = model.policy
        assert isinstance(policy, LatentTD3Policy)
        n = buffer.buffer_size if buffer.full else buffer.pos
        if n == 0:
            return
        idx = self._rng.integers(n, size=min(self.batch_size, n))
        device = policy.device

        def batch(array: np.ndarray | None) -> th.Tensor | None:
            return None if array is None else th.as_tensor(array[idx, 0], dtype=th.float32, device=device)

        obs, latents, env_actions = batch(buffer.observations), batch(buffer.actions), batch(buffer.env_actions)
        assert obs is not None and latents is not None
        latent_dim = latents.shape[1] - latent_action_dim(0, buffer.env_action_dim, policy.phi)
        values = latent_diagnostics(policy, obs, latents, env_actions, latent_dim)
        if self._q_bound is None or self._q_bound[0] != id(buffer):
            r_max = float(np.max(buffer.rewards[:n]))
            self._q_bound = (id(buffer), r_max / (1 - model.gamma))
        values["plas/q_bound"] = self._q_bound[1]
        for key, value in values.items():
            model.logger.record(key, value)


def attach_latent_diagnostics(model: OffPolicyAlgorithm) -> OffPolicyAlgorithm:
    """Have ``model`` (acting with a :class:`LatentTD3Policy`) log the ``plas/`` figures while it trains."""
    policy = model.policy
    if isinstance(policy, LatentTD3Policy):
        policy.train_start_hook = LatentDiagnostics(model)
    return model
