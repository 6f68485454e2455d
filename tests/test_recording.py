"""`collect` writes as it records: same files as Minari's one-shot writer, bounded memory, crash-safe; env ids
through sb3_latent.registration; bad input is one line, exit code 2, and loses no data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest

from sb3_latent.cli import main
from sb3_latent.collect import BehaviourPolicy, collect, load_sb3_model, record_episodes
from sb3_latent.recording import INTERRUPTED_KEY, STAGING_DIR, CollectError
from sb3_latent.registration import EnvIdError, make_env_id, resolve_env_id, split_env_id

MIX = [BehaviourPolicy.random(130), BehaviourPolicy("random", 70, noise_std=0.2, epsilon=0.1)]


def _one_shot(env_id, dataset_id, policies, seed=0, env_kwargs=None, ref_policy=None, **refs):
    """What collect did before it wrote incrementally: every episode in memory, one create_dataset_from_buffers."""
    env = gym.make(env_id, **(env_kwargs or {}))
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    episodes: list = []
    for policy in policies:
        episodes += record_episodes(env, policy.make(env, rng), policy.n_steps, seed, first_id=len(episodes))
    if ref_policy is not None:  # loaded after recording
        model = load_sb3_model(ref_policy)
        refs["expert_policy"] = lambda obs: model.predict(obs, deterministic=True)[0]
    mix = ", ".join(f"{Path(p.name).name} x {p.n_steps}" for p in policies)
    record_env = env_id if not env_kwargs else gym.make(env_id, **env_kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=episodes, env=record_env, eval_env=record_env,
            algorithm_name=f"sb3-latent collect ({mix})", description=f"Recorded with sb3-latent collect from {env_id}: {mix}.",
            **refs,
        )


def _h5(dataset) -> dict:
    """Every dataset and attribute of a Minari HDF5 file, by path."""
    out: dict = {}
    with h5py.File(dataset.storage.data_path / "main_data.hdf5", "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()] if isinstance(obj, h5py.Dataset) else None))
        f.visititems(lambda name, obj: out.update({f"{name}@{k}": v for k, v in obj.attrs.items()}))
    return out


@pytest.fixture(scope="module")
def sac_zip(tmp_path_factory):
    """An untrained tiny SAC for Pendulum: a stochastic SB3 behaviour policy (torch's RNG matters)."""
    from stable_baselines3 import SAC

    path = tmp_path_factory.mktemp("sac") / "sac.zip"
    SAC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"net_arch": [8]}, learning_starts=0, device="cpu").save(path)
    return str(path)


@pytest.mark.parametrize("case", ["hopper_measured_min", "pendulum_given_refs", "pendulum_sac_ref_policy"])
def test_incremental_writing_gives_the_one_shot_dataset(minari_root, case, sac_zip):
    env_id, env_kwargs, policies = "Pendulum-v1", None, MIX
    refs: dict = {"ref_min_score": -1500.0, "ref_max_score": -150.0}
    if case == "hopper_measured_min":
        env_id, env_kwargs, refs = "Hopper-v5", {"max_episode_steps": 25}, {"ref_max_score": 100.0}
    elif case == "pendulum_sac_ref_policy":
        policies = [BehaviourPolicy.random(50), BehaviourPolicy.sb3(sac_zip, 150, deterministic=False, noise_std=0.1)]
        refs = {"ref_policy": sac_zip}
    import torch

    torch.manual_seed(0)
    one_shot = _one_shot(env_id, f"test/{case}/oneshot-v0", policies, seed=4, env_kwargs=env_kwargs,
                         num_episodes_average_score=3, **refs)
    torch.manual_seed(0)
    ours = collect(
        env_id, f"test/{case}/chunks-v0", policies, seed=4, env_kwargs=env_kwargs, progress_bar=False,
        flush_steps=30, ref_episodes=3, **refs,  # several flushes
    )
    a, b = one_shot.storage.metadata, ours.storage.metadata
    assert a.pop("dataset_id") != b.pop("dataset_id")
    assert a == b  # spaces, env specs, totals, ref scores (measured the same way), size, versions
    h5_a, h5_b = _h5(one_shot), _h5(ours)
    assert h5_a.keys() == h5_b.keys() and len(h5_a) > 10
    for key, value in h5_a.items():
        np.testing.assert_array_equal(value, h5_b[key], err_msg=key)
    assert not (minari_root / STAGING_DIR).exists()


