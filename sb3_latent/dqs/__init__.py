from sb3_latent.dqs.dqs import DQS, CriticDivergenceError, DiffusionBC, DiffusionQL
from sb3_latent.dqs.policies import DiffusionPolicy, TwinCritic

__all__ = ["DQS", "CriticDivergenceError", "DiffusionBC", "DiffusionPolicy", "DiffusionQL", "TwinCritic"]
