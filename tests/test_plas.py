"""PLAS: the in-support property, Q-guided choice on a contextual bandit, policies, PLAS.train, one-artifact save/load.

The toy data: 2-D contexts, 2-D actions on two small clusters A and B; B pays 1, A pays 0, every
step terminal (a contextual bandit, so Q(s, a) = r).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ContinuousCritic

from sb3_latent.bc import BC
from sb3_latent.data import OfflineData
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.offline import train_offline
from sb3_latent.plas import (
    PLAS,
    LatentActionWrapper,
    LatentTD3Policy,
    latent_env,
    load_plas,
    load_plas_agent,
    save_env_agent,
    save_plas_agent,
)
from sb3_latent.plas.agent import load_latent_model
from sb3_latent.plas.cvae_training import train_cvae
from sb3_latent.plas.policies import DecodingCritic, lr_scaled

A = np.array([-0.4, 0.3])
B = np.array([0.4, -0.3])
SMALL = {"net_arch": [64, 64]}
STEPS = 500


class Bandit(gym.Env):
    """Contextual bandit: reward 1 within 0.2 of B, else 0; every step terminates."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), {}

    def step(self, action):
        reward = float(np.linalg.norm(np.asarray(action) - B) < 0.2)
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), reward, True, False, {}


def _distance_to_segment(actions: np.ndarray) -> np.ndarray:
    """Distance from each action to the segment [A, B]: the hull of the data's two clusters."""
    d = B - A
    t = np.clip((actions - A) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(actions - (A + t[:, None] * d), axis=1)




@pytest.fixture(scope="module")
def data() -> OfflineData:
    rng = np.random.default_rng(0)
    n = 2000
    label = rng.integers(0, 2, n)
    actions = np.where(label[:, None] == 1, B, A) + rng.normal(0, 0.03, (n, 2))
    return OfflineData.from_arrays(
        rng.uniform(-1, 1, (n, 2)),
        actions,
        label.astype(np.float32),
        rng.uniform(-1, 1, (n, 2)),
        np.ones(n, bool),
        np.zeros(n, bool),
        Bandit.observation_space,
        Bandit.action_space,
    )


@pytest.fixture(scope="module")
def cvae_path(data, tmp_path_factory) -> str:
    cvae = train_cvae(
        data,
        n_steps=1000,
        learning_rate=1e-3,
        hidden_sizes=(64, 64),
        seed=0,
        progress_bar=False,
        device="cpu",
    )
    path = tmp_path_factory.mktemp("plas") / "cvae.safetensors"
    cvae.save(path)
    return str(path)


@pytest.fixture(scope="module")
def test_obs() -> np.ndarray:
    return np.random.default_rng(1).uniform(-1, 1, (200, 2)).astype(np.float32)


@pytest.fixture(scope="module")
def bootstrapped_data(data) -> OfflineData:
    """The bandit's transitions with two thirds not terminal (a third truncated): the critic target bootstraps.

    The learning tests keep :func:`data`, where every step terminates and Q(s, a) = r.
    """
    kind = np.random.default_rng(2).integers(0, 3, len(data))  # 0 terminated, 1 truncated, 2 neither
    return OfflineData.from_arrays(
        data.observations,
        data.actions,
        data.rewards,
        data.next_observations,
        kind == 0,
        kind == 1,
        Bandit.observation_space,
        Bandit.action_space,
    )


def _decoded(env: LatentActionWrapper, model, obs: np.ndarray) -> np.ndarray:
    latents, _ = model.predict(obs, deterministic=True)
    with th.no_grad():
        return env.decoder(th.as_tensor(obs), th.as_tensor(latents)).numpy()


def test_in_support(cvae_path):
    """Every latent of the box decodes onto the data's hull, and most of the box onto a cluster.

    A continuous decoder cannot jump between two disjoint clusters, so a thin band of the box
    decodes between them; what it never does is leave the line they span.
    """
    cvae = ConditionalVAE.load(cvae_path)
    gen = th.Generator().manual_seed(0)
    z = (th.rand(20_000, cvae.latent_dim, generator=gen) * 2 - 1) * 2.0  # the box of max_latent_action=2
    obs = th.rand(20_000, 2, generator=gen) * 2 - 1
    with th.no_grad():
        actions = cvae.decode(obs, z).numpy()
    assert _distance_to_segment(actions).max() < 0.25
    assert np.quantile(_distance_to_segment(actions), 0.99) < 0.15
    near_cluster = np.minimum(np.linalg.norm(actions - A, axis=1), np.linalg.norm(actions - B, axis=1)) < 0.2
    assert near_cluster.mean() > 0.75


def test_policy_structure(cvae_path):
    env = LatentActionWrapper(Bandit(), cvae_path)
    model = TD3(LatentTD3Policy, env, policy_kwargs=env.policy_kwargs(), learning_starts=0)
    policy = model.policy
    assert isinstance(policy.critic, DecodingCritic) and isinstance(policy.critic_target, DecodingCritic)
    assert policy.actor.net_arch == [400, 300] and policy.critic_kwargs["net_arch"] == [400, 300]
    # Twin Q nets on (obs, decoded action): 2 + 2 inputs
    assert all(q[0].in_features == 4 for q in policy.critic.q_networks)
    cvae_params = {id(p) for p in policy.latent_decoder.parameters()}
    assert cvae_params and not any(p.requires_grad for p in policy.latent_decoder.parameters())
    for module in (policy.critic, policy.critic_target, policy.actor, policy.actor_target):
        assert not cvae_params & {id(p) for p in module.parameters()}
    for optimizer in (policy.actor.optimizer, policy.critic.optimizer):
        assert not cvae_params & {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert any(k.startswith("latent_decoder.cvae.decoder") for k in policy.state_dict())
    assert not any("cvae" in k for k in policy.critic.state_dict())


def test_decoding_critic_judges_decoded_actions(cvae_path):
    env = LatentActionWrapper(Bandit(), cvae_path)
    policy = TD3(LatentTD3Policy, env, policy_kwargs=env.policy_kwargs(**SMALL)).policy
    obs, scaled = th.rand(5, 2) * 2 - 1, th.rand(5, 4) * 2 - 1
    with th.no_grad():
        decoded = env.cvae.decode(obs, scaled * env.max_latent_action)  # unscaled from [-1, 1] to the latent box
        q1, q2 = policy.critic(obs, scaled)
        assert th.allclose(q1, policy.critic.q_networks[0](th.cat([obs, decoded], 1)), atol=1e-6)
        assert th.allclose(q2, policy.critic.q_networks[1](th.cat([obs, decoded], 1)), atol=1e-6)
        assert th.allclose(policy.critic.q1_forward(obs, scaled), q1)
        assert th.allclose(policy.critic.forward_env_actions(obs, decoded)[0], q1)


def test_actor_learning_rate_scale():
    """The actor's Adam steps with lr_scale * lr, and keeps doing so when SB3 resets the lr."""
    th.manual_seed(0)
    w1 = th.nn.Parameter(th.randn(3))
    w2 = th.nn.Parameter(w1.detach().clone())
    scaled = lr_scaled(th.optim.Adam)([w1], lr=1e-3, lr_scale=0.1)
    plain = th.optim.Adam([w2], lr=1e-4)
    for _ in range(3):
        for w, opt in ((w1, scaled), (w2, plain)):
            opt.zero_grad()
            (w**2).sum().backward()
            opt.step()
        scaled.param_groups[0]["lr"] = 1e-3  # what SB3's _update_learning_rate does
    assert th.allclose(w1, w2) and scaled.param_groups[0]["lr"] == 1e-3


def test_plas_defaults(cvae_path):
    env = LatentActionWrapper(Bandit(), cvae_path)
    model = PLAS("LatentTD3Policy", env, policy_kwargs=env.policy_kwargs())
    assert env.action_space.high.tolist() == [1.0] * 4  # the latent box: 1.0, half the reference code's 2.0
    assert (model.policy_delay, model.target_policy_noise, model.batch_size, model.tau, model.lmbda) == (
        1,
        0.0,
        100,
        0.005,
        0.75,
    )
    assert model.learning_rate == 1e-3 and model.actor.optimizer.lr_scale == 0.1
    with pytest.raises(TypeError, match="critic_input='decoded'"):
        PLAS(LatentTD3Policy, env, policy_kwargs={"critic_input": "latent"})


def _spy_regression_targets(forward):
    """Wrap a critic forward so every Q output records what the MSE loss regresses it to.

    With ``L = mean_b (q_b - y_b)^2`` (summed over the critics), ``dL/dq_b = 2 (q_b - y_b) / B``,
    so ``y = q - (B / 2) dL/dq``: the target the update actually used, read from its gradient.
    """
    targets: list[th.Tensor] = []

    def spy(obs, actions):
        qs = forward(obs, actions)
        for q in qs:
            q.register_hook(lambda grad, q=q: targets.append(q.detach() - grad * q.shape[0] / 2))
        return qs

    return spy, targets


@pytest.mark.parametrize("lmbda", [0.75, 0.3])
def test_critic_regresses_to_the_lambda_mixed_twin_target(bootstrapped_data, cvae_path, lmbda):
    """One PLAS update on a fixed batch: each critic regresses to
    ``r + gamma (1 - d) [lmbda min_i Q'_i + (1 - lmbda) max_i Q'_i](s', D(s', pi'(s')))``, by hand."""
    env = LatentActionWrapper(Bandit(), cvae_path)
    model = PLAS(LatentTD3Policy, env, lmbda=lmbda, gamma=0.9, policy_kwargs=env.policy_kwargs(**SMALL), seed=0)
    buffer = env.latent_buffer(bootstrapped_data, device="cpu")
    th.manual_seed(0)
    batch = buffer.sample(64)
    assert 10 < int((batch.dones == 0).sum()) < 54  # bootstrapped and terminal rows
    buffer.sample = lambda *args, **kwargs: batch
    model.replay_buffer = buffer
    model.set_logger(Logger(None, []))
    with th.no_grad():  # targets unlike the online nets, as after some training
        for p in (*model.critic_target.parameters(), *model.actor_target.parameters()):
            p.add_(0.3 * th.randn_like(p))

    def target(actor, critic, mix):
        with th.no_grad():
            s2 = batch.next_observations
            a2 = env.cvae.decode(s2, actor(s2) * env.max_latent_action)  # the decoder, not the critic's
            q = th.cat([q_net(th.cat([s2, a2], dim=1)) for q_net in critic.q_networks], dim=1)
            v = mix * q.min(dim=1, keepdim=True).values + (1 - mix) * q.max(dim=1, keepdim=True).values
            return batch.rewards + (1 - batch.dones) * 0.9 * v

    expected = target(model.actor_target, model.critic_target, lmbda)
    # the check can tell apart the online networks and another mix of the twins
    for other in (
        target(model.actor, model.critic_target, lmbda),
        target(model.actor_target, model.critic, lmbda),
        target(model.actor_target, model.critic_target, 1.0),
        target(model.actor_target, model.critic_target, 1 - lmbda),
    ):
        assert (other - expected).abs().max() > 1e-3
    model.critic.forward_env_actions, targets = _spy_regression_targets(model.critic.forward_env_actions)
    model.train(gradient_steps=1, batch_size=64)
    assert len(targets) == 2  # one per critic, both on the dataset's actions
    for y in targets:
        th.testing.assert_close(y, expected, atol=1e-5, rtol=1e-5)


def test_plas_needs_the_real_actions(data, cvae_path):
    env = LatentActionWrapper(Bandit(), cvae_path)
    model = PLAS(LatentTD3Policy, env, policy_kwargs=env.policy_kwargs(**SMALL))
    latents_only = data.to_replay_buffer(
        "cpu", actions=np.zeros((len(data), 4)), action_space=env.action_space
    )
    with pytest.raises(TypeError, match="latent_buffer"):
        train_offline(model, latents_only, n_gradient_steps=2, progress_bar=False)


@pytest.mark.parametrize("algo", ["plas", "td3-decoding-critic"])
def test_q_guided_choice(data, cvae_path, test_obs, algo):
    """PLAS picks the paying cluster B; BC (next test) lands between the clusters."""
    env = LatentActionWrapper(Bandit(), cvae_path)
    kwargs = {"learning_rate": 3e-3, "policy_kwargs": env.policy_kwargs(**SMALL), "seed": 0}
    if algo == "plas":
        model = PLAS(LatentTD3Policy, env, **kwargs)
    else:  # the stock path: TD3 unmodified, the policy class is ours
        model = TD3(LatentTD3Policy, env, batch_size=100, policy_delay=1, target_policy_noise=0.0, **kwargs)
    train_offline(model, env.latent_buffer(data, device="cpu"), n_gradient_steps=STEPS, progress_bar=False)
    decoded = _decoded(env, model, test_obs)
    assert np.linalg.norm(decoded - B, axis=1).max() < 0.25  # the clusters are 1.0 apart
    if algo == "plas":  # the critic learned the dataset's own actions: Q(s, B) ~ 1 > Q(s, A) ~ 0
        obs = th.as_tensor(test_obs)
        with th.no_grad():
            q_b = model.critic.forward_env_actions(obs, th.as_tensor(B, dtype=th.float32).expand(200, 2))[0]
            q_a = model.critic.forward_env_actions(obs, th.as_tensor(A, dtype=th.float32).expand(200, 2))[0]
        assert q_b.mean() > 0.8 and q_a.mean().abs() < 0.2


def test_bc_lands_between_the_clusters(data, test_obs):
    model = BC(
        "MlpPolicy", Bandit(), dataset=data, learning_rate=3e-3, batch_size=100, policy_kwargs=SMALL, seed=0
    )
    model.learn(STEPS)
    actions, _ = model.predict(test_obs, deterministic=True)
    to_cluster = np.minimum(np.linalg.norm(actions - A, axis=1), np.linalg.norm(actions - B, axis=1))
    assert np.median(to_cluster) > 0.35 and to_cluster.min() > 0.2  # the midpoint is 0.5 from both


def test_stock_td3_on_raw_actions_leaves_the_support(data, test_obs):
    model = TD3(
        "MlpPolicy",
        Bandit(),
        learning_rate=3e-3,
        batch_size=100,
        policy_delay=1,
        target_policy_noise=0.0,
        policy_kwargs=SMALL,
        seed=0,
    )
    train_offline(model, data, n_gradient_steps=STEPS, progress_bar=False)
    actions, _ = model.predict(test_obs, deterministic=True)
    assert np.median(_distance_to_segment(actions)) > 0.5


def test_plain_latent_critic(data, cvae_path, test_obs):
    """A critic on (s, z) rather than (s, decode(z)): it learns the data's rewards at the data's latents, and the
    actor, guided by it, picks the paying cluster B."""
    env = LatentActionWrapper(Bandit(), cvae_path)
    model = TD3(
        LatentTD3Policy,
        env,
        learning_rate=3e-3,
        batch_size=100,
        policy_delay=1,
        target_policy_noise=0.0,
        policy_kwargs={"critic_input": "latent", **SMALL},
        seed=0,
    )
    assert type(model.critic) is ContinuousCritic and model.critic.q_networks[0][0].in_features == 2 + 4
    buffer = env.latent_buffer(data, device="cpu")
    train_offline(model, buffer, n_gradient_steps=STEPS, progress_bar=False)
    batch = buffer.sample(1000)
    with th.no_grad():
        q = model.critic(batch.observations, batch.actions)[0].squeeze(1)
    paid = batch.rewards.squeeze(1) > 0.5
    assert q[paid].mean() > 0.8 and q[~paid].mean().abs() < 0.2  # Q(s, z) = r: every step terminates
    assert np.linalg.norm(_decoded(env, model, test_obs) - B, axis=1).max() < 0.25


@pytest.mark.parametrize("phi", [0.0, 0.1])
def test_save_load_identical_actions(data, cvae_path, test_obs, tmp_path, phi):
    env = LatentActionWrapper(Bandit(), cvae_path, phi=phi)
    model = PLAS(LatentTD3Policy, env, learning_rate=3e-3, policy_kwargs=env.policy_kwargs(**SMALL), seed=0)
    train_offline(model, env.latent_buffer(data, device="cpu"), n_gradient_steps=50, progress_bar=False)
    latents, _ = model.predict(test_obs, deterministic=True)

    model.save(tmp_path / "model.zip")
    reloaded = PLAS.load(tmp_path / "model.zip", device="cpu")
    np.testing.assert_array_equal(reloaded.predict(test_obs, deterministic=True)[0], latents)

    env.save_agent(tmp_path / "agent", model)
    agent = load_plas_agent(tmp_path / "agent")
    actions, state = agent.predict(test_obs)
    assert state is None and actions.shape == (200, 2)
    np.testing.assert_allclose(actions, _decoded(env, model, test_obs), atol=1e-6)
    single, _ = agent.predict(test_obs[0])
    np.testing.assert_allclose(single, actions[0], atol=1e-6)
    # The env action the wrapper would send is what the agent returns
    env.reset(seed=0)
    env._observe(test_obs[3])
    np.testing.assert_allclose(env.decode(latents[3]), actions[3], atol=1e-6)
    # load_plas is the one loader: without an env it gives the model alone, with one its latent env;
    # load_latent_model is a deprecated alias of it
    alone, none = load_plas(tmp_path / "model.zip", None, cvae_path, algorithm=PLAS, device="cpu")
    assert none is None
    np.testing.assert_array_equal(alone.predict(test_obs, deterministic=True)[0], latents)
    with pytest.warns(DeprecationWarning, match="load_plas"):
        old = load_latent_model(PLAS, tmp_path / "model.zip", cvae_path, env=env, device="cpu")
    assert old.get_env().envs[0].env is env  # an env already latent is taken as it is (under SB3's Monitor)
    np.testing.assert_array_equal(old.predict(test_obs, deterministic=True)[0], latents)


def test_agent_with_dict_observations(tmp_path):
    inner = gym.make("sb3_latent_test/DictPoint-v0")
    obs_dim = spaces.flatdim(inner.observation_space)
    ConditionalVAE(obs_dim, 2, hidden_sizes=(16,)).save(tmp_path / "cvae.safetensors")
    env = latent_env(inner, tmp_path / "cvae.safetensors")  # FlattenObservation under the wrapper
    model = TD3(LatentTD3Policy, env, policy_kwargs=env.policy_kwargs(**SMALL), seed=0)
    save_plas_agent(tmp_path / "agent", model, env.cvae, inner.action_space, inner.observation_space)
    agent = load_plas_agent(tmp_path / "agent")
    # saved from the env, the agent takes the raw Dict observations under the FlattenObservation too
    save_env_agent(tmp_path / "from_env", model, env)
    assert load_plas_agent(tmp_path / "from_env").observation_space == inner.observation_space

    raw_env = gym.make("sb3_latent_test/DictPoint-v0")
    raw_obs, _ = raw_env.reset(seed=5)
    flat_obs, _ = env.reset(seed=5)
    latent, _ = model.predict(flat_obs, deterministic=True)
    action, _ = agent.predict(raw_obs)
    np.testing.assert_allclose(action, env.decode(latent), atol=1e-6)
    raw_env.step(action)
    # a batch of Dict observations (one leading dimension on every entry) acts row by row
    raw_env.observation_space.seed(0)
    rows = [raw_env.observation_space.sample() for _ in range(3)]
    batch = {k: np.stack([r[k] for r in rows]) for k in ("achieved_goal", "desired_goal")}
    batch["observation"] = {k: np.stack([r["observation"][k] for r in rows]) for k in rows[0]["observation"]}
    actions, _ = agent.predict(batch)
    assert actions.shape == (3, 2)
    np.testing.assert_allclose(actions, np.stack([agent.predict(r)[0] for r in rows]), atol=1e-6)
    flat, single = agent._flatten(batch)
    assert not single
    np.testing.assert_array_equal(flat, np.stack([spaces.flatten(raw_env.observation_space, r) for r in rows]).astype(np.float32))


def test_with_observation_normalisation(data, cvae_path, test_obs, tmp_path):
    """The data layer's normalising features extractor composes with the latent policy and the artifact."""
    env = LatentActionWrapper(Bandit(), cvae_path)
    model = PLAS(
        LatentTD3Policy, env, policy_kwargs=env.policy_kwargs(**data.normalization_policy_kwargs(**SMALL))
    )
    train_offline(model, env.latent_buffer(data, device="cpu"), n_gradient_steps=10, progress_bar=False)
    env.save_agent(tmp_path / "agent", model)
    actions, _ = load_plas_agent(tmp_path / "agent").predict(test_obs)
    np.testing.assert_allclose(actions, _decoded(env, model, test_obs), atol=1e-6)
