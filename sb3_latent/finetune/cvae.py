"""PLAS's CVAE updated online (``cvae_update_freq > 0``): trained on the growing buffer, the buffer kept consistent.

The CVAE is frozen by default. With ``cvae_update_freq=N`` it takes ``cvae_gradient_steps`` Adam
steps of its own loss (:meth:`ConditionalVAE.loss <sb3_latent.models.cvae.ConditionalVAE.loss>`,
the objective of ``train_cvae``, which only trains a new CVAE from scratch so cannot continue one)
on (observation, env action) pairs of the replay buffer, the dataset's and the online ones, drawn
as the buffer draws its batches (``offline_fraction``), at the end of the first rollout at or after
every N env steps: after that step's transition is stored, before that step's ``train()``.

Why the buffer has to follow. The replay buffer of a PLAS run holds *latents* (SB3's [-1, 1]
units; the dataset's encoded by the wrapper, the online ones as the actor chose them), next to the
env actions they stood for (``env_actions``: the dataset's, and for online steps the action sent,
decoded when it was taken). Once the decoder changes, ``D'(s, z)`` of a stored latent is no longer
the action taken, so a stock critic ``Q(s, D(s, z))`` would learn the value of actions nobody took.
After every update therefore (chunked, on the model's device):

- every copy of the CVAE gets the new weights in place: the policy's (``latent_decoder``, saved in
  every checkpoint's state dict, so a resumed run continues with the updated CVAE), the env's
  wrapper (what acts) and the eval env's;
- every stored latent is re-encoded from its env action: ``z = clip(mu'(s, a), box)`` (the encoder
  mean, as ``LatentActionWrapper.latent_buffer`` encodes the dataset) and, for PLAS+P, the residual
  that covers the reconstruction error, ``r = clip((a - D'(s, z)) / phi, -1, 1)``, so ``D'(s, z)``
  (plus ``phi * r``) decodes to the env action taken up to the CVAE's reconstruction error.
  ``env_actions`` never change. The fine-tune buffer keeps no precomputed decoded actions (the
  offline ``LatentReplayBuffer.decoded_actions``): the stock critic decodes with the current decoder.

Only a critic on decoded actions is allowed (stock, reference, PLAS+P): a latent critic ``Q(s, z)``
(``variant=latent_critic``) learned values of latents whose meaning each update changes
(:func:`~sb3_latent.finetune.settings.check_cvae_updates` refuses it). The actor still outputs
latents of the old code right after an update; small, regular updates keep that drift small.

Saved: the policy's copy in every checkpoint (and ``best_model.zip`` / ``final_model.zip``), the
run folder's ``cvae.safetensors`` rewritten at every checkpoint and at the end (what ``load_run``
and the deployable ``agent/`` use, the latest weights); Adam's moments are not saved (a resumed run
restarts them). A resumed run puts the checkpoint's CVAE into the wrappers, takes the online env
actions from its journal (not decoded again) and re-encodes the whole buffer.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_latent.atomic import atomic_path
from sb3_latent.finetune.buffers import MixedReplayBuffer
from sb3_latent.finetune.settings import FinetuneError, FinetuneSettings, check_cvae_updates
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.decoding import LatentActionDecoder
from sb3_latent.plas.wrapper import LatentActionWrapper, find_latent_wrapper

#: the CVAE's KL weight online (``train_cvae``'s and the reference code's)
KL_WEIGHT = 0.5
#: rows encoded at once when the buffer is re-encoded
CHUNK = 65_536


def cvae_steps(
    cvae: ConditionalVAE, optimizer: th.optim.Optimizer, observations: np.ndarray, actions: np.ndarray,
    sample: Callable[[int], np.ndarray], n_steps: int, batch_size: int, kl_weight: float = KL_WEIGHT,
) -> tuple[float, float]:  # fmt: skip
    """``n_steps`` Adam steps of ``cvae``'s own loss on rows ``sample(batch_size)`` of (observations, scaled actions).

    :param observations: (N, obs_dim) raw observations.
    :param actions: (N, act_dim) env actions scaled to [-1, 1].
    :param sample: ``batch_size -> row indices``.
    :return: the mean reconstruction and KL losses.
    :raises FloatingPointError: as soon as a loss is NaN or infinite (as ``train_cvae``).
    """
    device = next(cvae.parameters()).device
    cvae.train()
    recon_sum = kl_sum = 0.0
    for step in range(1, n_steps + 1):
        idx = sample(batch_size)
        obs = th.as_tensor(observations[idx], device=device)
        act = th.as_tensor(actions[idx], device=device)
        loss, recon_loss, kl_loss = cvae.loss(obs, act, kl_weight=kl_weight)
        if not math.isfinite(loss.item()):
            raise FloatingPointError(f"CVAE loss became {loss.item()} at online step {step} (recon={recon_loss.item()}, "
                                     f"kl={kl_loss.item()}); try a lower cvae_learning_rate.")  # fmt: skip
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        recon_sum, kl_sum = recon_sum + recon_loss.item(), kl_sum + kl_loss.item()
    cvae.eval()
    return recon_sum / max(n_steps, 1), kl_sum / max(n_steps, 1)


def reencode(buffer: MixedReplayBuffer, decoder: LatentActionDecoder, chunk: int = CHUNK) -> None:
    """Every held latent of ``buffer`` from its env action with ``decoder``'s CVAE (module docstring), in place."""
    assert buffer.env_actions is not None
    cvae, box, phi = decoder.cvae, decoder.max_latent_action, decoder.phi
    device = next(cvae.parameters()).device
    n = buffer.n_offline + buffer.n_online
    with th.inference_mode():
        for i in range(0, n, chunk):
            rows = slice(i, min(i + chunk, n))
            s = th.as_tensor(buffer.observations[rows, 0], dtype=th.float32, device=device)
            a = th.as_tensor(buffer.env_actions[rows, 0], dtype=th.float32, device=device)
            z = cvae.encode_mean(s, a).clamp(-box, box)
            latents = z / box
            if phi > 0:
                residual = ((a - cvae.decode(s, z)) / phi).clamp(-1.0, 1.0)
                latents = th.cat([latents, residual], dim=1)
            buffer.actions[rows, 0] = latents.cpu().numpy()


