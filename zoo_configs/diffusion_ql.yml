# Diffusion-QL (Wang, Hunt, Zhou, ICLR 2023): the Q term backpropagated through the whole denoising
# chain from noise (q_guidance: full), 'vp' schedule, plain Mish critics -- sb3_latent.dqs.DiffusionQL.
#
# Its per-task table (the source of DQS Table A1, ../shared/specs/dqs.md): lr 3e-4, grad_norm per
# task, eta 1.0 locomotion, 0.005 kitchen; rewards as the dataset gives them except antmaze,
# (r - 0.5) * 4 with the max-Q backup. As its code runs (not as its table says): the learning rate is
# constant (--lr_decay is off by default there, and stepped a no-op schedule when on), locomotion
# trains 2000 epochs of 1000 steps = 2M, kitchen-complete 250 epochs, the rest 1000; the online
# denoiser acts (act_with_ema: false, the preset's default). `expert` takes the medium-expert settings, `simple`
# the medium ones (Minari's mujoco data; no published values).

default: &default
  n_timesteps: !!float 1e6
  policy: DiffusionPolicy
  n_diffusion_steps: 5
  n_action_candidates: 50
  learning_rate: !!float 3e-4
  lr_decay: null
  batch_size: 256
  eta: 1.0
  grad_norm: 9.0
  reward_scale: 1.0

mujoco/halfcheetah/medium-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 9.0}
mujoco/halfcheetah/medium-replay-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 2.0}
mujoco/halfcheetah/expert-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 7.0}
mujoco/halfcheetah/simple-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 9.0}
mujoco/hopper/medium-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 9.0}
mujoco/hopper/medium-replay-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 4.0}
mujoco/hopper/expert-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 5.0}
mujoco/hopper/simple-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 9.0}
mujoco/walker2d/medium-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 1.0}
mujoco/walker2d/medium-replay-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 4.0}
mujoco/walker2d/expert-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 5.0}
mujoco/walker2d/simple-v0: {<<: *default, n_timesteps: !!float 2e6, grad_norm: 1.0}

D4RL/kitchen/complete-v2: {<<: *default, eta: 0.005, grad_norm: 9.0, n_timesteps: !!float 2.5e5}
D4RL/kitchen/partial-v2: {<<: *default, eta: 0.005, grad_norm: 10.0}
D4RL/kitchen/mixed-v2: {<<: *default, eta: 0.005, grad_norm: 10.0}

D4RL/pointmaze/umaze-v2: *default
D4RL/pointmaze/umaze-dense-v2: *default
D4RL/pointmaze/medium-v2: *default
D4RL/pointmaze/medium-dense-v2: *default
D4RL/pointmaze/large-v2: *default
D4RL/pointmaze/large-dense-v2: *default
D4RL/pointmaze/open-v2: *default
D4RL/pointmaze/open-dense-v2: *default

# Diffusion-QL's per-task table (its main.py): umaze has no max-Q backup, medium-play uses lr 1e-3.
D4RL/antmaze/umaze-diverse-v1: &antmaze {<<: *default, max_q_backup: true, reward_scale: 4.0, reward_shift: -2.0, eta: 2.0, grad_norm: 3.0}
D4RL/antmaze/umaze-v1: {<<: *antmaze, max_q_backup: false, eta: 0.5, grad_norm: 2.0}
D4RL/antmaze/medium-play-v1: {<<: *antmaze, eta: 2.0, grad_norm: 2.0, learning_rate: !!float 1e-3}
D4RL/antmaze/medium-diverse-v1: {<<: *antmaze, eta: 3.0, grad_norm: 1.0}
D4RL/antmaze/large-play-v1: {<<: *antmaze, eta: 4.5, grad_norm: 10.0}
D4RL/antmaze/large-diverse-v1: {<<: *antmaze, eta: 3.5, grad_norm: 7.0}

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
