"""The data layer: Minari episodes -> flat transitions -> SB3 replay buffer, and its errors."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

import sb3_latent.data as sd
from sb3_latent.collect import BehaviourPolicy, collect
from sb3_latent.data import DatasetError, OfflineData


def test_transitions_match_minari_episodes_exactly(hopper_id):
    data = sd.load(hopper_id)
    ds = sd.open_minari(hopper_id)
    episodes = list(ds.iterate_episodes())
    assert len(data) == ds.total_steps == sum(len(ep.rewards) for ep in episodes)
    assert data.n_episodes == len(episodes)
    starts = data.episode_starts
    for start, ep in zip(starts, episodes, strict=False):
        t = len(ep.rewards)
        sl = slice(start, start + t)
        np.testing.assert_allclose(data.observations[sl], ep.observations[:-1], rtol=1e-6)
        np.testing.assert_allclose(data.next_observations[sl], ep.observations[1:], rtol=1e-6)
        # the episode's extra last observation is the successor of its last step, not the next episode's first
        np.testing.assert_allclose(data.next_observations[start + t - 1], ep.observations[-1], rtol=1e-6)
        np.testing.assert_allclose(data.actions[sl], ep.actions, rtol=1e-6)
        np.testing.assert_allclose(data.rewards[sl], ep.rewards, rtol=1e-6)
        np.testing.assert_array_equal(data.terminations[sl], ep.terminations)
        np.testing.assert_array_equal(data.truncations[sl], ep.truncations)
    # the 25-step limit truncates some episodes, falling over terminates others
    assert data.terminations.any() and data.truncations.any()


def test_truncation_bootstraps_and_termination_does_not(hopper_id):
    data = sd.load(hopper_id)
    np.testing.assert_array_equal(data.dones, data.terminations | data.truncations)
    np.testing.assert_array_equal(data.timeouts, data.truncations & ~data.terminations)
    buffer = data.to_replay_buffer(device="cpu")
    done_for_target = buffer._tensors["dones"].numpy().ravel()
    np.testing.assert_array_equal(done_for_target, data.terminations.astype(np.float32))


def test_dict_observations_flatten_like_flatten_observation(dict_id):
    data = sd.load(dict_id)
    ds = sd.open_minari(dict_id)
    env = gym.wrappers.FlattenObservation(gym.make("sb3_latent_test/DictPoint-v0"))
    assert data.observation_space.shape == env.observation_space.shape
    # replay the first episode's actions in the live flattened env: the observations must be identical
    ep = next(iter(ds.iterate_episodes()))
    obs, _ = env.reset(seed=int(ep.id) if ep.id is not None else 0)
    raw_first = {k: v for k, v in ep.observations.items()}
    first = spaces.flatten(ds.observation_space, {
        "achieved_goal": raw_first["achieved_goal"][0],
        "desired_goal": raw_first["desired_goal"][0],
        "observation": {k: v[0] for k, v in raw_first["observation"].items()},
    })
    np.testing.assert_allclose(data.observations[0], first, rtol=1e-6)
    env_seeded, _ = env.reset(seed=0)  # collect seeds episode i with seed + i (seed 0 here)
    np.testing.assert_allclose(env_seeded, data.observations[0], rtol=1e-6)
    for t in range(len(ep.rewards)):
        obs, *_ = env.step(ep.actions[t])
        np.testing.assert_allclose(obs, data.next_observations[t], rtol=1e-6)
    # the env the data builds for evaluation is flattened the same way
    assert data.make_env().observation_space.shape == data.observation_space.shape


def test_replay_buffer_samples_exactly_the_data(pendulum_id):
    data = sd.load(pendulum_id)
    buffer = data.to_replay_buffer(device="cpu")
    assert buffer.buffer_size == len(data) and buffer.full and buffer.size() == len(data)
    np.testing.assert_allclose(buffer.observations[:, 0], data.observations)
    np.testing.assert_allclose(buffer.actions[:, 0], data.scaled_actions())
    batch = buffer.sample(64)
    assert batch.observations.shape == (64, 3) and batch.actions.shape == (64, 1)
    assert batch.rewards.shape == (64, 1) and batch.dones.shape == (64, 1)
    # every sampled row is one stored transition, fields kept together
    table = np.concatenate([data.observations, data.scaled_actions(), data.rewards[:, None], data.next_observations], 1)
    rows = torch.cat([batch.observations, batch.actions, batch.rewards, batch.next_observations], 1).numpy()
    for row in rows:
        assert np.isclose(table, row, atol=1e-6).all(axis=1).any()
    with pytest.raises(RuntimeError, match="fixed dataset"):
        buffer.add(None, None, None, None, None, None)


def test_buffer_with_replacement_actions_scales_them():
    obs = np.zeros((4, 2), np.float32)
    data = OfflineData.from_arrays(
        obs, np.zeros((4, 1)), np.zeros(4), obs, np.zeros(4, bool), np.array([0, 0, 0, 1], bool),
        spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,)),
    )
    latent_space = spaces.Box(-2.0, 2.0, (3,))
    latents = np.array([[-2, 0, 2]] * 4, np.float32)
    buffer = data.to_replay_buffer("cpu", actions=latents, action_space=latent_space)
    np.testing.assert_allclose(buffer.actions[:, 0], [[-1, 0, 1]] * 4)


def test_normalized_score_formula(pendulum_id):
    data = sd.load(pendulum_id)
    assert data.ref_min_score == -1500.0 and data.ref_max_score == -150.0
    np.testing.assert_allclose(data.normalized_score([-1500.0, -150.0, -825.0]), [0.0, 100.0, 50.0])


def test_no_reference_scores_gives_a_clear_message(dict_id):
    data = sd.load(dict_id)
    assert not data.has_ref_scores
    with pytest.raises(ValueError, match="no ref_min_score/ref_max_score"):
        data.normalized_score(1.0)


def test_observation_normalization_stats_and_reward_scaling(pendulum_id):
    data = sd.load(pendulum_id)
    np.testing.assert_allclose(data.obs_mean, data.observations.mean(0), rtol=1e-5, atol=1e-6)
    scaled = data.with_rewards(scale=2.0, shift=1.0)
    np.testing.assert_allclose(scaled.rewards, data.rewards * 2 + 1, rtol=1e-6)
    assert scaled.reward_scale == 2.0 and scaled.reward_shift == 1.0
    returns = data.episode_returns()
    assert returns.shape == (data.n_episodes,)
    np.testing.assert_allclose(returns.sum(), data.rewards.sum(), rtol=1e-5)
    span = data.with_rewards(data.return_span_scale(1000.0)).episode_returns()
    assert span.max() - span.min() == pytest.approx(1000.0, rel=1e-4)


def test_collect_mixes_policies_and_cuts_the_last_episode(minari_root):
    ds = collect(
        "Pendulum-v1", "test/pendulum/cut-v0",
        [BehaviourPolicy.random(250), BehaviourPolicy("random", 130, noise_std=0.1, epsilon=0.5)],
        progress_bar=False, overwrite=True,
    )
    data = sd.load("test/pendulum/cut-v0")
    assert len(data) == 380 == ds.total_steps
    np.testing.assert_array_equal(data.episode_lengths, [200, 50, 130])
    assert data.truncations[[199, 249, 379]].all() and data.truncations.sum() == 3
    with pytest.raises(FileExistsError, match="overwrite"):
        collect("Pendulum-v1", "test/pendulum/cut-v0", [BehaviourPolicy.random(10)], progress_bar=False)


def test_behaviour_policy_cli_syntax():
    p = BehaviourPolicy.parse("ckpt.zip:2e4:noise_std=0.1,deterministic=false,algo=sac")
    assert (p.name, p.n_steps, p.noise_std, p.deterministic, p.algo) == ("ckpt.zip", 20000, 0.1, False, "sac")
    with pytest.raises(ValueError, match="unknown option 'noise'"):
        BehaviourPolicy.parse("random:10:noise=1")


# ---- bad input -----------------------------------------------------------------------------------
def test_unknown_dataset_says_where_it_looked_and_how_to_download(minari_root):
    with pytest.raises(FileNotFoundError) as err:
        sd.load("mujoco/hopper/nonexistent-v0")
    msg = str(err.value)
    assert str(minari_root) in msg and "download=True" in msg and "minari[hf]" in msg


def test_dataset_id_without_version_is_explained():
    with pytest.raises(DatasetError, match="must end with a version"):
        sd.load("mujoco/hopper/medium")


def _arrays(n=5, obs_dim=2):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    return dict(
        observations=obs, actions=rng.uniform(-1, 1, (n, 1)), rewards=np.ones(n), next_observations=obs,
        terminations=np.zeros(n, bool), truncations=np.eye(1, n, n - 1, dtype=bool)[0],
        observation_space=spaces.Box(-10, 10, (obs_dim,)), action_space=spaces.Box(-1, 1, (1,)),
    )


def test_nan_or_inf_in_a_dataset_is_rejected():
    arrays = _arrays()
    arrays["rewards"] = np.array([1, np.nan, 1, 1, 1])
    with pytest.raises(DatasetError, match="NaN/inf values in rewards .first at transition 1"):
        OfflineData.from_arrays(**arrays)
    arrays = _arrays()
    arrays["observations"][3, 0] = np.inf
    with pytest.raises(DatasetError, match="observations"):
        OfflineData.from_arrays(**arrays)


def test_empty_dataset_is_rejected():
    with pytest.raises(DatasetError, match="no transitions"):
        OfflineData.from_arrays(**_arrays(n=0))


def test_action_outside_the_action_space_is_rejected():
    arrays = _arrays()
    arrays["actions"][2] = 1.5
    with pytest.raises(DatasetError, match=r"outside the action space .*first at transition 2"):
        OfflineData.from_arrays(**arrays)


def test_non_box_action_space_is_rejected(minari_root):
    arrays = _arrays()
    arrays["action_space"] = spaces.Discrete(2)
    with pytest.raises(DatasetError, match="need continuous Box actions"):
        OfflineData.from_arrays(**arrays)
    with pytest.raises(ValueError, match="continuous"):
        collect("sb3_latent_test/DiscreteChain-v0", "test/chain/random-v0", [BehaviourPolicy.random(5)], progress_bar=False)


def test_eval_env_with_other_spaces_is_rejected(pendulum_id):
    data = sd.load(pendulum_id)
    with pytest.raises(DatasetError, match="spaces do not match"):
        data.make_env(env_id="MountainCarContinuous-v0")


def test_a_gymnasium_robotics_maze_round_trips_through_flattening(minari_root):
    pytest.importorskip("gymnasium_robotics")
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    collect("PointMaze_UMaze-v3", "test/pointmaze/umaze-v0", [BehaviourPolicy.random(120)], seed=3,
            progress_bar=False, overwrite=True)
    data = sd.load("test/pointmaze/umaze-v0")
    env = data.make_env()  # recovered from the dataset's spec, flattened
    assert isinstance(env, gym.wrappers.FlattenObservation)
    obs, _ = env.reset(seed=3)  # collect seeds episode i with seed + i
    np.testing.assert_allclose(obs, data.observations[0], rtol=1e-5, atol=1e-6)
    for t in range(10):
        obs, *_ = env.step(data.actions[t])
        np.testing.assert_allclose(obs, data.next_observations[t], rtol=1e-5, atol=1e-6)


# ---- one home per idea: scores, the dataset's env, space helpers ----------------------------------
def test_normalized_score_values_and_score_fns(pendulum_id, dict_id):
    scores = sd.normalized_score(np.array([-1500.0, -150.0, -825.0, 0.0]), -1500.0, -150.0)
    assert scores.dtype == np.float64
    np.testing.assert_allclose(scores, [0.0, 100.0, 50.0, 100.0 * 1500.0 / 1350.0])
    assert sd.normalized_score(3.0, 1.0, 5.0) == pytest.approx(50.0)
    assert sd.make_score_fn(None, 1.0) is None and sd.make_score_fn(0.0, None) is None
    fn = sd.make_score_fn(0, 10)
    assert fn is not None
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(fn))([5.0, 20.0]), [50.0, 200.0])
    # the dataset's references, read without loading the data, give the dataset's own scores
    data = sd.load(pendulum_id)
    from_meta = sd.dataset_score_fn(pendulum_id)
    assert from_meta is not None
    returns = np.array([-1200.0, -300.0])
    np.testing.assert_array_equal(from_meta(returns), data.normalized_score(returns))
    np.testing.assert_array_equal(data.to_replay_buffer("cpu").score_fn(returns), data.normalized_score(returns))
    assert sd.dataset_score_fn(dict_id) is None


def test_dataset_env_builds_the_data_env_without_reading_episodes(pendulum_id, dict_id, monkeypatch):
    data = sd.load(dict_id)
    from minari.dataset.minari_storage import MinariStorage

    def no_episodes(*args, **kwargs):
        raise AssertionError("dataset_env read the episodes")

    monkeypatch.setattr(MinariStorage, "get_episodes", no_episodes)
    env = sd.dataset_env(dict_id)
    assert isinstance(env, gym.wrappers.FlattenObservation)
    assert env.observation_space.shape == data.observation_space.shape and env.action_space == data.action_space
    # the same env as OfflineData.make_env: same observations from the same seed
    np.testing.assert_array_equal(env.reset(seed=4)[0], data.make_env().reset(seed=4)[0])
    assert not isinstance(sd.dataset_env(pendulum_id), gym.wrappers.FlattenObservation)
    assert sd.dataset_env(pendulum_id, env_id="Pendulum-v1", g=5.0).unwrapped.g == 5.0
    assert sd.dataset_env(pendulum_id, eval_env=False).spec.id == "Pendulum-v1"


def test_dataset_env_with_other_spaces_is_rejected(pendulum_id):
    with pytest.raises(DatasetError, match="spaces do not match test/pendulum/random-v0") as err:
        sd.dataset_env(pendulum_id, env_id="MountainCarContinuous-v0")
    msg = str(err.value)  # names both sides
    assert "the env has 2 dims" in msg and "the dataset 3" in msg and "Box(-2.0, 2.0, (1,), float32)" in msg


def _minari_from_buffers(dataset_id, obs_dim, env):
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    episode = EpisodeBuffer(
        observations=list(rng.uniform(-1, 1, (4, obs_dim)).astype(np.float32)),
        actions=list(rng.uniform(-2, 2, (3, 1)).astype(np.float32)),
        rewards=[0.0] * 3, terminations=[False] * 3, truncations=[False, False, True],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari's reminders to name an author, a description...
        minari.create_dataset_from_buffers(
            dataset_id, [episode], env=env, observation_space=spaces.Box(-1, 1, (obs_dim,), np.float32),
            action_space=spaces.Box(-2, 2, (1,), np.float32),
        )
    return dataset_id


def test_dataset_env_whose_recorded_env_does_not_match_is_rejected(minari_root):
    dataset_id = _minari_from_buffers("test/pendulum/wrong-obs-v0", 4, "Pendulum-v1")
    with pytest.raises(DatasetError, match=r"observations: the env has 3 dims .*, the dataset 4"):
        sd.dataset_env(dataset_id)
    with pytest.raises(DatasetError, match="observations: the env has 3 dims"):
        sd.load(dataset_id).make_env()


def test_dataset_without_an_env_needs_an_env_id(minari_root):
    dataset_id = _minari_from_buffers("test/none/no-env-v0", 3, None)
    for make in (lambda **kw: sd.dataset_env(dataset_id, **kw), lambda **kw: sd.load(dataset_id).make_env(**kw)):
        with pytest.raises(DatasetError, match=r"test/none/no-env-v0 records no environment; pass env_id="):
            make()
        assert make(env_id="Pendulum-v1").observation_space.shape == (3,)


def _dict_space():
    return spaces.Dict({
        "pos": spaces.Box(-1, 1, (2, 2), np.float64),
        "mode": spaces.Discrete(3, start=1),
        "bits": spaces.MultiBinary(2),
        "grid": spaces.MultiDiscrete([2, 3]),
        "pair": spaces.Tuple((spaces.Discrete(2), spaces.Box(0, 1, (1,), np.float32))),
    })


def test_flattening_matches_gymnasium_one_and_batched():
    from sb3_latent.data.spaces import flatten_observations, needs_flattening

    space = _dict_space()
    space.seed(0)
    samples = [space.sample() for _ in range(5)]
    expected = np.stack([spaces.flatten(space, s) for s in samples]).astype(np.float32)
    batch = {k: np.stack([s[k] for s in samples]) for k in ("pos", "mode", "bits", "grid")}
    batch["pair"] = (np.array([s["pair"][0] for s in samples]), np.stack([s["pair"][1] for s in samples]))
    np.testing.assert_array_equal(sd.flatten_batch(space, batch), expected)
    one, single = flatten_observations(space, samples[0])
    assert single and one.dtype == np.float32
    np.testing.assert_array_equal(one, expected[:1])
    many, single = flatten_observations(space, batch)
    assert not single
    np.testing.assert_array_equal(many, expected)
    flat = sd.flat_observation_space(space)
    assert flat.shape == (expected.shape[1],) and flat.dtype == np.float32 and flat.contains(expected[0])
    box = spaces.Box(-1, 1, (3,))
    assert needs_flattening(space) and needs_flattening(spaces.Box(-1, 1, (2, 2))) and not needs_flattening(box)
    rows, single = flatten_observations(box, np.zeros((4, 3)))
    assert rows.shape == (4, 3) and not single and flatten_observations(box, np.zeros(3))[1]
    with pytest.raises(DatasetError, match="cannot be flattened"):
        sd.flatten_batch(spaces.Text(4), ["ab"])


def test_action_scaling_round_trips_and_clips():
    from sb3_latent.data.spaces import scale_action, unscale_action

    space = spaces.Box(np.array([0.0, -2.0], np.float32), np.array([4.0, 2.0], np.float32))
    actions = np.array([[0.0, -2.0], [4.0, 2.0], [1.0, 0.5]], np.float32)
    scaled = scale_action(space, actions)
    np.testing.assert_allclose(scaled, [[-1, -1], [1, 1], [-0.5, 0.25]])
    back = unscale_action(space, scaled)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, actions, atol=1e-6)
    np.testing.assert_array_equal(unscale_action(space, np.array([[-1.5, 3.0]])), [[0.0, 2.0]])  # clipped
