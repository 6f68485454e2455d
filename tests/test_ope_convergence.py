"""FQE's estimator: the analytic value of a small MDP at gamma 0.99 with the default budget, batched fits
equal to separate ones, clipped targets, several draws of a stochastic policy, the interval, aggregate="min"."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from sb3_latent.data import OfflineData
from sb3_latent.ope import FQE, default_n_target_updates, fqe, fqe_batched
from sb3_latent.ope.policies import is_stochastic

N_STATES, GOAL = 6, 5
#: small critics and ensembles: the budget (target updates, steps per update) stays the default
SMALL = {"net_arch": (32, 32), "n_critics": 3}


def _line_step(s: int, a: float) -> tuple[int, float, bool]:
    """States 0..5 on a line: a > 0 moves right, else left (a wall at 0). Entering 5 pays 1 and terminates;
    otherwise a step pays 0.5 in state 0 and -0.1 elsewhere."""
    nxt = min(s + 1, GOAL) if a > 0 else max(s - 1, 0)
    return nxt, 1.0 if nxt == GOAL else (0.5 if s == 0 else -0.1), nxt == GOAL


def line_data(episodes: int = 300, seed: int = 0) -> OfflineData:
    """Uniform random actions from starts 1-3, one-hot observations; episodes of 3-39 steps cut by a time
    limit unless they reach the goal first (mixed lengths, terminations and truncations)."""
    rng, eye = np.random.default_rng(seed), np.eye(N_STATES, dtype=np.float32)
    rows = []
    for _ in range(episodes):
        s, limit = int(rng.integers(1, 4)), int(rng.integers(3, 40))
        for t in range(limit):
            a = float(rng.uniform(-1, 1))
            nxt, r, done = _line_step(s, a)
            rows.append((eye[s], a, r, eye[nxt], done, t == limit - 1 and not done))
            s = nxt
            if done:
                break
    obs, act, rew, nxt, term, trunc = (np.array(c) for c in zip(*rows, strict=True))
    return OfflineData.from_arrays(obs, act[:, None].astype(np.float32), rew, nxt, term, trunc,
                                   spaces.Box(0, 1, (N_STATES,)), spaces.Box(-1, 1, (1,)))  # fmt: skip


def line_value(p_right: list[float], gamma: float, data: OfflineData) -> float:
    """V^pi averaged over the data's episode starts, pi moving right with probability p_right[s]: (I - gamma P) V = r."""
    transitions, rewards = np.zeros((N_STATES, N_STATES)), np.zeros(N_STATES)
    for s in range(GOAL):
        for a, p in ((1.0, p_right[s]), (-1.0, 1.0 - p_right[s])):
            nxt, r, done = _line_step(s, a)
            rewards[s] += p * r
            transitions[s, nxt] += 0.0 if done else p
    values = np.linalg.solve(np.eye(N_STATES) - gamma * transitions, rewards)
    return float(values[data.observations[data.episode_starts].argmax(1)].mean())


class LinePolicy:
    """Moves right (+0.5) with probability p_right[s]; ``stochastic`` unless every p is 0 or 1."""

    def __init__(self, p_right: list[float], seed: int = 0):
        self.p_right, self.rng = np.asarray(p_right, float), np.random.default_rng(seed)
        self.stochastic = bool(np.any((self.p_right > 0) & (self.p_right < 1)))
        self.calls = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.calls += 1
        right = self.rng.random(len(obs)) < self.p_right[obs.argmax(1)]
        return np.where(right, 0.5, -0.5)[:, None].astype(np.float32)


@pytest.fixture(scope="module")
def line():
    return line_data()


