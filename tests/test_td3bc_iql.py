"""TD3+BC (sb3_latent.td3bc) and IQL (sb3_latent.iql): their losses rebuilt by hand, and what they learn.

The contract every algorithm meets (save/load, seeding, spaces, Dict observations) is in
tests/test_contract.py; here the maths: each loss on a fixed batch against the papers' formulas
computed independently, the expectile regression's fixed point, the clipped advantage weights,
the reward scale, and a contextual bandit both solve where a random policy gets half the reward.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.utils import polyak_update

import sb3_latent.data as sd
from sb3_latent import train_offline
from sb3_latent.data import NormalizedFlattenExtractor, OfflineData
from sb3_latent.iql import IQL, advantage_weights, expectile_loss
from sb3_latent.td3bc import TD3BC
from sb3_latent.zoo.config import load_config_file
from tests import test_zoo
from tests.conftest import Bandit, attach, bandit_data, bootstrapped_bandit_data

SMALL = [32, 32]


def _build(cls, data, **kwargs):
    return cls(
        "MlpPolicy", Bandit(), dataset=data, seed=0, device="cpu",
        policy_kwargs=data.normalization_policy_kwargs(net_arch=SMALL), **kwargs,
    )  # fmt: skip


def _fixed_batch(model, n=64):
    """A batch ``train()`` samples every time, with the target networks moved away from the online ones."""
    th.manual_seed(1)
    batch = model.replay_buffer.sample(n)
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    with th.no_grad():
        for p in model.critic_target.parameters():
            p.add_(0.3 * th.randn_like(p))
    return batch


def _z(data, obs):
    """Observations z-scored with the dataset's statistics, by hand."""
    return (obs - th.as_tensor(data.obs_mean)) / th.as_tensor(data.obs_std)


def _success(model, obs):
    """Share of the bandit's reward (a1 + a2 > 0) the deterministic policy collects on ``obs``."""
    return float((model.predict(obs, deterministic=True)[0].sum(axis=1) > 0).mean())


def _random_success(obs, seed=0):
    space = Bandit.action_space
    space.seed(seed)
    return float((np.stack([space.sample() for _ in obs]).sum(axis=1) > 0).mean())


# -- TD3+BC -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [2.5, 0.4])
def test_td3bc_actor_loss_is_the_papers_formula(alpha):
    """``-lambda Q1(s, pi(s)).mean() + MSE(pi(s), a)``, ``lambda = alpha / |Q1|.mean()`` a constant:
    the value, lambda and the actor's gradients, and what ``train()`` logs (learning rate 0)."""
    data = bootstrapped_bandit_data()
    model = attach(_build(TD3BC, data, alpha=alpha, policy_delay=1, learning_rate=0.0), data)
    batch = _fixed_batch(model)
    s, a = batch.observations, batch.actions

    pi = model.actor.mu(_z(data, s))  # tanh(MLP(z-scored s)), scaled action units
    with th.no_grad():  # Q1 of both signs, so |Q1|.mean() is not |Q1.mean()|
        model.critic.qf0[-1].bias -= model.critic.qf0(th.cat([_z(data, s), pi], dim=1)).median()
    q1 = model.critic.qf0(th.cat([_z(data, s), pi], dim=1))
    assert q1.abs().mean() > 2 * q1.mean().abs()
    lmbda = alpha / q1.abs().mean().item()
    expected = -lmbda * q1.mean() + ((pi - a) ** 2).mean()
    expected_grads = th.autograd.grad(expected, list(model.actor.parameters()))

    loss, got_lambda, bc_loss = model.actor_loss(s, a)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert got_lambda.item() == pytest.approx(lmbda, rel=1e-5)
    assert bc_loss.item() == pytest.approx(((pi - a) ** 2).mean().item(), rel=1e-5)
    for got, want in zip(th.autograd.grad(loss, list(model.actor.parameters())), expected_grads, strict=True):
        th.testing.assert_close(got, want)  # no gradient through lambda

    model.train(1, batch_size=64)
    logged = model.logger.name_to_value
    assert logged["train/actor_loss"] == pytest.approx(expected.item(), rel=1e-5)
    assert logged["train/lambda"] == pytest.approx(lmbda, rel=1e-5)


def test_td3bc_learns_the_bandit_better_than_a_random_policy():
    data = bandit_data(n=1000)
    model = _build(TD3BC, data, batch_size=64)
    train_offline(model, data, 600, progress_bar=False)
    obs = bandit_data(n=500, seed=1).observations
    assert _random_success(obs) < 0.6
    assert _success(model, obs) > 0.9


