"""Selection metrics against hand computations: ranks, Spearman, regret@k, the exact uniform regret, seeded rollouts."""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest

from sb3_latent.evaluation import rollouts
from sb3_latent.ope.validation import (
    average_ranks,
    bootstrap_indices,
    interval,
    mean_abs_error,
    pearson,
    regret_at_k,
    seeded_rollouts,
    spearman,
    uniform_regret_at_k,
)


def test_average_ranks_share_ties_and_put_nan_last():
    np.testing.assert_array_equal(average_ranks(np.array([3.0, 1.0, 2.0, 2.0])), [4.0, 1.0, 2.5, 2.5])
    np.testing.assert_array_equal(average_ranks(np.array([[2.0, np.nan, 1.0], [5.0, 5.0, 5.0]])), [[2, 3, 1], [2, 2, 2]])


def test_spearman_by_hand():
    # no ties: 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6 * 2 / 60
    assert spearman(np.array([1.0, 2.0, 3.0, 4.0]), np.array([1.0, 3.0, 2.0, 4.0])) == pytest.approx(0.8)
    # a tie: ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4): 4.5 / sqrt(4.5 * 5) = 3 / sqrt(10)
    assert spearman(np.array([1.0, 2.0, 2.0, 3.0]), np.arange(4.0)) == pytest.approx(3 / math.sqrt(10))
    truth = np.array([0.3, -2.0, 7.5, 1.0, 4.0])
    assert spearman(truth, truth) == pytest.approx(1.0) and spearman(-truth, truth) == pytest.approx(-1.0)
    assert spearman(np.exp(truth), truth) == pytest.approx(1.0)  # ranks only
    assert math.isnan(spearman(np.array([1.0, 2.0]), np.array([2.0, 1.0])))  # n < 3
    assert math.isnan(spearman(np.ones(4), np.arange(4.0)))  # a constant side


def test_nan_entries_are_left_out_row_by_row():
    x = np.array([1.0, np.nan, 3.0, 2.0, 5.0])
    y = np.array([1.0, 9.0, 2.0, 3.0, 4.0])
    keep = np.isfinite(x)
    assert spearman(x, y) == pytest.approx(spearman(x[keep], y[keep]))
    assert pearson(x, y) == pytest.approx(np.corrcoef(x[keep], y[keep])[0, 1])
    assert mean_abs_error(x, y) == pytest.approx(np.abs(x[keep] - y[keep]).mean())
    rows = np.stack([x, y, -y])
    np.testing.assert_allclose(spearman(rows, y), [spearman(x, y), 1.0, -1.0])


def test_regret_at_k_is_a_share_of_the_range():
    truth = np.array([1.0, 3.0, 2.0, 5.0])  # range 4
    assert regret_at_k(np.array([0.0, 9.0, 1.0, 2.0]), truth, 1) == pytest.approx((5 - 3) / 4)
    assert regret_at_k(np.array([0.0, 9.0, 1.0, 2.0]), truth, 3) == 0.0  # 3, 5 and 2 are picked
    assert regret_at_k(np.array([9.0, 8.0, 7.0, 0.0]), truth, 3) == pytest.approx((5 - 3) / 4)  # 1, 3, 2
    assert regret_at_k(truth, truth, 1) == 0.0 and regret_at_k(-truth, truth, 1) == 1.0
    assert regret_at_k(np.array([np.nan, 1.0, np.nan, 0.0]), truth, 1) == pytest.approx(0.5)  # NaN is never picked
    assert math.isnan(regret_at_k(np.arange(3.0), np.ones(3)))  # no range


@pytest.mark.parametrize("k", [1, 2, 3])
def test_uniform_regret_is_the_mean_over_every_subset(k):
    truth = np.array([4.0, -1.0, 2.5, 2.5, 10.0, 0.0])
    subsets = list(itertools.combinations(range(len(truth)), k))
    brute = np.mean([(truth.max() - truth[list(s)].max()) / np.ptp(truth) for s in subsets])
    assert uniform_regret_at_k(truth, k) == pytest.approx(brute)
    if k == 1:
        assert uniform_regret_at_k(truth, 1) == pytest.approx((truth.max() - truth.mean()) / np.ptp(truth))
    np.testing.assert_allclose(uniform_regret_at_k(np.stack([truth, truth]), k), [brute, brute])


def test_bootstrap_intervals():
    idx = bootstrap_indices(5, 200, seed=3)
    assert idx.shape == (200, 5) and idx.min() >= 0 and idx.max() <= 4
    np.testing.assert_array_equal(idx, bootstrap_indices(5, 200, seed=3))
    assert interval(np.arange(101.0)) == pytest.approx((2.5, 97.5))
    low, high = interval(np.array([np.nan, 1.0, 1.0]))
    assert low == high == 1.0


def test_seeded_rollouts_are_the_evaluation_rollouts_of_each_seed():
    class Linear:
        def predict(self, obs, deterministic=True):
            return np.clip(-np.asarray(obs)[..., :1] * 2.0, -2.0, 2.0).astype(np.float32), None

    model, gamma = Linear(), 0.9
    envs = [gym.make("Pendulum-v1", max_episode_steps=30) for _ in range(3)]
    result = seeded_rollouts(lambda obs: model.predict(obs)[0], envs, [0, 1, 2], gamma)
    for seed in range(3):
        env = gym.make("Pendulum-v1", max_episode_steps=30)
        assert result["returns"][seed] == pytest.approx(rollouts(model, env, 1, seed=seed).returns[0])
    assert result["lengths"].tolist() == [30, 30, 30] and not result["terminated"].any()
    rewards = []  # the discounted return of seed 0 by hand
    env = gym.make("Pendulum-v1", max_episode_steps=30)
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, r, *_ = env.step(model.predict(obs)[0])
        rewards.append(r)
    assert result["discounted"][0] == pytest.approx(sum(gamma**t * r for t, r in enumerate(rewards)))
