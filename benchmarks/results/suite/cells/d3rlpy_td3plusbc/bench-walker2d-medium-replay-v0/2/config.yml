{batch_size: '256 (td3bc.yml [bench/walker2d/medium-replay-v0])', d3rlpy_config: TD3PlusBCConfig,
  n_timesteps: 30000 (--n-timesteps), observation_scaler: standard (the paper), reward_scaler: none
    (the paper)}
