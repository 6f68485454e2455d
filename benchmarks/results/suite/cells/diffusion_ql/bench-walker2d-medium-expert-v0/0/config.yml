{batch_size: 256, eta: 1.0, grad_norm: 5.0, learning_rate: 0.0003, lr_decay: null,
  n_action_candidates: 50, n_diffusion_steps: 5, n_timesteps: 30000, policy: DiffusionPolicy,
  reward_scale: 1.0}
