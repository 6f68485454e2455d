{actor_optim_factory: 'Adam, cosine decay over 30000 steps (the paper)', batch_size: '256
    (iql.yml [bench/walker2d/medium-expert-v0])', d3rlpy_config: IQLConfig, n_timesteps: 30000
    (--n-timesteps), observation_scaler: none (the paper), reward_scaler: return_based
    (the paper)}
