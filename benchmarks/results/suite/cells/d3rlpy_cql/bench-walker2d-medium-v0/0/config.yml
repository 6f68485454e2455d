{batch_size: 256 (d3rlpy), d3rlpy_config: CQLConfig, n_timesteps: 30000 (--n-timesteps),
  observation_scaler: none (the paper), reward_scaler: none (the paper)}
