"""rl-zoo style training: config parsing, every zoo_configs entry building its model, run folders, resume."""

from __future__ import annotations

import contextlib
import csv
import functools
import json
import re
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.utils import LinearSchedule
from torch import nn

import sb3_latent.data as sd
from sb3_latent.plas.cache import cvae_cache_key, cvae_settings
from sb3_latent.zoo import plotting, rollout, runs, training
from sb3_latent.zoo.config import (
    ConfigError,
    config_dirs,
    load_config_file,
    parse_hyperparams_arg,
    parse_value,
    select_entry,
    to_yaml_value,
)
from sb3_latent.zoo.keys import PLAS_KEYS
from sb3_latent.zoo.registry import ALGOS, get_algo
from tests.conftest import ZOO_TINY as TINY
from tests.conftest import Interrupt

CONFIG_DIR = config_dirs()[0]
CONFIG_ALGOS = tuple(ALGOS)  # every registered algorithm has a zoo config



def _train(log_folder, algo, dataset, n=20, eval_freq=10, **kwargs):
    hyperparams = {**TINY[algo], **kwargs.pop("hyperparams", {})}
    return training.train(
        algo=algo,
        dataset=dataset,
        log_folder=str(log_folder),
        n_timesteps=n,
        eval_freq=eval_freq,
        eval_episodes=1,
        device="cpu",
        hyperparams=hyperparams,
        no_progress=True,
        verbose=0,
        **kwargs,
    )


# ----------------------------------------------------------------------------------------------
# Config parsing
# ----------------------------------------------------------------------------------------------
def test_values_are_read_as_rl_zoo_writes_them(tmp_path):
    path = tmp_path / "td3.yml"
    path.write_text(
        "default:\n  n_timesteps: !!float 2e5\n  learning_rate: lin_3e-4\n"
        '  policy_kwargs: "dict(net_arch=[400, 300], activation_fn=nn.Tanh)"\n'
        "me/pendulum/x-v0:\n  n_timesteps: !!float 1e3\n  batch_size: !!float 64\n"
    )
    entries = load_config_file(path)
    assert select_entry(entries, "me/pendulum/x-v0", str(path))[0] == "me/pendulum/x-v0"
    key, raw = select_entry(entries, "other/dataset-v0", str(path))
    assert key == "default" and raw["n_timesteps"] == 2e5
    checked = get_algo("td3").check(raw)
    assert checked["n_timesteps"] == 200_000 and isinstance(checked["n_timesteps"], int)
    assert get_algo("td3").check(entries["me/pendulum/x-v0"])["batch_size"] == 64

    lr = parse_value("learning_rate", raw["learning_rate"])
    assert (
        isinstance(lr, LinearSchedule) and lr(1.0) == pytest.approx(3e-4) and lr(0.5) == pytest.approx(1.5e-4)
    )
    assert parse_value("policy_kwargs", raw["policy_kwargs"]) == {
        "net_arch": [400, 300],
        "activation_fn": nn.Tanh,
    }
    # our package and torch are in scope, and YAML mappings get their class names evaluated
    kwargs = parse_value(
        "policy_kwargs", "dict(features_extractor_class=sb3_latent.data.NormalizedFlattenExtractor)"
    )
    assert kwargs["features_extractor_class"] is sd.NormalizedFlattenExtractor
    assert (
        parse_value("policy_kwargs", {"activation_fn": "nn.ReLU", "net_arch": [8]})["activation_fn"]
        is nn.ReLU
    )
    assert parse_value("optimizer_class", "th.optim.AdamW") is th.optim.AdamW
    assert parse_value("q_guidance", "late") == "late"  # plain strings stay strings


