"""Off-policy evaluation: episode splits, FQE on MDPs with known values, the signals, the callback, `analyze ope`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.logger import KVWriter, Logger

import sb3_latent
from sb3_latent.cli import main
from sb3_latent.data import DatasetError, OfflineData, load
from sb3_latent.ope import (
    FQE,
    OPE_BEST_MODEL,
    OffPolicyEvalCallback,
    OffPolicyEvaluator,
    action_distance,
    critic_reward_units,
    fqe,
    policy_fn_of,
    read_split,
    split_episodes,
    write_split,
)
from sb3_latent.zoo import training
from sb3_latent.zoo.runs import load_run

# pure FQE, no Monte-Carlo start, the whole budget: every value the tests check comes from bootstrapping
TINY_FQE = {"net_arch": (32, 32), "n_critics": 3, "batch_size": 64, "monte_carlo_steps": 0, "tolerance": 0.0}
TINY_TD3 = {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"}
SMALL_FQE = {"net_arch": (16,), "monte_carlo_steps": 10}
TINY_DQS = {"batch_size": 16, "n_action_candidates": 2, "policy_kwargs": "dict(net_arch=[16, 16], critic_net_arch=[16, 16])"}


def chain_data(length=10, episodes=40, terminated=False, reward=None, seed=0, **metadata) -> OfflineData:
    """Episodes of ``length`` steps with random 2-d observations and actions in [-1, 1], reward 1 per step
    (or ``reward(actions)``), ending by termination or by truncation (the time limit). Terminating episodes
    show the step in the first observation (``t / length``): the steps left are then part of the state."""
    rng = np.random.default_rng(seed)
    n = length * episodes
    actions = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    obs, next_obs = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    if terminated:
        t = np.tile(np.arange(length), episodes)
        obs[:, 0], next_obs[:, 0] = t / length, (t + 1) / length
    ends = np.zeros(n, bool)
    ends[length - 1 :: length] = True
    rewards = np.ones(n, np.float32) if reward is None else reward(actions).astype(np.float32)
    return OfflineData.from_arrays(
        obs, actions, rewards, next_obs, ends & terminated, ends & ~terminated,
        spaces.Box(-10, 10, (2,)), spaces.Box(-1, 1, (1,)), **metadata,
    )  # fmt: skip


def constant(action):
    return lambda obs: np.full((len(obs), 1), action, np.float32)


# ----------------------------------------------------------------------------------------------
# Splits
# ----------------------------------------------------------------------------------------------
def test_split_holds_out_whole_episodes_reproducibly(hopper_id, tmp_path):
    data = load(hopper_id)
    train, validation, info = split_episodes(data, fraction=0.25, seed=3)
    held = info["validation_episodes"]
    assert len(held) == round(0.25 * data.n_episodes) == validation.n_episodes
    assert train.n_episodes + validation.n_episodes == data.n_episodes and len(train) + len(validation) == len(data)
    for k, i in enumerate(held):  # each held-out episode is copied whole, in order
        a, n = data.episode_starts[i], data.episode_lengths[i]
        b = validation.episode_starts[k]
        np.testing.assert_array_equal(validation.observations[b : b + n], data.observations[a : a + n])
        np.testing.assert_array_equal(validation.truncations[b : b + n], data.truncations[a : a + n])
    assert validation.dataset_id == data.dataset_id and validation.reward_scale == data.reward_scale
    assert split_episodes(data, 0.25, seed=3)[2] == info and split_episodes(data, 0.25, seed=4)[2] != info
    json.dumps(info)
    write_split(tmp_path, info)
    again = split_episodes(data, validation_episodes=read_split(tmp_path)["validation_episodes"])
    np.testing.assert_array_equal(again[1].actions, validation.actions)
    assert read_split(tmp_path / "nothing") is None


def test_split_errors_say_what_to_do(pendulum_id):
    data = load(pendulum_id)  # 3 episodes
    with pytest.raises(DatasetError, match="holds out 0 of them. Use a fraction of at least 0.167"):
        split_episodes(data, fraction=0.1)
    with pytest.raises(DatasetError, match="no training episode"):
        split_episodes(data, validation_episodes=[0, 1, 2])
    with pytest.raises(DatasetError, match="outside"):
        split_episodes(data, validation_episodes=[5])
    one = split_episodes(data, validation_episodes=[0, 1])[0]
    with pytest.raises(DatasetError, match="at least 2 whole episodes"):
        split_episodes(one, fraction=0.5)
    with pytest.raises(DatasetError, match=r"in \(0, 1\)"):
        split_episodes(data, fraction=1.0)


# ----------------------------------------------------------------------------------------------
# FQE
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("terminated", [False, True])
def test_fqe_recovers_the_value_of_a_known_mdp(terminated):
    """Reward 1 per step for 10 steps: a time limit bootstraps (V = 1 / (1 - gamma)), a termination does not
    (V = (1 - gamma^10) / (1 - gamma))."""
    data = chain_data(terminated=terminated, ref_min_score=0.0, ref_max_score=20.0)
    result = fqe(constant(0.0), data, n_steps=1500, gamma=0.9, **TINY_FQE)
    true_value = (1 - 0.9**10) / (1 - 0.9) if terminated else 10.0
    assert result.value == pytest.approx(true_value, rel=0.06)
    assert result.value_low <= result.value <= result.value_high
    assert result.n_initial_states == 40 and result.n_steps == 1500 and result.n_target_updates == 150


def test_fqe_ranks_a_good_policy_above_a_bad_one():
    data = chain_data(reward=lambda a: 1.0 - a[:, 0] ** 2)  # V = (1 - a^2) / (1 - gamma) for a constant action a
    good, bad = (fqe(constant(a), data, n_steps=1000, gamma=0.9, **TINY_FQE) for a in (0.0, 0.8))
    assert good.value > bad.value + 3
    assert good.value == pytest.approx(10.0, rel=0.1) and bad.value == pytest.approx(3.6, rel=0.15)


def test_fqe_starts_from_the_behaviour_value():
    """Uniform behaviour actions: V_beta = E[1 - a^2] / (1 - gamma) = 6.67, so Q_beta(s, 0) = 1 + 0.9 * 6.67 = 7:
    with 0 FQE steps the estimate is the shared start's, the behaviour's Monte-Carlo fit."""
    estimator = FQE(chain_data(reward=lambda a: 1.0 - a[:, 0] ** 2), gamma=0.9, n_steps=0,
                    **{**TINY_FQE, "monte_carlo_steps": 1000})  # fmt: skip
    (result,) = estimator.fit([constant(0.0)])
    assert result.value == pytest.approx(7.0, rel=0.05) and result.n_steps == 0


def test_fqe_undoes_reward_scaling_exactly_also_with_terminations():
    data = chain_data(terminated=True, reward=lambda a: 1.0 - np.abs(a[:, 0]))
    raw, scaled = (fqe(constant(0.3), d, n_steps=300, gamma=0.9, **TINY_FQE) for d in (data, data.with_rewards(2.0, 1.0)))
    assert scaled.value == pytest.approx(raw.value, rel=1e-3) and scaled.value_high == pytest.approx(raw.value_high, rel=1e-3)


def test_every_fit_starts_from_the_same_state_and_checks_the_policy():
    """No warm start: a second fit of the same policy, after another policy's, gives the first fit's curve exactly."""
    data = chain_data()
    estimator = FQE(data, gamma=0.9, n_steps=200, **{**TINY_FQE, "monte_carlo_steps": 50})
    with pytest.raises(ValueError, match="2-d actions"):
        estimator.fit([lambda obs: np.zeros((len(obs), 2), np.float32)])
    (first,) = estimator.fit([constant(0.0)])
    estimator.fit([constant(0.5)])
    (again,) = estimator.fit([constant(0.0)])
    assert again.curve == first.curve and again.n_steps == first.n_steps == 200
    with pytest.raises(ValueError, match="gamma"):
        FQE(data, gamma=1.0)


def test_action_distance_in_scaled_units():
    data = chain_data()  # actions uniform in [-1, 1]: E|a| = 0.5
    assert action_distance(constant(0.0), data) == pytest.approx(np.abs(data.actions).mean(), rel=1e-6)


# ----------------------------------------------------------------------------------------------
# Signals of trained runs, and the analyze command
# ----------------------------------------------------------------------------------------------
def _train(log_folder, algo, dataset, hyperparams, n=20):
    return training.train(
        algo=algo, dataset=dataset, log_folder=str(log_folder), n_timesteps=n, eval_freq=10, eval_episodes=1,
        device="cpu", hyperparams=dict(hyperparams), no_progress=True, verbose=0,
    )["run_dir"]  # fmt: skip


@pytest.fixture(scope="module")
def runs(pendulum_id, tmp_path_factory):
    """Tiny runs on the Pendulum dataset (checkpoints at steps 10 and 20): td3, plas, bc, dqs."""
    logs = tmp_path_factory.mktemp("ope_logs")
    tiny_plas = {**TINY_TD3, "cvae_n_timesteps": 20, "cvae_hidden_sizes": [16, 16]}
    return {
        "td3": _train(logs, "td3", pendulum_id, TINY_TD3),
        "plas": _train(logs, "plas", pendulum_id, tiny_plas),
        "bc": _train(logs, "bc", pendulum_id, TINY_TD3),
        "dqs": _train(logs, "dqs", pendulum_id, TINY_DQS),
    }


def test_plas_policy_decodes_its_latents_like_its_wrapper(runs):
    loaded = load_run(runs["plas"], device="cpu")
    policy = policy_fn_of(loaded.model, loaded.env)
    obs, _ = loaded.env.reset(seed=0)
    latent = policy.model_actions(obs[None])
    assert latent.shape == (1, loaded.model.action_space.shape[0])
    np.testing.assert_allclose(policy(obs[None])[0], loaded.env.decode(latent[0]), atol=1e-5)
    assert policy_fn_of(loaded.model).wrapper is loaded.env  # found through the model's own VecEnv
    with pytest.raises(ValueError, match="latent space"):
        policy_fn_of(TD3.load(loaded.run_dir / "final_model.zip", device="cpu", custom_objects={}))


def test_signals_of_a_critic_and_of_bc(runs, pendulum_id):
    data = load(pendulum_id)
    _, validation, _ = split_episodes(data, fraction=0.34)
    evaluator = OffPolicyEvaluator(validation, data, fqe_steps=10, fqe_kwargs=SMALL_FQE)
    td3 = evaluator.evaluate(load_run(runs["td3"], device="cpu").model)
    assert td3["td_error"] >= 0 and np.isfinite(td3["q_initial"]) and td3["q_initial_env"] == td3["q_initial"]
    assert 0 <= td3["action_distance"] <= 2 * np.sqrt(1) and td3["fqe_steps"] == 10
    dqs_model = load_run(runs["dqs"], device="cpu").model  # rewards x reward_scale_ ("auto") inside its critic
    dqs = OffPolicyEvaluator(validation, fqe_steps=5, fqe_kwargs=SMALL_FQE).evaluate(dqs_model)
    assert dqs_model.reward_scale_ != 1 and critic_reward_units(dqs_model, validation) == (dqs_model.reward_scale_, 0.0)
    assert dqs["q_initial_env"] == pytest.approx(dqs["q_initial"] / dqs_model.reward_scale_) and dqs["td_error"] >= 0
    bc = OffPolicyEvaluator(validation, fqe_steps=5, fqe_kwargs=SMALL_FQE).evaluate(load_run(runs["bc"], device="cpu").model)
    assert np.isnan(bc["td_error"]) and np.isnan(bc["q_initial"]) and np.isfinite(bc["fqe_value"])
    assert bc["fqe_value_low"] < bc["fqe_value"] < bc["fqe_value_high"]  # the bootstrap members' 95% interval
    # a diffusion policy draws its actions even when acting "deterministically": FQE averages draws of it
    assert policy_fn_of(dqs_model).stochastic and not policy_fn_of(load_run(runs["td3"], device="cpu").model).stochastic


def test_analyze_ope_writes_one_table_of_runs_and_checkpoints(runs, pendulum_id, tmp_path, capsys):
    write_split(runs["plas"], split_episodes(load(pendulum_id), validation_episodes=[1])[2])
    out = tmp_path / "report"
    argv = ["analyze", "ope", runs["td3"], runs["plas"], runs["bc"], "--checkpoints", "--fqe-steps", "5", "--fqe-mc-steps", "5",
            "--fqe-net-arch", "16"]  # fmt: skip
    assert main([*argv, "--fraction", "0.34", "--device", "cpu", "--out", str(out)]) == 0
    md = (out / "ope.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith(f"| {runs['td3']} | td3 |")]
    assert len(rows) == 3 and "| final | 20 |" in rows[0] and "| checkpoint | 10 |" in rows[1]
    assert "Checkpoint each signal selects" in md and "| fqe_value |" in md
    csv = (out / "ope.csv").read_text().splitlines()
    assert len(csv) == 1 + 9 and "fqe_value_low" in csv[0] and "fqe_converged" in csv[0]
    curves = json.loads((out / "ope_curves.json").read_text())
    assert len(curves) == 9 and all(len(c["fqe_curve"]) == 1 + 1 for c in curves)  # the start, then 5 steps: 1 update
    assert sum("recorded" in line for line in csv) == 3 and sum("seed 0" in line for line in csv) == 6
    bc_row = next(line for line in md.splitlines() if line.startswith(f"| {runs['bc']} | bc | final"))
    assert bc_row.split(" | ")[7:9] == ["-", "-"]  # no critic: no TD error, no Q(s0)
    assert "wrote" in capsys.readouterr().out


def test_analyze_ope_fits_fqe_as_training_does(monkeypatch, tmp_path):
    """The same estimator settings as the OPE callback: FQE's own budget, its defaults, the same transition cap."""
    import sb3_latent.analysis.ope as analysis_ope
    from sb3_latent.zoo.selection import OPE_MAX_TRANSITIONS

    seen = []
    monkeypatch.setattr(analysis_ope, "ope_run", lambda *a: seen.append(a) or [])
    assert main(["analyze", "ope", str(tmp_path)]) == 0
    assert main(["analyze", "ope", str(tmp_path), "--fqe-max-transitions", "0", "--fqe-critics", "3"]) == 0
    (_, _, fqe_steps, *_, default), (*_, given) = seen
    assert fqe_steps is None and default == {"max_transitions": OPE_MAX_TRANSITIONS}
    assert given == {"n_critics": 3}  # 0: every transition, FQE's default


