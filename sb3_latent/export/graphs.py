"""The exported graphs: torch modules mapping raw flat observations to raw env actions.

Every graph takes ``observations`` (B, obs_dim) float32, the env's observations flattened as the
data layer flattens them, *raw* (each graph z-scores them itself with the normaliser the policy
trained with), and returns ``actions`` (B, action_dim) float32 in the env's units (its Box), the
policy's [-1, 1] output unscaled as SB3's ``policy.unscale_action`` does and clipped to the Box.
The diffusion graph also takes its noise as inputs (:class:`DiffusionGraph`), so it is a
deterministic function, testable against ``predict(obs, deterministic=True)``.

The graphs hold the policy's own submodules (no weights are copied here); :func:`~sb3_latent.export.build.policy_graph`
builds one and hands the exporter a private CPU copy.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from torch import nn
from torch.nn import functional as F

from sb3_latent.data.spaces import bounded_box_problem
from sb3_latent.dqs.policies import DiffusionPolicy, TwinCritic
from sb3_latent.models.diffusion import ddpm_posterior
from sb3_latent.plas.decoding import LatentActionDecoder

#: the batch axis in :attr:`PolicyGraph.input_shapes`
BATCH = "batch"


class ExportError(ValueError):
    """A model, agent or input the exporter cannot handle, with what to do instead."""


class Unscale(nn.Module):
    """[-1, 1] -> a Box's units, ``low + 0.5 (a + 1) (high - low)`` (SB3's ``unscale_action``), clipped to the Box.

    ``(..., dim) -> (..., dim)``, float32; the bounds are buffers (exported as constants).
    """

    low: th.Tensor
    high: th.Tensor
    span: th.Tensor

    def __init__(self, space: spaces.Box):
        super().__init__()
        if bounded_box_problem(space) is not None:
            raise ExportError(f"the action space {space} is unbounded: there is no [-1, 1] scaling to undo")
        low, high = np.asarray(space.low, dtype=np.float32), np.asarray(space.high, dtype=np.float32)
        self.register_buffer("low", th.as_tensor(low))
        self.register_buffer("high", th.as_tensor(high))
        self.register_buffer("span", th.as_tensor(high - low))

    def forward(self, scaled: th.Tensor) -> th.Tensor:
        return th.minimum(th.maximum(self.low + 0.5 * (scaled + 1.0) * self.span, self.low), self.high)


def flat_obs_dim(policy: BasePolicy) -> int:
    """The width of the flat observations ``policy`` takes; an :class:`ExportError` unless a 1-D Box."""
    space = policy.observation_space
    if not (isinstance(space, spaces.Box) and len(space.shape) == 1):
        raise ExportError(
            f"the policy takes {space} observations; the exporter handles flat ones (a 1-D Box): "
            "train on the dataset's env (data.make_env() flattens Dict observations)"
        )
    return int(space.shape[0])


def _action_box(policy: BasePolicy) -> spaces.Box:
    space = policy.action_space
    if not isinstance(space, spaces.Box):
        raise ExportError(f"the policy acts in {space}; the exporter handles Box action spaces")
    return space


class PolicyGraph(nn.Module):
    """Base of the exported graphs: ``forward(observations, *noise) -> actions`` (see the module docstring).

    :param obs_dim: Width of the flat observations.
    :param action_space: The env's action space (the output's units).
    :param algorithm: Name recorded in the exported file's metadata.
    """

    def __init__(self, obs_dim: int, action_space: spaces.Box, algorithm: str):
        super().__init__()
        self.obs_dim, self.action_dim = int(obs_dim), int(np.prod(action_space.shape))
        self.action_space, self.algorithm = action_space, algorithm
        self.to_env = Unscale(action_space)

    @property
    def input_shapes(self) -> dict[str, list[int | str]]:
        """Input name -> shape, :data:`BATCH` for the batch axis, in ``forward``'s order."""
        return {"observations": [BATCH, self.obs_dim]}

    @property
    def noise_inputs(self) -> dict[str, str]:
        """Noise input name -> its distribution (``"normal"``: N(0, 1), ``"exponential"``: Exp(1))."""
        return {}

    def metadata(self) -> dict[str, Any]:
        """What the exported file records about itself (JSON-able)."""
        return {
            "algorithm": self.algorithm,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "inputs": self.input_shapes,
            "noise": self.noise_inputs,
            "action_low": self.action_space.low.astype(float).tolist(),
            "action_high": self.action_space.high.astype(float).tolist(),
        }