class _StopAfter:
    """A behaviour policy's act() that raises ``exc`` at call ``n`` and, at call ``check_at``, records what is on disk."""

    def __init__(self, n, exc, check_at=None):
        self.calls, self.n, self.exc, self.check_at, self.on_disk = 0, n, exc, check_at, None

    def patch(self, monkeypatch, minari_root):
        make = BehaviourPolicy.make

        def patched(policy, env, rng):
            act = make(policy, env, rng)

            def stopping(obs):
                self.calls += 1
                if self.calls == self.check_at:
                    meta = next((minari_root / STAGING_DIR).glob("*/dataset/data/metadata.json"))
                    self.on_disk = json.loads(meta.read_text())["total_steps"]
                if self.calls == self.n:
                    raise self.exc
                return act(obs)

            return stopping

        monkeypatch.setattr(BehaviourPolicy, "make", patched)


def test_episodes_reach_disk_while_recording_and_a_crash_keeps_the_finished_ones(minari_root, monkeypatch, capsys):
    stop = _StopAfter(n=530, exc=KeyboardInterrupt(), check_at=450)
    stop.patch(monkeypatch, minari_root)
    with pytest.raises(KeyboardInterrupt):
        collect("Pendulum-v1", "test/pendulum/stopped-v0", [BehaviourPolicy.random(1000)], progress_bar=False,
                overwrite=True, flush_steps=100, ref_min_score=-1500.0, ref_max_score=-150.0)
    assert stop.on_disk == 400  # episodes 1-2 (200 steps each) were written before step 450, not held in memory
    err = capsys.readouterr().err
    assert "stopped by KeyboardInterrupt; its 2 finished episodes (400 of 1000 steps) are saved as the dataset" in err
    ds = minari.load_dataset("test/pendulum/stopped-v0")
    assert (ds.total_episodes, ds.total_steps) == (2, 400)
    meta = ds.storage.metadata
    assert "400 of 1000 steps" in meta[INTERRUPTED_KEY] and "INCOMPLETE" in meta["description"]
    assert meta["ref_max_score"] == -150.0  # given as numbers: kept
    assert not (minari_root / STAGING_DIR).exists()


def test_a_crash_before_any_episode_finished_writes_nothing_and_keeps_the_old_dataset(minari_root, monkeypatch, capsys):
    collect("Pendulum-v1", "test/pendulum/keep-v0", [BehaviourPolicy.random(50)], progress_bar=False, overwrite=True)
    _StopAfter(n=30, exc=RuntimeError("env exploded")).patch(monkeypatch, minari_root)
    with pytest.raises(RuntimeError, match="env exploded"):
        collect("Pendulum-v1", "test/pendulum/keep-v0", [BehaviourPolicy.random(500)], progress_bar=False, overwrite=True)
    err = capsys.readouterr().err
    assert "nothing was written; the existing test/pendulum/keep-v0 is unchanged" in err
    assert minari.load_dataset("test/pendulum/keep-v0").total_steps == 50
    assert not (minari_root / STAGING_DIR).exists()


def test_a_killed_recording_is_reported_and_overwrite_starts_over(minari_root):
    staging = minari_root / STAGING_DIR / "test-pendulum-killed-v0"
    (staging / "dataset").mkdir(parents=True)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (staging / "owner.pid").write_text(dead.stdout.strip())
    with pytest.raises(FileExistsError, match="killed before it finished"):
        collect("Pendulum-v1", "test/pendulum/killed-v0", [BehaviourPolicy.random(20)], progress_bar=False)
    ds = collect("Pendulum-v1", "test/pendulum/killed-v0", [BehaviourPolicy.random(20)], progress_bar=False, overwrite=True)
    assert ds.total_steps == 20 and not staging.exists()