# -- IQL: the pieces -----------------------------------------------------------------------------------
def test_expectile_loss_weighs_positive_residuals_tau_and_negative_ones_one_minus_tau():
    assert expectile_loss(th.tensor([2.0]), 0.7).item() == pytest.approx(0.7 * 4)
    assert expectile_loss(th.tensor([-2.0]), 0.7).item() == pytest.approx(0.3 * 4)
    assert expectile_loss(th.tensor([0.0, 3.0, -1.0]), 0.9).item() == pytest.approx((0.9 * 9 + 0.1 * 1) / 3)
    assert expectile_loss(th.tensor([1.0, -1.0]), 0.5).item() == pytest.approx(0.5)  # tau 0.5: half the MSE


def _expectile(q: np.ndarray, tau: float) -> float:
    """The tau-expectile of the sample ``q`` by bisection on ``tau E(q - v)+ = (1 - tau) E(v - q)+``."""
    lo, hi = float(q.min()), float(q.max())
    for _ in range(60):
        v = 0.5 * (lo + hi)
        if tau * np.maximum(q - v, 0).mean() > (1 - tau) * np.maximum(v - q, 0).mean():
            lo = v
        else:
            hi = v
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("tau", [0.1, 0.5, 0.7, 0.9])
def test_minimising_the_expectile_loss_gives_the_expectile(tau):
    q = np.random.default_rng(0).exponential(size=4000)  # skewed: mean, median and expectiles all differ
    v = th.zeros((), dtype=th.float64, requires_grad=True)
    optimizer = th.optim.LBFGS([v], line_search_fn="strong_wolfe", max_iter=200)

    def closure():
        optimizer.zero_grad()
        loss = expectile_loss(th.as_tensor(q) - v, tau)
        loss.backward()
        return loss

    optimizer.step(closure)
    assert v.item() == pytest.approx(_expectile(q, tau), abs=1e-4)
    if tau == 0.5:
        assert v.item() == pytest.approx(q.mean(), abs=1e-4)


def test_advantage_weights_are_exp_beta_advantage_clipped_at_100():
    adv = th.tensor([-1.0, 0.0, 0.5, 2.0, 1e4])
    np.testing.assert_allclose(
        advantage_weights(adv, 3.0).numpy(), [math.exp(-3), 1.0, math.exp(1.5), 100.0, 100.0], rtol=1e-6
    )
    assert advantage_weights(adv, 0.0).eq(1.0).all()  # temperature 0: behaviour cloning
    assert advantage_weights(adv, 3.0, max_weight=5.0).max().item() == 5.0


def test_reward_scale_is_1000_over_the_span_of_episode_returns():
    # episodes ending at steps 1 (truncated), 4 (terminated) and 5: returns 3, 10, 5
    rewards = np.array([1, 2, 4, 4, 2, 5], np.float32)
    term, trunc = np.array([0, 0, 0, 0, 1, 0], bool), np.array([0, 1, 0, 0, 0, 0], bool)
    obs = np.zeros((6, 2), np.float32)
    data = OfflineData.from_arrays(
        obs, np.zeros((6, 2)), rewards, obs, term, trunc, Bandit.observation_space, Bandit.action_space
    )
    assert data.return_span_scale(1000.0) == pytest.approx(1000.0 / (10 - 3))
    assert IQL("MlpPolicy", Bandit(), dataset=data, device="cpu").reward_scale_ == pytest.approx(1000.0 / 7)
    assert IQL("MlpPolicy", Bandit(), dataset=data, normalize_reward=False, device="cpu").reward_scale_ == 1.0
    with pytest.raises(RuntimeError, match="normalize_reward"):
        attach(IQL("MlpPolicy", Bandit(), device="cpu"), data).train(1, batch_size=4)


# -- IQL: the update --------------------------------------------------------------------------------------
def test_iql_update_on_a_fixed_batch_is_the_papers_losses():
    """One update with learning rate 0 (every loss sees the same networks), rebuilt by hand:
    V on ``min_i Q'_i(s, a)`` with the expectile loss; the actor by ``-(min(exp(beta (Q' - V)), 100)
    log pi(a | s)).mean()``; the critics on ``r * scale + gamma (1 - d) V(s')``."""
    data = bootstrapped_bandit_data()
    tau, beta, gamma = 0.8, 40.0, 0.9  # beta large: some weights are clipped
    model = attach(
        _build(IQL, data, expectile=tau, temperature=beta, gamma=gamma, learning_rate=0.0, lr_decay=None), data
    )
    batch = _fixed_batch(model, n=128)
    a, z, z_next = batch.actions, _z(data, batch.observations), _z(data, batch.next_observations)
    with th.no_grad():
        for p in model.actor.parameters():
            p.add_(0.2 * th.randn_like(p))
        za = th.cat([z, a], dim=1)
        q_target = th.minimum(model.critic_target.qf0(za), model.critic_target.qf1(za))
        model.value.v_net[-1].bias += (q_target - model.value.v_net(z)).median()  # advantages of both signs
        v, v_next = model.value.v_net(z), model.value.v_net(z_next)
        u = q_target - v
        value_loss = (th.where(u > 0, tau, 1 - tau) * u**2).mean()
        w = th.exp(beta * u).clamp(max=100.0)
        mean, log_std = model.actor.mu(z), model.actor.log_std.clamp(-5, 2)  # N(mean, exp(log_std)^2)
        log_density = -((a - mean) ** 2) / (2 * th.exp(2 * log_std)) - log_std - 0.5 * math.log(2 * math.pi)
        log_pi = log_density.sum(dim=1, keepdim=True)
        actor_loss = -(w * log_pi).mean()
        y = batch.rewards * model.reward_scale_ + gamma * (1 - batch.dones) * v_next
        critic_loss = ((model.critic.qf0(za) - y) ** 2).mean() + ((model.critic.qf1(za) - y) ** 2).mean()
    assert 0 < int((w == 100.0).sum()) < len(w)
    assert model.reward_scale_ == pytest.approx(data.return_span_scale(1000.0))

    model.train(1, batch_size=128)
    logged = model.logger.name_to_value
    assert logged["train/value_loss"] == pytest.approx(value_loss.item(), rel=1e-5)
    assert logged["train/advantage_weight"] == pytest.approx(w.mean().item(), rel=1e-5)
    assert logged["train/actor_loss"] == pytest.approx(actor_loss.item(), rel=1e-5)
    assert logged["train/critic_loss"] == pytest.approx(critic_loss.item(), rel=1e-5)


