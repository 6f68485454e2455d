{batch_size: 256, expectile: 0.7, gamma: 0.99, learning_rate: 0.0003, lr_decay: cosine,
  max_weight: 100.0, n_timesteps: 30000, normalize_observations: false, normalize_reward: true,
  policy: MlpPolicy, policy_kwargs: 'dict(net_arch=[256, 256])', tau: 0.005, temperature: 3.0}
