"""Diffusion-QL and Diffusion-BC: :class:`~sb3_latent.dqs.DQS` with other defaults, the same update.

Each preset only changes default arguments. Its positional arguments are :class:`DQS`'s
(``policy``, ``env``, ``dataset``); every other :class:`DQS` argument can still be passed by
keyword. The changed defaults stay in the ``__init__`` signature, where the zoo's
``constructor_keys`` reads them (it follows ``**kwargs`` up the MRO to :class:`DQS`'s).
"""

from __future__ import annotations

from typing import Any

from sb3_latent.dqs.dqs import DQS


class DiffusionQL(DQS):
    """Diffusion-QL (Wang, Hunt, Zhou, ICLR 2023, https://arxiv.org/abs/2208.06193) as a :class:`DQS` preset.

    Differs from DQS's defaults in: ``q_guidance="full"`` (backprop through the whole chain
    from noise), ``schedule="vp"``, plain Mish critics (``critic_layer_norm=False``), Polyak
    targets, Adam for the denoiser (``weight_decay=0``), initial acting noise 1, and, as its
    reference code runs: a constant learning rate (``lr_decay=None``: its ``--lr_decay`` is off by
    default, and when on it stepped a no-op schedule) and acting with the online denoiser
    (``act_with_ema=False``: its EMA copy only draws the critic target's a'). Every :class:`DQS`
    argument can still be passed.
    """

    def __init__(
        self,
        *args: Any,
        q_guidance: str = "full",
        schedule: str = "vp",
        critic_layer_norm: bool = False,
        target_update: str | None = "polyak",
        weight_decay: float = 0.0,
        action_noise_scale: float = 1.0,
        lr_decay: str | None = None,
        act_with_ema: bool = False,
        **kwargs: Any,
    ):
        super().__init__(
            *args,
            q_guidance=q_guidance,
            schedule=schedule,
            critic_layer_norm=critic_layer_norm,
            target_update=target_update,
            weight_decay=weight_decay,
            action_noise_scale=action_noise_scale,
            lr_decay=lr_decay,
            act_with_ema=act_with_ema,
            **kwargs,
        )


class DiffusionBC(DQS):
    """Diffusion-BC (DQS Table 3 ablation, eta = 0) as a :class:`DQS` preset: only the noise-prediction loss.

    ``q_guidance="none"`` and one action per observation (``n_action_candidates=1``), so no critic
    is trained. With ``n_action_candidates > 1`` the critics are trained (on the behaviour
    policy's samples) and pick among the candidates.
    """

    def __init__(self, *args: Any, q_guidance: str = "none", n_action_candidates: int = 1, **kwargs: Any):
        super().__init__(*args, q_guidance=q_guidance, n_action_candidates=n_action_candidates, **kwargs)
