"""sb3-latent: offline reinforcement learning for Stable-Baselines3, Gymnasium and Minari."""

__version__ = "0.1.0"

from sb3_latent._lazy import lazy_getattr  # noqa: E402

#: public name -> module holding it; loaded on first use, so `sb3-latent --help` imports no torch
_LAZY = {
    "data": "data",
    "evaluate": "evaluation",
    "export": "export",
    "finetune": "finetune",
    "latest_checkpoint": "offline",
    "resume_offline": "offline",
    "train_offline": "offline",
}

__all__ = ["__version__", "data", "evaluate", "export", "finetune", "latest_checkpoint", "resume_offline", "train_offline"]

__getattr__ = lazy_getattr(__name__, _LAZY)
