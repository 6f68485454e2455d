"""Offline to online: fine-tune a trained agent in its env, its replay buffer starting with the dataset.

    sb3_latent.finetune(model, env, data, n_env_steps, eval_env=..., save_dir="ft/")
    sb3-latent finetune --run logs/plas/sb3-latent-hopper-mixed-v0_1 --n-timesteps 50000

The model keeps learning with SB3's own ``learn()`` (``collect_rollouts``, ``train_freq``,
``gradient_steps``, action noise); PLAS acts in its latent space (``LatentActionWrapper``), the
CVAE frozen unless ``cvae_update_freq > 0`` (:mod:`sb3_latent.finetune.cvae`); BC goes online as
a TD3 with BC's actor. The package itself is callable:
``sb3_latent.finetune(...)`` is :func:`~sb3_latent.finetune.loop.finetune`. Public names load on
first use, so ``sb3-latent --help`` imports no torch.
"""

from __future__ import annotations

from sb3_latent._lazy import callable_package, lazy_getattr

#: public name -> module holding it
_LAZY = {
    "FinetuneArgs": "run",
    "FinetuneError": "settings",
    "FinetuneSettings": "settings",
    "MixedReplayBuffer": "buffers",
    "TransitionJournal": "journal",
    "bc_as_td3": "adapt",
    "early_dip": "run",
    "finetune": "loop",
    "finetune_run": "run",
    "load_online_data": "online_data",
    "mixed_buffer": "loop",
}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)


callable_package(__name__, "finetune")