def test_fqe_reaches_the_analytic_value_at_gamma_099_with_the_default_budget(line):
    """Left everywhere: stay at the wall, 0.5 a step for ever (V ~ 48.8). Left in 0-2, right from 3: the starts
    in 1-2 reach the wall, those in 3 the goal two steps on (V ~ 31). A budget of 2,000 steps, as the callback
    ran before, reaches about 87% of the way from the start; the default's 500 target updates, 99%."""
    assert line.terminations.any() and line.truncations.any() and len(set(line.episode_lengths)) > 10
    policies = [[0.0] * 6, [0, 0, 0, 1, 1, 1]]
    results = fqe_batched([LinePolicy(p) for p in policies], line, gamma=0.99, tolerance=0.0, **SMALL)
    for p, result in zip(policies, results, strict=True):
        truth = line_value(p, 0.99, line)
        assert result.value == pytest.approx(truth, rel=0.1), (p, truth, result.value)
        assert result.n_target_updates == default_n_target_updates(0.99) == 500 and result.n_steps == 5_000
        assert len(result.curve) == 501 and result.value_low < result.value < result.value_high
    assert results[0].curve[0] < 0.5 * line_value(policies[0], 0.99, line)  # the behaviour's start is far below


def test_batched_fqe_equals_separate_fits_on_the_same_seed(line):
    policies = [[0.0] * 6, [1.0] * 6, [0, 0, 0, 1, 1, 1]]
    kwargs = {**SMALL, "gamma": 0.99, "n_steps": 300, "monte_carlo_steps": 50}
    batched = fqe_batched([LinePolicy(p) for p in policies], line, **kwargs)
    for p, together in zip(policies, batched, strict=True):
        alone = fqe(LinePolicy(p), line, **kwargs)
        np.testing.assert_allclose(together.curve, alone.curve, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(together.member_values, alone.member_values, rtol=1e-4, atol=1e-4)
        assert together.n_steps == alone.n_steps == 300
    assert len({round(r.value, 3) for r in batched}) == 3  # three policies, three values
    other = fqe(LinePolicy(policies[0]), line, **{**kwargs, "seed": 1})
    assert other.curve[-1] != pytest.approx(batched[0].curve[-1], rel=1e-6)


def test_targets_are_clipped_to_the_values_the_data_can_reach():
    """Rewards 1 - a^2 in [0.96, 1] for actions in [-0.2, 0.2]: values in [96, 100]. A critic that starts (or
    extrapolates) far above, here at 50x the range, is pulled back into it by the clipped targets within 40
    target updates; without the clip the bootstrap keeps it up there, losing only 1% a target update."""
    rng = np.random.default_rng(0)
    n = 2_000
    obs, actions = rng.normal(size=(n, 2)).astype(np.float32), rng.uniform(-0.2, 0.2, (n, 1)).astype(np.float32)
    ends = np.zeros(n, bool)
    ends[49::50] = True
    data = OfflineData.from_arrays(obs, actions, 1 - actions[:, 0] ** 2, rng.normal(size=(n, 2)), np.zeros(n, bool), ends,
                                   spaces.Box(-10, 10, (2,)), spaces.Box(-1, 1, (1,)))  # fmt: skip
    edge = lambda o: np.ones((len(o), 1), np.float32)  # noqa: E731  (never in the data)
    values = []
    for clip in (True, False):
        estimator = FQE(data, gamma=0.99, n_steps=400, monte_carlo_steps=0, **SMALL)
        assert (estimator.value_low, estimator.value_high) == pytest.approx((96.0, 100.0), abs=0.01)
        estimator.start()[f"layers.{len(SMALL['net_arch'])}.bias"] += 50.0  # Q ~ 5,000 everywhere
        if not clip:
            estimator.clip = (-np.inf, np.inf)
        values.append(estimator.fit([edge])[0])
    clipped, unclipped = values
    assert 96.0 - 1e-3 <= clipped.value <= 100.0 + 1e-3 and max(clipped.curve) <= 100.0 + 1e-3
    assert abs(unclipped.value - 98.0) > 100.0  # still far out (or diverging) after the same 40 updates


def test_terminations_widen_the_range_to_zero(line):
    estimator = FQE(line, gamma=0.99, **SMALL)
    assert estimator.value_low == pytest.approx(-0.1 / 0.01) and estimator.value_high == pytest.approx(1.0 / 0.01)


def test_a_stochastic_policy_is_averaged_over_its_draws():
    """One-step episodes (terminated) paying the action: V(s0) = E[a]. A policy drawing +-1 with probability 0.75 /
    0.25 is worth 0.5; FQE draws it n_action_samples times at every s' and s0, a deterministic one once."""
    rng = np.random.default_rng(0)
    n = 400
    obs, actions = rng.normal(size=(n, 2)).astype(np.float32), rng.choice([-1.0, 1.0], (n, 1)).astype(np.float32)
    data = OfflineData.from_arrays(obs, actions, actions[:, 0], rng.normal(size=(n, 2)), np.ones(n, bool), np.zeros(n, bool),
                                   spaces.Box(-10, 10, (2,)), spaces.Box(-1, 1, (1,)))  # fmt: skip

    class Coin:
        stochastic = True

        def __init__(self):
            self.rng, self.calls = np.random.default_rng(1), 0

        def sample(self, o):
            self.calls += 1
            return np.where(self.rng.random((len(o), 1)) < 0.75, 1.0, -1.0).astype(np.float32)

        __call__ = sample

    coin, fixed = Coin(), LinePolicy([1.0] * 6)
    assert is_stochastic(coin) and not is_stochastic(fixed) and not is_stochastic(lambda o: o)
    many, one = fqe_batched([coin, lambda o: np.ones((len(o), 1), np.float32)], data, gamma=0.99, n_steps=600,
                            n_action_samples=16, monte_carlo_steps=0, **SMALL)  # fmt: skip
    assert coin.calls == 2 * 16  # s' and s0, 16 draws each
    assert many.value == pytest.approx(0.5, abs=0.08) and one.value == pytest.approx(1.0, abs=0.08)


def test_the_interval_and_aggregate_min(line):
    kwargs = {**SMALL, "gamma": 0.99, "n_steps": 500, "monte_carlo_steps": 100}
    mean, smallest = (fqe(LinePolicy([0.3] * 6), line, aggregate=a, **kwargs) for a in ("mean", "min"))
    assert mean.value == pytest.approx(np.mean(mean.member_values), rel=0.05)
    half = mean.value_high - mean.value
    assert half == pytest.approx(4.303 * np.std(mean.member_values, ddof=1)) and half > 0  # t(2 dof) of 3 members
    assert smallest.value < mean.value  # the members' minimum is pessimistic
    assert np.isnan(fqe(LinePolicy([0.3] * 6), line, **{**kwargs, "n_critics": 1}).value_low)
    with pytest.raises(ValueError, match="aggregate"):
        FQE(line, aggregate="max")


def test_early_stop_once_the_value_has_settled(line):
    """Right everywhere: every start reaches the goal in 2-4 steps, so the value settles long before the budget."""
    result = fqe(LinePolicy([1.0] * 6), line, gamma=0.99, **SMALL)
    assert result.converged and result.n_steps < 5_000
    assert result.value == pytest.approx(line_value([1.0] * 6, 0.99, line), abs=0.3)
    zero = fqe(LinePolicy([1.0] * 6), line, gamma=0.99, n_steps=0, **SMALL)
    assert zero.n_steps == 0 and not zero.converged and zero.curve == [pytest.approx(zero.value)]


def test_aggregate_min_is_pessimistic_but_near_the_analytic_value(line):
    """On the line MDP (the next state follows the action; episodes of mixed lengths), ``aggregate="min"`` at the
    default budget: below the mean aggregate, above half the analytic value, and the policies in the same order.
    The members' minimum is biased low by their disagreement; a target that sinks to the lower clip (-10 here,
    for values of 31 and 49) is not that bias."""
    policies = [[0.0] * 6, [0, 0, 0, 1, 1, 1]]
    kwargs = {**SMALL, "gamma": 0.99, "tolerance": 0.0}
    mean = fqe_batched([LinePolicy(p) for p in policies], line, **kwargs)
    smallest = fqe_batched([LinePolicy(p) for p in policies], line, aggregate="min", **kwargs)
    truths = [line_value(p, 0.99, line) for p in policies]
    for truth, m, s in zip(truths, mean, smallest, strict=True):
        assert 0.5 * truth < s.value <= m.value + 1e-6, (truth, m.value, s.value)
    assert (smallest[0].value > smallest[1].value) == (truths[0] > truths[1])
