{batch_size: '100 (plas.yml [bench/walker2d/medium-replay-v0])', d3rlpy_config: PLASConfig,
  n_timesteps: 30000 (--n-timesteps), observation_scaler: none (the paper), reward_scaler: none
    (the paper), warmup_steps: '20000.0 (cvae_n_timesteps of plas.yml [bench/walker2d/medium-replay-v0])'}
