# IQL (Implicit Q-Learning, Kostrikov, Nair & Levine, ICLR 2022, https://arxiv.org/abs/2110.06169):
# V(s) by expectile regression on the target critics at dataset actions, Q(s, a) on r + gamma V(s'),
# the policy by advantage-weighted regression, weights exp(temperature * (Q - V)) clipped at 100.
# Keys: sb3_latent.iql.IQL's arguments.
#
# Per-task settings: the paper's Table / the IQL code's configs (ikostrikov/implicit_q_learning): 256-256
# networks, Adam 3e-4 for all with cosine decay of the actor's, batch 256, tau 0.005, gamma 0.99, 1M steps;
#   locomotion  expectile 0.7, temperature 3.0, rewards scaled so episode returns span 1000 (normalize_reward)
#   antmaze     expectile 0.9, temperature 10.0, rewards r - 1 (reward_shift -1), not scaled
#   kitchen     expectile 0.7, temperature 0.5, actor dropout 0.1, rewards as they are
# Observations are not normalised in the IQL code (normalize_observations: false; CORL's IQL z-scores them).
# Point mazes: no published IQL settings; the locomotion ones.
# Minari's mujoco/*-v0 datasets are Gymnasium v5 data, not D4RL's: scores do not compare with the paper's.

default: &default
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  expectile: 0.7
  temperature: 3.0
  max_weight: 100.0
  learning_rate: !!float 3e-4
  lr_decay: cosine
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  normalize_reward: true
  normalize_observations: false
  policy_kwargs: "dict(net_arch=[256, 256])"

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

D4RL/kitchen/complete-v2: &kitchen
  <<: *default
  temperature: 0.5
  normalize_reward: false
  policy_kwargs: "dict(net_arch=[256, 256], dropout_rate=0.1)"
D4RL/kitchen/partial-v2: *kitchen
D4RL/kitchen/mixed-v2: *kitchen

D4RL/pointmaze/umaze-v2: *default
D4RL/pointmaze/umaze-dense-v2: *default
D4RL/pointmaze/medium-v2: *default
D4RL/pointmaze/medium-dense-v2: *default
D4RL/pointmaze/large-v2: *default
D4RL/pointmaze/large-dense-v2: *default
D4RL/pointmaze/open-v2: *default
D4RL/pointmaze/open-dense-v2: *default

D4RL/antmaze/umaze-v1: &antmaze {<<: *default, expectile: 0.9, temperature: 10.0, normalize_reward: false, reward_shift: -1.0}
D4RL/antmaze/umaze-diverse-v1: *antmaze
D4RL/antmaze/medium-play-v1: *antmaze
D4RL/antmaze/medium-diverse-v1: *antmaze
D4RL/antmaze/large-play-v1: *antmaze
D4RL/antmaze/large-diverse-v1: *antmaze

# The bundled dataset (60k transitions, medium-replay-like): a budget that runs on a laptop CPU.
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