def test_iql_target_critics_follow_polyak():
    data = bandit_data(n=256)
    model = attach(_build(IQL, data, tau=0.1, normalize_reward=False), data)
    expected = [p.detach().clone() for p in model.critic_target.parameters()]
    model.train(1, batch_size=32)
    polyak_update(model.critic.parameters(), expected, 0.1)
    for got, want in zip(model.critic_target.parameters(), expected, strict=True):
        th.testing.assert_close(got, want)


@pytest.mark.parametrize("expectile", [0.5, 0.9])
def test_iql_value_reaches_the_expectile_and_the_policy_solves_the_bandit(expectile):
    """On the bandit Q(s, good) = 1, Q(s, bad) = 0 and a share p of the data is good, so V(s) tends to
    the expectile of that two-point law, ``tau p / (tau p + (1 - tau) (1 - p))``; the advantage
    weights then favour the good actions."""
    data = bandit_data(n=1000)
    model = _build(IQL, data, expectile=expectile, normalize_reward=False, tau=0.05, batch_size=128)
    train_offline(model, data, 800, progress_bar=False)
    p = float(data.rewards.mean())
    want = expectile * p / (expectile * p + (1 - expectile) * (1 - p))
    obs = bandit_data(n=500, seed=1).observations
    with th.no_grad():
        v = model.value(th.as_tensor(obs)).mean().item()
    assert v == pytest.approx(want, abs=0.03)
    assert _random_success(obs) < 0.6
    assert _success(model, obs) > 0.9


# -- the zoo (every config entry builds its model: tests/test_zoo.py, for every registered algorithm) -------------
def test_config_entries_hold_the_papers_settings():
    td3bc, iql = (load_config_file(test_zoo.CONFIG_DIR / f"{a}.yml") for a in ("td3bc", "iql"))
    assert {entry["alpha"] for entry in td3bc.values()} == {2.5}
    hopper, antmaze, kitchen = (
        iql[k] for k in ("mujoco/hopper/medium-v0", "D4RL/antmaze/large-play-v1", "D4RL/kitchen/mixed-v2")
    )
    assert (hopper["expectile"], hopper["temperature"], hopper["normalize_reward"]) == (0.7, 3.0, True)
    assert (antmaze["expectile"], antmaze["temperature"], antmaze["reward_shift"]) == (0.9, 10.0, -1.0)
    assert antmaze["normalize_reward"] is False and kitchen["temperature"] == 0.5


@pytest.mark.parametrize("algo", ["td3bc", "iql"])
def test_zoo_run_trains_evaluates_and_reloads(algo, pendulum_id, tmp_path, monkeypatch):
    monkeypatch.setitem(test_zoo.TINY, algo, {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"})
    summary, initial = test_zoo._train_from_snapshot(monkeypatch, tmp_path, algo, pendulum_id, n=10, eval_freq=5)
    loaded = test_zoo._check_evaluations(summary, [5, 10])
    model, final = loaded.model, loaded.model.policy.state_dict()
    assert model.num_timesteps == 10
    for prefix in ("actor.", "critic.", *(("value.",) if algo == "iql" else ())):
        assert test_zoo._changed(initial, final, prefix)
    # the configs' observation normalisation: TD3+BC's paper z-scores, the IQL code does not
    assert isinstance(model.actor.features_extractor, NormalizedFlattenExtractor) == (algo == "td3bc")
    if algo == "iql":
        assert model.reward_scale_ == pytest.approx(sd.load(pendulum_id).return_span_scale(1000.0))
