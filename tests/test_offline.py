"""train_offline: stock SB3 off-policy algorithms trained from a fixed buffer, callbacks in gradient steps."""

from __future__ import annotations

import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback, StopTrainingOnRewardThreshold
from stable_baselines3.common.logger import configure

import sb3_latent.data as sd
from sb3_latent import latest_checkpoint, resume_offline, train_offline
from sb3_latent.data import DatasetError

SMALL = dict(net_arch=[32, 32])


def _td3(data, **kwargs):
    return TD3("MlpPolicy", data.make_env(), batch_size=32, learning_starts=0, seed=0, policy_kwargs=dict(SMALL), **kwargs)


class StepRecorder(BaseCallback):
    def __init__(self, stop_at: int | None = None, interrupt_at: int | None = None):
        super().__init__()
        self.seen: list[int] = []
        self.stop_at, self.interrupt_at = stop_at, interrupt_at

    def _on_step(self) -> bool:
        self.seen.append(self.num_timesteps)
        if self.interrupt_at is not None and self.num_timesteps == self.interrupt_at:
            raise KeyboardInterrupt
        return self.num_timesteps != self.stop_at


def test_stock_td3_changes_its_policy_and_counts_gradient_steps(pendulum_id):
    data = sd.load(pendulum_id)
    model = _td3(data)
    obs = data.observations[:16]
    before = model.predict(obs, deterministic=True)[0]
    recorder = StepRecorder()
    train_offline(model, data, 30, callback=recorder, progress_bar=False, chunk_size=8)
    after = model.predict(obs, deterministic=True)[0]
    assert not np.allclose(before, after)
    assert model.num_timesteps == 30 and model._n_updates == 30
    assert recorder.seen == list(range(1, 31))  # one on_step per gradient step, even across chunks
    assert model.offline_stats["gradient_steps"] == 30 and model.offline_stats["gradient_steps_per_s"] > 0


def test_stock_sac_trains(pendulum_id):
    data = sd.load(pendulum_id)
    model = SAC("MlpPolicy", data.make_env(), batch_size=32, learning_starts=0, seed=0, policy_kwargs=dict(SMALL))
    train_offline(model, data, 12, progress_bar=False)
    assert model.num_timesteps == 12 and model._n_updates == 12


def test_the_env_is_never_stepped(pendulum_id):
    data = sd.load(pendulum_id)
    model = _td3(data)

    def fail(*args, **kwargs):
        raise AssertionError("train_offline stepped the env")

    model.env.step_async = fail  # type: ignore[method-assign]
    train_offline(model, data, 5, progress_bar=False)


