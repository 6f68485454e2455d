"""``benchmarks/make_datasets.py --suite walker2d`` at tiny budgets: five D4RL-style datasets from one SAC run.

One build (600 SAC steps, 300 steps per rollout dataset, 3 reference episodes; ~10 s) is checked
against the files it used: the datasets load, medium-expert is medium then expert, medium-replay
is the SAC run's own transitions up to the medium checkpoint (replayed in the env from SB3's
seeded first reset), every termination is the env's health check failing, the reference scores
are measured again, and the recorded hashes are those of the files.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_latent.data import load, open_minari

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "make_datasets.py"
TINY = ["--sac-steps", "600", "--ckpt-every", "200", "--learning-starts", "100", "--dataset-steps", "300",
        "--select-episodes", "2", "--ref-episodes", "3", "--seed", "3", "--no-progress"]  # fmt: skip
NAMES = ("random", "medium", "medium-replay", "medium-expert", "expert")


@functools.cache
def _script():
    """The script as a module (in ``sys.modules``, as its dataclasses need)."""
    spec = importlib.util.spec_from_file_location("make_datasets", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """(script module, workdir, manifest) of one tiny build; MINARI_DATASETS_PATH is its folder meanwhile."""
    module, workdir = _script(), tmp_path_factory.mktemp("walker2d_suite")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(workdir / "elsewhere"))  # main() points it at WORKDIR/minari
        manifest = module.main(["--suite", "walker2d", "--workdir", str(workdir),
                                "--manifest-out", str(workdir / "out" / "manifest.json"), *TINY])  # fmt: skip
        yield module, workdir, manifest


def _ids(manifest) -> dict[str, str]:
    return {name: f"bench/walker2d/{name}-v0" for name in NAMES if f"bench/walker2d/{name}-v0" in manifest["datasets"]}


def _healthy(next_obs: np.ndarray) -> np.ndarray:
    """Walker2d-v5's health check on observations (z = obs[0] in (0.8, 2), angle = obs[1] in (-1, 1))."""
    z, angle = next_obs[:, 0], next_obs[:, 1]
    return (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)


def test_select_checkpoints_rule():
    select = _script().select_checkpoints
    returns = {10: 200.0, 20: 900.0, 30: 1500.0, 40: 2800.0, 50: 4200.0, 60: 3900.0}
    assert select(returns) == (30, 50)  # 1500 is the first >= 4200 / 3 = 1400; the best, 4200, at 50
    assert select(returns, medium_fraction=0.5) == (40, 50)
    assert select({10: 5.0, 20: 5.0, 30: 1.0}) == (10, 20)  # a tie for the best: the later one
    assert select({10: 3000.0, 20: 100.0, 30: 2500.0}) == (10, 10)  # nothing after the expert
    assert select({10: -4.0, 20: -2.0}) == (20, 20)  # a non-positive best: only its own level qualifies
    with pytest.raises(ValueError, match="no checkpoint"):
        select({})


def test_five_datasets_load_with_the_manifests_figures(suite):
    module, workdir, manifest = suite
    ids = _ids(manifest)
    assert list(ids) == list(NAMES)
    assert manifest["minari_datasets_path"] == str(workdir / "minari")
    assert json.loads((workdir / "walker2d_manifest.json").read_text()) == manifest
    assert json.loads((workdir / "out" / "manifest.json").read_text()) == manifest
    refs = manifest["reference_scores"]
    for name, dataset_id in ids.items():
        data = load(dataset_id)
        row = manifest["datasets"][dataset_id]
        assert (len(data), data.n_episodes) == (row["transitions"], row["episodes"])
        assert data.env_spec.id == "Walker2d-v5" and data.has_env
        assert (data.ref_min_score, data.ref_max_score) == (refs["ref_min_score"], refs["ref_max_score"])
        assert open_minari(dataset_id).storage.metadata["num_episodes_average_score"] == 3
        np.testing.assert_allclose(
            row["normalized_score"], data.normalized_score(data.episode_returns()).mean(), atol=0.01
        )
        if name in ("random", "medium", "expert"):
            assert len(data) == 300


