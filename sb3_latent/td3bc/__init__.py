from sb3_latent.td3bc.policies import TD3BCPolicy
from sb3_latent.td3bc.td3bc import TD3BC

__all__ = ["TD3BC", "TD3BCPolicy"]