def test_sb3_eval_callback_fires_at_the_right_gradient_steps(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    model = _td3(data)
    eval_cb = EvalCallback(data.make_env(), eval_freq=7, n_eval_episodes=1, log_path=str(tmp_path), verbose=0)
    train_offline(model, data, 22, callback=eval_cb, progress_bar=False, chunk_size=5)
    np.testing.assert_array_equal(np.load(tmp_path / "evaluations.npz")["timesteps"], [7, 14, 21])


def test_built_in_evaluation_reports_return_and_normalized_score(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    model = _td3(data)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    train_offline(
        model, data, 20, eval_env=data.make_env(), eval_freq=10, n_eval_episodes=2, log_interval=10,
        eval_log_path=str(tmp_path), best_model_save_path=str(tmp_path), progress_bar=False,
    )
    evals = np.load(tmp_path / "evaluations.npz")
    np.testing.assert_array_equal(evals["timesteps"], [10, 20])
    np.testing.assert_allclose(evals["normalized_scores"], data.normalized_score(evals["results"]))
    assert (tmp_path / "best_model.zip").exists()
    with open(tmp_path / "progress.csv") as f:
        columns = set(csv.DictReader(f).fieldnames or [])
    assert {"eval/normalized_score", "eval/mean_reward", "time/gradient_steps_per_s"} <= columns
    stats = model.offline_stats
    assert stats["best_normalized_score"] == pytest.approx(evals["normalized_scores"].mean(1).max())


def test_stop_training_on_reward_threshold_works_unchanged(pendulum_id):
    data = sd.load(pendulum_id)
    model = _td3(data)
    stop = StopTrainingOnRewardThreshold(reward_threshold=-1e9, verbose=0)
    eval_cb = EvalCallback(data.make_env(), eval_freq=4, n_eval_episodes=1, callback_on_new_best=stop, verbose=0)
    train_offline(model, data, 50, callback=eval_cb, progress_bar=False)
    assert model.num_timesteps == 4


def test_interrupted_run_resumes_from_its_last_checkpoint(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    model = _td3(data)
    with pytest.raises(KeyboardInterrupt):
        train_offline(
            model, data, 40, callback=StepRecorder(interrupt_at=15), checkpoint_dir=tmp_path, checkpoint_freq=10,
            progress_bar=False, chunk_size=5,
        )
    assert sorted(p.name for p in tmp_path.glob("*.zip")) == ["rl_model_10_steps.zip", "rl_model_15_steps.zip"]
    assert latest_checkpoint(tmp_path).name == "rl_model_15_steps.zip"
    recorder = StepRecorder()
    resumed = resume_offline(
        TD3, tmp_path, data.make_env(), data, 40, callback=recorder, progress_bar=False, chunk_size=5,
        eval_env=data.make_env(), eval_freq=10, n_eval_episodes=1, eval_log_path=str(tmp_path),
    )
    assert resumed.num_timesteps == 40 and resumed._n_updates == 40
    assert recorder.seen[0] == 16 and recorder.seen[-1] == 40
    # evaluations and checkpoints keep their step labels across the resume
    np.testing.assert_array_equal(np.load(tmp_path / "evaluations.npz")["timesteps"], [20, 30, 40])
    assert latest_checkpoint(tmp_path).name == "rl_model_40_steps.zip"


def test_observation_normalization_is_saved_with_the_model(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    model = TD3("MlpPolicy", data.make_env(), batch_size=32, seed=0, policy_kwargs=data.normalization_policy_kwargs(**SMALL))
    train_offline(model, data, 5, progress_bar=False)
    extractor = model.actor.features_extractor
    np.testing.assert_allclose(extractor.normalize.mean.numpy(), data.obs_mean)
    model.save(tmp_path / "m")
    loaded = TD3.load(tmp_path / "m", device="cpu")
    obs = data.observations[:8]
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    np.testing.assert_allclose(loaded.actor.features_extractor.normalize.std.numpy(), data.obs_std)


def test_a_model_with_other_spaces_is_rejected(pendulum_id, hopper_id):
    pendulum, hopper = sd.load(pendulum_id), sd.load(hopper_id)
    model = _td3(hopper)
    with pytest.raises(DatasetError, match="model's spaces do not match test/pendulum/random-v0"):
        train_offline(model, pendulum, 5, progress_bar=False)


def test_a_ready_buffer_carries_the_normalized_score(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    model = _td3(data)
    train_offline(model, data.to_replay_buffer("cpu"), 10, eval_env=data.make_env(), eval_freq=10,
                  n_eval_episodes=1, eval_log_path=str(tmp_path), progress_bar=False)
    evals = np.load(tmp_path / "evaluations.npz")
    np.testing.assert_allclose(evals["normalized_scores"], data.normalized_score(evals["results"]))


# --- success detection (goal envs) -------------------------------------------------------------


def test_episode_success_reads_each_envs_signal():
    from sb3_latent.evaluation import episode_success

    # SB3's is_success (HER, most goal envs): the last step's value
    assert episode_success({"is_success": True}) is True
    assert episode_success({"is_success": 0.0}) is False
    assert episode_success({"is_success": False}, reached=True) is False  # is_success is final, not "any step"
    # Minari's mazes: info["success"] at the last step, or reached at an earlier one
    assert episode_success({"success": np.bool_(True)}) is True
    assert episode_success({"success": False}) is False
    assert episode_success({"success": False}, reached=True) is True
    # FrankaKitchen: every task of the episode completed
    assert episode_success({"tasks_to_complete": []}) is True
    assert episode_success({"tasks_to_complete": ["microwave"], "episode_task_completions": ["kettle"]}) is False
    # no success signal at all: None, never a failure
    assert episode_success({}) is None
    assert episode_success({"TimeLimit.truncated": True, "terminal_observation": np.zeros(3)}, reached=True) is None


class _Signals(gym.Wrapper):
    """Pendulum for 4 steps, its infos carrying one env's success signal (``form``) or none."""

    def __init__(self, form: str | None):
        super().__init__(gym.make("Pendulum-v1", max_episode_steps=4))
        self.form, self.t = form, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        at_2, last = self.t == 2, terminated or truncated
        if self.form == "is_success":  # reached at step 2, lost by the end: SB3 counts the last step only
            info["is_success"] = at_2
        elif self.form == "success":  # a maze: reached at step 2, moved on after (the mazes do not stop there)
            info["success"] = at_2
        elif self.form == "kitchen_done":
            info["tasks_to_complete"] = [] if self.t >= 3 else ["kettle"]
        elif self.form == "kitchen_undone":
            info["tasks_to_complete"] = ["kettle"] if last else []
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize(
    "form, rate", [("is_success", 0.0), ("success", 1.0), ("kitchen_done", 1.0), ("kitchen_undone", 0.0), (None, None)]
)
def test_the_evaluation_reports_each_envs_success_rate_and_none_without_a_signal(pendulum_id, tmp_path, form, rate):
    data = sd.load(pendulum_id)
    model = _td3(data)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    train_offline(model, data, 4, eval_env=_Signals(form), eval_freq=2, n_eval_episodes=3, log_interval=2,
                  eval_log_path=str(tmp_path), progress_bar=False)  # fmt: skip
    with np.load(tmp_path / "evaluations.npz") as evals:
        assert evals["timesteps"].tolist() == [2, 4]
        if rate is None:
            assert "successes" not in evals
        else:
            assert evals["successes"].shape == (2, 3) and np.all(evals["successes"] == rate)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    logged = [float(r["eval/success_rate"]) for r in rows if r.get("eval/success_rate")]
    assert logged == ([] if rate is None else [rate, rate])  # eval/success_rate, once per evaluation


def test_a_run_that_reaches_its_goals_reports_a_success_rate(minari_root, pendulum_id, tmp_path):
    """BC on scripted expert DictPoint data (straight to the goal) succeeds where a random policy does ~10 %."""
    import json

    from sb3_latent.collect import BehaviourPolicy, collect
    from sb3_latent.zoo.training import train

    class Expert(BehaviourPolicy):
        def check(self) -> None:
            pass

        def make(self, env, rng):
            return lambda obs: np.clip((obs["desired_goal"] - obs["achieved_goal"]) / 0.3, -1, 1).astype(np.float32)

    collect("sb3_latent_test/DictPoint-v0", "test/dictpoint/expert-v0", [Expert("expert", 1000)], progress_bar=False,
            overwrite=True)  # fmt: skip
    common = dict(log_folder=str(tmp_path), eval_freq=0, eval_episodes=10, no_progress=True, verbose=0, device="cpu")
    summary = train(algo="bc", dataset="test/dictpoint/expert-v0", n_timesteps=500,
                    hyperparams={"batch_size": 64, "policy_kwargs": "dict(net_arch=[32, 32])"}, **common)  # fmt: skip
    on_disk = json.loads((Path(summary["run_dir"]) / "summary.json").read_text())
    assert on_disk["final_success_rate"] == on_disk["best_success_rate"] == summary["final_success_rate"]
    assert on_disk["final_success_rate"] >= 0.8
    with np.load(Path(summary["run_dir"]) / "evaluations.npz") as evals:
        assert evals["successes"].shape == (1, 10)
    # an env without a success signal: no success rate at all
    plain = train(algo="bc", dataset=pendulum_id, n_timesteps=5, **{**common, "eval_episodes": 1})
    assert plain["final_success_rate"] is None and plain["best_success_rate"] is None