def save_cvae(cvae: ConditionalVAE, path: str | Path) -> Path:
    """``cvae`` to ``path``, whole or not at all; ``cvae.path`` is left as it was."""
    before = cvae.path
    with atomic_path(path) as tmp:
        cvae.save(tmp)
    cvae.path = before
    return Path(path)


class OnlineCVAE:
    """The CVAE of a PLAS model being fine-tuned, updated on ``buffer`` (module docstring).

    Built before the buffer: it puts the policy's CVAE (a checkpoint's, when resuming) into the
    wrappers of ``envs`` at once, so the dataset is encoded with it.

    :param model: a PLAS model whose policy decodes latents (:func:`check_cvae_updates`).
    :param envs: the envs whose :class:`LatentActionWrapper` decodes with the CVAE (the env, the eval env).
    :param settings: the run's settings (``cvae_*``).
    """

    def __init__(self, model: OffPolicyAlgorithm, envs: Iterable[Any], settings: FinetuneSettings):
        check_cvae_updates(model)
        self.model, self.settings = model, settings
        self.decoder: LatentActionDecoder = model.policy.latent_decoder  # type: ignore[assignment]
        found = [find_latent_wrapper(env) for env in envs if env is not None]
        self.wrappers: list[LatentActionWrapper] = list({id(w): w for w in found if w is not None}.values())
        if not self.wrappers:
            raise FinetuneError("cvae_update_freq: the env has no LatentActionWrapper whose CVAE could be updated.")
        self.trainee = copy.deepcopy(self.decoder.cvae).requires_grad_(True)
        self.optimizer = th.optim.Adam(self.trainee.parameters(), lr=float(settings.cvae_learning_rate))
        self.buffer: MixedReplayBuffer | None = None
        self.n_updates = 0
        self._publish(self.decoder.cvae.state_dict(), policy=False)

    @property
    def cvae(self) -> ConditionalVAE:
        """The CVAE the policy and the wrappers decode with (frozen)."""
        return self.decoder.cvae

    def _publish(self, state: dict[str, th.Tensor], policy: bool = True) -> None:
        for cvae in ([self.decoder.cvae] if policy else []) + [w.cvae for w in self.wrappers]:
            cvae.load_state_dict(state)

    def reencode(self) -> None:
        """Every held latent of the buffer from its env action with the current CVAE (:func:`reencode`)."""
        assert self.buffer is not None
        reencode(self.buffer, self.decoder)

    def update(self) -> None:
        """One update: the trainee's gradient steps, its weights into every copy, the buffer re-encoded."""
        buffer = self.buffer
        assert buffer is not None and buffer.env_actions is not None
        s = self.settings
        recon, kl = cvae_steps(self.trainee, self.optimizer, buffer.observations[:, 0], buffer.env_actions[:, 0],
                               buffer.sample_indices, int(s.cvae_gradient_steps), int(s.cvae_batch_size))  # fmt: skip
        self._publish(self.trainee.state_dict())
        reencode(buffer, self.decoder)
        self.n_updates += 1
        logger = getattr(self.model, "_logger", None)
        if logger is not None:
            logger.record("cvae/recon_loss", recon)
            logger.record("cvae/kl_loss", kl)
            logger.record("cvae/n_updates", self.n_updates)


