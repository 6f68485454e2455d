"""Plain torch modules, testable without SB3: the CVAE of PLAS, the diffusion model of DQS, the obs normaliser.

Their training loops belong to the algorithms (PLAS's CVAE stage: :mod:`sb3_latent.plas.cvae_training`)."""

from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.models.diffusion import GaussianDiffusion, NoisePredictor, SinusoidalTimeEmbedding, make_schedule
from sb3_latent.models.normalization import ObsNormalizer

__all__ = [
    "ConditionalVAE",
    "GaussianDiffusion",
    "NoisePredictor",
    "ObsNormalizer",
    "SinusoidalTimeEmbedding",
    "make_schedule",
]
