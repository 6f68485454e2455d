"""Offline to online: sb3_latent.finetune and `sb3-latent finetune` for every algorithm, the mixed replay buffer,
PLAS's latent exploration, the run folder, and resuming after a crash or a SIGKILL with every collected transition."""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback

import sb3_latent
import sb3_latent.data as sd
from sb3_latent.cli import build_parser, main
from sb3_latent.finetune import FinetuneError, MixedReplayBuffer, TransitionJournal, load_online_data
from sb3_latent.finetune.buffers import mixed_replay_buffer
from sb3_latent.finetune.run import finetune_run
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.models.normalization import ObsNormalizer
from sb3_latent.zoo import training
from sb3_latent.zoo.runs import load_run
from tests.conftest import end_stopped_child, start_to_kill_point, wait_for_kill_point

MLP = {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"}
PLAS = {**MLP, "cvae_n_timesteps": 20, "cvae_hidden_sizes": [16, 16]}
DIFFUSION = {"batch_size": 16, "n_action_candidates": 2, "critic_layer_norm": False,
             "policy_kwargs": "dict(net_arch=[16, 16], critic_net_arch=[16, 16])"}  # fmt: skip
#: case -> (--algo, tiny hyperparameters)
CASES = {
    "plas": ("plas", PLAS), "plas_reference": ("plas", {**PLAS, "variant": "reference"}), "plas_p": ("plas_p", PLAS),
    "dqs": ("dqs", DIFFUSION), "diffusion_ql": ("diffusion_ql", DIFFUSION), "diffusion_bc": ("diffusion_bc", DIFFUSION),
    "bc": ("bc", MLP), "td3": ("td3", MLP), "sac": ("sac", MLP), "td3bc": ("td3bc", MLP), "iql": ("iql", MLP),
}  # fmt: skip
#: the class each case fine-tunes as (BC goes online as a TD3 with BC's actor)
ONLINE_CLASS = {"plas": "TD3", "plas_reference": "PLAS", "plas_p": "TD3", "dqs": "DQS", "diffusion_ql": "DiffusionQL",
                "diffusion_bc": "DiffusionBC", "bc": "TD3", "td3": "TD3", "sac": "SAC", "td3bc": "TD3BC", "iql": "IQL"}  # fmt: skip


@pytest.fixture(scope="module")
def source(pendulum_id, tmp_path_factory):
    """case -> the run folder of a tiny `sb3-latent train` run of it (trained once per module)."""
    root, made = tmp_path_factory.mktemp("sources"), {}

    def get(case: str) -> Path:
        if case not in made:
            algo, hyperparams = CASES[case]
            summary = training.train(algo=algo, dataset=pendulum_id, log_folder=str(root / case), n_timesteps=20,
                                     eval_freq=0, eval_episodes=1, device="cpu", hyperparams=hyperparams,
                                     no_progress=True, verbose=0)  # fmt: skip
            made[case] = Path(summary["run_dir"])
        return made[case]

    return get


def _finetune(run: Path, log_folder: Path, n: int = 40, **kwargs):
    kwargs = {"eval_freq": 0, "eval_episodes": 1, "device": "cpu", "no_progress": True, "verbose": 0, **kwargs}
    return finetune_run(run=str(run), n_timesteps=n, log_folder=str(log_folder), **kwargs)


def _normalizers(model) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(m.mean.cpu().numpy(), m.std.cpu().numpy()) for m in model.policy.modules() if isinstance(m, ObsNormalizer)]


def _key(mean: np.ndarray, std: np.ndarray) -> bytes:
    return mean.tobytes() + std.tobytes()


# ----------------------------------------------------------------------------------------------
# The mixed replay buffer
# ----------------------------------------------------------------------------------------------
def _add(buffer: MixedReplayBuffer, n: int, reward: float = 1.0, truncated_every: int = 0) -> None:
    obs_dim, act_dim = buffer.obs_shape[0], buffer.action_dim
    for i in range(n):
        truncated = bool(truncated_every) and (i + 1) % truncated_every == 0
        buffer.add(np.full((1, obs_dim), i, np.float32), np.full((1, obs_dim), i + 1, np.float32),
                   np.zeros((1, act_dim), np.float32), np.array([reward]), np.array([truncated]),
                   [{"TimeLimit.truncated": truncated}])  # fmt: skip


