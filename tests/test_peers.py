"""d3rlpy peers: the MDPDataset holds our transitions, the settings follow ours and the paper, a grid cell is a table row."""

from __future__ import annotations

import importlib
import importlib.util
import json
import os

import numpy as np
import pytest
from gymnasium import spaces

import sb3_latent.data as sd
from sb3_latent.peers import folder_name, is_peer, split_algo, train_command
from sb3_latent.peers.d3rlpy_data import episode_ends, mdp_arrays
from sb3_latent.zoo.config import ConfigError


@pytest.fixture(scope="module")
def d3rlpy():
    """d3rlpy, skipped only off CI: CI installs it (``make install-dev``), so there a missing install step fails."""
    if os.environ.get("CI"):
        return importlib.import_module("d3rlpy")
    return pytest.importorskip("d3rlpy", reason="needs d3rlpy: pip install 'sb3-latent[peers]' && pip install --no-deps d3rlpy==2.8.1")


def _transitions(mdp):
    """Every transition of a d3rlpy dataset in order, as d3rlpy's sampler picks them, per episode."""
    return [[mdp.transition_picker(ep, j) for j in range(ep.transition_count)] for ep in mdp.episodes]


def _assert_same_transitions(data, mdp):
    episodes = _transitions(mdp)
    flat = [t for ep in episodes for t in ep]
    assert len(flat) == len(data) == mdp.transition_count
    for i, t in enumerate(flat):
        np.testing.assert_array_equal(t.observation, data.observations[i])
        np.testing.assert_array_equal(t.action, data.actions[i])
        assert float(t.reward[0]) == pytest.approx(float(data.rewards[i]))
        assert bool(t.terminal) == bool(data.terminations[i])
        if data.terminations[i]:  # d3rlpy's zeros, masked by 1 - terminal in every target
            np.testing.assert_array_equal(t.next_observation, np.zeros_like(data.next_observations[i]))
        else:
            np.testing.assert_array_equal(t.next_observation, data.next_observations[i])
    return episodes


@pytest.mark.parametrize("fixture", ["hopper_id", "pendulum_id"])
def test_the_mdp_dataset_has_our_transitions_episode_by_episode_without_a_shift(d3rlpy, fixture, request):
    from sb3_latent.peers.d3rlpy_data import to_mdp_dataset

    data = sd.load(request.getfixturevalue(fixture))
    mdp = to_mdp_dataset(data)
    episodes = _assert_same_transitions(data, mdp)
    assert [len(ep) for ep in episodes] == data.episode_lengths.tolist()
    for ep, start in zip(episodes, data.episode_starts, strict=True):  # each episode starts where ours does
        np.testing.assert_array_equal(ep[0].observation, data.observations[start])
    if fixture == "hopper_id":  # both kinds of episode end are covered
        assert data.terminations.any() and data.timeouts.any()
    else:
        assert not data.terminations.any() and data.n_episodes == 3


def test_the_transition_table_gives_d3rlpys_own_batches_uniformly(d3rlpy, hopper_id):
    from sb3_latent.peers.d3rlpy_data import TransitionTable, to_mdp_dataset

    mdp = to_mdp_dataset(sd.load(hopper_id))
    table = TransitionTable(mdp)
    assert len(table) == mdp.transition_count
    ends = np.flatnonzero(table.terminals[:, 0])
    indices = np.concatenate([[0, 1, len(table) - 1], ends[:2], ends[:2] - 1])  # terminal rows and their neighbours
    ours = table.batch(indices)
    theirs = d3rlpy.dataset.TransitionMiniBatch.from_transitions(
        [mdp.transition_picker(*mdp.buffer[int(i)]) for i in indices]
    )
    for field in ("observations", "actions", "rewards", "next_observations", "next_actions", "terminals", "intervals"):
        a, b = getattr(ours, field), getattr(theirs, field)
        assert a.dtype == b.dtype == np.float32 and a.shape == b.shape, field
        np.testing.assert_array_equal(a, b, err_msg=field)
    assert ours.terminals[3:5].all() and not ours.terminals[5:].any()
    np.random.seed(3)  # what d3rlpy.seed seeds
    drawn = np.random.randint(len(table), size=64)
    np.random.seed(3)
    np.testing.assert_array_equal(table.sample(64).observations, table.observations[drawn])  # uniform indices