def test_analyze_ope_bad_input_is_one_line_and_exit_code_2(runs, tmp_path, capsys):
    assert main(["analyze", "ope", str(tmp_path / "missing"), "--device", "cpu"]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main(["analyze", "ope", runs["td3"], "--fqe-steps", "-1"]) == 2
    assert "--fqe-steps must be >= 0" in capsys.readouterr().err
    assert main(["analyze", "ope", runs["td3"], "--device", "cpu"]) == 2  # 3 episodes, fraction 0.1
    assert "holds out 0 of them" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# The callback
# ----------------------------------------------------------------------------------------------
class Recorder(KVWriter):
    def __init__(self):
        self.rows = []

    def write(self, key_values, key_excluded, step=0):
        self.rows.append((step, dict(key_values)))


def test_callback_logs_writes_and_saves_the_ope_best_model(pendulum_id, tmp_path):
    data = load(pendulum_id)
    train, validation, _ = split_episodes(data, fraction=0.34)
    model = TD3("MlpPolicy", data.make_env(), batch_size=16, policy_kwargs={"net_arch": [16]}, buffer_size=1, device="cpu")
    recorder = Recorder()
    model.set_logger(Logger(None, [recorder]))
    callback = OffPolicyEvalCallback(
        validation, eval_freq=20, fqe_data=train, fqe_steps=5, log_path=tmp_path,
        best_model_save_path=tmp_path, select_by="td_error", fqe_kwargs=SMALL_FQE,
    )  # fmt: skip
    sb3_latent.train_offline(model, train, 40, callback=callback, progress_bar=False, log_interval=0)
    logged = [(step, kv) for step, kv in recorder.rows if "ope/fqe_value" in kv]
    assert [step for step, _ in logged] == [20, 40]
    keys = {"ope/fqe_value", "ope/fqe_value_low", "ope/fqe_value_high", "ope/td_error", "ope/q_initial", "ope/action_distance"}
    assert keys <= set(logged[0][1])
    assert [e["fqe_steps"] for e in callback.evaluations] == [5, 5]  # the same budget from the same start each time
    with np.load(tmp_path / "ope.npz") as saved:
        assert saved["timesteps"].tolist() == [20, 40] and saved["td_error"].shape == (2,)
    content = json.loads((tmp_path / "ope.json").read_text())
    assert content["select_by"] == "td_error"
    td_errors = [e["td_error"] for e in content["evaluations"]]
    assert td_errors[0] != td_errors[1] and content["best_timestep"] == (20 if td_errors[0] < td_errors[1] else 40)
    assert callback.best_value == min(td_errors)  # the lowest TD error is the best
    assert [len(e["fqe_curve"]) for e in content["evaluations"]] == [2, 2]
    assert (tmp_path / OPE_BEST_MODEL).is_file()
    again = OffPolicyEvalCallback(validation, log_path=tmp_path, select_by="td_error")
    again.restore(20)
    assert again.timesteps == [20] and again.best_timestep == 20
    with pytest.raises(ValueError, match="select_by"):
        OffPolicyEvalCallback(validation, select_by="score")


def test_summary_carries_the_fqe_interval(tmp_path):
    from types import SimpleNamespace

    from sb3_latent.zoo.selection import ope_summary

    record = {"fqe_value": 5.0, "fqe_value_low": 4.0, "fqe_value_high": 6.5, "fqe_converged": 1.0, "td_error": 0.1,
              "q_initial": 3.0, "action_distance": 0.2}  # fmt: skip
    callback = SimpleNamespace(evaluations=[{**record, "fqe_value": 7.0}, record], timesteps=[10, 20], select_by="fqe_value",
                               best_timestep=10, best_value=7.0)  # fmt: skip
    summary = ope_summary(callback, tmp_path)
    assert summary["final_ope_fqe_value_low"] == 4.0 and summary["final_ope_fqe_value_high"] == 6.5
    assert summary["ope_best_fqe_value_interval"] == [4.0, 6.5] and summary["final_ope_fqe_converged"] == 1.0
