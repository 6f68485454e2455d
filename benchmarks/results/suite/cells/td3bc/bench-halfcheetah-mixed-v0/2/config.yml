{alpha: 2.5, batch_size: 256, gamma: 0.99, learning_rate: 0.0003, n_timesteps: 30000,
  policy: MlpPolicy, policy_delay: 2, policy_kwargs: 'dict(net_arch=[256, 256])',
  target_noise_clip: 0.5, target_policy_noise: 0.2, tau: 0.005}