def test_a_broken_observation_chain_starts_a_new_d3rlpy_episode(d3rlpy):
    from sb3_latent.peers.d3rlpy_data import to_mdp_dataset

    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    next_obs = np.concatenate([obs[1:], obs[-1:] + 2.0])  # s'_i = s_{i+1}
    next_obs[2] = [100.0, 100.0]  # s'_2 is not s_3 inside one episode (e.g. a logged reset)
    data = sd.from_arrays(obs, np.zeros((6, 1)), np.arange(6.0), [0, 0, 0, 0, 0, 1], [0] * 6,
                          next_observations=next_obs, observation_space=spaces.Box(-200, 200, (2,)),
                          action_space=spaces.Box(-1, 1, (1,)))  # fmt: skip
    assert episode_ends(data).tolist() == [False, False, True, False, False, True]
    arrays = mdp_arrays(data)
    assert arrays.episode_starts.tolist() == [0, 3]
    assert arrays.rows.tolist() == [0, 1, 2, 4, 5, 6] and arrays.timeouts.tolist() == [0, 0, 0, 1, 0, 0, 0]
    np.testing.assert_array_equal(arrays.observations[3], [100.0, 100.0])  # the extra row: s'_2
    assert arrays.rewards[3] == 0.0 and arrays.terminals.tolist() == [0, 0, 0, 0, 0, 0, 1]
    _assert_same_transitions(data, to_mdp_dataset(data))


def test_scalers_from_our_arrays_equal_what_d3rlpy_fits_from_the_mdp_dataset(d3rlpy, hopper_id):
    from sb3_latent.peers.d3rlpy_data import return_based_reward_scaler, standard_observation_scaler, to_mdp_dataset

    data = sd.load(hopper_id)
    mdp = to_mdp_dataset(data)
    fitted = d3rlpy.preprocessing.StandardObservationScaler()
    fitted.fit_with_transition_picker(mdp.episodes, mdp.transition_picker)
    ours = standard_observation_scaler(data)
    np.testing.assert_allclose(ours.mean, fitted.mean, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ours.std, fitted.std, rtol=1e-9, atol=1e-10)
    fitted_r = d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0)
    fitted_r.fit_with_transition_picker(mdp.episodes, mdp.transition_picker)
    ours_r = return_based_reward_scaler(data)
    returns = data.episode_returns()
    assert ours_r.return_max == pytest.approx(fitted_r.return_max, rel=1e-6) == pytest.approx(returns.max(), rel=1e-6)
    assert ours_r.return_min == pytest.approx(fitted_r.return_min, rel=1e-6) == pytest.approx(returns.min(), rel=1e-6)