class DeterministicActor(nn.Module):
    """An SB3 actor's deterministic action in [-1, 1]: (B, obs_dim) raw -> (B, action_dim) scaled.

    TD3 / DDPG / BC (``Actor``): ``mu(features(s))``, ``mu`` ending in tanh. SAC-like actors
    (``latent_pi`` and ``mu`` heads, a squashed Gaussian): ``tanh(mu(latent_pi(features(s))))``,
    the distribution's mode. ``features`` is the actor's features extractor (z-scoring inside
    for :class:`~sb3_latent.data.normalization.NormalizedFlattenExtractor`).
    """

    def __init__(self, policy: BasePolicy):
        super().__init__()
        actor = getattr(policy, "actor", None)
        if actor is None or not hasattr(actor, "mu") or not hasattr(actor, "features_extractor"):
            raise ExportError(
                f"{type(policy).__name__} has no deterministic SB3 actor (actor.mu); the exporter handles "
                "BC, TD3, DDPG, SAC (and TQC / CrossQ-like) policies, PLAS and the diffusion policies"
            )
        if not policy.squash_output:
            raise ExportError(f"{type(policy).__name__} does not squash its actions to [-1, 1]")
        self.features = actor.features_extractor
        self.head = nn.Sequential(actor.latent_pi, actor.mu, nn.Tanh()) if hasattr(actor, "latent_pi") else actor.mu

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.head(self.features(observations.float()))


class ActorGraph(PolicyGraph):
    """BC / TD3 / DDPG / SAC: :class:`DeterministicActor`, then the env's Box.

    ``observations`` (B, obs_dim) raw -> ``actions`` (B, action_dim) in env units.
    """

    def __init__(self, policy: BasePolicy, algorithm: str):
        super().__init__(flat_obs_dim(policy), _action_box(policy), algorithm)
        self.actor = DeterministicActor(policy)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.to_env(self.actor(observations))


class PLASGraph(PolicyGraph):
    """PLAS / PLAS+P: the latent actor, the latent box, the CVAE decoder (and residual), the env's Box.

    ``observations`` (B, obs_dim) raw -> latent ``z = unscale_latent(actor(s))`` clipped to the
    latent box (what ``LatentActionWrapper.step`` gets) -> ``D(s, z[:, :L])`` (+ ``phi * r``,
    clipped to [-1, 1], when phi > 0) -> ``actions`` (B, action_dim) in env units.

    :param policy: The policy acting in the latent space (e.g. :class:`~sb3_latent.plas.LatentTD3Policy`).
    :param decoder: Latent action -> scaled env action (the wrapper's or the agent's).
    :param action_space: The raw env's action space.
    """

    def __init__(self, policy: BasePolicy, decoder: LatentActionDecoder, action_space: spaces.Box, algorithm: str):
        super().__init__(flat_obs_dim(policy), action_space, algorithm)
        latent_space = _action_box(policy)
        if latent_space.shape != (decoder.input_dim,):
            raise ExportError(f"the policy acts in {latent_space}, the decoder takes {decoder.input_dim} components")
        if decoder.cvae.obs_dim != self.obs_dim:
            raise ExportError(f"the policy takes {self.obs_dim}-d observations, the CVAE {decoder.cvae.obs_dim}-d")
        self.actor = DeterministicActor(policy)
        self.to_latent = Unscale(latent_space)
        self.decoder = decoder

    def forward(self, observations: th.Tensor) -> th.Tensor:
        latent = self.to_latent(self.actor(observations))
        return self.to_env(self.decoder(observations, latent))


class StackedCritic(nn.Module):
    """``min_k Q_k(s, a)`` of a :class:`~sb3_latent.dqs.policies.TwinCritic`: (R, obs_dim), (R, action_dim) -> (R, 1).

    Every critic in one broadcast matmul per layer over the stacked weights (K, out, in), with the
    layer widths as constants (the ONNX exporter needs LayerNorm's shape fixed).
    """

    def __init__(self, critic: TwinCritic):
        super().__init__()
        self.critic = critic
        self.widths = [int(w.shape[1]) for w in list(critic.weights)[:-1]]

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        c = self.critic
        h = th.cat([obs, actions], dim=-1).unsqueeze(0)  # (1, R, in), broadcast over the K critics
        for i, width in enumerate(self.widths):
            h = th.matmul(h, c.weights[i].transpose(1, 2)) + c.biases[i]  # (K, R, width)
            if c.layer_norm:
                h = F.layer_norm(h, (width,)) * c.ln_weights[i] + c.ln_biases[i]
            h = c._activation(i, h)
        return (th.matmul(h, c.weights[-1].transpose(1, 2)) + c.biases[-1]).amin(dim=0)


