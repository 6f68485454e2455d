"""`sb3-latent analyze`: Monte-Carlo returns, Q-estimation error on tiny trained runs, the phi and T x N tables."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th

from sb3_latent import analysis
from sb3_latent.analysis import (
    NoCriticError,
    critic_values,
    discounted_returns,
    load_run,
    q_error,
    q_error_stats,
    record_rollouts,
    tail_weights,
)
from sb3_latent.benchmark import AlgoSpec, Cell, CellResult
from sb3_latent.data import load
from sb3_latent.zoo import training

TINY_TD3 = {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"}
TINY_PLAS = {**TINY_TD3, "cvae_n_timesteps": 20, "cvae_hidden_sizes": [16, 16]}
TINY_DQS = {
    "batch_size": 16,
    "n_action_candidates": 2,
    "critic_layer_norm": False,
    "policy_kwargs": "dict(net_arch=[16, 16], critic_net_arch=[16, 16])",
}


def _train(log_folder, algo, dataset, hyperparams, n=20):
    summary = training.train(
        algo=algo,
        dataset=dataset,
        log_folder=str(log_folder),
        n_timesteps=n,
        eval_freq=0,
        eval_episodes=1,
        device="cpu",
        hyperparams=dict(hyperparams),
        no_progress=True,
        verbose=0,
    )
    return summary["run_dir"]


@pytest.fixture(scope="module")
def runs(pendulum_id, tmp_path_factory):
    """Tiny trained runs on the Pendulum dataset: td3, dqs, plas_p with phi = 0 (i.e. PLAS), bc, diffusion_bc."""
    logs = tmp_path_factory.mktemp("analysis_logs")
    return {
        "td3": _train(logs, "td3", pendulum_id, TINY_TD3),
        "dqs": _train(logs, "dqs", pendulum_id, TINY_DQS),
        "plas_p": _train(logs, "plas_p", pendulum_id, {**TINY_PLAS, "phi": 0}),
        "bc": _train(logs, "bc", pendulum_id, TINY_TD3, n=5),
        "diffusion_bc": _train(logs, "diffusion_bc", pendulum_id, {**TINY_DQS, "n_action_candidates": 1}, n=5),
    }


# ----------------------------------------------------------------------------------------------
# Monte-Carlo returns
# ----------------------------------------------------------------------------------------------
def test_discounted_returns_of_a_known_sequence_terminated_and_truncated():
    rewards = [1.0, 2.0, 3.0]
    # terminated: nothing after the last step
    np.testing.assert_allclose(
        discounted_returns(rewards, 0.5, terminated=True), [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3]
    )
    # truncated: the episode would have gone on; tail_value stands for V(s_T)
    np.testing.assert_allclose(
        discounted_returns(rewards, 0.5, terminated=False, tail_value=4.0),
        [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4, 2 + 1.5 + 1.0, 3 + 2.0],
    )
    np.testing.assert_allclose(discounted_returns(rewards, 0.5, terminated=False), discounted_returns(rewards, 0.5))
    np.testing.assert_allclose(tail_weights(3, 0.5), [0.125, 0.25, 0.5])  # the weight of V(s_T) in each G_t
    assert discounted_returns([], 0.9).shape == (0,)


def test_q_error_stats():
    s = q_error_stats(np.array([1.0, 3.0, 2.0, 0.0]), np.array([0.0, 1.0, 2.0, 2.0]))
    assert s["n"] == 4 and s["mse"] == pytest.approx((1 + 4 + 0 + 4) / 4) and s["rmse"] == pytest.approx(1.5)
    assert s["bias"] == pytest.approx(0.25) and s["overestimated_fraction"] == pytest.approx(0.5)
    assert s["mean_q"] == pytest.approx(1.5) and s["mean_return"] == pytest.approx(1.25)


# ----------------------------------------------------------------------------------------------
# Q-estimation error on trained runs
# ----------------------------------------------------------------------------------------------
def _rollout_by_hand(model, env, n_episodes, seed):
    """What the agent saw, did and got, stepping ``env`` here (first reset seeded, as evaluations are)."""
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed if i == 0 else None)
        observations, actions, rewards, done = [], [], [], False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            observations.append(np.asarray(obs, dtype=np.float32))
            actions.append(np.asarray(action, dtype=np.float32))
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
        episodes.append(
            SimpleNamespace(observations=np.stack(observations), actions=np.stack(actions), rewards=np.array(rewards))
        )
    return episodes


def _hand_returns(episodes, gamma, scale=1.0):
    out = []
    for ep in episodes:
        rewards = [r * scale for r in ep.rewards]
        out += [sum(gamma**k * r for k, r in enumerate(rewards[t:])) for t in range(len(rewards))]
    return np.asarray(out)


def test_q_error_of_td3_matches_a_hand_computation_on_the_recorded_rollout(runs):
    result = q_error(runs["td3"], n_episodes=2, truncation="ignore", device="cpu")
    assert result.algo == "td3" and result.reward_scale == 1.0 and result.gamma == 0.99
    assert result.n_steps == result.n_steps_used == 400 and result.q.shape == (2, 400)  # Pendulum: 200 steps, truncated
    for stats in result.stats.values():
        assert all(np.isfinite(v) for v in stats.values())
        assert 0.0 <= stats["overestimated_fraction"] <= 1.0
    assert result.stats["min"]["mean_q"] <= result.stats["q1"]["mean_q"]
    # the same (deterministic, same seeds) rollout again, G_t by hand
    loaded = load_run(runs["td3"], device="cpu")
    episodes, evaluation = record_rollouts(
        loaded.model, loaded.env, 2, seed=loaded.seed + 20_000, score_fn=loaded.score_fn
    )
    np.testing.assert_allclose([ep.rewards.sum() for ep in episodes], evaluation.returns, rtol=1e-6)
    np.testing.assert_allclose(result.episode_returns, evaluation.returns, rtol=1e-6)
    hand = _rollout_by_hand(loaded.model, loaded.env, 2, loaded.seed + 20_000)
    for ep, mine in zip(episodes, hand, strict=True):
        np.testing.assert_allclose(ep.observations, mine.observations, rtol=1e-6)
        np.testing.assert_allclose(ep.actions, mine.actions, rtol=1e-6)
    np.testing.assert_allclose(result.g, _hand_returns(hand, 0.99), rtol=1e-6)
    # Q of the recorded (env-unit) action is the critic's Q of the actor's own scaled action
    obs = th.as_tensor(np.concatenate([ep.observations for ep in hand]))
    with th.no_grad():
        q_actor = th.cat(loaded.model.critic(obs, loaded.model.actor(obs)), dim=1).T.numpy()
    np.testing.assert_allclose(result.q, q_actor, rtol=1e-4, atol=1e-4)
    files = json.loads(open(result.files["json"]).read())
    assert files["stats"]["min"]["mse"] == pytest.approx(result.stats["min"]["mse"])
    assert open(result.files["png"], "rb").read(4) == b"\x89PNG"
    with np.load(result.files["npz"]) as saved:
        np.testing.assert_allclose(saved["g"], result.g)


def test_q_error_of_dqs_compares_in_its_scaled_reward_units(runs):
    result = q_error(runs["dqs"], n_episodes=1, truncation="ignore", device="cpu", plot=False)
    loaded = load_run(runs["dqs"], device="cpu")
    assert result.reward_scale == pytest.approx(loaded.model.reward_scale_) and result.reward_scale != 1.0
    episodes = _rollout_by_hand(loaded.model, loaded.env, 1, loaded.seed + 20_000)
    np.testing.assert_allclose(result.g, _hand_returns(episodes, loaded.model.gamma, result.reward_scale), rtol=1e-6)
    assert result.q.shape == (2, 200) and np.isfinite(result.q).all()
    assert all(np.isfinite(v) for v in result.stats["min"].values())
    # the twin critic by hand: z-scored observations (the dataset's statistics), actions scaled to [-1, 1]
    data = load(loaded.dataset)
    policy, space = loaded.model.policy, loaded.env.action_space
    np.testing.assert_allclose(policy.obs_normalizer.mean.numpy(), data.obs_mean, rtol=1e-6)
    np.testing.assert_allclose(policy.obs_normalizer.std.numpy(), data.obs_std, rtol=1e-6)
    obs, actions = episodes[0].observations, episodes[0].actions
    s = th.as_tensor((obs - data.obs_mean) / data.obs_std, dtype=th.float32)
    a = th.as_tensor(2 * (actions - space.low) / (space.high - space.low) - 1, dtype=th.float32)
    with th.no_grad():
        q, q_target = (critic(s, a)[..., 0].numpy() for critic in (loaded.model.critic, loaded.model.critic_target))
    np.testing.assert_allclose(result.q, q, rtol=1e-4, atol=1e-4)
    target = critic_values(loaded.model, obs, actions, target=True)
    np.testing.assert_allclose(target, q_target, rtol=1e-4, atol=1e-4)
    assert not np.allclose(q_target, q)


def test_q_error_of_plas_judges_latent_actions_and_drops_truncated_tails(runs):
    loaded = load_run(runs["plas_p"], device="cpu")
    # phi = 0: plas_p is PLAS (no residual components, the latent box only)
    assert loaded.env.action_space.shape == (2,) and loaded.model.policy.phi == 0.0
    with pytest.raises(analysis.ConfigError, match="truncation='ignore'"):
        q_error(runs["plas_p"], n_episodes=1, device="cpu", write=False, plot=False)  # gamma 0.99, 200-step episodes
    # gamma 0.9: steps with 0.9^(200 - t) <= 0.01 are kept, i.e. t <= 156
    result = q_error(runs["plas_p"], n_episodes=1, gamma=0.9, device="cpu", write=False, plot=False)
    assert result.n_steps == 200 and result.n_steps_used == 157 and result.q.shape == (2, 157)
    episodes = _rollout_by_hand(loaded.model, loaded.env, 1, loaded.seed + 20_000)
    np.testing.assert_allclose(result.g, _hand_returns(episodes, 0.9)[:157], rtol=1e-6)
    # the recorded actions are latents: the critic decodes them, as it decodes the actor's output
    obs = th.as_tensor(episodes[0].observations[:157])
    with th.no_grad():
        q_actor = loaded.model.critic.q1_forward(obs, loaded.model.actor(obs))[:, 0].numpy()
    np.testing.assert_allclose(result.q[0], q_actor, rtol=1e-4, atol=1e-4)


def test_q_error_needs_a_critic(runs, capsys):
    from sb3_latent.cli import main

    with pytest.raises(NoCriticError, match=r"no critic .*\(td3, td3bc, iql, plas, plas_p, dqs, diffusion_ql\)"):
        q_error(runs["bc"], n_episodes=1, device="cpu")
    with pytest.raises(NoCriticError, match="trained no critic"):
        q_error(runs["diffusion_bc"], n_episodes=1, device="cpu")
    assert main(["analyze", "q-error", runs["bc"], "--n-episodes", "1", "--device", "cpu"]) == 2
    assert "has no critic" in capsys.readouterr().err


def _q_result(run_dir, bias, over, scale=1.0, shift=0.0, score=1.0):
    stats = {"n": 10, "mse": bias**2, "rmse": abs(bias), "bias": bias, "overestimated_fraction": over,
             "mean_q": 10.0 + bias, "mean_return": 10.0}  # fmt: skip
    return analysis.QErrorResult(
        run_dir, "td3", "ds/a-v0", 0.99, scale, shift, "online", "drop", 0.01, 1, 10, 10, [0.0], score,
        {"min": stats, "q1": stats}, np.zeros((2, 0)), np.zeros(0),
    )  # fmt: skip


def test_q_error_summary_groups_the_seeds_of_a_folder_in_env_reward_units():
    results = [
        _q_result("logs/dqs/ds-a-v0_1", bias=2.0, over=1.0, scale=0.5, score=4.0),
        _q_result("logs/dqs/ds-a-v0_2", bias=-1.0, over=0.0, scale=0.5, score=2.0),
        _q_result("logs/td3/ds-a-v0_1", bias=3.0, over=0.5, shift=1.0),
    ]
    dqs, td3 = analysis.q_error_summary(results)
    assert (dqs["group"], dqs["runs"], td3["runs"]) == ("logs/dqs", 2, 1)
    assert dqs["bias"] == pytest.approx(1.0) and dqs["bias_std"] == pytest.approx(3.0)
    assert dqs["mean_return"] == pytest.approx(20.0) and dqs["mean_q"] == pytest.approx(21.0)  # / scale 0.5
    assert dqs["normalized_score"] == 3.0 and (dqs["overestimated_pct_min"], dqs["overestimated_pct_max"]) == (0, 100)
    assert np.isnan(td3["mean_q"]) and td3["bias"] == 3.0  # a reward shift: no env-unit Q or G
    md = analysis.q_error_summary_markdown([dqs, td3])
    assert "| logs/dqs | td3 | 2 | 3.0 | 21 | 20 | +1 ± 3 | 3 | 50% (0-100) |" in md and "| - | - |" in md


def test_q_error_command_writes_one_table_of_all_runs(runs, tmp_path, capsys):
    from sb3_latent.cli import main

    out = tmp_path / "q_error"
    argv = ["analyze", "q-error", runs["td3"], runs["dqs"], "--n-episodes", "1", "--truncation", "ignore"]
    assert main([*argv, "--device", "cpu", "--no-plot", "--out", str(out)]) == 0
    md = (out / "q_error.md").read_text()
    lines = md.strip().splitlines()
    assert len(lines) == 11 and "| td3 |" in lines[2] and "| dqs |" in lines[3]  # header, rule, one line per run
    assert lines[7].startswith("| runs in |") and len(lines[9:]) == 2  # then one summary line per folder
    assert (out / "q_error_summary.csv").read_text().count("\n") == 3
    rows = (out / "q_error.csv").read_text().splitlines()
    assert len(rows) == 3 and "min_mse" in rows[0] and "q1_overestimated_fraction" in rows[0]
    stored = json.loads((Path(runs["td3"]) / "q_error.json").read_text())
    assert f"{stored['stats']['min']['mse']:.4g}" in md  # the table holds what each run folder holds
    assert "wrote" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------
# phi sweep
# ----------------------------------------------------------------------------------------------
def _fake_result(tmp_path, label, algo, seed, final, best, hyperparams=()):
    run = tmp_path / "runs" / f"{label}_{seed}"
    run.mkdir(parents=True)
    np.savez(
        run / "evaluations.npz",
        timesteps=[10, 20],
        results=np.ones((2, 1)),
        ep_lengths=np.ones((2, 1)),
        normalized_scores=np.array([[best], [final]]),
    )
    summary = {
        "final_normalized_score": final,
        "best_normalized_score": best,
        "final_return": final,
        "gradient_steps_per_s": 1.0,
        "wall_s": 1.0,
        "peak_memory_mb": 1.0,
    }
    return CellResult(Cell(AlgoSpec(label, algo, hyperparams), "ds/a-v0", seed), "done", str(run), summary)


def test_phi_specs_are_labelled_plas_p_variants():
    specs = analysis.phi_specs([0, 0.05, 0.5])
    assert [s.label for s in specs] == ["plas_p_phi0", "plas_p_phi0.05", "plas_p_phi0.5"]
    assert {s.algo for s in specs} == {"plas_p"} and specs[1].hyperparams == (("phi", "0.05"),)
    assert AlgoSpec.parse("plas_p_phi0.05=plas_p:phi=0.05") == specs[1]  # the benchmark's own syntax
    with pytest.raises(analysis.ConfigError, match="phi must be >= 0"):
        analysis.phi_specs([-0.1])


def test_phi_table_and_report_from_run_results(tmp_path):
    phis = [0.0, 0.1, 0.5]
    results = [
        _fake_result(tmp_path, analysis.phi_label(phi), "plas_p", seed, final=10 * i + seed, best=10 * i + seed + 5)
        for i, phi in enumerate(phis)
        for seed in (0, 1)
    ]
    results.append(
        CellResult(Cell(AlgoSpec("plas_p_phi0.5", "plas_p"), "ds/a-v0", 2), "failed", log_path="x.log", error="boom")
    )
    report = analysis.write_phi_report(results, phis, tmp_path / "out")
    assert [r["phi"] for r in report.rows] == phis
    row = report.rows[1]
    assert row["final_score_mean"] == pytest.approx(10.5) and row["final_score_std"] == pytest.approx(0.5)
    assert row["best_score_mean"] == pytest.approx(15.5) and report.rows[2]["failed"] == 1
    text = report.files["phi_md"].read_text()
    assert "| ds/a-v0 | 0 (PLAS) | 0.5 ± 0.5 | 5.5 ± 0.5 |" in text and "| 20 ± 0 | 2 (1 failed) |" in text
    for key in ("phi_md", "phi_csv", "phi_png", "table_md", "failures"):
        assert report.files[key].stat().st_size > 0, key


# ----------------------------------------------------------------------------------------------
# DQS T x N
# ----------------------------------------------------------------------------------------------
def test_tn_specs_table_and_plot(tmp_path):
    specs = analysis.tn_specs([2, 5])
    assert [(s.label, s.algo, s.hyperparams) for s in specs] == [
        ("dqs_T2", "dqs", (("n_diffusion_steps", "2"),)),
        ("dqs_T5", "dqs", (("n_diffusion_steps", "5"),)),
    ]
    with pytest.raises(analysis.ConfigError, match="diffusion policy"):
        analysis.tn_specs([5], algo="bc")
    records = [
        {
            "dataset": "ds/a-v0",
            "T": t,
            "N": n,
            "seed": seed,
            "normalized_score": 10.0 * t + n + seed,
            "mean_return": -float(t),
            "latency_ms": 0.1 * t * n + seed,
        }
        for t in (2, 5)
        for n in (1, 10)
        for seed in (0, 1)
    ]
    rows = analysis.tn_table(records)
    assert [(r["T"], r["N"]) for r in rows] == [(2, 1), (2, 10), (5, 1), (5, 10)]
    r = rows[1]
    assert r["seeds"] == 2 and r["score_mean"] == pytest.approx(30.5) and r["score_std"] == pytest.approx(0.5)
    assert r["latency_ms"] == pytest.approx(2.5)  # median over seeds
    text = analysis.tn_markdown(rows)
    assert "| T \\ N | N = 1 | N = 10 |" in text and "| T = 5 | 51.5 ± 0.5 (1.00 ms) | 60.5 ± 0.5 (5.50 ms) |" in text
    png = analysis.plot_tn(rows, tmp_path / "tn.png")
    assert png.stat().st_size > 0
    # without reference scores the table shows returns
    no_ref = analysis.tn_table([{**rec, "normalized_score": None} for rec in records])
    assert "return, mean ± std" in analysis.tn_markdown(no_ref)


def test_candidates_are_set_on_the_loaded_policy_and_cached(runs, monkeypatch):
    records = analysis.evaluate_candidates(runs["dqs"], [1, 3], n_episodes=1, latency_repeats=3, device="cpu")
    assert [(r["T"], r["N"]) for r in records] == [(5, 1), (5, 3)]
    for r in records:
        assert len(r["returns"]) == 1 and np.isfinite(r["normalized_score"]) and r["latency_ms"] > 0
    with open(f"{runs['dqs']}/{analysis.TN_EVAL_JSON}") as f:
        assert len(json.load(f)) == 2

    def no_evaluation(*args, **kwargs):
        raise AssertionError("cached (model, N) pairs are not evaluated again")

    monkeypatch.setattr("sb3_latent.evaluation.evaluate", no_evaluation)
    assert analysis.evaluate_candidates(runs["dqs"], [3], n_episodes=1, latency_repeats=3, device="cpu") == [records[1]]


def test_dqs_tn_command_on_a_local_ray(pendulum_id, tmp_path):
    """End to end: two T variants trained on Ray (num_cpus=2), evaluated with two N each, tables written."""
    pytest.importorskip("ray", reason="needs the distributed extra: pip install 'sb3-latent[distributed]'")
    from sb3_latent.cli import main

    hyperparams = [f"{k}:{v}" for k, v in TINY_DQS.items()]
    out = tmp_path / "out"
    code = main(
        [
            "analyze",
            "dqs-tn",
            "--dataset",
            pendulum_id,
            "--T",
            "2",
            "3",
            "--N",
            "1",
            "2",
            "--seeds",
            "0",
            "--n-timesteps",
            "10",
            "-f",
            str(tmp_path / "logs"),
            "--out",
            str(out),
            "--eval-freq",
            "0",
            "--eval-episodes",
            "1",
            "--n-episodes",
            "1",
            "--latency-repeats",
            "2",
            "--device",
            "cpu",
            "--num-cpus",
            "2",
            "--hyperparams",
            *hyperparams,
        ]
    )
    assert code == 0
    rows = list(csv_rows(out / "dqs_tn.csv"))
    assert [(int(r["T"]), int(r["N"])) for r in rows] == [(2, 1), (2, 2), (3, 1), (3, 2)]
    assert all(float(r["latency_ms"]) > 0 for r in rows)
    assert "| T = 3 |" in (out / "dqs_tn.md").read_text() and (out / "dqs_tn.png").stat().st_size > 0
    assert (tmp_path / "logs" / "dqs_T2" / "dqs").is_dir()  # each T in its own labelled folder


def csv_rows(path):
    import csv

    with open(path, newline="") as f:
        yield from csv.DictReader(f)


def test_candidate_selection_can_be_overridden_and_is_part_of_the_cache_key(runs):
    soft = analysis.evaluate_candidates(runs["dqs"], [3], n_episodes=1, latency_repeats=2, device="cpu")
    arg = analysis.evaluate_candidates(
        runs["dqs"], [3], n_episodes=1, latency_repeats=2, device="cpu", candidate_selection="argmax"
    )
    assert soft[0]["selection"] == "softmax" and arg[0]["selection"] == "argmax"
    with open(f"{runs['dqs']}/{analysis.TN_EVAL_JSON}") as f:
        assert {(r["N"], r["selection"]) for r in json.load(f)} >= {(3, "softmax"), (3, "argmax")}
    with pytest.raises(analysis.ConfigError, match="candidate_selection must be one of"):
        analysis.evaluate_candidates(runs["dqs"], [3], n_episodes=1, device="cpu", candidate_selection="max")
