"""sb3_latent.data.from_arrays: logs without an env -> OfflineData, and models built on SpacesOnlyEnv."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium import spaces

import sb3_latent
import sb3_latent.data as sd
from sb3_latent.data import DatasetError, NoEnvError, SpacesOnlyEnv, from_arrays
from tests.conftest import log_arrays

BOX = spaces.Box(-1.0, 1.0, (2,), np.float32)


_log = log_arrays


def _quiet(**kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return from_arrays(**kwargs)


def test_episodes_from_flags_next_observations_like_d3rlpy():
    log = _log()
    obs = log["observations"].astype(np.float32)
    with pytest.warns(UserWarning, match=r"dropped the last step of each of 1 truncated episode"):
        data = from_arrays(**log, action_space=BOX, observation_space=spaces.Box(-np.inf, np.inf, (3,)))
    keep = np.r_[0:7, 8:12]  # step 7 (truncated, no next observation) is dropped
    np.testing.assert_array_equal(data.observations, obs[keep])
    np.testing.assert_array_equal(data.episode_lengths, [4, 3, 4])
    # within an episode: the next row's observation; a terminated last step: its own (masked anyway)
    expected_next = obs[[1, 2, 3, 3, 5, 6, 7, 9, 10, 11, 11]]
    np.testing.assert_array_equal(data.next_observations, expected_next)
    np.testing.assert_array_equal(np.flatnonzero(data.terminations), [3, 10])
    np.testing.assert_array_equal(np.flatnonzero(data.timeouts), [6])  # step 6 now ends its episode, bootstraps
    assert not data.has_env and data.dataset_id is None


def test_next_observations_keep_every_step_and_ids_define_episodes():
    log = _log()
    ids = np.array(["a"] * 4 + ["b"] * 4 + ["c"] * 4)
    nxt = log["observations"] + 1.0
    data = _quiet(**log, next_observations=nxt, episode_ids=ids)
    assert len(data) == 12
    np.testing.assert_array_equal(data.episode_lengths, [4, 4, 4])
    np.testing.assert_allclose(data.next_observations, nxt.astype(np.float32))
    # ids: an episode ending unflagged ends truncated; flags are kept
    no_flags = {**log, "terminations": np.zeros(12, bool), "truncations": np.zeros(12, bool)}
    data = _quiet(**no_flags, episode_ids=np.repeat([5, 9, 2], 4))
    np.testing.assert_array_equal(data.episode_lengths, [3, 3, 3])
    assert data.timeouts.sum() == 3 and not data.terminations.any()


def test_a_log_that_never_ends_is_an_error_unless_asked_to_truncate_it():
    log = _log()
    log["terminations"][-1] = False
    with pytest.raises(DatasetError, match=r"rows 8 to 11\) is neither terminated nor truncated.*set the last "
                                           r"step's truncation flag, or pass truncate_last_episode=True") as info:
        _quiet(**log, action_space=BOX, observation_space=spaces.Box(-9, 9, (3,)))
    assert "\n" not in str(info.value) and "--truncate-last-episode" in str(info.value)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = from_arrays(**log, action_space=BOX, observation_space=spaces.Box(-9, 9, (3,)), truncate_last_episode=True)
    # no warning about the missing flag; only the usual one for the dropped last steps of truncated episodes
    assert [str(w.message) for w in caught if "dropped" not in str(w.message)] == []
    np.testing.assert_array_equal(data.episode_lengths, [4, 3, 3])
    assert data.timeouts[-1] and not data.terminations[-1]
    # the same as flagging the last step truncated
    flagged = _quiet(**{**log, "truncations": np.r_[log["truncations"][:-1], True]}, action_space=BOX,
                     observation_space=spaces.Box(-9, 9, (3,)))
    np.testing.assert_array_equal(data.observations, flagged.observations)
    np.testing.assert_array_equal(data.truncations, flagged.truncations)


def test_one_step_truncated_episodes_vanish_and_all_dropped_is_an_error():
    log = _log()
    log["truncations"][4] = True  # episode 4..4 of one step
    data = _quiet(**log)
    np.testing.assert_array_equal(data.episode_lengths, [4, 2, 4])
    with pytest.raises(DatasetError, match="every episode is one truncated step"):
        _quiet(**{**log, "terminations": np.zeros(12, bool), "truncations": np.ones(12, bool)})


def test_inferred_spaces_warn_and_squash_hint():
    log = _log()
    with pytest.warns(UserWarning, match=r"action_space inferred as the data's per-dimension min/max. SB3 policies squash"):
        data = from_arrays(**log, next_observations=log["observations"])
    np.testing.assert_allclose(data.action_space.low, log["actions"].min(0).astype(np.float32))
    np.testing.assert_allclose(data.observation_space.high, log["observations"].max(0).astype(np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # given spaces, next observations: nothing to warn about
        from_arrays(**log, next_observations=log["observations"], action_space=BOX, observation_space=data.observation_space)


def test_one_dimensional_and_multi_dimensional_observations():
    log = _log()
    data = _quiet(**{**log, "observations": log["rewards"], "actions": log["actions"][:, 0]})
    assert data.observations.shape == (11, 1) and data.actions.shape == (11, 1)
    data = _quiet(**{**log, "observations": np.zeros((12, 2, 3)) + np.arange(12)[:, None, None]})
    assert data.observations.shape == (11, 6) and data.observation_space.shape == (6,)


def test_matches_from_minari(hopper_id):
    """The same steps through flat arrays give the transitions load() gives (the Minari path)."""
    ref = sd.load(hopper_id)
    rows = dict(
        observations=ref.observations, actions=ref.actions, rewards=ref.rewards,
        terminations=ref.terminations, truncations=ref.truncations,
        observation_space=ref.observation_space, action_space=ref.action_space,
    )
    same = from_arrays(**rows, next_observations=ref.next_observations)
    for key in ("observations", "next_observations", "actions", "rewards", "terminations", "truncations", "episode_lengths"):
        np.testing.assert_array_equal(getattr(same, key), getattr(ref, key), err_msg=key)
    # without next observations: identical except the dropped last step of each truncated episode
    with pytest.warns(UserWarning, match="dropped"):
        derived = from_arrays(**rows)
    last = np.cumsum(ref.episode_lengths) - 1
    dropped = last[ref.timeouts[last]]
    keep = np.setdiff1d(np.arange(len(ref)), dropped)
    one_step = np.sum((ref.episode_lengths == 1) & ref.timeouts[last])  # such episodes vanish
    assert len(derived) == len(keep) and derived.n_episodes == ref.n_episodes - one_step
    np.testing.assert_array_equal(derived.observations, ref.observations[keep])
    live = ~derived.terminations  # terminal next observations are placeholders
    np.testing.assert_array_equal(derived.next_observations[live], ref.next_observations[keep][live])


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (dict(actions=np.zeros((11, 2))), r"different lengths \(observations 12, actions 11, rewards 12"),
        (dict(rewards=np.r_[np.nan, np.zeros(11)]), r"NaN/inf values in rewards \(first at row 0"),
        (dict(observations=np.where(np.eye(12, 3) > 0, np.inf, 0.0)), r"NaN/inf values in observations"),
        (dict(actions=np.full((12, 2), np.nan)), r"NaN/inf values in actions"),
        (dict(observations=np.full((12, 3), "x")), r"observations has dtype <U1; it must hold real numbers"),
        (dict(rewards=np.zeros((12, 2))), r"rewards has shape \(12, 2\); it must be one number per step"),
        (dict(terminations=np.full(12, 2)), r"terminations must be True/False or 0/1, found 2 "),
        (dict(truncations=np.full(12, np.nan)), r"truncations must be True/False or 0/1"),
        (dict(observations=[[1.0, 2.0]] * 11 + [[1.0]]), r"observations is not a rectangular array"),
        (dict(episode_ids=np.array([1, 1, 2, 2, 1, 1, 3, 3, 3, 3, 3, 3])), r"episode id 1 appears in two separate runs"),
        (dict(episode_ids=np.repeat([1, 2], 6)), r"row 3 is terminated or truncated but episode 1 goes on at row 4"),
        (dict(observation_space=spaces.Box(-1, 1, (4,))), r"observations have 3 values per step, observation_space"),
        (dict(action_space=spaces.Box(-0.5, 0.5, (2,), np.float32)), r"actions lie outside the action space"),
        (dict(action_space=spaces.Discrete(3)), r"PLAS and DQS need continuous"),
        (dict(actions=np.c_[np.zeros(12), np.ones(12)]), r"action dimension 0 is constant \(0.0\)"),
        (dict(ref_min_score=0.0), r"give both ref_min_score and ref_max_score"),
        (dict(ref_min_score=1.0, ref_max_score=1.0), r"they must differ"),
        (dict(rewards=np.zeros(0), observations=np.zeros((0, 3)), actions=np.zeros((0, 2)),
              terminations=np.zeros(0), truncations=np.zeros(0)), r"the log holds no steps"),
    ],
)
def test_bad_input_is_one_line_saying_what_to_do(change, match):
    with pytest.raises(DatasetError, match=match) as info:
        _quiet(**{**_log(), **change})
    assert "\n" not in str(info.value)


def test_spaces_only_env_resets_but_never_steps():
    data = _quiet(**_log(), dataset_id="me/plant/log-v0")
    env = data.spaces_env()
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info == {}
    np.testing.assert_array_equal(obs, data.observations[0])
    with pytest.raises(NoEnvError, match=r"me/plant/log-v0 has no env: .*off-policy evaluation \(sb3-latent train --no-env\)"):
        env.step(env.action_space.sample())
    zeros = SpacesOnlyEnv(spaces.Box(1.0, 2.0, (2,), np.float32), BOX).reset()[0]
    np.testing.assert_array_equal(zeros, [1.0, 1.0])  # zeros clipped into the box
    with pytest.raises(DatasetError, match=r"records no environment; pass env_id=.*sb3-latent train --no-env"):
        data.make_env()


def _build(algo, data, env, tmp_path):
    from stable_baselines3 import SAC, TD3

    from sb3_latent.bc import BC
    from sb3_latent.dqs import DQS
    from sb3_latent.plas import make_plas

    small = dict(net_arch=[16])
    common = dict(batch_size=8, seed=0, device="cpu")
    if algo == "plas":
        setup = make_plas(data, env=env, cvae_kwargs=dict(n_steps=20, hidden_sizes=[16]), cache_dir=tmp_path,
                          policy_kwargs=small, **common)
        return setup.model, setup.buffer, setup.env
    if algo == "dqs":
        model = DQS("DiffusionPolicy", env, dataset=data, n_action_candidates=2,
                    policy_kwargs=dict(net_arch=[16], critic_net_arch=[16]), **common)
        return model, data, env
    cls = {"td3": TD3, "sac": SAC, "bc": BC}[algo]
    kwargs = dict(dataset=data) if algo == "bc" else dict(buffer_size=1, learning_starts=0)
    return cls("MlpPolicy", env, policy_kwargs=small, **kwargs, **common), data, env


@pytest.mark.parametrize("algo", ["td3", "sac", "bc", "dqs", "plas"])
def test_every_algorithm_builds_on_the_spaces_and_trains_offline(algo, tmp_path):
    data = _quiet(**_log(n=40), dataset_id="me/plant/train-v0")
    model, source, env = _build(algo, data, data.spaces_env(), tmp_path)
    sb3_latent.train_offline(model, source, 5, progress_bar=False)
    assert model.num_timesteps == 5
    action, _ = model.predict(data.observations[:3], deterministic=True)
    assert action.shape[0] == 3 and model.action_space.contains(action[0].astype(np.float32))  # PLAS: latents
    if algo == "plas":  # what a run saves, with the env only its spaces
        env.save_agent(tmp_path / "agent", model)
    else:
        model.save(tmp_path / "model.zip")
        loaded = type(model).load(tmp_path / "model.zip", env=data.spaces_env())
        np.testing.assert_allclose(loaded.predict(data.observations[:3], deterministic=True)[0], action, atol=1e-6)