class DiffusionGraph(PolicyGraph):
    """DQS / Diffusion-QL / Diffusion-BC: the whole sampler, N candidates and the critics' pick.

    Inputs, in this order:

    - ``observations`` (B, obs_dim) raw;
    - ``noise`` (B, N, T, action_dim), N(0, 1): ``noise[:, :, 0]`` is the chain's initial noise
      (scaled by ``action_noise_scale`` inside) and ``noise[:, :, T - t]`` the noise of the DDPM
      step from level t (t = T-1 .. 1; the last step, from level 0, draws none);
    - ``selection_noise`` (B, N), Exp(1), only with ``candidate_selection="softmax"`` and N > 1:
      the softmax draw is ``argmax(softmax(minQ / temperature) / selection_noise)``, which is how
      ``torch.multinomial`` draws one sample (the Gumbel-max trick; ``-log(U)`` for U ~ U(0, 1)).

    Output ``actions`` (B, action_dim) in env units. The acting denoiser (EMA or online) samples, the target critics
    score by min(Q1', Q2'), as ``DiffusionPolicy._predict``; :func:`~sb3_latent.export.build.predict_noise`
    gives the noise ``predict(obs, deterministic=True)`` uses.
    """

    def __init__(self, policy: DiffusionPolicy, algorithm: str):
        super().__init__(flat_obs_dim(policy), _action_box(policy), algorithm)
        self.normalizer, self.denoiser, self.critic = (
            policy.obs_normalizer, policy.acting_denoiser, StackedCritic(policy.critic_target)
        )
        diffusion = policy.diffusion
        self.n_steps, self.n_candidates = int(diffusion.n_steps), int(policy.n_action_candidates)
        self.noise_scale = float(policy.action_noise_scale)
        self.softmax = policy.candidate_selection == "softmax" and self.n_candidates > 1
        self.temperature = float(policy.selection_temperature)
        self.alpha, self.sigma = diffusion.alpha.tolist(), diffusion.sigma.tolist()
        self.c_x0, self.c_xt, self.std = (c.tolist() for c in ddpm_posterior(diffusion.alpha, diffusion.sigma))

    @property
    def input_shapes(self) -> dict[str, list[int | str]]:
        shapes = {**super().input_shapes, "noise": [BATCH, self.n_candidates, self.n_steps, self.action_dim]}
        if self.softmax:
            shapes["selection_noise"] = [BATCH, self.n_candidates]
        return shapes

    @property
    def noise_inputs(self) -> dict[str, str]:
        return {"noise": "normal", **({"selection_noise": "exponential"} if self.softmax else {})}

    def metadata(self) -> dict[str, Any]:
        return {**super().metadata(), "n_diffusion_steps": self.n_steps, "n_action_candidates": self.n_candidates}

    def _p_step(self, x: th.Tensor, t: int, s: th.Tensor, z: th.Tensor | None) -> th.Tensor:
        """One DDPM step from level t with the given noise z, as ``GaussianDiffusion.p_step``."""
        eps = self.denoiser(x, t, s)
        x0 = ((x - self.sigma[t] * eps) / self.alpha[t]).clamp(-1.0, 1.0)
        mean = self.c_x0[t] * x0 + self.c_xt[t] * x
        return mean if z is None else mean + self.std[t] * z

    def forward(
        self, observations: th.Tensor, noise: th.Tensor, selection_noise: th.Tensor | None = None
    ) -> th.Tensor:
        n, a = self.n_candidates, self.action_dim
        s = self.normalizer(observations.float())
        # (B, obs_dim) -> (B * N, obs_dim), rows b * N + k: repeat_interleave's order
        s = s.unsqueeze(1).expand(-1, n, -1).reshape(-1, self.obs_dim)
        x = self.noise_scale * noise[:, :, 0].reshape(-1, a)
        for t in range(self.n_steps - 1, -1, -1):
            x = self._p_step(x, t, s, noise[:, :, self.n_steps - t].reshape(-1, a) if t > 0 else None)
        x = x.clamp(-1.0, 1.0)
        if n == 1:
            return self.to_env(x)
        q = self.critic(s, x).reshape(-1, n)
        if self.softmax:
            assert selection_noise is not None, "softmax selection needs selection_noise (B, N)"
            idx = (F.softmax(q / self.temperature, dim=1) / selection_noise).argmax(dim=1)
        else:
            idx = q.argmax(dim=1)
        candidates = x.reshape(-1, n, a)
        picked = th.gather(candidates, 1, idx.reshape(-1, 1, 1).expand(-1, 1, a)).squeeze(1)
        return self.to_env(picked)
