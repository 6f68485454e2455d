# PLAS (Zhou, Bajracharya, Held, CoRL 2020, https://arxiv.org/abs/2011.07213): a CVAE, then TD3 in its
# latent action space. `sb3-latent train --algo plas --dataset DATASET_ID` runs both stages.
#
# Keys: the TD3 stage's constructor arguments (PLAS / SB3 TD3), `policy_kwargs` for LatentTD3Policy, and
#   n_timesteps        gradient steps of the TD3 stage
#   cvae_*             the CVAE stage (a CVAE trained for the same dataset and cvae_* settings is reused
#                      from LOG_DIR/cvae_cache/); cvae_seed: the CVAE's seed, 0 (one CVAE for every run
#                      seed) or null (the run's seed: one CVAE per seed, as the reference code)
#   max_latent_action  bound of the latent box (2.0 in the reference code), or auto (read off the data:
#                      the bound holding 99 % of the encoder means, plas/latent_box.py)
#   variant            reference (the paper's update: critic on the dataset's actions, lambda-mixed
#                      twin target), stock (stock TD3, critic on decoded actions) or latent_critic
# Defaults are the reference code's (../shared/specs/plas.md) but for the latent box (1.0, not 2.0) and the
# CVAE's seed (the run's), measured below; the VAE is 128-128 on medium-replay data as in d3rlpy's
# reproduction, 750-750 elsewhere.
# Minari's mujoco/*-v0 datasets are Gymnasium v5 data, not D4RL's: scores do not compare with the paper's.

default: &default
  n_timesteps: !!float 5e5
  # stock TD3 + decoding critic. The paper's own update (`reference`) on the suite at these defaults,
  # 3 seeds: Hopper 27.1 +- 6.7 (stock 14.6 +- 12.8), HalfCheetah 21.1 +- 0.8 (19.9 +- 3.5), but Walker2d
  # medium-expert 76.3 +- 19.1 (86.7 +- 6.1), medium 25.8 +- 9.9 (30.6 +- 2.2), medium-replay 14.3 +- 1.3
  # (17.6 +- 5.1): it loses on the three Walker2d splits, so stock stays.
  variant: stock
  cvae_n_timesteps: !!float 5e5
  cvae_batch_size: 100
  cvae_learning_rate: !!float 1e-4
  cvae_hidden_sizes: [750, 750]
  cvae_kl_weight: 0.5
  # The latent box and the CVAE seed: bound 1.0 (the reference code's 2.0 halved), one CVAE per run seed.
  # TD3 pins 58-97 % of its latent components at the box's edge; at bound 1 the corners lie at the
  # prior's typical norm sqrt(latent_dim), at bound 2 twice beyond it. On the committed suite (3 seeds,
  # 30k TD3 steps, benchmarks/README.md "PLAS on the suite"), against bound 2 with one shared CVAE:
  # Walker2d medium-expert 86.7 +- 6.1 (45.0 +- 9.6), medium 30.6 +- 2.2 (18.0 +- 13.1), medium-replay
  # 17.6 +- 5.1 (11.2 +- 1.9), Hopper 14.6 +- 12.8 (8.9 +- 6.2), HalfCheetah 19.9 +- 3.5 (22.8 +- 1.1):
  # it costs 2.9 there, every other dataset gains. No seed's mean Q came near r_max / (1 - gamma) (peak
  # 281 against 781); at bound 2 two Walker2d medium seeds went past it (942 and 1,391).
  max_latent_action: 1.0
  cvae_seed: null       # one CVAE per seed, as the reference code: one bad CVAE no longer fails every seed
  learning_rate: !!float 1e-3          # critic; the actor learns at actor_lr_scale (0.1) times it
  batch_size: 100
  tau: 0.005
  gamma: 0.99
  policy_delay: 1
  target_policy_noise: 0.0
  policy_kwargs: "dict(net_arch=[400, 300], actor_lr_scale=0.1)"

# Minari ports of the D4RL locomotion tasks (Minari hosts expert, medium and simple; medium-replay
# entries are for ports or `sb3-latent collect` recordings under these ids).
mujoco/halfcheetah/medium-replay-v0: &medium_replay
  <<: *default
  cvae_hidden_sizes: [128, 128]
mujoco/halfcheetah/medium-v0: *default
mujoco/halfcheetah/expert-v0: *default
mujoco/halfcheetah/simple-v0: *default
mujoco/hopper/medium-v0: *default
mujoco/hopper/medium-replay-v0: *medium_replay
mujoco/hopper/expert-v0: *default
mujoco/hopper/simple-v0: *default
mujoco/walker2d/medium-v0: *default
mujoco/walker2d/medium-replay-v0: *medium_replay
mujoco/walker2d/expert-v0: *default
mujoco/walker2d/simple-v0: *default

# Kitchen and mazes: the paper's defaults (it reports antmaze-umaze 62.0).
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

# The bundled dataset (60k transitions, medium-replay-like): a budget that runs on a laptop CPU.
sb3-latent/hopper/mixed-v0:
  <<: *medium_replay
  n_timesteps: !!float 3e4
  cvae_n_timesteps: !!float 2e4

# Datasets recorded by benchmarks/make_datasets.py (Hopper medium, HalfCheetah medium-replay-like), CPU budgets.
bench/hopper/medium-v0: &bench
  <<: *default
  n_timesteps: !!float 3e4
  cvae_n_timesteps: !!float 2e4
  cvae_hidden_sizes: [256, 256]
bench/halfcheetah/mixed-v0: *bench

# The Walker2d-v5 suite of `benchmarks/make_datasets.py --suite walker2d` (D4RL's five splits, made
# here): each split takes its Minari/D4RL counterpart's settings (random: `simple`'s, expert and
# medium-expert: `expert`'s, which are the medium-expert values), at the issue-15 grid's CPU budget.
bench/walker2d/random-v0: {<<: *default, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
bench/walker2d/medium-v0: {<<: *default, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
bench/walker2d/medium-replay-v0: {<<: *medium_replay, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4}
bench/walker2d/medium-expert-v0: {<<: *default, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
bench/walker2d/expert-v0: {<<: *default, n_timesteps: !!float 3e4, cvae_n_timesteps: !!float 2e4, cvae_hidden_sizes: [256, 256]}
