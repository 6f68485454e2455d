"""The zoo config keys the runner knows: rejected offline (with the reason), common, data and PLAS keys."""

from __future__ import annotations

import copy
from typing import Any

from sb3_latent.plas.cache import DEFAULT_CVAE_SETTINGS
from sb3_latent.plas.decoding import MAX_LATENT_ACTION

#: keys an rl-zoo config may hold that make no sense offline, with the reason given to the user
REJECTED_KEYS: dict[str, str] = {
    "normalize": "VecNormalize statistics come from env rollouts. Offline, observations are z-scored inside "
    "the model with the dataset's mean/std (normalize_observations, on by default) and saved with it.",
    "frame_stack": "the model sees the dataset's observations as they were recorded; stacked frames would "
    "have to be in the dataset.",
    "n_envs": "offline training steps no env, and evaluation runs one env (--eval-episodes episodes).",
    "save_replay_buffer": "the dataset is the replay buffer; nothing is collected, so nothing is saved.",
    "buffer_size": "the dataset is the replay buffer (an OfflineReplayBuffer of exactly its transitions).",
    "replay_buffer_class": "the dataset is the replay buffer (an OfflineReplayBuffer of exactly its transitions).",
    "replay_buffer_kwargs": "the dataset is the replay buffer (an OfflineReplayBuffer of exactly its transitions).",
    "optimize_memory_usage": "the dataset is the replay buffer (an OfflineReplayBuffer of exactly its transitions).",
    "learning_starts": "online only: offline, every timestep is one gradient step on the dataset.",
    "train_freq": "online only: offline, every timestep is one gradient step on the dataset.",
    "gradient_steps": "online only: offline, every timestep is one gradient step on the dataset.",
    "n_steps": "n-step returns need the NStepReplayBuffer of online collection.",
    "action_noise": "exploration noise: offline no action is taken in the env while training.",
    "noise_type": "exploration noise: offline no action is taken in the env while training.",
    "noise_std": "exploration noise: offline no action is taken in the env while training.",
    "use_sde": "exploration (gSDE): offline no action is taken in the env while training.",
    "sde_sample_freq": "exploration (gSDE): offline no action is taken in the env while training.",
    "use_sde_at_warmup": "exploration (gSDE): offline no action is taken in the env while training.",
    "env_wrapper": "a wrapper would change the spaces the dataset was recorded in; use env_kwargs for the eval env.",
    "vec_env_wrapper": "a wrapper would change the spaces the dataset was recorded in; use env_kwargs for the eval env.",
    "seed": "set it with --seed.",
    "device": "set it with --device.",
    "verbose": "the CLI sets it.",
    "tensorboard_log": "set it with -tb / --tensorboard-log.",
}
#: values of rejected keys that change nothing offline, dropped silently (rl-zoo files often carry them)
HARMLESS_VALUES: dict[str, tuple] = {
    "normalize": (False, None),
    "n_envs": (1, None),
    "frame_stack": (None, 0, 1),
}
#: keys of every algorithm, consumed by the runner: name -> default
COMMON_KEYS: dict[str, Any] = {
    "n_timesteps": 1_000_000,  # gradient steps
    "env_kwargs": None,  # keyword arguments of the eval env
    "callback": None,  # extra SB3 callbacks, rl-zoo syntax (rl_zoo3.utils.get_callback_list)
}
#: data keys of algorithms that do not normalise from the dataset themselves
DATA_KEYS: dict[str, Any] = {"normalize_observations": True, "reward_scale": 1.0, "reward_shift": 0.0}
#: the PLAS stages' own keys (CVAE and latent space), defaults the reference code's (the CVAE's from
#: ``plas.cache.DEFAULT_CVAE_SETTINGS``, ``n_steps`` as ``cvae_n_timesteps``); plas_p adds ``phi``
PLAS_KEYS: dict[str, Any] = {
    "variant": "stock",  # SB3's own TD3; benchmarks/README.md compares it with "reference"
    **{
        "cvae_n_timesteps" if name == "n_steps" else f"cvae_{name}": copy.deepcopy(value)
        for name, value in DEFAULT_CVAE_SETTINGS.items()
        if name != "normalize_observations"  # a data key (DATA_KEYS), shared with the TD3 stage
    },
    "max_latent_action": MAX_LATENT_ACTION,  # 1.0, not the reference code's 2.0 (zoo_configs/plas.yml says why)
    "cvae_seed": None,  # the run's seed: one CVAE per seed, as the reference code
}
