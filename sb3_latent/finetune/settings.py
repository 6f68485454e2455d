"""What changes when an offline model goes online: SB3's own knobs, set per algorithm, checked up front."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

#: exploration noise of deterministic actors (TD3 and its kin, PLAS in its latent box), SB3 [-1, 1] units
DETERMINISTIC_NOISE_STD = 0.1
#: gradient steps of critic-only training before a BC actor goes online in a TD3 (its critic starts untrained)
BC_CRITIC_WARMUP_STEPS = 1_000


class FinetuneError(ValueError):
    """Bad input to a fine-tune (a setting out of range, an env that does not fit the model), found before any step."""


@dataclass
class FinetuneSettings:
    """How the model learns online (the ``--hyperparams`` keys of ``sb3-latent finetune``).

    ``None`` keeps the model's own value or picks the algorithm's default (below).
    """

    #: env steps with uniform random actions before learning starts (0: the dataset already fills the buffer)
    learning_starts: int = 0
    #: env steps between two calls of ``train()``
    train_freq: int = 1
    #: gradient steps per ``train()`` call
    gradient_steps: int = 1
    #: minibatch size (None: the model's)
    batch_size: int | None = None
    #: share of each batch from the dataset, the rest from online data (RLPD: 0.5); None: uniform over both
    offline_fraction: float | None = None
    #: std of Gaussian exploration noise in SB3's [-1, 1] action units (PLAS: in its latent box);
    #: None: 0.1 for deterministic actors (TD3, DDPG, TD3+BC, PLAS, BC), 0 for stochastic ones (SAC, IQL, DQS)
    noise_std: float | None = None
    #: learning rate from now on (None: the model's schedule, restarted over the online budget)
    learning_rate: float | None = None
    #: gradient steps training only the critic on the dataset before going online (None: 1000 for BC, else 0)
    critic_warmup_steps: int | None = None
    #: diffusion policies: candidates drawn per action online (None: the model's)
    n_action_candidates: int | None = None
    #: diffusion policies: softmax temperature of the candidate draw online (None: the model's)
    selection_temperature: float | None = None
    #: room for online transitions (None: the online budget, so none is ever dropped)
    buffer_size: int | None = None
    #: PLAS: env steps between two updates of the CVAE on the growing buffer (0: the CVAE stays frozen). Only
    #: for a critic on decoded actions (variant stock or reference, plas_p too); after each update every copy
    #: of the CVAE (policy, env and eval env wrappers) gets the new weights and the buffer's latents are
    #: re-encoded from the env actions taken (see :mod:`sb3_latent.finetune.cvae`)
    cvae_update_freq: int = 0
    #: PLAS: the CVAE's gradient steps per update (Adam, the CVAE's own loss, KL weight 0.5 as ``train_cvae``'s)
    cvae_gradient_steps: int = 1_000
    #: PLAS: minibatch of (observation, env action) pairs per CVAE step, drawn as the buffer draws its batches
    cvae_batch_size: int = 100
    #: PLAS: the CVAE's Adam learning rate online (``train_cvae``'s default)
    cvae_learning_rate: float = 1e-4

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> FinetuneSettings:
        """Settings from ``--hyperparams``-style values; an unknown key is an error naming the valid ones."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise FinetuneError(f"unknown fine-tuning setting(s) {', '.join(unknown)}; valid: {', '.join(names)}.")
        settings = cls(**values)
        settings.check()
        return settings

    def check(self) -> None:
        """Raise :class:`FinetuneError` naming the first setting out of range."""
        at_least = {"learning_starts": 0, "train_freq": 1, "gradient_steps": 0, "batch_size": 1,
                    "critic_warmup_steps": 0, "n_action_candidates": 1, "buffer_size": 1, "cvae_update_freq": 0,
                    "cvae_gradient_steps": 1, "cvae_batch_size": 1}  # fmt: skip
        for name, low in at_least.items():
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low):
                raise FinetuneError(f"{name} must be an integer >= {low}, got {value!r}.")
        for name in ("noise_std", "learning_rate", "selection_temperature", "offline_fraction", "cvae_learning_rate"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value)):
                raise FinetuneError(f"{name} must be a number, got {value!r}.")
        if self.offline_fraction is not None and not 0.0 <= self.offline_fraction <= 1.0:
            raise FinetuneError(f"offline_fraction must be in [0, 1] (or None: uniform), got {self.offline_fraction}.")
        if self.noise_std is not None and self.noise_std < 0:
            raise FinetuneError(f"noise_std must be >= 0, got {self.noise_std}.")
        for name in ("learning_rate", "selection_temperature", "cvae_learning_rate"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise FinetuneError(f"{name} must be > 0, got {value}.")

    def resolved(self, model: OffPolicyAlgorithm, from_bc: bool = False) -> FinetuneSettings:
        """These settings with every default filled in for ``model`` (what the run's summary records).

        :raises FinetuneError: a setting ``model`` has no use for (candidates of a non-diffusion policy,
            CVAE updates of anything but a PLAS whose critic judges decoded actions).
        """
        for name in ("n_action_candidates", "selection_temperature"):
            if getattr(self, name) is not None and not hasattr(model.policy, name):
                raise FinetuneError(f"{name} is a setting of diffusion policies; {type(model).__name__} has none.")
        if self.cvae_update_freq:
            check_cvae_updates(model)
        return dataclasses.replace(
            self,
            batch_size=int(self.batch_size or model.batch_size),
            noise_std=float(default_noise_std(model) if self.noise_std is None else self.noise_std),
            critic_warmup_steps=int(
                (BC_CRITIC_WARMUP_STEPS if from_bc else 0) if self.critic_warmup_steps is None else self.critic_warmup_steps
            ),
        )


def check_cvae_updates(model: OffPolicyAlgorithm) -> None:
    """Raise :class:`FinetuneError` unless ``model`` is a PLAS whose policy decodes latents (so holds the CVAE).

    A latent critic ``Q(s, z)`` (``variant=latent_critic``) is refused: every CVAE update changes
    which action each z means, so what it learned would silently stop holding. A critic on decoded
    actions ``Q(s, D(s, z))`` (stock, reference, PLAS+P) judges env actions, which an update leaves alone.
    """
    if not hasattr(model.policy, "latent_decoder"):
        raise FinetuneError(f"cvae_update_freq is a setting of PLAS (its CVAE); {type(model).__name__} has no CVAE.")
    if model.policy.latent_decoder is None:
        raise FinetuneError("cvae_update_freq needs PLAS's critic on decoded actions (variant stock or reference): "
                            "a latent critic Q(s, z) would be invalidated by every CVAE update.")  # fmt: skip


def default_noise_std(model: OffPolicyAlgorithm) -> float:
    """0.1 for a deterministic actor (SB3's TD3 and subclasses: DDPG, TD3+BC, PLAS), 0 for stochastic policies."""
    return DETERMINISTIC_NOISE_STD if isinstance(model, TD3) else 0.0


def configure(model: OffPolicyAlgorithm, settings: FinetuneSettings) -> None:
    """Set SB3's online knobs on ``model`` from resolved ``settings`` (:meth:`FinetuneSettings.resolved`)."""
    model.learning_starts = int(settings.learning_starts)
    model.train_freq = int(settings.train_freq)  # type: ignore[assignment]
    model._convert_train_freq()
    model.gradient_steps = int(settings.gradient_steps)
    model.batch_size = int(settings.batch_size or model.batch_size)
    dim = int(np.prod(model.action_space.shape))  # type: ignore[arg-type]
    noise = float(settings.noise_std or 0.0)
    model.action_noise = NormalActionNoise(np.zeros(dim), np.full(dim, noise)) if noise > 0 else None
    if settings.learning_rate is not None:
        model.learning_rate = float(settings.learning_rate)
        model._setup_lr_schedule()
    for name in ("n_action_candidates", "selection_temperature"):
        value = getattr(settings, name)
        if value is None:
            continue
        setattr(model.policy, name, value)
        if name in (model.policy_kwargs or {}):  # what load() rebuilds the policy with
            model.policy_kwargs[name] = value