class CVAEUpdateCallback(BaseCallback):
    """Runs :meth:`OnlineCVAE.update` on schedule and writes ``cvae_path`` with each checkpoint.

    Put first in the callback list: on a resume its update due at the checkpoint's step comes
    before the ``train()`` that :class:`~sb3_latent.finetune.callbacks.OnlineStart` makes there.

    :param save_freq: the checkpoint frequency (env steps); ``n_calls`` is set to the start step.
    :param cvae_path: the run folder's CVAE file (None: no file).
    """

    def __init__(self, online: OnlineCVAE, save_freq: int, cvae_path: Path | None, resumed: bool):
        super().__init__()
        self.online, self.save_freq, self.cvae_path, self.resumed = online, int(save_freq), cvae_path, resumed
        self._anchor = 0  # the multiple of cvae_update_freq the last update was made for
        self._saved = -1  # online.n_updates when cvae_path was last written

    def _on_training_start(self) -> None:
        freq, t = int(self.online.settings.cvae_update_freq), int(self.model.num_timesteps)
        self._anchor = t // freq * freq
        if not self.resumed or self._anchor == 0:
            return
        every = self.model.train_freq.frequency  # type: ignore[union-attr]
        due = -(-self._anchor // every) * every  # the first rollout end at or after the anchor
        if due == t:
            self.online.update()  # the uninterrupted run made it after this step, after the checkpoint
        elif due > t:
            self._anchor -= freq  # not made yet: at the next rollout end

    def _on_step(self) -> bool:
        if self.cvae_path is not None and self.n_calls % self.save_freq == 0:
            self.save()
        return True

    def _on_rollout_end(self) -> None:
        freq = int(self.online.settings.cvae_update_freq)
        anchor = int(self.model.num_timesteps) // freq * freq
        if anchor > self._anchor:
            self._anchor = anchor
            self.online.update()

    def save(self) -> None:
        """Write the current CVAE to ``cvae_path`` unless it is there already."""
        if self.cvae_path is not None and self._saved != self.online.n_updates:
            save_cvae(self.online.cvae, self.cvae_path)
            self._saved = self.online.n_updates
