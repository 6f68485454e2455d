# PLAS+P: PLAS with the perturbation layer, a residual |delta|_inf <= phi on the decoded action (in
# SB3's [-1, 1] action units), trained with the actor. Same keys as plas.yml plus `phi`.
#
# phi matters per dataset (../shared/specs/plas.md): with phi = 0.05 everywhere the reference PLAS+P
# collapses on hopper/walker2d medium-replay and hopper medium-expert. The values below are d3rlpy's
# per-dataset phi: medium and medium-replay as published, expert datasets take the medium-expert
# value (more perturbation hurts on expert data), Minari's `simple` (low-quality) datasets the random one.

default: &default
  n_timesteps: !!float 5e5
  variant: stock        # stock TD3 + decoding critic, as plas.yml
  phi: 0.05
  cvae_n_timesteps: !!float 5e5
  cvae_batch_size: 100
  cvae_learning_rate: !!float 1e-4
  cvae_hidden_sizes: [750, 750]
  cvae_kl_weight: 0.5
  max_latent_action: 2.0  # the reference code's: PLAS's 1.0 (plas.yml) was measured without the residual, not with it
  learning_rate: !!float 1e-3
  batch_size: 100
  tau: 0.005
  gamma: 0.99
  policy_delay: 1
  target_policy_noise: 0.0
  policy_kwargs: "dict(net_arch=[400, 300], actor_lr_scale=0.1)"

mujoco/halfcheetah/medium-v0: {<<: *default, phi: 0.1}
mujoco/halfcheetah/medium-replay-v0: &medium_replay {<<: *default, phi: 0.05, cvae_hidden_sizes: [128, 128]}
mujoco/halfcheetah/expert-v0: {<<: *default, phi: 0.01}
mujoco/halfcheetah/simple-v0: {<<: *default, phi: 0.01}
mujoco/hopper/medium-v0: {<<: *default, phi: 0.01}
mujoco/hopper/medium-replay-v0: {<<: *medium_replay, phi: 0.2}
mujoco/hopper/expert-v0: {<<: *default, phi: 0.01}
mujoco/hopper/simple-v0: {<<: *default, phi: 0.5}
mujoco/walker2d/medium-v0: {<<: *default, phi: 0.1}
# No published phi for walker2d-medium-replay; 0.05 collapsed in the reference: hopper-medium-replay's 0.2.
mujoco/walker2d/medium-replay-v0: {<<: *medium_replay, phi: 0.2}
mujoco/walker2d/expert-v0: {<<: *default, phi: 0.01}
mujoco/walker2d/simple-v0: {<<: *default, phi: 0.05}

D4RL/kitchen/complete-v2: *default
D4RL/kitchen/partial-v2: *default
D4RL/kitchen/mixed-v2: *default
D4RL/pointmaze/umaze-v2: *default
D4RL/pointmaze/umaze-dense-v2: *default
D4RL/pointmaze/medium-v2: *default
D4RL/pointmaze/medium-dense-v2: *default
D4RL/pointmaze/large-v2: *default
D4RL/pointmaze/large-dense-v2: *default
D4RL/pointmaze/open-v2: *default
D4RL/pointmaze/open-dense-v2: *default
D4RL/antmaze/umaze-v1: *default
D4RL/antmaze/umaze-diverse-v1: *default
D4RL/antmaze/medium-play-v1: *default
D4RL/antmaze/medium-diverse-v1: *default
D4RL/antmaze/large-play-v1: *default
D4RL/antmaze/large-diverse-v1: *default

# The bundled dataset (medium-replay-like Hopper): hopper-medium-replay's phi, a CPU-sized budget.
sb3-latent/hopper/mixed-v0:
  <<: *medium_replay
  phi: 0.2
  n_timesteps: !!float 3e4
  cvae_n_timesteps: !!float 2e4

# Datasets recorded by benchmarks/make_datasets.py (Hopper medium, HalfCheetah medium-replay-like), CPU budgets.
bench/hopper/medium-v0: &bench
  <<: *default
  phi: 0.01                 # d3rlpy's hopper-medium
  n_timesteps: !!float 3e4
  cvae_n_timesteps: !!float 2e4
  cvae_hidden_sizes: [256, 256]
bench/halfcheetah/mixed-v0: {<<: *bench, phi: 0.05}   # halfcheetah-medium-replay

# The Walker2d-v5 suite of `benchmarks/make_datasets.py --suite walker2d` (D4RL's five splits, made
# here): each split takes its Minari/D4RL counterpart's settings (random: `simple`'s, expert and
# medium-expert: `expert`'s, which are the medium-expert values), at the issue-15 grid's CPU budget.
bench/walker2d/random-v0: {<<: *default, phi: 0.05, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
bench/walker2d/medium-v0: {<<: *default, phi: 0.1, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
bench/walker2d/medium-replay-v0: {<<: *medium_replay, phi: 0.2, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4}
bench/walker2d/medium-expert-v0: {<<: *default, phi: 0.01, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
bench/walker2d/expert-v0: {<<: *default, phi: 0.01, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