def test_bad_values_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"learning_rate.*lin_fast.*lin_3e-4"):
        parse_value("learning_rate", "lin_fast")
    with pytest.raises(ConfigError, match=r"policy_kwargs.*NameError"):
        parse_value("policy_kwargs", "dict(net_arch=undefined_name)")
    bad = tmp_path / "bad.yml"
    bad.write_text("default: [1, 2]\n")
    with pytest.raises(ConfigError, match=r"bad.yml.*'default' must be a mapping"):
        load_config_file(bad)
    bad.write_text("default: {a: [1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config_file(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config_file(tmp_path / "missing.yml")
    bad.write_text("me/a-v0: {n_timesteps: 10}\n")
    with pytest.raises(
        ConfigError, match=r"no entry for 'me/b-v0' and no 'default' entry \(entries: me/a-v0\)"
    ):
        select_entry(load_config_file(bad), "me/b-v0", str(bad))
    with pytest.raises(ConfigError, match="n_timesteps must be a non-negative integer"):
        get_algo("bc").check({"n_timesteps": "many"})


def test_hyperparams_argument_is_parsed_like_rl_zoo():
    parsed = parse_hyperparams_arg(
        [
            "learning_rate:1e-4",
            "policy:MlpPolicy",
            "max_q_backup:true",
            "lr_decay:None",
            "policy_kwargs:dict(net_arch=[64, 64])",
            "schedule:lin_1e-3",
            "cvae_hidden_sizes:[32, 32]",
        ]
    )
    assert parsed == {
        "learning_rate": 1e-4,
        "policy": "MlpPolicy",
        "max_q_backup": True,
        "lr_decay": None,
        "policy_kwargs": {"net_arch": [64, 64]},
        "schedule": "lin_1e-3",
        "cvae_hidden_sizes": [32, 32],
    }
    with pytest.raises(ConfigError, match=r"--hyperparams: 'learning_rate' is not key:value"):
        parse_hyperparams_arg(["learning_rate"])


def test_yaml_values_round_trip_through_config_yml():
    value = {"net_arch": [64], "activation_fn": nn.ReLU}
    text = to_yaml_value(value)
    assert text == "dict(net_arch=[64], activation_fn=nn.ReLU)"
    assert parse_value("policy_kwargs", yaml.safe_load(yaml.safe_dump(text))) == value
    assert to_yaml_value({"net_arch": [64]}) == {"net_arch": [64]}


def test_unknown_key_is_named_with_the_valid_ones():
    with pytest.raises(ConfigError) as info:
        get_algo("bc").check({"learnin_rate": 1e-3}, {"learnin_rate": "--hyperparams"})
    message = str(info.value)
    assert "unknown hyperparameter 'learnin_rate' (from --hyperparams)" in message
    assert "Valid keys:" in message and "learning_rate" in message and "n_timesteps" in message
    # keys are the algorithm's own: TD3 knows policy_delay, BC does not; PLAS's reference variant knows lmbda
    assert "policy_delay" in get_algo("td3").valid_keys({})
    assert "policy_delay" not in get_algo("bc").valid_keys({})
    assert "lmbda" in get_algo("plas").valid_keys({"variant": "reference"})
    assert "lmbda" not in get_algo("plas").valid_keys({})  # the default variant is stock TD3
    assert "phi" in get_algo("plas_p").valid_keys({}) and "phi" not in get_algo("plas").valid_keys({})
    assert {"eta", "q_guidance", "grad_norm", "reward_scale"} <= set(get_algo("dqs").valid_keys({}))
    with pytest.raises(ConfigError, match="variant must be one of reference, stock, latent_critic"):
        get_algo("plas").check({"variant": "fast"})


@pytest.mark.parametrize(
    "key, value, reason",
    [
        ("normalize", True, "VecNormalize"),
        ("normalize", "dict(norm_obs=True, norm_reward=False)", "VecNormalize"),
        ("frame_stack", 4, "stacked frames"),
        ("n_envs", 8, "steps no env"),
        ("save_replay_buffer", True, "dataset is the replay buffer"),
        ("buffer_size", 1_000_000, "dataset is the replay buffer"),
        ("noise_type", "normal", "exploration"),
        ("learning_starts", 10_000, "online only"),
        ("env_wrapper", "rl_zoo3.wrappers.TimeFeatureWrapper", "change the spaces"),
        ("seed", 3, "--seed"),
    ],
)
def test_online_only_rl_zoo_keys_are_rejected_with_the_reason(key, value, reason):
    with pytest.raises(ConfigError, match=rf"'{key}'.* is not accepted: .*{reason}"):
        get_algo("td3").check({key: value})


def test_harmless_rl_zoo_values_are_dropped():
    assert get_algo("td3").check({"normalize": False, "n_envs": 1, "frame_stack": None}) == {}


def test_algo_names():
    assert [get_algo(n).name for n in ("PLAS", "sac", "ddpg")] == ["plas", "sac", "ddpg"]
    with pytest.raises(
        ConfigError,
        match=r"unknown algorithm\. Accepted: plas, plas_p, dqs, diffusion_ql, diffusion_bc, bc, td3",
    ):
        get_algo("nope")
    with pytest.raises(ConfigError, match="on-policy algorithm"):
        get_algo("ppo")
    with pytest.raises(ConfigError, match="needs Discrete actions"):
        get_algo("dqn")


def test_sb3_contrib_algorithms_by_name():
    pytest.importorskip("sb3_contrib", reason="needs sb3-contrib, which the zoo extra brings: pip install 'sb3-latent[zoo]'")
    assert [get_algo(n).name for n in ("tqc", "TQC", "crossq")] == ["tqc", "tqc", "crossq"]
    assert get_algo("tqc").module == "sb3_contrib"


# ----------------------------------------------------------------------------------------------
# Every config entry builds its model
# ----------------------------------------------------------------------------------------------
def _kitchen_space(tasks):
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_INDICES

    goal = spaces.Dict(
        {t: spaces.Box(-np.inf, np.inf, (len(OBS_ELEMENT_INDICES[t]),), np.float64) for t in tasks}
    )
    return spaces.Dict(
        {"achieved_goal": goal, "desired_goal": goal, "observation": spaces.Box(-np.inf, np.inf, (59,))}
    )


MAZES = {"umaze": "UMaze", "medium": "Medium", "large": "Large", "open": "Open"}


@functools.cache
def dataset_spaces(dataset_id: str) -> tuple[spaces.Space, spaces.Box]:
    """(observation space, action space) of a Minari D4RL port, from the env it was recorded on.

    FrankaKitchen-v1 does not build with this MuJoCo, so its space is assembled from the env's task table.
    """
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    kind, name = dataset_id.split("/")[-2:]
    name = name.rsplit("-v", 1)[0]
    if dataset_id.startswith(("mujoco/", "bench/")):  # bench/*: recorded by benchmarks/make_datasets.py
        env_id = {"halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5", "walker2d": "Walker2d-v5"}[kind]
    elif kind == "kitchen":
        tasks = (
            ["microwave", "kettle", "light switch", "slide cabinet"]
            if name == "complete"
            else ["microwave", "kettle", "bottom burner", "light switch"]
        )
        return _kitchen_space(tasks), spaces.Box(-1.0, 1.0, (9,), np.float32)
    elif kind == "pointmaze":
        maze, dense = name.split("-")[0], name.endswith("dense")
        env_id = f"PointMaze_{MAZES[maze]}{'Dense' if dense else ''}-v3"
    elif kind == "antmaze":
        maze = name.split("-")[0]
        suffix = "_Diverse_GR" if ("diverse" in name or "play" in name) and maze != "umaze" else ""
        env_id = f"AntMaze_{MAZES[maze]}{suffix}-v4"
    else:
        raise KeyError(dataset_id)
    # MuJoCo writes MUJOCO_LOG.TXT (deprecation warnings of the Ant model) into the working directory
    with tempfile.TemporaryDirectory() as scratch, contextlib.chdir(scratch):
        env = gym.make(env_id)
    return env.observation_space, env.action_space


class SpacesEnv(gym.Env):
    """An env with given spaces that returns random observations (the model is built, never trained)."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def fake_data(dataset_id: str, n: int = 64) -> tuple[sd.OfflineData, gym.Env]:
    raw_space, action_space = dataset_spaces(dataset_id)
    flat = sd.flat_observation_space(raw_space)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n + 1, flat.shape[0])).astype(np.float32)
    actions = rng.uniform(action_space.low, action_space.high, size=(n, *action_space.shape)).astype(
        np.float32
    )
    done = np.zeros(n, bool)
    done[-1] = True
    data = sd.OfflineData.from_arrays(
        obs[:-1],
        actions,
        rng.normal(size=n),
        obs[1:],
        done,
        np.zeros(n, bool),
        flat,
        action_space,
        dataset_id=dataset_id,
        ref_min_score=0.0,
        ref_max_score=100.0,
    )
    return data, SpacesEnv(flat, action_space)


def _entries():
    for algo in CONFIG_ALGOS:
        for key in load_config_file(CONFIG_DIR / f"{algo}.yml"):
            yield algo, key


def test_every_algorithm_has_its_config_and_the_benchmark_datasets():
    wanted = {
        f"mujoco/{env}/{kind}-v0"
        for env in ("halfcheetah", "hopper", "walker2d")
        for kind in ("medium", "medium-replay", "expert", "simple")
    }
    wanted |= {f"D4RL/kitchen/{k}-v2" for k in ("complete", "partial", "mixed")}
    wanted |= {"default", "sb3-latent/hopper/mixed-v0", "D4RL/antmaze/umaze-v1", "D4RL/pointmaze/umaze-v2"}
    for algo in CONFIG_ALGOS:
        entries = load_config_file(CONFIG_DIR / f"{algo}.yml")
        assert wanted <= set(entries), (algo, wanted - set(entries))
        assert sum(k.startswith("D4RL/pointmaze/") for k in entries) == 8
        assert sum(k.startswith("D4RL/antmaze/") for k in entries) == 6


def test_per_dataset_settings_follow_the_specs():
    def entry(algo, key):
        return load_config_file(CONFIG_DIR / f"{algo}.yml")[key]

    assert entry("plas_p", "mujoco/hopper/medium-replay-v0")["phi"] == 0.2
    assert entry("plas_p", "mujoco/hopper/medium-v0")["phi"] == 0.01
    assert entry("plas_p", "mujoco/halfcheetah/medium-v0")["phi"] == 0.1
    assert entry("plas", "mujoco/walker2d/medium-replay-v0")["cvae_hidden_sizes"] == [128, 128]
    assert entry("plas", "mujoco/walker2d/medium-v0")["cvae_hidden_sizes"] == [750, 750]
    assert entry("dqs", "mujoco/walker2d/medium-v0")["grad_norm"] == 1.0
    assert entry("dqs", "mujoco/halfcheetah/medium-replay-v0")["grad_norm"] == 2.0
    assert entry("dqs", "D4RL/kitchen/partial-v2")["eta"] == 0.005
    antmaze = entry("diffusion_ql", "D4RL/antmaze/large-play-v1")
    assert antmaze["max_q_backup"] is True and (antmaze["reward_scale"], antmaze["reward_shift"]) == (
        4.0,
        -2.0,
    )


@functools.lru_cache(maxsize=1)
def _bundled() -> sd.OfflineData:
    return sd.load("sb3-latent/hopper/mixed-v0")


@pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning")
@pytest.mark.parametrize("algo, key", list(_entries()))
def test_every_config_entry_builds_its_model(algo, key, tmp_path):
    spec = get_algo(algo)
    raw = dict(load_config_file(CONFIG_DIR / f"{algo}.yml")[key])
    if "cvae_n_timesteps" in raw:
        raw["cvae_n_timesteps"] = 0  # the CVAE at the entry's sizes, untrained
    parsed = {k: parse_value(k, v) for k, v in spec.check(raw).items()}
    if key == "sb3-latent/hopper/mixed-v0":
        data = _bundled()
        env = data.make_env()
    else:
        data, env = fake_data("mujoco/hopper/medium-v0" if key == "default" else key)
    built = spec.build(
        parsed, data, env, device="cpu", seed=0, run_dir=tmp_path, cache_dir=tmp_path / "cache"
    )
    model = built.model
    assert (
        model.replay_buffer is None or model.replay_buffer.buffer_size <= 1
    )  # nothing dataset-sized allocated
    action, _ = model.predict(built.eval_env.observation_space.sample()[None], deterministic=True)
    assert action.shape == (1, *built.eval_env.action_space.shape)
    if "n_diffusion_steps" in parsed:
        assert model.policy.n_diffusion_steps == parsed["n_diffusion_steps"]
    if "phi" in parsed:
        assert model.policy.phi == parsed["phi"]


# ----------------------------------------------------------------------------------------------
# Run folders
# ----------------------------------------------------------------------------------------------
SUMMARY_KEYS = {
    "algo",
    "dataset",
    "env",
    "seed",
    "n_timesteps",
    "final_normalized_score",
    "best_normalized_score",
    "final_return",
    "gradient_steps_per_s",
    "wall_s",
    "package_version",
}


def test_train_writes_an_rl_zoo_run_folder(pendulum_id, tmp_path):
    conf = tmp_path / "bc.yml"
    conf.write_text(
        "default:\n  n_timesteps: !!float 1e6\n  learning_rate: !!float 3e-3\n  batch_size: 16\n"
        '  policy_kwargs: "dict(net_arch=[16])"\n'
    )
    summary = training.train(
        algo="bc",
        dataset=pendulum_id,
        conf_file=str(conf),
        n_timesteps=25,
        eval_freq=10,
        eval_episodes=2,
        seed=3,
        log_folder=str(tmp_path / "logs"),
        hyperparams={"batch_size": 8},
        no_progress=True,
        verbose=0,
        device="cpu",
    )
    run = tmp_path / "logs" / "bc" / "test-pendulum-random-v0_1"
    assert Path(summary["run_dir"]) == run
    for name in (
        "config.yml",
        "args.yml",
        "progress.csv",
        "evaluations.npz",
        "best_model.zip",
        "final_model.zip",
        "summary.json",
        "checkpoints/rl_model_10_steps.zip",
        "checkpoints/rl_model_20_steps.zip",
    ):
        assert (run / name).is_file(), name

    config = yaml.safe_load((run / "config.yml").read_text())
    assert config == {
        "n_timesteps": 25,
        "learning_rate": 3e-3,
        "batch_size": 8,
        "policy_kwargs": "dict(net_arch=[16])",
    }
    args = yaml.safe_load((run / "args.yml").read_text())
    assert args["algo"] == "bc" and args["dataset"] == pendulum_id and args["seed"] == 3
    assert args["config_entry"] == f"{conf} [default]" and args["env_id"] == "Pendulum-v1"

    on_disk = json.loads((run / "summary.json").read_text())
    assert on_disk == summary and SUMMARY_KEYS <= set(summary)
    assert summary["n_timesteps"] == 25 and summary["env"] == "Pendulum-v1" and summary["seed"] == 3
    assert summary["gradient_steps_per_s"] > 0 and summary["wall_s"] > 0

    with np.load(run / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == [10, 20, 25]  # the final model is evaluated too
        assert ev["results"].shape == (3, 2) and ev["normalized_scores"].shape == (3, 2)
        scores = ev["normalized_scores"].mean(axis=1)
        assert summary["final_normalized_score"] == pytest.approx(scores[-1])
        assert summary["best_normalized_score"] == pytest.approx(scores.max())
        assert summary["final_return"] == pytest.approx(ev["results"][-1].mean())
    with open(run / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert "eval/normalized_score" in rows[0] and "train/bc_loss" in rows[0]

    # the model in the folder is the trained one, with the dataset's normalisation inside
    from sb3_latent.bc import BC

    model = BC.load(run / "final_model.zip", device="cpu")
    data = sd.load(pendulum_id)
    assert np.allclose(model.policy.actor.features_extractor.normalize.mean.numpy(), data.obs_mean)

    second = training.train(
        algo="bc",
        dataset=pendulum_id,
        conf_file=str(conf),
        n_timesteps=5,
        eval_freq=0,
        eval_episodes=1,
        log_folder=str(tmp_path / "logs"),
        no_progress=True,
        verbose=0,
        device="cpu",
    )
    assert second["run_dir"].endswith("test-pendulum-random-v0_2") and second["eval_timesteps"] == [5]


def test_stock_sb3_algorithm_by_name_and_enjoy(pendulum_id, tmp_path, capsys):
    summary = _train(tmp_path, "sac", pendulum_id)
    assert summary["algo"] == "sac" and summary["n_timesteps"] == 20
    result = rollout.enjoy(
        "sac", pendulum_id, log_folder=str(tmp_path), n_episodes=2, deterministic=True, device="cpu"
    )
    out = capsys.readouterr().out
    assert len(result.returns) == 2 and "episode 2: return" in out and "normalized score" in out


def test_plas_runs_both_stages_and_reuses_the_cvae(hopper_id, tmp_path):
    first = _train(tmp_path, "plas", hopper_id)
    run = Path(first["run_dir"])
    assert first["cvae_cached"] is False and first["cvae_gradient_steps_per_s"] > 0
    assert (run / "cvae.safetensors").is_file() and (run / "agent" / "agent.json").is_file()
    cache = tmp_path / "cvae_cache"
    assert len([p for p in cache.iterdir() if p.is_dir()]) == 1

    # another TD3 variant, same seed: same dataset and CVAE settings, so the same CVAE
    second = _train(tmp_path, "plas", hopper_id, hyperparams={"variant": "reference"})
    assert second["cvae_cached"] is True and second["cvae_path"] == first["cvae_path"]
    # another CVAE setting: a new one
    third = _train(tmp_path, "plas", hopper_id, hyperparams={"cvae_learning_rate": 3e-4})
    assert third["cvae_cached"] is False and len([p for p in cache.iterdir() if p.is_dir()]) == 2
    # the default cvae_seed (null): one CVAE per run seed, as the reference code trains them
    other_seed = _train(tmp_path, "plas", hopper_id, seed=1)
    assert other_seed["cvae_cached"] is False and other_seed["cvae_path"] != first["cvae_path"]
    # cvae_seed 0: one CVAE shared by every run seed (seed 0's)
    shared = _train(tmp_path, "plas", hopper_id, seed=1, hyperparams={"cvae_seed": 0})
    assert shared["cvae_cached"] is True and shared["cvae_path"] == first["cvae_path"]

    data = sd.load(hopper_id)
    own = {**PLAS_KEYS, **TINY["plas"]}
    settings = cvae_settings(**get_algo("plas").cvae_kwargs(own), normalize_observations=True)
    assert Path(first["cvae_path"]).parent.name == cvae_cache_key(data, settings)

    # the deployable agent acts in the raw env; enjoy replays the run in the latent wrapper
    from sb3_latent.plas import load_plas_agent

    agent = load_plas_agent(run / "agent")
    action, _ = agent.predict(data.observations[0])
    assert data.action_space.contains(action.astype(np.float32))
    result = rollout.enjoy("plas", hopper_id, log_folder=str(tmp_path), exp_id=1, n_episodes=1, device="cpu")
    assert len(result.returns) == 1


def test_plas_p_carries_phi(pendulum_id, tmp_path):
    summary = _train(tmp_path, "plas_p", pendulum_id, hyperparams={"phi": 0.3})
    model, env = get_algo("plas_p").load(
        Path(summary["run_dir"]) / "final_model.zip",
        sd.dataset_env(pendulum_id),
        Path(summary["run_dir"]),
        {"phi": 0.3, "max_latent_action": 2.0},  # plas_p.yml's box (PLAS's default is 1.0)
        device="cpu",
    )
    assert model.policy.phi == 0.3 and model.action_space.shape == (2 + 1,)  # latent 2 * 1 + residual 1
    assert env.phi == 0.3 and env.action_space == model.action_space


class SnapshotParams(BaseCallback):
    """The policy's state dict when training starts (the initialisation), for a later comparison."""

    def _on_training_start(self) -> None:
        self.initial = {k: v.detach().clone() for k, v in self.model.policy.state_dict().items()}

    def _on_step(self) -> bool:
        return True


def _train_from_snapshot(monkeypatch, *args, **kwargs):
    """``_train``, returning the summary and the policy's parameters at initialisation."""
    snapshot = SnapshotParams()
    with monkeypatch.context() as mp:
        mp.setattr(training, "_extra_callbacks", lambda spec: [snapshot])
        summary = _train(*args, **kwargs)
    return summary, snapshot.initial


def _changed(initial, final, prefix):
    """Whether any tensor of the state dict entries starting with ``prefix`` moved from its initial value."""
    keys = [k for k in initial if k.startswith(prefix)]
    assert keys, prefix
    return any(not th.equal(initial[k], final[k]) for k in keys)


def _check_evaluations(summary, schedule, n_episodes=1):
    """``evaluations.npz`` has one row per scheduled evaluation, finite, and each row is what the model
    saved at that step scores when evaluated again in the same order on an eval env seeded
    ``seed + 10_000`` (training's convention: one env, seeded once, for every evaluation).

    :return: the loaded run.
    """
    from sb3_latent.evaluation import evaluate, vec_env

    run = Path(summary["run_dir"])
    with np.load(run / "evaluations.npz") as ev:
        saved = {k: ev[k] for k in ev.files}
    assert saved["timesteps"].tolist() == schedule
    assert saved["results"].shape == saved["ep_lengths"].shape == (len(schedule), n_episodes)
    assert np.isfinite(saved["results"]).all() and (saved["ep_lengths"] > 0).all()
    loaded = runs.load_run(run, device="cpu")
    if loaded.score_fn is None:
        assert "normalized_scores" not in saved
    else:
        np.testing.assert_allclose(saved["normalized_scores"], loaded.score_fn(saved["results"]), rtol=1e-6)
        assert summary["final_normalized_score"] == pytest.approx(saved["normalized_scores"][-1].mean())
    assert summary["final_return"] == pytest.approx(saved["results"][-1].mean())
    spec = get_algo(loaded.algo)
    eval_env = vec_env(loaded.env, loaded.seed + 10_000)
    for step, returns, lengths in zip(schedule, saved["results"], saved["ep_lengths"], strict=True):
        if step == schedule[-1]:
            model = loaded.model  # final_model.zip
        else:
            path = run / "checkpoints" / f"rl_model_{step}_steps.zip"
            model, _ = spec.load(path, sd.dataset_env(loaded.dataset), run, loaded.hyperparams, device="cpu")
        again = evaluate(model, eval_env, n_episodes, True, loaded.score_fn)
        np.testing.assert_allclose(again.returns, returns, rtol=1e-5, err_msg=f"step {step}")
        np.testing.assert_array_equal(again.lengths, lengths)
    return loaded


@pytest.mark.parametrize("algo, candidates", [("dqs", 2), ("diffusion_bc", 2), ("diffusion_bc", 1)])
def test_diffusion_algorithms_train(algo, candidates, pendulum_id, tmp_path, monkeypatch):
    # ema_start 0: the EMA denoiser (the one that acts) moves within these 10 steps
    hyperparams = {"ema_start": 0, "n_action_candidates": candidates}
    summary, initial = _train_from_snapshot(
        monkeypatch, tmp_path, algo, pendulum_id, n=10, eval_freq=5, hyperparams=hyperparams
    )
    assert summary["n_timesteps"] == 10
    loaded = _check_evaluations(summary, [5, 10])
    assert loaded.model.num_timesteps == 10 and loaded.model._n_updates == 10
    final = loaded.model.policy.state_dict()
    assert _changed(initial, final, "actor.") and _changed(initial, final, "ema_actor.")
    # DQS trains its critics; Diffusion-BC (q_guidance none) only to choose among several candidates
    assert loaded.model.train_critic == (algo == "dqs" or candidates > 1)
    assert _changed(initial, final, "critic.") == loaded.model.train_critic
    assert _changed(initial, final, "critic_target.") == loaded.model.train_critic
    # the observation statistics are the dataset's, fixed while training
    data = sd.load(pendulum_id)
    for key, value in (("obs_normalizer.mean", data.obs_mean), ("obs_normalizer.std", data.obs_std)):
        assert th.equal(initial[key], final[key])
        np.testing.assert_allclose(final[key].numpy(), value, rtol=1e-6)


def test_dict_observation_dataset(dict_id, tmp_path, monkeypatch):
    summary, initial = _train_from_snapshot(monkeypatch, tmp_path, "plas", dict_id)  # no reference scores: returns only
    assert summary["final_normalized_score"] is None and summary["best_normalized_score"] is None
    loaded = _check_evaluations(summary, [10, 20])
    final = loaded.model.policy.state_dict()
    assert _changed(initial, final, "actor.") and _changed(initial, final, "critic.")
    assert not _changed(initial, final, "latent_decoder.")  # the CVAE is frozen while the policy trains

    # Dict observations, one and a batch: the deployable agent's actions lie in the raw env's action space
    from sb3_latent.plas import load_plas_agent

    agent = load_plas_agent(Path(summary["run_dir"]) / "agent")
    raw_env = gym.make("sb3_latent_test/DictPoint-v0")
    raw_env.observation_space.seed(0)
    rows = [raw_env.reset(seed=i)[0] for i in range(4)] + [raw_env.observation_space.sample() for _ in range(4)]
    actions = []
    for obs in rows:
        action, _ = agent.predict(obs)
        assert action.shape == (2,) and raw_env.action_space.contains(action.astype(np.float32)), action
        actions.append(action)
    batch = {k: np.stack([r[k] for r in rows]) for k in ("achieved_goal", "desired_goal")}
    batch["observation"] = {k: np.stack([r["observation"][k] for r in rows]) for k in rows[0]["observation"]}
    batched, _ = agent.predict(batch)
    np.testing.assert_allclose(batched, np.stack(actions), atol=1e-6)
    # the model acts in the latent box of the run's wrapper, which decodes into the same space
    flat = np.stack([spaces.flatten(raw_env.observation_space, r) for r in rows]).astype(np.float32)
    latents, _ = loaded.model.predict(flat, deterministic=True)
    assert all(loaded.env.action_space.contains(z) for z in latents)
    loaded.env.reset(seed=0)
    for obs, z, action in zip(flat, latents, actions, strict=True):
        loaded.env._observe(obs)
        decoded = loaded.env.decode(z)
        assert raw_env.action_space.contains(decoded.astype(np.float32))
        np.testing.assert_allclose(decoded, action, atol=1e-5)


@pytest.mark.filterwarnings("ignore::tqdm.TqdmExperimentalWarning")
def test_progress_bar_is_drawn(pendulum_id, tmp_path, capfd):
    hyperparams = TINY["bc"]
    summary = training.train(
        algo="bc",
        dataset=pendulum_id,
        log_folder=str(tmp_path),
        n_timesteps=12,
        eval_freq=0,
        eval_episodes=1,
        device="cpu",
        hyperparams=hyperparams,
        no_progress=False,  # train_offline(progress_bar=True): SB3's ProgressBarCallback (tqdm + rich)
        verbose=0,
    )
    out, err = capfd.readouterr()
    assert summary["n_timesteps"] == 12
    assert re.search(r"100%.*12/12", out + err), out + err


def test_tensorboard_log_writes_the_run_scalars(pendulum_id, tmp_path):
    pytest.importorskip("tensorboard", reason="needs the zoo extra: pip install 'sb3-latent[zoo]'")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    summary = _train(tmp_path / "logs", "bc", pendulum_id, n=10, eval_freq=5, tensorboard_log=str(tmp_path / "tb"))
    tb_dir = tmp_path / "tb" / "bc" / Path(summary["run_dir"]).name
    assert list(tb_dir.glob("events.out.tfevents.*"))
    events = EventAccumulator(str(tb_dir))
    events.Reload()
    scalars = events.Tags()["scalars"]
    assert {"eval/mean_reward", "eval/normalized_score", "train/bc_loss"} <= set(scalars), scalars
    evals = events.Scalars("eval/mean_reward")
    assert [e.step for e in evals] == [5, 10]
    with np.load(Path(summary["run_dir"]) / "evaluations.npz") as ev:
        np.testing.assert_allclose([e.value for e in evals], ev["results"].mean(axis=1), rtol=1e-5)


def test_env_override_must_match_the_dataset(pendulum_id, tmp_path):
    assert _train(tmp_path, "bc", pendulum_id, n=5, env="Pendulum-v1")["env"] == "Pendulum-v1"
    with pytest.raises(sd.DatasetError, match="spaces do not match"):
        _train(tmp_path, "bc", pendulum_id, n=5, env="MountainCarContinuous-v0")


class CountSteps(BaseCallback):
    """A config ``callback`` (rl-zoo syntax, imported by name)."""

    calls = 0

    def _on_step(self) -> bool:
        CountSteps.calls += 1
        return True


def test_callback_key_uses_rl_zoo_syntax(pendulum_id, tmp_path):
    pytest.importorskip("rl_zoo3", reason="needs the zoo extra: pip install 'sb3-latent[zoo]'")
    CountSteps.calls = 0
    _train(tmp_path, "bc", pendulum_id, n=12, hyperparams={"callback": "tests.test_zoo.CountSteps"})
    assert CountSteps.calls == 12


# ----------------------------------------------------------------------------------------------
# Resume
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["bc", "td3", "plas", "dqs"])
def test_resume_after_ctrl_c_continues_the_step_count(algo, pendulum_id, tmp_path, monkeypatch):
    real = training._extra_callbacks
    monkeypatch.setattr(training, "_extra_callbacks", lambda spec: [Interrupt(25)])
    with pytest.raises(KeyboardInterrupt):
        _train(tmp_path, algo, pendulum_id, n=40)
    run = tmp_path / algo / "test-pendulum-random-v0_1"
    # Ctrl-C at 25 is honoured at the end of its chunk (21..30): the checkpoint's label is its updates
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["rl_model_10_steps.zip", "rl_model_20_steps.zip", "rl_model_30_steps.zip"]
    saved, _, _ = load_from_zip_file(run / "checkpoints" / "rl_model_30_steps.zip", device="cpu", print_system_info=False)
    assert saved["num_timesteps"] == 30 and saved["_n_updates"] == 30
    assert not (run / "summary.json").exists()

    monkeypatch.setattr(training, "_extra_callbacks", real)
    summary = training.train(
        algo=algo,
        dataset=pendulum_id,
        log_folder=str(tmp_path),
        device="cpu",
        no_progress=True,
        verbose=0,
        resume=True,  # eval_freq 10 and eval_episodes 1 come from the run's args.yml
    )
    assert summary["run_dir"] == str(run) and summary["resumed_from"] == 30 and summary["n_timesteps"] == 40
    with np.load(run / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == [10, 20, 30, 40] and ev["results"].shape == (4, 1)
    with open(run / "progress.csv") as f:
        steps = [
            int(float(r["time/total_timesteps"])) for r in csv.DictReader(f) if r["time/total_timesteps"]
        ]
    assert steps == sorted(steps) and steps[-1] == 40
    assert not (tmp_path / algo / "test-pendulum-random-v0_2").exists()

    # a finished run is not trained again
    again = training.train(algo=algo, dataset=pendulum_id, log_folder=str(tmp_path), resume=True, verbose=0)
    assert again == summary


def test_resume_errors(pendulum_id, tmp_path):
    with pytest.raises(ConfigError, match=r"No run of bc on test/pendulum/random-v0 in .*bc/"):
        training.train(algo="bc", dataset=pendulum_id, log_folder=str(tmp_path), resume=True)
    with pytest.raises(KeyboardInterrupt), pytest.MonkeyPatch.context() as mp:
        mp.setattr(training, "_extra_callbacks", lambda spec: [Interrupt(5)])
        _train(tmp_path, "bc", pendulum_id)
    with pytest.raises(
        ConfigError, match=r"--hyperparams / -conf cannot change batch_size \(start a new run"
    ):
        _train(tmp_path, "bc", pendulum_id, resume=True, hyperparams={"batch_size": 8})
    # the same command line again, plus --resume, continues
    assert _train(tmp_path, "bc", pendulum_id, resume=True)["resumed_from"] == 10  # Ctrl-C at 5, honoured at its chunk's end


def test_a_failed_build_leaves_no_run_folder(pendulum_id, tmp_path):
    with pytest.raises(TypeError):
        _train(tmp_path, "bc", pendulum_id, hyperparams={"policy_kwargs": "dict(no_such_argument=1)"})
    assert runs.run_ids(tmp_path, "bc", pendulum_id) == []


# ----------------------------------------------------------------------------------------------
# Plot
# ----------------------------------------------------------------------------------------------
def test_plot_writes_a_png_of_learning_curves(pendulum_id, tmp_path):
    for seed in (0, 1):
        _train(tmp_path, "bc", pendulum_id, seed=seed)
    _train(tmp_path, "td3", pendulum_id)
    out = plotting.plot_runs([tmp_path], tmp_path / "curves.png")
    assert out.stat().st_size > 1000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    single = plotting.plot_runs([tmp_path / "td3" / "test-pendulum-random-v0_1"])
    assert (
        single == tmp_path / "td3" / "test-pendulum-random-v0_1" / "learning_curves.png" and single.is_file()
    )
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="No run folder with an evaluations.npz"):
        plotting.plot_runs([tmp_path / "empty"])
    with pytest.raises(ConfigError, match="does not exist"):
        plotting.plot_runs([tmp_path / "missing"])