def test_bad_input_is_caught_before_recording(minari_root, tmp_path):
    for policies, match in [
        ([BehaviourPolicy("missing.zip", 10)], "not found"),
        ([BehaviourPolicy.random(10), BehaviourPolicy("missing.zip", 10)], "not found"),  # the 2nd component too
    ]:
        with pytest.raises(FileNotFoundError, match=match):
            collect("Pendulum-v1", "test/pendulum/bad-v0", policies, progress_bar=False)
    not_a_model = tmp_path / "x.zip"
    not_a_model.write_bytes(b"nope")
    with pytest.raises(CollectError, match="Could not load"):
        collect("Pendulum-v1", "test/pendulum/bad-v0", [BehaviourPolicy(str(not_a_model), 10)], progress_bar=False)
    with pytest.raises(CollectError, match="not a Minari dataset id"):
        collect("Pendulum-v1", "pendulum", [BehaviourPolicy.random(10)], progress_bar=False)
    with pytest.raises(EnvIdError, match="--gym-packages MODULE or write MODULE:Nope-v0"):
        collect("Nope-v0", "test/nope/x-v0", [BehaviourPolicy.random(10)], progress_bar=False)
    if "sb3_latent_test/Callable-v0" not in gym.registry:  # an entry point Minari cannot save as JSON
        from gymnasium.envs.classic_control import PendulumEnv

        gym.register("sb3_latent_test/Callable-v0", entry_point=PendulumEnv, max_episode_steps=20)
    with pytest.raises(CollectError, match="string entry point"):
        collect("sb3_latent_test/Callable-v0", "test/pendulum/bad-v0", [BehaviourPolicy.random(10)], progress_bar=False)
    assert not (minari_root / "test" / "pendulum" / "bad-v0").exists() and not (minari_root / STAGING_DIR).exists()


def test_env_ids_resolve_through_one_function(tmp_path, monkeypatch):
    assert split_env_id("gymnasium:Pendulum-v1") == ("gymnasium", "Pendulum-v1")
    assert split_env_id("Pendulum-v1") == (None, "Pendulum-v1")
    assert resolve_env_id("gymnasium:Pendulum-v1") == "Pendulum-v1"
    assert make_env_id("Pendulum-v1", max_episode_steps=7).spec.max_episode_steps == 7
    # a module that registers an env on import, named with --gym-packages
    (tmp_path / "my_envs_mod.py").write_text(
        "import gymnasium as gym\n"
        "gym.register('my_envs_mod/Pend-v0', entry_point='gymnasium.envs.classic_control:PendulumEnv', max_episode_steps=5)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(EnvIdError, match="not registered"):
        resolve_env_id("my_envs_mod/Pend-v0")
    assert resolve_env_id("my_envs_mod/Pend-v0", ["my_envs_mod"]) == "my_envs_mod/Pend-v0"
    with pytest.raises(EnvIdError, match="--gym-packages nope_mod: no module named 'nope_mod'"):
        resolve_env_id("Pendulum-v1", ["nope_mod"])
    (tmp_path / "broken_envs_mod.py").write_text("import not_installed_dep\n")
    with pytest.raises(EnvIdError, match="needs the module 'not_installed_dep'"):
        resolve_env_id("Pendulum-v1", ["broken_envs_mod"])


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--env", "Pendulum-v1", "--gym-packages", "nope_mod"], "--gym-packages nope_mod: no module named 'nope_mod'"),
        (["--env", "nope_mod:Pendulum-v1"], "env id 'nope_mod:Pendulum-v1': no module named 'nope_mod'"),
        (["--env", "Nope-v0"], "env id 'Nope-v0' is not registered"),
        (["--env", "Pendulum-v1", "--policy", "random:ten"], "--policy 'random:ten'"),
        (["--env", "Pendulum-v1", "--dataset", "pendulum"], "not a Minari dataset id"),
        (["--env", "sb3_latent_test/DiscreteChain-v0"], "continuous (Box) actions only"),
    ],
)
def test_cli_bad_input_is_one_line_with_exit_code_2(minari_root, argv, expected, capsys):
    args = ["collect", "--dataset", "test/cli/bad-v0", "--policy", "random:10", "--no-progress", *argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("sb3-latent collect: error: ") and expected in err and err.count("\n") == 1, err


def test_cli_ctrl_c_exits_130_and_keeps_the_finished_episodes(minari_root, monkeypatch, capsys):
    _StopAfter(n=250, exc=KeyboardInterrupt()).patch(monkeypatch, minari_root)
    argv = ["collect", "--env", "gymnasium:Pendulum-v1", "--dataset", "test/cli/ctrlc-v0", "--policy", "random:600", "--no-progress"]
    assert main(argv) == 130
    assert "1 finished episodes (200 of 600 steps) are saved as the dataset test/cli/ctrlc-v0" in capsys.readouterr().err
    ds = minari.load_dataset("test/cli/ctrlc-v0")
    assert ds.total_steps == 200 and ds.env_spec.id == "Pendulum-v1"  # recorded without the module prefix
    assert main(argv) == 2 and "--overwrite" in capsys.readouterr().err  # an existing dataset is not replaced
    assert os.path.isdir(minari_root / "test" / "cli" / "ctrlc-v0")
