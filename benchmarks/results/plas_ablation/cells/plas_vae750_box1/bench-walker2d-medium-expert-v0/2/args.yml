algo: plas
conf_file: null
config_entry: /work/wt-grid/zoo_configs/plas.yml [bench/walker2d/medium-expert-v0]
dataset: bench/walker2d/medium-expert-v0
device: cpu
env: null
env_id: Walker2d-v5
eval_episodes: 10
eval_freq: 5000
exp_id: 0
gym_packages: []
hyperparams:
  cvae_hidden_sizes: [750, 750]
keep_checkpoints: 3
log_folder: /work/build/logs/ablation/plas_vae750_box1
n_timesteps: 30000
no_env: false
no_progress: true
ope: false
ope_fqe_steps: 2000
ope_fraction: 0.1
package_version: 0.1.0
resume: false
seed: 2
select_by: eval
tensorboard_log: null
verbose: 1