def test_the_buffer_keeps_the_dataset_and_appends_online_transitions(pendulum_id):
    data = sd.load(pendulum_id).with_rewards(scale=2.0, shift=1.0)
    offline = data.to_replay_buffer(device="cpu")
    buffer = mixed_replay_buffer(offline, 50, device="cpu", reward_scale=data.reward_scale, reward_shift=data.reward_shift)
    assert buffer.n_offline == len(data) and buffer.n_online == 0 and buffer.size() == len(data)
    _add(buffer, 30, reward=3.0, truncated_every=10)
    assert buffer.n_online == 30 and buffer.size() == len(data) + 30
    np.testing.assert_array_equal(buffer.observations[: len(data), 0], data.observations)
    np.testing.assert_array_equal(buffer.rewards[: len(data), 0], data.rewards)
    online = slice(len(data), len(data) + 30)
    np.testing.assert_allclose(buffer.rewards[online, 0], 3.0 * 2.0 + 1.0)  # the dataset's reward transform
    assert buffer.timeouts[online, 0].sum() == 3 and buffer.dones[online, 0].sum() == 3
    samples = buffer._get_samples(np.arange(len(data), len(data) + 30))
    assert float(samples.dones.sum()) == 0.0  # a time limit bootstraps
    _add(buffer, 40)  # 70 > 50: the online part wraps onto itself, never onto the dataset
    assert buffer.n_online == 50 and buffer.size() == len(data) + 50
    np.testing.assert_array_equal(buffer.observations[: len(data), 0], data.observations)
    assert buffer.pos == len(data) + 20


def test_symmetric_sampling_draws_the_offline_fraction(pendulum_id):
    offline = sd.load(pendulum_id).with_rewards(scale=0.0).to_replay_buffer(device="cpu")  # offline rewards 0
    for fraction in (0.5, 0.25, 1.0, 0.0):
        buffer = MixedReplayBuffer(offline, 100, device="cpu", offline_fraction=fraction)
        assert float(buffer.sample(64).rewards.sum()) == 0.0  # nothing online yet: all from the dataset
        _add(buffer, 10)  # online rewards 1
        for _ in range(5):
            assert float(buffer.sample(64).rewards.sum()) == 64 - round(64 * fraction)
    uniform = MixedReplayBuffer(offline, 100, device="cpu")
    _add(uniform, 200)  # 100 kept online, 600 offline
    drawn = np.mean([float(uniform.sample(256).rewards.mean()) for _ in range(40)])
    assert abs(drawn - 100 / 700) < 0.03
    with pytest.raises(ValueError, match="offline_fraction"):
        MixedReplayBuffer(offline, 10, offline_fraction=1.5)


# ----------------------------------------------------------------------------------------------
# The Python API
# ----------------------------------------------------------------------------------------------
def _td3(data: sd.OfflineData, **kwargs) -> TD3:
    model = TD3("MlpPolicy", data.make_env(), buffer_size=1, learning_starts=0, batch_size=32, seed=0,
                policy_kwargs=data.normalization_policy_kwargs(net_arch=[16]), **kwargs)  # fmt: skip
    return sb3_latent.train_offline(model, data, 10, progress_bar=False)