def test_medium_expert_is_medium_then_expert(suite):
    module, _, manifest = suite
    ids = _ids(manifest)
    medium, expert, both = load(ids["medium"]), load(ids["expert"]), load(ids["medium-expert"])
    assert len(both) == len(medium) + len(expert) and both.n_episodes == medium.n_episodes + expert.n_episodes
    for key in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations"):
        np.testing.assert_array_equal(getattr(both, key), np.concatenate([getattr(medium, key), getattr(expert, key)]))
    np.testing.assert_array_equal(
        both.episode_lengths, np.concatenate([medium.episode_lengths, expert.episode_lengths])
    )
    # the episodes keep their reset seeds: collect resets episode i of a recording with its seed + i
    seeds = [ep.seed for ep in module.stored_episodes(ids["medium-expert"])]
    start = manifest["seeds"]
    assert seeds == [start["medium"] + i for i in range(medium.n_episodes)] + [
        start["expert"] + i for i in range(expert.n_episodes)
    ]


def test_medium_replay_is_the_sac_runs_transitions(suite):
    module, workdir, manifest = suite
    replay = load(_ids(manifest)["medium-replay"])
    seeds = [ep.seed for ep in module.stored_episodes(_ids(manifest)["medium-replay"])]
    assert seeds[0] == manifest["seeds"]["sac"] == 3 and set(seeds[1:]) == {None}  # SB3 seeds its first reset only
    assert len(replay) == manifest["medium"]["step"]  # every env step up to the medium checkpoint
    buffer = np.load(workdir / "walker2d_sac" / "replay_buffer.npz")
    assert len(buffer["rewards"]) == manifest["sac"]["replay_buffer"]["transitions"] == 600
    n = len(replay)
    np.testing.assert_array_equal(replay.actions, buffer["actions"][:n])
    np.testing.assert_array_equal(replay.rewards, buffer["rewards"][:n].astype(np.float32))
    np.testing.assert_allclose(replay.observations, buffer["observations"][:n], rtol=1e-6)
    # SB3 seeds its vec env's first reset with the SAC seed: replaying the first episodes' actions
    # in a fresh env gives the same observations, rewards and ends (final observations included).
    env = gym.make("Walker2d-v5")
    obs, _ = env.reset(seed=manifest["seeds"]["sac"])
    assert replay.n_episodes >= 3
    for episode in range(3):
        start, length = replay.episode_starts[episode], replay.episode_lengths[episode]
        np.testing.assert_allclose(replay.observations[start], obs, rtol=1e-6, atol=1e-6)
        for t in range(start, start + length):
            obs, reward, terminated, truncated, _ = env.step(replay.actions[t])
            np.testing.assert_allclose(replay.next_observations[t], obs, rtol=1e-5, atol=1e-5)
            assert replay.rewards[t] == pytest.approx(reward, rel=1e-6, abs=1e-6)
            assert replay.terminations[t] == terminated
            assert replay.truncations[t] == (truncated or (t == n - 1 and not terminated))  # the cut at the end
        obs, _ = env.reset()  # unseeded, as SB3's DummyVecEnv resets
    # the first learning_starts steps are uniform random actions, the rest SAC's: [-1, 1] either way
    assert np.abs(replay.actions).max() <= 1.0


def test_replay_buffer_tells_time_limits_from_terminations():
    """SB3's buffer with a 20-step limit: truncations where the limit cut, true final observations, one sequence."""
    from stable_baselines3 import SAC

    module, limit, n = _script(), 20, 400
    model = SAC("MlpPolicy", gym.make("Walker2d-v5", max_episode_steps=limit), seed=1, learning_starts=n,
                buffer_size=n, device="cpu")  # fmt: skip
    model.learn(n)  # uniform random actions only: no gradient step before learning_starts
    episodes = list(module.replay_episodes(module.replay_buffer_arrays(model), n))
    assert sum(len(ep.rewards) for ep in episodes) == n
    env = gym.make("Walker2d-v5", max_episode_steps=limit)
    obs, _ = env.reset(seed=1)  # SB3's first reset is seeded with the model's seed
    ends = {"terminated": 0, "time limit": 0}
    for i, ep in enumerate(episodes):
        np.testing.assert_allclose(ep.observations[0], obs, rtol=1e-6, atol=1e-6)
        assert len(ep.observations) == len(ep.rewards) + 1
        for t, action in enumerate(ep.actions):
            obs, reward, terminated, truncated, _ = env.step(action)
            np.testing.assert_allclose(ep.observations[t + 1], obs, rtol=1e-6, atol=1e-6)
            assert ep.rewards[t] == pytest.approx(reward, rel=1e-6, abs=1e-6)
            cut = i == len(episodes) - 1 and t == len(ep.rewards) - 1 and not (terminated or truncated)
            assert (bool(ep.terminations[t]), bool(ep.truncations[t])) == (
                terminated,
                (truncated and not terminated) or cut,
            )
        ends["terminated" if ep.terminations[-1] else "time limit"] += not cut
        obs, _ = env.reset()
    assert ends["terminated"] > 0 and ends["time limit"] > 0, ends


