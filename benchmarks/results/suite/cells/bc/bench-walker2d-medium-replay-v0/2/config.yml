{batch_size: 256, learning_rate: 0.001, n_timesteps: 30000, policy: MlpPolicy, policy_kwargs: 'dict(net_arch=[400,
    300])'}
