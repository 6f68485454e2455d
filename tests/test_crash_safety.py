"""Nothing lost on a crash: a real `sb3-latent train` SIGKILLed after a checkpoint and during one resumes
to the same end as an uninterrupted run; files are whole or absent; a corrupt checkpoint is skipped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_latent.atomic import atomic_write, save_model
from sb3_latent.checkpoints import AtomicCheckpointCallback, checkpoints, is_valid_checkpoint, latest_checkpoint
from sb3_latent.zoo import runs
from tests.conftest import end_stopped_child, start_to_kill_point, wait_for_kill_point

N, FREQ = 300, 50
TRAIN = ["--algo", "bc", "--n-timesteps", str(N), "--eval-freq", str(FREQ), "--eval-episodes", "1", "--no-progress",
         "--hyperparams", "batch_size:32", "policy_kwargs:dict(net_arch=[16])"]  # fmt: skip


def _kill(proc: subprocess.Popen) -> None:
    end_stopped_child(proc)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


@pytest.fixture
def child_env(pendulum_id, minari_root):
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root), "OMP_NUM_THREADS": "1"}
    return env


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sb3_latent", "train", *args], env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip


def test_sigkill_after_a_checkpoint_and_during_one_resumes_to_the_same_end(pendulum_id, child_env, tmp_path):
    args = [*TRAIN, "--dataset", pendulum_id, "-f", str(tmp_path / "logs")]
    run = tmp_path / "logs" / "bc" / "test-pendulum-random-v0_1"

    # 1. killed right after the checkpoint at step 100 was written
    proc = start_to_kill_point(["train", *args], child_env, "after:rl_model_100_steps.zip")
    assert wait_for_kill_point(proc) == str(run / "checkpoints" / "rl_model_100_steps.zip")
    _kill(proc)
    assert [s for s, _ in checkpoints(run / "checkpoints")] == [50, 100]
    # 2. resumed, then killed while writing the checkpoint at step 150 (its temporary file written, not renamed)
    proc = start_to_kill_point(["train", *args, "--resume"], child_env, "during:rl_model_150_steps.zip")
    assert "rl_model_150_steps.zip" in wait_for_kill_point(proc)
    _kill(proc)
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert "rl_model_150_steps.zip" not in names  # only its temporary file, which nothing reads
    assert all(is_valid_checkpoint(p) for _, p in checkpoints(run / "checkpoints"))
    # 3. resumed to the end
    done = _run([*args, "--resume"], child_env)
    assert done.returncode == 0, done.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["n_timesteps"] == N and summary["resumed_from"] == 100
    with np.load(run / "evaluations.npz") as ev:
        steps = ev["timesteps"].tolist()
    assert steps == list(range(FREQ, N + 1, FREQ))  # strictly increasing, none duplicated, none missing
    final, _, _ = load_from_zip_file(run / "final_model.zip", device="cpu", print_system_info=False)
    # an uninterrupted run makes exactly N updates
    straight = _run([*TRAIN, "--dataset", pendulum_id, "-f", str(tmp_path / "straight")], child_env)
    assert straight.returncode == 0, straight.stderr
    reference, _, _ = load_from_zip_file(tmp_path / "straight" / "bc" / run.name / "final_model.zip", device="cpu",
                                         print_system_info=False)  # fmt: skip
    assert final["_n_updates"] == reference["_n_updates"] == N
    assert len(checkpoints(run / "checkpoints")) <= 3 + 1  # --keep-checkpoints 3, plus the best one


def test_a_truncated_newest_checkpoint_is_skipped_with_a_warning(tmp_path):
    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", "Pendulum-v1", buffer_size=1, policy_kwargs={"net_arch": [8]})
    good = save_model(model, tmp_path / "rl_model_10_steps.zip")
    bad = tmp_path / "rl_model_20_steps.zip"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])  # what a kill mid-write of model.save leaves
    assert is_valid_checkpoint(good) and not is_valid_checkpoint(bad)
    with pytest.warns(UserWarning, match="Skipping .*rl_model_20_steps.zip"):
        assert latest_checkpoint(tmp_path) == good
    with zipfile.ZipFile(tmp_path / "rl_model_30_steps.zip", "w") as z:
        z.writestr("data", "{}")  # a zip, but not a model
    with pytest.warns(UserWarning) as caught:
        assert latest_checkpoint(tmp_path) == good
    assert ["rl_model_30" in str(w.message) for w in caught] == [True, False]


def test_an_interrupted_write_leaves_the_previous_file(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("old")

    def crash(f):
        f.write(b"half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_write(target, crash)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_pruning_keeps_the_newest_and_the_best(tmp_path):
    for step in (10, 20, 30, 40, 50):
        (tmp_path / f"rl_model_{step}_steps.zip").write_bytes(b"")
    callback = AtomicCheckpointCallback(10, str(tmp_path), keep=2, best_step=lambda: 20)
    deleted = callback.prune()
    assert sorted(p.name for p in deleted) == ["rl_model_10_steps.zip", "rl_model_30_steps.zip"]
    assert [s for s, _ in checkpoints(tmp_path)] == [20, 40, 50]


def test_run_numbers_never_collide(tmp_path, monkeypatch):
    # Another process created _2 between our listing and our mkdir: we take _3
    real = runs.run_ids
    monkeypatch.setattr(runs, "run_ids", lambda *a: [1])
    (tmp_path / "bc" / "d-v0_1").mkdir(parents=True)
    (tmp_path / "bc" / "d-v0_2").mkdir()
    assert runs.new_run_dir(tmp_path, "bc", "d-v0").name == "d-v0_3"
    monkeypatch.setattr(runs, "run_ids", real)
    assert runs.new_run_dir(tmp_path, "bc", "d-v0").name == "d-v0_4"


def test_a_run_killed_before_its_config_was_written_starts_again(pendulum_id, tmp_path):
    from sb3_latent.zoo.training import train

    empty = runs.new_run_dir(tmp_path, "bc", pendulum_id)  # what a kill right after the mkdir leaves
    summary = train(algo="bc", dataset=pendulum_id, log_folder=str(tmp_path), n_timesteps=10, eval_freq=5,
                    eval_episodes=1, resume=True, no_progress=True, verbose=0, device="cpu")  # fmt: skip
    assert summary["run_dir"] == str(empty) and summary["n_timesteps"] == 10 and summary["resumed_from"] is None
    assert runs.run_ids(tmp_path, "bc", pendulum_id) == [1]


def test_resume_takes_the_run_named_by_exp_id(pendulum_id, tmp_path, monkeypatch):
    from sb3_latent.zoo import training

    common = dict(algo="bc", dataset=pendulum_id, log_folder=str(tmp_path), eval_freq=5, eval_episodes=1,
                  no_progress=True, verbose=0, device="cpu")  # fmt: skip
    first = training.train(n_timesteps=10, **common)
    stopped = runs.new_run_dir(tmp_path, "bc", pendulum_id)  # run 2, killed at its very start
    assert training.train(n_timesteps=10, resume=True, exp_id=1, **common)["run_dir"] == first["run_dir"]
    assert training.train(n_timesteps=10, resume=True, exp_id=2, **common)["run_dir"] == str(stopped)


def _dead_pid() -> int:
    """The pid of a process that has ended (what a SIGKILLed save leaves in its temporary file's name)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_killed_saves_temporary_file_is_removed_on_resume_and_never_taken_for_a_checkpoint(pendulum_id, tmp_path):
    from stable_baselines3 import TD3

    import sb3_latent.data as sd
    from sb3_latent.offline import resume_offline, train_offline

    data = sd.load(pendulum_id)
    model = TD3("MlpPolicy", data.make_env(), batch_size=32, learning_starts=0, seed=0, policy_kwargs={"net_arch": [8]})
    folder = tmp_path / "checkpoints"
    train_offline(model, data, 20, checkpoint_dir=folder, checkpoint_freq=10, progress_bar=False)
    whole = folder / "rl_model_20_steps.zip"
    # a killed save of step 30 (a whole zip even, renamed never), one of this very pid (a recycled pid
    # after a container restart), a live process's save in flight, and someone else's temporary file
    dead = folder / f".rl_model_30_steps.zip.{_dead_pid()}.tmp"
    dead.write_bytes(whole.read_bytes())
    own = folder / f".rl_model_40_steps.zip.{os.getpid()}.tmp"
    own.write_bytes(b"half")
    live = folder / f".rl_model_50_steps.zip.{os.getppid()}.tmp"
    live.write_bytes(b"in flight")
    other = folder / f".notes.txt.{_dead_pid()}.tmp"
    other.write_text("not ours")
    assert [s for s, _ in checkpoints(folder)] == [10, 20] and latest_checkpoint(folder) == whole

    resumed = resume_offline(TD3, folder, data.make_env(), data, 25, progress_bar=False, checkpoint_freq=10)
    assert resumed.num_timesteps == 25  # from step 20, not from the temporary file of step 30
    assert not dead.exists() and not own.exists()
    assert live.exists() and other.exists()  # a live writer's file and files that are not checkpoints stay
    # the callback's pruning removes them as well, once they are stale
    os.utime(live, (time.time() - 2 * 3600,) * 2)
    AtomicCheckpointCallback(10, str(folder), keep=None).prune()
    assert not live.exists() and other.exists()


def test_an_interrupted_agent_save_leaves_the_previous_agent(tmp_path):
    import gymnasium as gym
    import torch
    from stable_baselines3 import TD3

    from sb3_latent.models.cvae import ConditionalVAE
    from sb3_latent.plas import LatentActionWrapper, LatentTD3Policy, load_plas_agent, save_plas_agent

    inner = gym.make("Pendulum-v1")
    obs = np.random.default_rng(0).uniform(-1, 1, (8, 3)).astype(np.float32)

    def agent(seed):
        torch.manual_seed(seed)  # a different CVAE and policy per seed
        cvae_file = tmp_path / f"cvae_{seed}.safetensors"
        ConditionalVAE(3, 1, hidden_sizes=(16,)).save(cvae_file)
        env = LatentActionWrapper(inner, cvae_file)
        return TD3(LatentTD3Policy, env, policy_kwargs=env.policy_kwargs(net_arch=[8]), seed=seed), env.cvae

    folder = tmp_path / "agent"
    save_plas_agent(folder, *agent(0), inner.action_space)
    before = load_plas_agent(folder).predict(obs)[0]
    model, cvae = agent(1)

    def killed(file, *args, **kwargs):  # what a kill in the middle of writing the model leaves
        file.write(b"PK half a zip")
        raise KeyboardInterrupt

    model.save = killed
    with pytest.raises(KeyboardInterrupt):
        save_plas_agent(folder, model, cvae, inner.action_space)
    assert sorted(p.name for p in folder.iterdir()) == ["agent.json", "cvae.safetensors", "model.zip"]
    np.testing.assert_array_equal(load_plas_agent(folder).predict(obs)[0], before)  # the previous agent, whole
    cvae_path = cvae.path
    del model.save  # the new agent, saved whole, replaces it
    save_plas_agent(folder, model, cvae, inner.action_space)
    assert cvae.path == cvae_path and sorted(p.name for p in folder.iterdir()) == ["agent.json", "cvae.safetensors", "model.zip"]
    assert not np.allclose(load_plas_agent(folder).predict(obs)[0], before)


def test_train_resume_skips_a_truncated_newest_checkpoint_and_finishes(pendulum_id, child_env, tmp_path):
    args = [*TRAIN, "--dataset", pendulum_id, "-f", str(tmp_path / "logs")]
    run = tmp_path / "logs" / "bc" / "test-pendulum-random-v0_1"
    first = _run(args, child_env)
    assert first.returncode == 0, first.stderr
    # what a kill while writing the last checkpoint (by a version without atomic saves) leaves
    (run / "summary.json").unlink()
    (run / "final_model.zip").unlink()
    newest = run / "checkpoints" / f"rl_model_{N}_steps.zip"
    newest.write_bytes(newest.read_bytes()[:1000])
    stray = run / "checkpoints" / f".rl_model_{N + FREQ}_steps.zip.{_dead_pid()}.tmp"  # a killed save's leftover
    stray.write_bytes((run / "checkpoints" / f"rl_model_{N - FREQ}_steps.zip").read_bytes())
    stray_summary = run / f".summary.json.{_dead_pid()}.tmp"  # and a killed summary write's
    stray_summary.write_text("{")

    resumed = _run([*args, "--resume"], child_env)
    assert resumed.returncode == 0, resumed.stderr
    assert f"Skipping {newest}" in resumed.stderr and "not a whole SB3 checkpoint" in resumed.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumed_from"] == N - FREQ and summary["n_timesteps"] == N
    assert not stray.exists() and not stray_summary.exists()
    with np.load(run / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == list(range(FREQ, N + 1, FREQ))
    final, _, _ = load_from_zip_file(run / "final_model.zip", device="cpu", print_system_info=False)
    assert final["_n_updates"] == N and is_valid_checkpoint(newest)  # rewritten whole by the resumed run