def test_termination_and_truncation_flags(suite):
    _, _, manifest = suite
    for dataset_id in _ids(manifest).values():
        data = load(dataset_id)
        ends = np.zeros(len(data), dtype=bool)
        ends[np.cumsum(data.episode_lengths) - 1] = True
        assert not (data.dones & ~ends).any(), dataset_id  # flags only at episode ends ...
        assert (data.dones == ends).all(), dataset_id  # ... and every episode ends with one
        np.testing.assert_array_equal(data.terminations, ~_healthy(data.next_observations), err_msg=dataset_id)
        # no 1,000-step time limit in these short episodes: a truncation is the cut at the end of a recording
        assert data.truncations.sum() == (2 if "medium-expert" in dataset_id else 1) == data.timeouts.sum()
        assert data.truncations[-1] or data.terminations[-1]
        assert manifest["datasets"][dataset_id]["terminations"] == data.terminations.sum()


def test_reference_scores_measured_again(suite):
    module, workdir, manifest = suite
    refs, seeds = manifest["reference_scores"], manifest["seeds"]
    expert_zip = workdir / "walker2d_sac" / f"sac_{manifest['expert']['step']}_steps.zip"
    random = module.evaluate_policy_returns("Walker2d-v5", "random", 3, seeds["ref_random"], False)
    expert = module.evaluate_policy_returns("Walker2d-v5", expert_zip, 3, seeds["ref_expert"], False)
    assert refs["ref_min_score"] == pytest.approx(random.mean()) and refs["ref_max_score"] == pytest.approx(
        expert.mean()
    )
    assert refs["episodes"] == 3 and len(set(seeds.values())) == len(seeds)


def test_checkpoints_hashes_and_selection_recorded(suite):
    module, workdir, manifest = suite
    run_dir = workdir / "walker2d_sac"
    rows = manifest["sac"]["checkpoints"]
    assert [row["step"] for row in rows] == [200, 400, 600]
    for row in rows:
        assert row["sha256"] == module.sha256(run_dir / f"sac_{row['step']}_steps.zip")
        assert row["episodes"] == 2 and np.isfinite(row["mean_return"])
    for role in ("medium", "expert"):
        assert manifest[role]["sha256"] == module.sha256(manifest[role]["path"])
        assert Path(manifest[role]["path"]) == run_dir / f"sac_{manifest[role]['step']}_steps.zip"
    assert manifest["sac"]["replay_buffer"]["sha256"] == module.sha256(run_dir / "replay_buffer.npz")
    picked = module.select_checkpoints({row["step"]: row["mean_return"] for row in rows}, 1 / 3)
    assert picked == (manifest["medium"]["step"], manifest["expert"]["step"])
    assert manifest["config"]["sac_steps"] == 600 and manifest["config"]["dataset_steps"] == 300
    assert manifest["sac"]["training"]["seed"] == 3 and manifest["sac"]["steps_per_s"] > 0
    assert manifest["command"].startswith("python benchmarks/make_datasets.py --suite walker2d")


def test_finished_sac_run_is_reused(suite):
    module, workdir, manifest = suite
    cfg = module.SuiteConfig(seed=3, sac_steps=600, ckpt_every=200, learning_starts=100)
    run_dir = workdir / "walker2d_sac"
    mtimes = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()}
    info = module.train_sac_run(cfg, run_dir, progress=False)
    assert info["wall_s"] == manifest["sac"]["wall_s"]
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()} == mtimes


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--sac-steps", "500", "--ckpt-every", "200"], "multiple of --ckpt-every"),
        (["--sac-steps", "400", "--ckpt-every", "200", "--learning-starts", "400"], "--learning-starts"),
        (["--medium-fraction", "1.5"], "--medium-fraction"),
    ],
)
def test_bad_budgets_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit):
        _script().parse_args(["--suite", "walker2d", *argv])
    assert message in capsys.readouterr().err