def test_registry_is_complete():
    assert set(CONFIG_ALGOS) <= set(ALGOS)


def test_the_last_line_says_when_the_final_model_collapsed():
    from sb3_latent.zoo.training import _finish_message

    collapsed = _finish_message(Path("logs/r"), {"final_return": 19.9, "final_normalized_score": 0.1,
                                                 "best_normalized_score": 14.7, "n_timesteps": 10})  # fmt: skip
    assert "far below the best (14.7)" in collapsed and "best_model.zip" in collapsed
    steady = _finish_message(Path("logs/r"), {"final_return": 19.9, "final_normalized_score": 14.0,
                                              "best_normalized_score": 14.7, "n_timesteps": 10})  # fmt: skip
    assert "far below" not in steady and steady.endswith("(best 14.7).")


WALKER2D_COUNTERPART = {
    "random": "simple",
    "medium": "medium",
    "medium-replay": "medium-replay",
    "medium-expert": "expert",
    "expert": "expert",
}
CPU_BUDGET_KEYS = {"n_timesteps", "cvae_n_timesteps", "cvae_hidden_sizes"}


@pytest.mark.parametrize(
    "algo", ["bc", "td3", "td3bc", "iql", "dqs", "diffusion_ql", "diffusion_bc", "plas", "plas_p"]
)
def test_walker2d_suite_entries_take_their_d4rl_counterparts_settings(algo):
    """bench/walker2d/* (make_datasets.py --suite walker2d) = mujoco/walker2d/*'s settings at a CPU budget."""
    from sb3_latent.zoo.config import default_config_path, load_config_file

    entries = load_config_file(default_config_path(algo))
    for split, counterpart in WALKER2D_COUNTERPART.items():
        ours, theirs = entries[f"bench/walker2d/{split}-v0"], entries[f"mujoco/walker2d/{counterpart}-v0"]
        assert ours["n_timesteps"] == 3e4
        assert {k: v for k, v in ours.items() if k not in CPU_BUDGET_KEYS} == {
            k: v for k, v in theirs.items() if k not in CPU_BUDGET_KEYS
        }, split
