{batch_size: 256, grad_norm: 5.0, learning_rate: 0.0003, lr_decay: cosine, n_diffusion_steps: 5,
  n_timesteps: 30000, policy: DiffusionPolicy}
