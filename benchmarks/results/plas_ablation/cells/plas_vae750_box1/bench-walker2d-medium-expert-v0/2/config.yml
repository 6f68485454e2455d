batch_size: 100
cvae_batch_size: 100
cvae_hidden_sizes: [750, 750]
cvae_kl_weight: 0.5
cvae_learning_rate: 0.0001
cvae_n_timesteps: 20000
cvae_seed: null
gamma: 0.99
learning_rate: 0.001
max_latent_action: 1.0
n_timesteps: 30000
policy_delay: 1
policy_kwargs: dict(net_arch=[400, 300], actor_lr_scale=0.1)
target_policy_noise: 0.0
tau: 0.005
variant: stock
