from sb3_latent.plas.agent import PLASAgent, load_plas_agent, save_env_agent, save_plas_agent
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.cvae_training import train_cvae
from sb3_latent.plas.decoding import LatentActionDecoder
from sb3_latent.plas.latent_box import data_latent_bound
from sb3_latent.plas.pipeline import VARIANTS, PLASSetup, latent_env, latent_policy_kwargs, load_plas, make_plas
from sb3_latent.plas.plas import PLAS
from sb3_latent.plas.policies import LatentTD3Policy
from sb3_latent.plas.wrapper import LatentActionWrapper, find_latent_wrapper

__all__ = [
    "PLAS",
    "VARIANTS",
    "LatentActionDecoder",
    "LatentActionWrapper",
    "LatentReplayBuffer",
    "LatentTD3Policy",
    "PLASAgent",
    "PLASSetup",
    "data_latent_bound",
    "load_plas",
    "load_plas_agent",
    "find_latent_wrapper",
    "latent_env",
    "latent_policy_kwargs",
    "make_plas",
    "save_env_agent",
    "save_plas_agent",
    "train_cvae",
]
