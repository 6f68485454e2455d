from sb3_latent.dqs.dqs import DQS
from sb3_latent.dqs.policies import DiffusionPolicy, TwinCritic
from sb3_latent.dqs.presets import DiffusionBC, DiffusionQL
from sb3_latent.dqs.utils import CosineSchedule, CriticDivergenceError

__all__ = [
    "DQS",
    "CosineSchedule",
    "CriticDivergenceError",
    "DiffusionBC",
    "DiffusionPolicy",
    "DiffusionQL",
    "TwinCritic",
]