def test_finetune_steps_the_env_and_grows_the_buffer(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    model = _td3(data)
    updates = model._n_updates
    model = sb3_latent.finetune(model, data.make_env(), data, 250, save_dir=tmp_path, eval_env=data.make_env(),
                                eval_freq=100, n_eval_episodes=1, seed=0, offline_fraction=0.5)  # fmt: skip
    buffer = model.replay_buffer
    assert model.num_timesteps == 250 and model._n_updates == updates + 250  # train_freq 1, gradient_steps 1
    assert buffer.n_offline == len(data) and buffer.n_online == 250 and buffer.offline_fraction == 0.5
    np.testing.assert_array_equal(buffer.observations[: len(data), 0], data.observations)
    assert model.action_noise is not None and model.learning_starts == 0  # TD3's Gaussian noise, no random warm-up
    with np.load(tmp_path / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == [0, 100, 200, 250]  # offline score first, then env steps
    online = load_online_data(tmp_path)  # the online experience is a dataset of its own
    assert len(online) == 250 and online.episode_lengths.tolist() == [200, 50] and online.has_ref_scores
    np.testing.assert_allclose(online.observations, buffer.observations[len(data) :, 0], rtol=1e-6)
    bc = sb3_latent.bc.BC("MlpPolicy", online.make_env(), dataset=online, batch_size=16, policy_kwargs={"net_arch": [8]})
    bc.learn(5)


def test_a_relative_save_dir_keeps_the_online_dataset_where_it_says(pendulum_id, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # `sb3-latent benchmark -f logs/...` runs fine-tunes in relative folders
    data = sd.load(pendulum_id)
    sb3_latent.finetune(_td3(data), data.make_env(), data, 210, save_dir="runs/ft", seed=0)  # one episode ends at 200
    online = load_online_data(tmp_path / "runs" / "ft")
    assert len(online) == 210 and online.episode_lengths.tolist() == [200, 10]


def test_bad_settings_are_refused_before_any_step(pendulum_id):
    data = sd.load(pendulum_id)
    model = _td3(data)
    for bad, match in ((dict(offline_fraction=2.0), "offline_fraction"), (dict(train_freq=0), "train_freq"),
                       (dict(no_such_key=1), "unknown fine-tuning setting"), (dict(noise_std=-1), "noise_std"),
                       (dict(n_action_candidates=4), "diffusion policies"), (dict(cvae_update_freq=-1), "cvae_update_freq"),
                       (dict(cvae_update_freq=10), "setting of PLAS"), (dict(cvae_gradient_steps=0), "cvae_gradient_steps"),
                       (dict(cvae_learning_rate=0.0), "cvae_learning_rate")):  # fmt: skip
        with pytest.raises(FinetuneError, match=match):
            sb3_latent.finetune(model, data.make_env(), data, 10, **bad)
    assert model.num_timesteps == 10  # untouched: the offline step count


class _CrashAt(BaseCallback):
    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            raise RuntimeError("crash")
        return True


def test_a_resumed_run_continues_the_step_count_and_the_transitions(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    kwargs = dict(eval_env=data.make_env(), eval_freq=40, n_eval_episodes=1, seed=0)
    straight = sb3_latent.finetune(_td3(data), data.make_env(), data, 120, save_dir=tmp_path / "straight", **kwargs)
    with pytest.raises(RuntimeError, match="crash"):
        sb3_latent.finetune(_td3(data), data.make_env(), data, 120, save_dir=tmp_path / "run", callback=_CrashAt(100), **kwargs)
    before = TransitionJournal(tmp_path / "run" / "online").read()
    assert len(before["rewards"]) == 80  # flushed with each checkpoint (40, 80)
    model = TD3.load(tmp_path / "run" / "checkpoints" / "rl_model_80_steps.zip", device="cpu")
    model = sb3_latent.finetune(model, data.make_env(), data, 120, save_dir=tmp_path / "run", resume=True, **kwargs)
    assert model.num_timesteps == 120 and model.replay_buffer.n_online == 120
    assert model._n_updates == straight._n_updates  # the update SB3 makes after the checkpoint's step is made
    after = TransitionJournal(tmp_path / "run" / "online").read()
    assert len(after["rewards"]) == 120 and [p.name for *_, p in TransitionJournal(tmp_path / "run" / "online").chunks()] == [
        "steps_0-120.npz"]  # fmt: skip
    for key, value in before.items():
        expected = value.copy()
        if key == "truncations":
            expected[-1] = True  # the episode cut by the resume ends there
        np.testing.assert_array_equal(after[key][:80], expected)
    np.testing.assert_array_equal(model.replay_buffer.observations[len(data) : len(data) + 120, 0], after["observations"])
    assert load_online_data(tmp_path / "run").episode_lengths.tolist() == [80, 40]
    with np.load(tmp_path / "run" / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == [0, 40, 80, 120]


class _Probe(BaseCallback):
    """Reads the run folder's online data at one env step, while the run goes on."""

    def __init__(self, step: int, save_dir: Path):
        super().__init__()
        self.step, self.save_dir, self.seen = step, save_dir, None

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            import minari

            dataset = minari.MinariDataset(self.save_dir / "online_dataset" / "data")
            self.seen = (dataset.total_episodes, dataset.total_steps, TransitionJournal(self.save_dir / "online").chunks())
        return True


def test_each_episode_reaches_the_dataset_as_it_ends(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    probe = _Probe(230, tmp_path)
    sb3_latent.finetune(_td3(data), data.make_env(), data, 240, save_dir=tmp_path, checkpoint_freq=1_000, callback=probe)
    assert probe.seen == (1, 200, [])  # the first episode (200 steps) is in the dataset; no checkpoint, no chunk yet
    assert load_online_data(tmp_path).episode_lengths.tolist() == [200, 40]


def test_finetuning_improves_a_poor_offline_policy(pendulum_id):
    """SAC trained on 600 random Pendulum steps for 50 updates, then 2,000 env steps online."""
    data = sd.load(pendulum_id)
    model = SAC("MlpPolicy", data.make_env(), buffer_size=1, learning_starts=0, batch_size=128, learning_rate=1e-3,
                seed=0, policy_kwargs=data.normalization_policy_kwargs(net_arch=[64, 64]))  # fmt: skip
    sb3_latent.train_offline(model, data, 50, progress_bar=False)
    before = sb3_latent.evaluate(model, data.make_env(), 5, seed=123).mean_return
    sb3_latent.finetune(model, data.make_env(), data, 2_000, seed=0)
    after = sb3_latent.evaluate(model, data.make_env(), 5, seed=123).mean_return
    assert after > before + 200, (before, after)


# ----------------------------------------------------------------------------------------------
# `sb3-latent finetune` run folders, for every algorithm
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", list(CASES))
def test_every_algorithm_finetunes_in_its_env(case, source, tmp_path):
    run = source(case)
    summary = _finetune(run, tmp_path, n=40)
    out = Path(summary["run_dir"])
    assert out.parent == tmp_path / f"finetune-{CASES[case][0]}" and out.name == run.name
    assert summary["n_timesteps"] == 40 == summary["online_transitions"] and summary["gradient_steps"] >= 40
    assert summary["eval_timesteps"] == [0, 40] and summary["offline_return"] is not None
    with np.load(out / "evaluations.npz") as ev:
        returns = ev["results"].mean(axis=1).tolist()  # the offline evaluation (step 0), then the one at step 40
    assert len(returns) == 2
    assert summary["offline_return"] == pytest.approx(returns[0]) and summary["final_return"] == pytest.approx(returns[1])
    assert summary["min_return"] == pytest.approx(min(returns)) and summary["best_return"] == pytest.approx(max(returns))
    assert len(load_online_data(out)) == 40
    loaded = load_run(out, device="cpu")  # a fine-tune run folder loads like a train run folder
    assert type(loaded.model).__name__ == ONLINE_CLASS[case] and loaded.model.num_timesteps == 40
    with open(out / "progress.csv") as f:
        header = next(csv.reader(f))
    assert "time/total_timesteps" in header and "time/gradient_steps" in header


@pytest.mark.parametrize("case", ["td3", "dqs", "bc", "plas"])
def test_finetuning_a_saved_run_keeps_its_normalisation_statistics(case, source, pendulum_id, tmp_path):
    run = source(case)
    summary = _finetune(run, tmp_path, n=30)
    before, after = load_run(run, device="cpu").model, load_run(summary["run_dir"], device="cpu").model
    stats_before, stats_after = _normalizers(before), _normalizers(after)
    assert stats_after and {_key(*p) for p in stats_after} == {_key(*p) for p in stats_before}  # BC: 1 -> TD3's 4
    if case != "plas":  # PLAS's policy also holds the CVAE's normaliser
        for mean, _ in stats_after:
            np.testing.assert_allclose(mean, sd.load(pendulum_id).obs_mean, rtol=1e-6)


def test_plas_explores_inside_its_latent_box_with_the_cvae_frozen(source, tmp_path):
    run = source("plas_reference")
    summary = _finetune(run, tmp_path, n=60, hyperparams={"noise_std": 5.0})  # noise far beyond the box
    out = Path(summary["run_dir"])
    rows = TransitionJournal(out / "online").read()
    assert np.abs(rows["actions"]).max() <= 1.0 and np.abs(rows["actions"]).max() > 0.99  # clipped to the box
    assert np.abs(rows["env_actions"]).max() <= 2.0  # Pendulum's torque bound: the decoded actions the env got
    assert summary["settings"]["noise_std"] == 5.0
    before, after = load_run(run, device="cpu").model, load_run(out, device="cpu").model
    for name, value in before.policy.latent_decoder.state_dict().items():
        assert th.equal(value, after.policy.latent_decoder.state_dict()[name]), name
    assert (out / "cvae.safetensors").read_bytes() == (run / "cvae.safetensors").read_bytes()
    assert (out / "agent").is_dir()  # the deployable PLAS agent, as train writes it


# ----------------------------------------------------------------------------------------------
# PLAS's CVAE updated online (cvae_update_freq)
# ----------------------------------------------------------------------------------------------
#: a CVAE trained for 20 steps only: the online updates then move its latent code well past its reconstruction error
CVAE_KWARGS = {"n_steps": 20, "hidden_sizes": (32, 32), "learning_rate": 1e-3, "seed": 0}
CVAE_UPDATES = {"cvae_update_freq": 20, "cvae_gradient_steps": 500, "cvae_learning_rate": 3e-3}


def _plas(data: sd.OfflineData, folder: Path, variant: str = "stock"):
    from sb3_latent.plas import make_plas

    setup = make_plas(data, variant=variant, cvae_kwargs=CVAE_KWARGS, cache_dir=folder / "cache", cvae_dir=folder / "cvae",
                      device="cpu", seed=0, batch_size=32, policy_kwargs={"net_arch": [16]})  # fmt: skip
    sb3_latent.train_offline(setup.model, setup.buffer, 10, progress_bar=False)
    return setup


def _state(cvae: ConditionalVAE) -> dict[str, th.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in cvae.state_dict().items()}


def _same(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> bool:
    return a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)


def _decoding_error(model, latents: np.ndarray) -> float:
    """Mean |D(s, latent) - env action taken| over the buffer's held rows, with the policy's decoder."""
    buffer = model.replay_buffer
    n = buffer.n_offline + buffer.n_online
    with th.inference_mode():
        decoded = model.policy.decode(th.as_tensor(buffer.observations[:n, 0]), th.as_tensor(latents, dtype=th.float32))
    return float(np.abs(decoded.numpy() - buffer.env_actions[:n, 0]).mean())


def test_the_cvae_is_frozen_by_default_and_updated_on_the_growing_buffer_with_cvae_update_freq(pendulum_id, tmp_path):
    from sb3_latent.data.spaces import scale_action
    from sb3_latent.plas import LatentActionWrapper

    data = sd.load(pendulum_id)
    setup = _plas(data, tmp_path)
    original = _state(setup.env.cvae)
    offline_latents = setup.buffer.actions[:, 0].copy()  # the dataset encoded with the CVAE before any update
    eval_env = LatentActionWrapper(data.make_env(), setup.env.cvae_path)
    model = sb3_latent.finetune(setup.model, setup.env, data, 20, seed=0)  # default: frozen, bit for bit
    assert _same(_state(setup.env.cvae), original) and _same(_state(model.policy.latent_decoder.cvae), original)

    save_dir = tmp_path / "ft"
    model = sb3_latent.finetune(model, setup.env, data, 40, eval_env=eval_env, eval_freq=0, n_eval_episodes=1, seed=0,
                                save_dir=save_dir, **CVAE_UPDATES)  # fmt: skip
    assert model.finetune_stats["cvae_updates"] == 2  # after env steps 20 and 40
    updated = _state(model.policy.latent_decoder.cvae)
    assert not _same(updated, original)
    for copy in (setup.env.cvae, eval_env.cvae, ConditionalVAE.load(save_dir / "cvae.safetensors")):  # one CVAE everywhere
        assert _same(_state(copy), updated)
    assert _same(_state(ConditionalVAE.load(setup.env.cvae_path)), original)  # the source's file is left alone
    rows = TransitionJournal(save_dir / "online").read()
    buffer = model.replay_buffer
    np.testing.assert_allclose(buffer.env_actions[buffer.n_offline :, 0],  # the env actions taken, never decoded again
                               scale_action(setup.env.env.action_space, rows["env_actions"]), atol=1e-6)  # fmt: skip
    # the re-encoded latents decode to the env actions taken (the CVAE's reconstruction error); the stored ones,
    # the old encoding of the dataset and the latents the actor chose, no longer do
    reencoded = _decoding_error(model, buffer.actions[: len(buffer.env_actions), 0])
    stale = _decoding_error(model, np.concatenate([offline_latents, rows["actions"]]))
    assert reencoded < 0.25 < stale, (reencoded, stale)


def test_a_resumed_run_decodes_with_the_cvae_of_its_checkpoint(pendulum_id, tmp_path):
    from sb3_latent.data.spaces import scale_action
    from sb3_latent.plas import LatentActionWrapper
    from sb3_latent.plas.agent import load_latent_model

    data = sd.load(pendulum_id)
    setup = _plas(data, tmp_path)
    original, source_file, save_dir = _state(setup.env.cvae), setup.env.cvae_path, tmp_path / "ft"
    kwargs = dict(seed=0, checkpoint_freq=20, save_dir=save_dir, **{**CVAE_UPDATES, "cvae_update_freq": 15})
    with pytest.raises(RuntimeError, match="crash"):
        sb3_latent.finetune(setup.model, setup.env, data, 40, callback=_CrashAt(30), **kwargs)
    env = LatentActionWrapper(data.make_env(), source_file)  # the CVAE of before the fine-tune
    model = load_latent_model(TD3, save_dir / "checkpoints" / "rl_model_20_steps.zip", source_file, env=env, device="cpu")
    at_checkpoint = _state(model.policy.latent_decoder.cvae)
    assert not _same(at_checkpoint, original)  # the update after step 15 is in the checkpoint's policy
    assert _same(_state(ConditionalVAE.load(save_dir / "cvae.safetensors")), at_checkpoint)  # and in the run's file

    class AtStart(BaseCallback):
        def _on_training_start(self) -> None:
            self.cvae, buffer = _state(env.cvae), self.model.replay_buffer
            self.env_actions = buffer.env_actions[buffer.n_offline : buffer.n_offline + buffer.n_online, 0].copy()

        def _on_step(self) -> bool:
            return True

    probe = AtStart()
    model = sb3_latent.finetune(model, env, data, 40, resume=True, callback=probe, **kwargs)
    assert _same(probe.cvae, at_checkpoint)  # the env decodes with the checkpoint's CVAE, not its file's
    taken = TransitionJournal(save_dir / "online").read()["env_actions"][:20]
    np.testing.assert_allclose(probe.env_actions, scale_action(env.env.action_space, taken), atol=1e-6)
    assert model.num_timesteps == 40 and model.finetune_stats["cvae_updates"] == 1  # after step 30
    final = _state(model.policy.latent_decoder.cvae)
    assert not _same(final, at_checkpoint) and _same(_state(env.cvae), final)
    assert _same(_state(ConditionalVAE.load(save_dir / "cvae.safetensors")), final)


def test_cvae_updates_are_a_command_setting_and_land_in_the_run_folder(source, tmp_path):
    run = source("plas")
    summary = _finetune(run, tmp_path, n=40, hyperparams={"cvae_update_freq": 20, "cvae_gradient_steps": 5})
    out = Path(summary["run_dir"])
    assert summary["settings"]["cvae_update_freq"] == 20 and summary["settings"]["cvae_gradient_steps"] == 5
    cvae = _state(ConditionalVAE.load(out / "cvae.safetensors"))
    assert not _same(cvae, _state(ConditionalVAE.load(run / "cvae.safetensors")))
    loaded = load_run(out, device="cpu")  # final model, env and deployable agent agree on the updated CVAE
    assert _same(_state(loaded.model.policy.latent_decoder.cvae), cvae) and _same(_state(loaded.env.cvae), cvae)
    assert _same(_state(ConditionalVAE.load(out / "agent" / "cvae.safetensors")), cvae)


def test_cvae_updates_need_a_critic_on_decoded_actions(pendulum_id, tmp_path):
    data = sd.load(pendulum_id)
    setup = _plas(data, tmp_path, variant="latent_critic")
    with pytest.raises(FinetuneError, match="latent critic") as error:
        sb3_latent.finetune(setup.model, setup.env, data, 10, cvae_update_freq=5)
    assert len(str(error.value).splitlines()) == 1


def test_dqs_acts_online_with_the_candidates_temperature_and_noise_it_is_given(source, pendulum_id):
    """The settings reach the policy that acts in collect_rollouts: the candidates it draws, the
    temperature it picks with, and Gaussian noise on the action it picked (none by default)."""
    data = sd.load(pendulum_id)
    gaps = {}
    for noise_std in (0.0, 0.3):
        model = load_run(source("dqs"), device="cpu").model
        policy, seen = model.policy, []
        draw, predict = policy._draw_candidates, policy._predict

        def spy_draw(obs, n_candidates, deterministic, draw=draw, policy=policy, seen=seen):
            seen.append((n_candidates, policy.selection_temperature))
            return draw(obs, n_candidates, deterministic)

        def spy_predict(obs, deterministic=False, predict=predict, seen=seen):
            action = predict(obs, deterministic)
            seen.append(action.cpu().numpy())  # the policy's pick, scaled to [-1, 1]
            return action

        class Gap(BaseCallback):  # the action stored (noise included) against the policy's pick of this step
            def _on_step(self, seen=seen, key=noise_std) -> bool:
                gaps.setdefault(key, []).append(float(np.abs(self.locals["buffer_actions"] - seen[-1]).max()))
                return True

        policy._draw_candidates, policy._predict = spy_draw, spy_predict
        settings = {"n_action_candidates": 3, "selection_temperature": 0.25} if noise_std else {}
        sb3_latent.finetune(model, data.make_env(), data, 20, seed=0, noise_std=noise_std, callback=Gap(), **settings)
        draws = [x for x in seen if isinstance(x, tuple)]
        assert len(draws) == 20  # one draw per env step
        if noise_std:
            assert set(draws) == {(3, 0.25)} and model.policy.n_action_candidates == 3
            assert model.action_noise is not None and np.allclose(model.action_noise._sigma, 0.3)
        else:
            assert {n for n, _ in draws} == {2} and model.action_noise is None  # the run's own (DIFFUSION), no noise
    assert max(gaps[0.0]) < 1e-5  # the action taken is the policy's pick
    assert np.mean(gaps[0.3]) > 0.1  # the pick plus N(0, 0.3) noise


def test_resume_takes_the_fine_tune_named_by_exp_id(source, tmp_path, capsys):
    run = source("td3")
    argv = ["finetune", "--run", str(run), "-f", str(tmp_path), "--n-timesteps", "20", "--eval-freq", "10",
            "--eval-episodes", "1", "--no-progress", "--device", "cpu"]  # fmt: skip
    assert main(argv) == 0 and main(argv) == 0
    slug = run.name.rsplit("_", 1)[0]
    first, second = (tmp_path / "finetune-td3" / f"{slug}_{n}" for n in (1, 2))
    for path in (first / "summary.json", first / "final_model.zip", first / "checkpoints" / "rl_model_20_steps.zip"):
        path.unlink()  # run 1 as if killed after its checkpoint at step 10
    latest = (second / "summary.json").read_text()
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0  # the latest run, finished: nothing to do
    assert "nothing to resume" in capsys.readouterr().out and not (first / "summary.json").exists()
    assert main([*argv, "--resume", "--exp-id", "1"]) == 0
    assert json.loads((first / "summary.json").read_text())["resumed_from"] == 10
    assert (second / "summary.json").read_text() == latest


def test_the_command_line_refuses_bad_input_in_one_line(source, tmp_path, capsys):
    run = str(source("td3"))
    for argv, match in (
        (["--run", run], "--n-timesteps is required"),
        (["--run", run, "--n-timesteps", "5", "--hyperparams", "bogus:1"], "unknown fine-tuning setting"),
        (["--run", run, "--n-timesteps", "5", "--hyperparams", "offline_fraction:2"], "offline_fraction"),
        (["--run", run, "--n-timesteps", "5", "--hyperparams", "cvae_batch_size:0"], "cvae_batch_size must be"),
        (["--run", run, "--n-timesteps", "5", "--hyperparams", "cvae_update_freq:5"], "setting of PLAS"),
        (["--run", str(tmp_path), "--n-timesteps", "5"], "is not a run folder"),
        (["--run", run, "--resume", "-f", str(tmp_path)], "No fine-tune"),
    ):
        assert main(["finetune", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err


# ----------------------------------------------------------------------------------------------
# A real SIGKILL
# ----------------------------------------------------------------------------------------------
def test_a_sigkilled_finetune_resumes_with_every_collected_transition(source, minari_root, tmp_path):
    run = source("td3")
    args = ["finetune", "--run", str(run), "-f", str(tmp_path), "--n-timesteps", "500", "--eval-freq", "100",
            "--eval-episodes", "1", "--no-progress"]  # fmt: skip
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root), "OMP_NUM_THREADS": "1"}
    out = tmp_path / "finetune-td3" / run.name
    proc = start_to_kill_point(args, env, "after:rl_model_200_steps.zip")
    assert wait_for_kill_point(proc) == str(out / "checkpoints" / "rl_model_200_steps.zip")
    end_stopped_child(proc)
    proc.wait(timeout=30)
    assert proc.returncode == -9  # SIGKILL
    done = subprocess.run([sys.executable, "-m", "sb3_latent", *args, "--resume"], env=env, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_timesteps"] == 500 and summary["resumed_from"] == 200
    assert summary["eval_timesteps"] == [0, 100, 200, 300, 400, 500]
    assert len(TransitionJournal(out / "online").read()["rewards"]) == 500 == len(load_online_data(out))
    with open(out / "progress.csv") as f:
        steps = [int(float(r["time/total_timesteps"])) for r in csv.DictReader(f) if r["time/total_timesteps"]]
    assert steps == sorted(steps)  # rows after the checkpoint were dropped on resume, none duplicated


def test_finetune_takes_trains_flags_and_shows_every_default(capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    flags = {s for a in sub["finetune"]._actions for s in a.option_strings}
    shared = {"-f", "--log-folder", "--n-timesteps", "--seed", "--eval-freq", "--eval-episodes", "--hyperparams",
              "--device", "--num-threads", "-tb", "--tensorboard-log", "--no-progress", "--resume", "--exp-id",
              "--keep-checkpoints", "--track", "--wandb-project-name", "--wandb-entity", "--wandb-group", "-tags",
              "--wandb-tags"}  # fmt: skip
    assert shared <= {s for a in sub["train"]._actions for s in a.option_strings}
    assert flags == shared | {"-h", "--help", "--run"}
    with pytest.raises(SystemExit):
        main(["finetune", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for action in sub["finetune"]._actions:
        if action.option_strings and not action.required and not isinstance(action, argparse._HelpAction):
            assert "default:" in (action.help or "") or f"(default: {action.default})" in text, action.dest
