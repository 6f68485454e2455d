# Diffusion-BC (DQS Table 3's ablation, eta = 0): the diffusion policy trained with the noise-prediction
# loss only, one action per observation, no critic -- sb3_latent.dqs.DiffusionBC. Same optimiser,
# schedule and per-task grad_norm as dqs.yml, so the two differ only in the Q term.

default: &default
  n_timesteps: !!float 1e6
  policy: DiffusionPolicy
  n_diffusion_steps: 5
  learning_rate: !!float 3e-4
  lr_decay: cosine
  batch_size: 256
  grad_norm: 9.0

mujoco/halfcheetah/medium-v0: {<<: *default, grad_norm: 9.0}
mujoco/halfcheetah/medium-replay-v0: {<<: *default, grad_norm: 2.0}
mujoco/halfcheetah/expert-v0: {<<: *default, grad_norm: 7.0}
mujoco/halfcheetah/simple-v0: {<<: *default, grad_norm: 9.0}
mujoco/hopper/medium-v0: {<<: *default, grad_norm: 9.0}
mujoco/hopper/medium-replay-v0: {<<: *default, grad_norm: 4.0}
mujoco/hopper/expert-v0: {<<: *default, grad_norm: 5.0}
mujoco/hopper/simple-v0: {<<: *default, grad_norm: 9.0}
mujoco/walker2d/medium-v0: {<<: *default, grad_norm: 1.0}
mujoco/walker2d/medium-replay-v0: {<<: *default, grad_norm: 4.0}
mujoco/walker2d/expert-v0: {<<: *default, grad_norm: 5.0}
mujoco/walker2d/simple-v0: {<<: *default, grad_norm: 1.0}

D4RL/kitchen/complete-v2: {<<: *default, grad_norm: 9.0, n_timesteps: !!float 2.5e5}
D4RL/kitchen/partial-v2: {<<: *default, grad_norm: 10.0}
D4RL/kitchen/mixed-v2: {<<: *default, grad_norm: 10.0}

D4RL/pointmaze/umaze-v2: *default
D4RL/pointmaze/umaze-dense-v2: *default
D4RL/pointmaze/medium-v2: *default
D4RL/pointmaze/medium-dense-v2: *default
D4RL/pointmaze/large-v2: *default
D4RL/pointmaze/large-dense-v2: *default
D4RL/pointmaze/open-v2: *default
D4RL/pointmaze/open-dense-v2: *default

D4RL/antmaze/umaze-v1: {<<: *default, grad_norm: 2.0}
D4RL/antmaze/umaze-diverse-v1: {<<: *default, grad_norm: 3.0}
D4RL/antmaze/medium-play-v1: {<<: *default, grad_norm: 2.0}
D4RL/antmaze/medium-diverse-v1: {<<: *default, grad_norm: 1.0}
D4RL/antmaze/large-play-v1: {<<: *default, grad_norm: 10.0}
D4RL/antmaze/large-diverse-v1: {<<: *default, grad_norm: 7.0}

sb3-latent/hopper/mixed-v0: {<<: *default, grad_norm: 4.0, n_timesteps: !!float 2e4}

# Datasets recorded by benchmarks/make_datasets.py (Hopper medium, HalfCheetah medium-replay-like), CPU budgets.
bench/hopper/medium-v0: {<<: *default, grad_norm: 9.0, n_timesteps: !!float 2e4}      # hopper-medium
bench/halfcheetah/mixed-v0: {<<: *default, grad_norm: 2.0, n_timesteps: !!float 2e4}  # halfcheetah-medium-replay

# The Walker2d-v5 suite of `benchmarks/make_datasets.py --suite walker2d` (D4RL's five splits, made
# here): each split takes its Minari/D4RL counterpart's settings (random: `simple`'s, expert and
# medium-expert: `expert`'s, which are the medium-expert values), at the issue-15 grid's CPU budget.
bench/walker2d/random-v0: {<<: *default, n_timesteps: !!float 3e4, grad_norm: 1.0}
bench/walker2d/medium-v0: {<<: *default, n_timesteps: !!float 3e4, grad_norm: 1.0}
bench/walker2d/medium-replay-v0: {<<: *default, n_timesteps: !!float 3e4, grad_norm: 4.0}
bench/walker2d/medium-expert-v0: {<<: *default, n_timesteps: !!float 3e4, grad_norm: 5.0}
bench/walker2d/expert-v0: {<<: *default, n_timesteps: !!float 3e4, grad_norm: 5.0}