def test_settings_take_the_batch_size_and_budget_of_ours_and_the_papers_preprocessing(d3rlpy, hopper_id, pendulum_id):
    from sb3_latent.peers.d3rlpy_runner import peer_settings

    hopper, pendulum = sd.load(hopper_id), sd.load(pendulum_id)
    td3 = peer_settings("td3plusbc", hopper, 1000)
    assert td3.config.batch_size == 256 and "td3bc.yml" in td3.sources["batch_size"] and td3.total_steps == 1000
    np.testing.assert_allclose(td3.config.observation_scaler.mean, hopper.observations.mean(axis=0), rtol=1e-5, atol=1e-6)
    assert td3.config.reward_scaler is None and td3.config.action_scaler is None  # Hopper's box is [-1, 1]

    iql = peer_settings("iql", hopper, 1000)
    assert iql.config.observation_scaler is None  # the IQL paper's code (and our iql.yml) do not z-score
    assert iql.config.reward_scaler.return_max - iql.config.reward_scaler.return_min == pytest.approx(np.ptp(hopper.episode_returns()), rel=1e-5)
    assert iql.config.actor_optim_factory.lr_scheduler_factory.T_max == 1000

    plas = peer_settings("plas", hopper, 1000)  # the VAE warm-up is our plas's CVAE stage, before the budget
    assert (plas.config.batch_size, plas.warmup_steps, plas.total_steps) == (100, 500_000, 501_000)
    plas = peer_settings("plas", hopper, 1000, {"cvae_n_timesteps": 30, "lam": 1.0})
    assert (plas.config.warmup_steps, plas.total_steps, plas.config.lam) == (30, 1030, 1.0)

    cql = peer_settings("cql", pendulum, 10, {"batch_size": 64, "actor_encoder_factory": [32, 16]})
    assert cql.config.batch_size == 64 and cql.config.actor_encoder_factory.hidden_units == [32, 16]
    assert cql.config.action_scaler.minimum.tolist() == [-2.0] and cql.config.action_scaler.maximum.tolist() == [2.0]
    assert peer_settings("td3plusbc", hopper, 10, {"observation_scaler": "none"}).config.observation_scaler is None

    with pytest.raises(ConfigError, match="has no such field"):
        peer_settings("td3plusbc", hopper, 10, {"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="use one of standard, none"):
        peer_settings("td3plusbc", hopper, 10, {"observation_scaler": "zscore"})
    with pytest.raises(ConfigError, match="whole number"):
        peer_settings("plas", hopper, 10, {"warmup_steps": -5})


def test_the_model_predicts_with_sb3s_signature_in_env_units(d3rlpy, pendulum_id):
    from sb3_latent.peers.d3rlpy_data import to_mdp_dataset
    from sb3_latent.peers.d3rlpy_runner import D3rlpyModel, peer_settings

    data = sd.load(pendulum_id)
    algo = peer_settings("td3plusbc", data, 10).config.create(device="cpu:0")
    algo.build_with_dataset(to_mdp_dataset(data))
    model = D3rlpyModel(algo, data.action_space)
    obs = data.observations[:3]
    batch, state = model.predict(obs, deterministic=True)
    single, _ = model.predict(obs[0])
    assert batch.shape == (3, 1) and single.shape == (1,) and state is None
    np.testing.assert_allclose(batch, np.clip(algo.predict(obs), -2.0, 2.0), rtol=1e-6)
    np.testing.assert_allclose(single, batch[0], rtol=1e-6)
    assert np.all(np.abs(model.predict(obs * 50.0)[0]) <= 2.0)


def test_peer_names_route_to_their_runner_and_folder():
    assert is_peer("d3rlpy:iql") and not is_peer("iql")
    assert split_algo("d3rlpy:cql:conservative_weight=10") == ("d3rlpy:cql", "conservative_weight=10")
    assert split_algo("plas:variant=stock") == ("plas", "variant=stock")
    assert folder_name("d3rlpy:td3plusbc") == "d3rlpy_td3plusbc" and folder_name("plas") == "plas"
    assert train_command("d3rlpy:iql") == ["-m", "sb3_latent.peers"]
    assert train_command("bc") == ["-m", "sb3_latent", "train"]


def test_a_labelled_peer_variant_parses_and_a_bad_peer_name_is_a_bad_algos(d3rlpy, monkeypatch):
    from sb3_latent.benchmark import AlgoSpec

    spec = AlgoSpec.parse("cql10=d3rlpy:cql:conservative_weight=10")
    assert (spec.label, spec.algo, spec.hyperparams) == ("cql10", "d3rlpy:cql", (("conservative_weight", "10"),))
    assert AlgoSpec.parse("d3rlpy:iql") == AlgoSpec("d3rlpy:iql", "d3rlpy:iql")
    with pytest.raises(ValueError, match="not a d3rlpy peer; use one of d3rlpy:td3plusbc"):
        AlgoSpec.parse("d3rlpy:bear")
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ValueError, match="d3rlpy is not installed: pip install"):
        AlgoSpec.parse("d3rlpy:iql")


def test_bad_input_is_one_line_and_exit_code_2(d3rlpy, pendulum_id, tmp_path, capsys, monkeypatch):
    from sb3_latent.peers.cli import main
    from sb3_latent.peers.d3rlpy_data import import_d3rlpy

    common = ["--dataset", pendulum_id, "--n-timesteps", "10", "-f", str(tmp_path), "--no-progress"]
    assert main(["--algo", "d3rlpy:td3plusbc", *common, "--hyperparams", "no_such_key:1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no_such_key" in err and "TD3PlusBCConfig" in err
    assert not (tmp_path / "d3rlpy_td3plusbc").exists()  # no half-made run folder
    with pytest.raises(SystemExit) as exc:
        main(["--algo", "d3rlpy:bear", *common])
    assert exc.value.code == 2
    monkeypatch.setitem(__import__("sys").modules, "d3rlpy", None)
    with pytest.raises(ConfigError, match="pip install --no-deps d3rlpy"):
        import_d3rlpy()


def test_a_tiny_d3rlpy_cell_through_the_grid_is_a_row_of_the_report(d3rlpy, pendulum_id, tmp_path):
    from sb3_latent.benchmark import AlgoSpec, Cell, run_cell, write_report

    cell = Cell(AlgoSpec.parse("d3rlpy:td3plusbc"), pendulum_id, 0)
    extra = ["--eval-freq", "100", "--eval-episodes", "1", "--device", "cpu", "--hyperparams", "batch_size:64"]
    result = run_cell(cell, str(tmp_path), 200, extra)
    assert result.status == "done", result.error
    run = tmp_path / "d3rlpy_td3plusbc" / "test-pendulum-random-v0_1"
    assert result.run_dir == str(run)
    with np.load(run / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == [100, 200] and ev["results"].shape == (2, 1)
        scores = sd.load(pendulum_id).normalized_score(ev["results"][-1])
        np.testing.assert_allclose(ev["normalized_scores"][-1], scores)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["n_timesteps"] == summary["gradient_steps"] == 200 and summary["batch_size"] == 64
    assert summary["final_normalized_score"] == pytest.approx(float(np.mean(scores)))
    assert summary["gradient_steps_per_s"] > 0 and summary["peer"]["algo"] == "TD3PlusBC"
    assert (run / "final_model.d3").stat().st_size > 0
    loaded = d3rlpy.load_learnable(str(run / "final_model.d3"), device="cpu:0")
    assert loaded.predict(sd.load(pendulum_id).observations[:2]).shape == (2, 1)
    progress = (run / "progress.csv").read_text().splitlines()
    assert "eval/mean_reward" in progress[0] and "train/critic_loss" in progress[0] and len(progress) == 3

    files = write_report([result], tmp_path / "out")
    table = files["table_md"].read_text()
    row = next(line for line in table.splitlines() if "d3rlpy:td3plusbc" in line)
    assert row.startswith(f"| {pendulum_id} | d3rlpy:td3plusbc | {summary['final_normalized_score']:.1f} ± 0.0 |")
    assert run_cell(cell, str(tmp_path), 200, extra).status == "skipped"


@pytest.mark.parametrize("algo,hyperparams,gradient_steps", [
    ("d3rlpy:iql", {}, 3), ("d3rlpy:cql", {}, 3), ("d3rlpy:plas", {"cvae_n_timesteps": 2}, 5)])  # fmt: skip
def test_every_peer_trains_its_budget_and_is_evaluated_at_its_end(d3rlpy, pendulum_id, tmp_path, algo, hyperparams,
                                                                  gradient_steps):  # fmt: skip
    from sb3_latent.peers.d3rlpy_runner import train_d3rlpy

    summary = train_d3rlpy(algo, pendulum_id, 3, log_folder=str(tmp_path), eval_freq=0, eval_episodes=1,
                           device="cpu", hyperparams={"batch_size": 8, **hyperparams}, no_progress=True, verbose=0)  # fmt: skip
    assert (summary["n_timesteps"], summary["gradient_steps"], summary["batch_size"]) == (3, gradient_steps, 8)
    assert summary["eval_timesteps"] == [3] and summary["final_return"] == summary["best_return"] < 0
    assert summary["run_dir"] == str(tmp_path / algo.replace(":", "_") / "test-pendulum-random-v0_1")
