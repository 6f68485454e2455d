# DQS (Diffusion-Q Synergy, Li, Zhu, Que 2025): a T = 5 DDPM policy trained with L_bc + eta * L_q, the
# Q term on late-denoised dataset actions (q_guidance: late). Keys: sb3_latent.dqs.DQS's arguments.
#
# Per-task settings: DQS Table A1 (taken from Diffusion-QL), ../shared/specs/dqs.md -- lr 3e-4 with
# cosine decay everywhere; grad_norm per task; eta 1.0 locomotion, 0.005 kitchen. Rewards: rescaled so
# episode returns span 1000 (reward_scale: auto) as the DQS code does; antmaze as Diffusion-QL,
# (r - 0.5) * 4 (reward_scale 4, reward_shift -2) with the max-Q backup.
# Minari hosts expert/medium/simple mujoco data (Gymnasium v5): `expert` takes the medium-expert
# settings, `simple` the medium ones (no published values for either).

default: &default
  n_timesteps: !!float 1e6
  policy: DiffusionPolicy
  q_guidance: late
  n_diffusion_steps: 5
  n_action_candidates: 50
  learning_rate: !!float 3e-4
  lr_decay: cosine
  batch_size: 256
  eta: 1.0
  grad_norm: 9.0
  reward_scale: auto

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

# Kitchen: eta 0.005; kitchen-complete trains 250 epochs of 1000 steps (Diffusion-QL).
D4RL/kitchen/complete-v2: {<<: *default, eta: 0.005, grad_norm: 9.0, n_timesteps: !!float 2.5e5}
D4RL/kitchen/partial-v2: {<<: *default, eta: 0.005, grad_norm: 10.0}
D4RL/kitchen/mixed-v2: {<<: *default, eta: 0.005, grad_norm: 10.0}

# Point mazes: no published DQS / Diffusion-QL settings; the defaults.
D4RL/pointmaze/umaze-v2: *default
D4RL/pointmaze/umaze-dense-v2: *default
D4RL/pointmaze/medium-v2: *default
D4RL/pointmaze/medium-dense-v2: *default
D4RL/pointmaze/large-v2: *default
D4RL/pointmaze/large-dense-v2: *default
D4RL/pointmaze/open-v2: *default
D4RL/pointmaze/open-dense-v2: *default

# Ant mazes (Diffusion-QL; DQS does not report them): eta 0.5-4.5 per maze, max-Q backup, (r - 0.5) * 4.
# Diffusion-QL's per-task table (its main.py): umaze has no max-Q backup, medium-play uses lr 1e-3.
D4RL/antmaze/umaze-diverse-v1: &antmaze {<<: *default, max_q_backup: true, reward_scale: 4.0, reward_shift: -2.0, eta: 2.0, grad_norm: 3.0}
D4RL/antmaze/umaze-v1: {<<: *antmaze, max_q_backup: false, eta: 0.5, grad_norm: 2.0}
D4RL/antmaze/medium-play-v1: {<<: *antmaze, eta: 2.0, grad_norm: 2.0, learning_rate: !!float 1e-3}
D4RL/antmaze/medium-diverse-v1: {<<: *antmaze, eta: 3.0, grad_norm: 1.0}
D4RL/antmaze/large-play-v1: {<<: *antmaze, eta: 4.5, grad_norm: 10.0}
D4RL/antmaze/large-diverse-v1: {<<: *antmaze, eta: 3.5, grad_norm: 7.0}

# The bundled dataset (medium-replay-like Hopper): hopper-medium-replay's grad_norm, a CPU-sized budget.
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
