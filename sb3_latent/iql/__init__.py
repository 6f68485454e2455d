from sb3_latent.iql.iql import IQL, advantage_weights, expectile_loss
from sb3_latent.iql.policies import GaussianActor, IQLPolicy, ValueNet

__all__ = ["IQL", "GaussianActor", "IQLPolicy", "ValueNet", "advantage_weights", "expectile_loss"]
