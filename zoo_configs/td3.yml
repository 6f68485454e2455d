# Plain stock SB3 TD3 trained offline on the dataset: the failure baseline (extrapolation error makes
# its critic overestimate actions the data never took). Same networks, batch and critic learning rate
# as PLAS's TD3 stage, TD3's own target policy smoothing and policy delay.
# Observations are z-scored inside the policy with the dataset's statistics (normalize_observations).

default: &default
  n_timesteps: !!float 5e5
  policy: MlpPolicy
  learning_rate: !!float 1e-3
  batch_size: 100
  tau: 0.005
  gamma: 0.99
  policy_delay: 2
  target_policy_noise: 0.2
  target_noise_clip: 0.5
  policy_kwargs: "dict(net_arch=[400, 300])"

mujoco/halfcheetah/medium-v0: *default
mujoco/halfcheetah/medium-replay-v0: *default
mujoco/halfcheetah/expert-v0: *default
mujoco/halfcheetah/simple-v0: *default
mujoco/hopper/medium-v0: *default
mujoco/hopper/medium-replay-v0: *default
mujoco/hopper/expert-v0: *default
mujoco/hopper/simple-v0: *default
mujoco/walker2d/medium-v0: *default
mujoco/walker2d/medium-replay-v0: *default
mujoco/walker2d/expert-v0: *default
mujoco/walker2d/simple-v0: *default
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

sb3-latent/hopper/mixed-v0:
  <<: *default
  n_timesteps: !!float 3e4

# Datasets recorded by benchmarks/make_datasets.py (Hopper medium, HalfCheetah medium-replay-like), CPU budgets.
bench/hopper/medium-v0: &bench {<<: *default, n_timesteps: !!float 3e4}
bench/halfcheetah/mixed-v0: *bench

# The Walker2d-v5 suite of `benchmarks/make_datasets.py --suite walker2d` (D4RL's five splits, made
# here): each split takes its Minari/D4RL counterpart's settings (random: `simple`'s, expert and
# medium-expert: `expert`'s, which are the medium-expert values), at the issue-15 grid's CPU budget.
bench/walker2d/random-v0: {<<: *default, n_timesteps: !!float 3e4}
bench/walker2d/medium-v0: {<<: *default, n_timesteps: !!float 3e4}
bench/walker2d/medium-replay-v0: {<<: *default, n_timesteps: !!float 3e4}
bench/walker2d/medium-expert-v0: {<<: *default, n_timesteps: !!float 3e4}
bench/walker2d/expert-v0: {<<: *default, n_timesteps: !!float 3e4}
