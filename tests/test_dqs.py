"""DQS / Diffusion-QL / Diffusion-BC (sb3_latent.dqs) on tiny nets and a contextual bandit."""

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

import sb3_latent.dqs.dqs as dqs_module
from sb3_latent.dqs import DQS, CriticDivergenceError, DiffusionBC, DiffusionPolicy, DiffusionQL
from sb3_latent.dqs.dqs import dqs_actor_loss
from sb3_latent.models.diffusion import GaussianDiffusion
from tests.conftest import Bandit, attach, bandit_data, bootstrapped_bandit_data

TINY = {"net_arch": [32, 32], "critic_net_arch": [32, 32]}




def flat_params(module):
    return th.cat([p.detach().flatten() for p in module.parameters()]).clone()


@pytest.fixture(scope="module")
def data():
    return bandit_data()


# -- acting ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("selection", ["softmax", "argmax"])
def test_predict_shapes_single_and_vectorised(data, selection):
    model = DQS(
        "DiffusionPolicy",
        Bandit(),
        dataset=data,
        n_action_candidates=7,
        candidate_selection=selection,
        policy_kwargs=TINY,
        seed=0,
    )
    action, _ = model.predict(data.observations[0])
    assert action.shape == (2,)
    actions, _ = model.predict(data.observations[:5])
    assert actions.shape == (5, 2)
    assert np.all(np.abs(actions) <= 2.0)  # unscaled from [-1, 1] to the env's bounds
    assert model.policy.sample_candidates(th.as_tensor(data.observations[:3])).shape == (3, 7, 2)


def test_deterministic_predict_repeats_and_leaves_the_global_rng_alone(data):
    model = DQS("DiffusionPolicy", Bandit(), dataset=data, n_action_candidates=4, policy_kwargs=TINY, seed=0)
    obs = data.observations[:8]
    state = th.get_rng_state()
    first, _ = model.predict(obs, deterministic=True)
    assert th.equal(th.get_rng_state(), state)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], first)
    assert not np.array_equal(model.predict(obs)[0], model.predict(obs)[0])


def test_deterministic_noise_is_a_function_of_each_observation_not_of_its_place_in_the_batch(data):
    # One noise for every state (a generator re-seeded per call) makes a one-candidate policy a
    # biased one: each observation gets its own noise, the same wherever it comes in a batch.
    model = DQS("DiffusionPolicy", Bandit(), dataset=data, n_action_candidates=1, policy_kwargs=TINY, seed=0)
    obs = data.observations[:200]
    actions = model.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(model.predict(obs[::-1], deterministic=True)[0], actions[::-1])
    np.testing.assert_array_equal(model.predict(obs[7], deterministic=True)[0], actions[7])
    noise, selection = model.policy.deterministic_noise(th.as_tensor(obs))
    assert noise.shape == (200, 1, model.policy.n_diffusion_steps, 2) and selection.shape == (200, 1)
    first = noise[:, 0, 0].numpy()  # the initial noise of the chain, one row per observation
    assert abs(first.mean()) < 0.2 and 0.85 < first.std() < 1.15  # N(0, 1) across observations
    assert len(np.unique(first[:, 0])) == 200 and (selection > 0).all()
    model.policy.deterministic_seed = 1
    assert not np.array_equal(model.predict(obs, deterministic=True)[0], actions)


def test_argmax_picks_the_best_candidate(data):
    model = DQS(
        "DiffusionPolicy",
        Bandit(),
        dataset=data,
        n_action_candidates=16,
        candidate_selection="argmax",
        policy_kwargs=TINY,
        seed=0,
    )
    policy = model.policy
    obs = th.as_tensor(data.observations[:4])
    th.manual_seed(1)
    chosen = policy._predict(obs)
    th.manual_seed(1)
    candidates = policy.sample_candidates(obs)  # the same draws
    s = policy.obs_normalizer(obs).repeat_interleave(16, dim=0)
    q = policy.critic_target.q_min(s, candidates.reshape(-1, 2)).view(4, 16)
    assert th.allclose(chosen, candidates[th.arange(4), q.argmax(dim=1)])


def test_deterministic_acting_draws_the_deterministic_candidates(data):
    model = DQS("DiffusionPolicy", Bandit(), dataset=data, n_action_candidates=8, policy_kwargs=TINY, seed=0)
    obs = th.as_tensor(data.observations[:5])
    with th.no_grad():
        chosen = model.policy._predict(obs, deterministic=True)
        candidates = model.policy.sample_candidates(obs, deterministic=True)  # re-seeded: the same draws
    assert candidates.shape == (5, 8, 2)
    assert all((candidates[i] == chosen[i]).all(dim=1).any() for i in range(5))


def test_observations_and_rewards_are_normalised_from_the_dataset(data):
    model = DQS("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY)
    assert np.allclose(model.policy.obs_normalizer.mean.numpy(), data.obs_mean)
    assert np.allclose(model.policy.obs_normalizer.std.numpy(), data.obs_std)
    assert model.reward_scale_ == pytest.approx(1000.0)  # returns span [0, 1]
    raw = DQS(
        "DiffusionPolicy",
        Bandit(),
        dataset=data,
        policy_kwargs=TINY,
        normalize_observations=False,
        reward_scale=2.0,
    )
    assert np.allclose(raw.policy.obs_normalizer.std.numpy(), 1.0) and raw.reward_scale_ == 2.0


# -- the update -------------------------------------------------------------------------------------
def spy_actor_calls(model):
    calls = []

    def hook(module, args, output):
        calls.append((args[1] if isinstance(args[1], int) else "random", args[0].detach().clone()))

    model.actor.register_forward_hook(hook)
    ema_calls = []
    model.ema_actor.register_forward_hook(lambda m, args, out: ema_calls.append(args[1]))
    return calls, ema_calls


def spy_batches(model):
    batches, sample = [], model.replay_buffer.sample

    def spy(*args, **kwargs):
        batches.append(sample(*args, **kwargs))
        return batches[-1]

    model.replay_buffer.sample = spy
    return batches


@pytest.mark.parametrize(
    "q_guidance, actor_labels",
    [
        ("late", ["random", 2, 1]),  # BC, then x_2 denoised 2 -> 1 -> 0 (cosine: level 0 is clean)
        ("late_as_published", ["random", 1]),  # one step, labelled one level too low
        ("full", ["random", 4, 3, 2, 1, 0]),  # the whole chain from noise
        ("none", ["random"]),
    ],
)
def test_q_guided_chain_labels_and_noise_level(data, q_guidance, actor_labels):
    model = attach(
        DQS(
            "DiffusionPolicy",
            Bandit(),
            dataset=data,
            q_guidance=q_guidance,
            batch_size=512,
            n_action_candidates=2,
            policy_kwargs=TINY,
            seed=0,
        ),
        data,
    )
    calls, ema_calls = spy_actor_calls(model)
    batches = spy_batches(model)
    model.train(1, batch_size=512)
    assert [t for t, _ in calls] == actor_labels
    assert ema_calls == [4, 3, 2, 1, 0]  # the critic target: full chain of the EMA denoiser at s'
    if q_guidance.startswith("late"):
        # The first Q-guided call sees the dataset action noised to level n = int(0.4 * 5) = 2.
        x_n, a = calls[1][1], batches[0].actions
        alpha, sigma = model.diffusion._alpha[2], model.diffusion._sigma[2]
        residual = (x_n - alpha * a) / sigma
        assert abs(residual.mean().item()) < 0.1 and abs(residual.std().item() - 1.0) < 0.1
    if q_guidance == "full":
        assert abs(calls[1][1].std().item() - 1.0) < 0.1  # starts from N(0, I)


@pytest.mark.parametrize(
    "kwargs, actor_labels",
    [
        ({"late_final_step": True}, ["random", 2, 1, 0]),  # the 0 -> clean step kept on request
        ({"schedule": "vp"}, ["random", 2, 1, 0]),  # vp's level 0 is noisy (sigma_0 = 0.44): kept
        ({"late_fraction": 0.1}, ["random", 0]),  # n = 0: the final step is the only one
    ],
)
def test_late_chain_keeps_the_final_step_where_it_matters(data, kwargs, actor_labels):
    model = attach(DQS("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY, seed=0, **kwargs), data)
    calls, _ = spy_actor_calls(model)
    model.train(1, batch_size=64)
    assert [t for t, _ in calls] == actor_labels


def test_late_chain_without_the_final_step_gives_the_same_q_gradient(data):
    """The cosine schedule's 0 -> clean step moves x0 by sigma_0 * eps_theta (about 0.006) only:
    dropping it leaves x0 within that bound and the actor's Q-loss gradient pointing the same way."""
    grads, x0s = [], []
    for final_step in (True, False):
        model = attach(
            DQS("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY, seed=0, late_final_step=final_step),
            data,
        )
        batch = model.replay_buffer.sample(256)
        th.manual_seed(1)  # the same noise for both chains: the 0 -> clean step draws none
        x0 = model._q_guided_action(batch.observations, batch.actions)
        q_loss = -model.critic(batch.observations, x0)[0].mean()
        model.actor.zero_grad()
        q_loss.backward()
        grads.append(th.cat([p.grad.flatten() for p in model.actor.parameters()]))
        x0s.append(x0.detach())
    sigma_0 = model.diffusion._sigma[0]
    eps = model.actor(x0s[1], 0, batch.observations).detach()
    assert (x0s[0] - x0s[1]).abs().max() <= sigma_0 * eps.abs().max() + 1e-5
    assert (x0s[0] - x0s[1]).abs().max() > 0  # a real step was dropped, not a no-op
    assert th.nn.functional.cosine_similarity(grads[0], grads[1], dim=0) > 0.99


# -- the actor loss: L_bc + eta * L_q, L_q normalised by the other critic -----------------------------------
#: twin-critic values for a batch of 3: Q_0 = (1, 3, -1), Q_1 = (-2, 4, 7)
Q = th.tensor([[[1.0], [3.0], [-1.0]], [[-2.0], [4.0], [7.0]]])
#: L_q by hand: -mean(Q_i) / mean|Q_j|; no swap: (i, j) = (0, 1): -1 / (13 / 3); swap: -3 / (5 / 3)
L_Q = {False: -3.0 / 13.0, True: -9.0 / 5.0}


@pytest.mark.parametrize("swap", [False, True])
@pytest.mark.parametrize("eta", [0.0, 0.3, 2.5])
def test_actor_loss_by_hand(eta, swap):
    bc = th.tensor(0.7, requires_grad=True)
    q = Q.clone().requires_grad_(True)
    actor_loss, q_loss = dqs_actor_loss(bc, q, eta, swap)
    assert q_loss.item() == pytest.approx(L_Q[swap], rel=1e-6)
    assert actor_loss.item() == pytest.approx(0.7 + eta * L_Q[swap], rel=1e-6)
    actor_loss.backward()
    assert bc.grad.item() == 1.0
    i, j = (1, 0) if swap else (0, 1)
    other_abs_mean = Q[j].abs().mean().item()
    # d/dQ_i = -eta / (batch * mean|Q_j|); the normaliser is detached: no gradient to Q_j
    th.testing.assert_close(q.grad[i], th.full((3, 1), -eta / (3 * other_abs_mean)))
    th.testing.assert_close(q.grad[j], th.zeros(3, 1))


def _spy_actor_loss(monkeypatch):
    """Records (bc_loss, q, eta, swap, actor_loss, q_loss) of every call the train step makes."""
    calls = []

    def spy(bc_loss, q, eta, swap):
        actor_loss, q_loss = dqs_actor_loss(bc_loss, q, eta, swap)
        calls.append((bc_loss.item(), q.detach().clone(), eta, swap, actor_loss.item(), q_loss.item()))
        return actor_loss, q_loss

    monkeypatch.setattr(dqs_module, "dqs_actor_loss", spy)
    return calls


def _dqs(data, eta):
    return attach(
        DQS("DiffusionPolicy", Bandit(), dataset=data, eta=eta, grad_norm=None, n_action_candidates=2,
            policy_kwargs=TINY, seed=0),
        data,
    )  # fmt: skip


@pytest.mark.parametrize("eta", [0.0, 0.5, 4.0])
def test_train_step_actor_loss_is_bc_plus_eta_times_the_normalised_q_term(data, eta, monkeypatch):
    calls = _spy_actor_loss(monkeypatch)
    model = _dqs(data, eta)
    # numpy's global RNG draws only the critic order in a step (minibatches and noise come from torch)
    np.random.seed(3)
    swaps = [np.random.random() >= 0.5 for _ in range(12)]
    assert set(swaps) == {False, True}
    np.random.seed(3)
    model.train(12, batch_size=64)
    assert [c[3] for c in calls] == swaps and {c[2] for c in calls} == {eta}
    for bc, q, _, swap, actor_loss, q_loss in calls:
        i, j = (1, 0) if swap else (0, 1)
        by_hand = -q[i].mean().item() / q[j].abs().mean().item()
        assert q_loss == pytest.approx(by_hand, rel=1e-5)
        assert actor_loss == pytest.approx(bc + eta * by_hand, rel=1e-5, abs=1e-6)
    logged = model.logger.name_to_value
    assert logged["train/bc_loss"] == pytest.approx(np.mean([c[0] for c in calls]), rel=1e-5)
    assert logged["train/actor_q_loss"] == pytest.approx(np.mean([c[5] for c in calls]), rel=1e-5)


def test_the_q_term_enters_the_actor_gradient_times_eta(data):
    """With the same seeds, the actor's first gradient is g_bc + eta * g_q: linear in eta."""
    grads = {}
    for eta in (0.0, 1.0, 3.0):
        model = _dqs(data, eta)
        step = model.actor.optimizer.step

        def record(*args, eta=eta, model=model, step=step, **kwargs):
            grads.setdefault(eta, th.cat([p.grad.flatten() for p in model.actor.parameters()]).clone())
            return step(*args, **kwargs)

        model.actor.optimizer.step = record
        th.manual_seed(0)
        np.random.seed(0)
        model.train(1, batch_size=64)
    g_q = grads[1.0] - grads[0.0]
    assert g_q.norm() > 1e-3 * grads[0.0].norm()  # the Q term moves the actor
    th.testing.assert_close(grads[3.0] - grads[0.0], 3.0 * g_q, rtol=1e-4, atol=1e-6)


def test_target_update_defaults_follow_the_variant(data):
    assert DQS("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY).target_update == "polyak"
    published = DQS(
        "DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY, q_guidance="late_as_published"
    )
    assert published.target_update == "as_published"
    ql = DiffusionQL("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY)
    assert (ql.q_guidance, ql.policy.schedule, ql.policy.critic_layer_norm) == ("full", "vp", False)
    bc = DiffusionBC("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY)
    assert bc.q_guidance == "none" and not bc.train_critic


def test_diffusion_ql_acts_with_the_online_denoiser_at_a_constant_rate_as_its_code(data, tmp_path):
    """Diffusion-QL's code: lr_decay off by default, actions drawn by the online actor (the EMA
    copy only draws the target's a'). DQS's own defaults stay: cosine decay, EMA acting."""
    ql = attach(DiffusionQL("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY, seed=0), data)
    dqs = attach(DQS("DiffusionPolicy", Bandit(), dataset=data, policy_kwargs=TINY, seed=0), data)
    assert ql.policy.acting_denoiser is ql.actor and dqs.policy.acting_denoiser is dqs.ema_actor
    for model in (ql, dqs):
        model._total_timesteps = 100
        model.num_timesteps = 50  # half-way: the cosine schedule is at half the rate
        model.train(1, batch_size=64)
    assert ql.actor.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    assert dqs.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1.5e-4, rel=0.05)
    # The online denoiser really acts: perturbing the EMA copy leaves the actions unchanged.
    obs = np.zeros((4, 2), np.float32)
    before = ql.predict(obs, deterministic=True)[0]
    with th.no_grad():
        for p in ql.ema_actor.parameters():
            p.add_(1.0)
    assert np.array_equal(ql.predict(obs, deterministic=True)[0], before)
    ql.save(tmp_path / "ql.zip")
    assert DiffusionQL.load(tmp_path / "ql.zip").policy.act_with_ema is False


def test_ema_and_target_updates_after_k_steps(data):
    model = attach(
        DQS(
            "DiffusionPolicy",
            Bandit(),
            dataset=data,
            ema_decay=0.5,
            ema_start=2,
            ema_interval=2,
            tau=0.1,
            n_action_candidates=2,
            policy_kwargs=TINY,
            seed=0,
        ),
        data,
    )
    ema, target = flat_params(model.ema_actor), flat_params(model.critic_target)
    assert th.equal(ema, flat_params(model.actor)) and th.equal(target, flat_params(model.critic))
    for step in range(6):
        model.train(1, batch_size=32)
        actor, critic = flat_params(model.actor), flat_params(model.critic)
        if step >= 2 and step % 2 == 0:
            ema = 0.5 * ema + 0.5 * actor
        target = 0.9 * target + 0.1 * critic
        assert th.allclose(flat_params(model.ema_actor), ema, atol=1e-6), step
        assert th.allclose(flat_params(model.critic_target), target, atol=1e-6), step
    assert model._n_updates == 6


def test_as_published_target_update(data):
    model = attach(
        DQS(
            "DiffusionPolicy",
            Bandit(),
            dataset=data,
            q_guidance="late_as_published",
            ema_interval=3,
            n_action_candidates=2,
            policy_kwargs=TINY,
            seed=0,
        ),
        data,
    )
    target = flat_params(model.critic_target)
    for step in range(4):
        model.train(1, batch_size=32)
        if step % 3 == 0:
            target = 0.995 * flat_params(model.critic) + 0.005 * target
        assert th.allclose(flat_params(model.critic_target), target, atol=1e-6), step


class RecordLR(BaseCallback):
    def __init__(self):
        super().__init__()
        self.lrs = []

    def _on_step(self):
        self.lrs.append(
            (
                self.model.actor.optimizer.param_groups[0]["lr"],
                self.model.critic.optimizer.param_groups[0]["lr"],
            )
        )
        return True


@pytest.mark.parametrize("log_interval", [1, 5])
def test_cosine_lr_is_exact_per_gradient_step(data, log_interval):
    steps, lr0 = 10, 1e-3
    opt = th.optim.SGD([th.zeros(1, requires_grad=True)], lr=lr0)
    reference_schedule = th.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    reference = []
    for _ in range(steps):
        reference.append(reference_schedule.get_last_lr()[0])
        opt.step()
        reference_schedule.step()
    model = DQS(
        "DiffusionPolicy",
        Bandit(),
        dataset=data,
        learning_rate=lr0,
        critic_learning_rate=2 * lr0,
        batch_size=16,
        n_action_candidates=2,
        policy_kwargs=TINY,
        seed=0,
    )
    recorder = RecordLR()
    model.learn(steps, callback=recorder, log_interval=log_interval)
    # train() runs chunks of log_interval steps; the callback sees the lr of each chunk's last step.
    for k in range(log_interval - 1, steps, log_interval):
        actor_lr, critic_lr = recorder.lrs[k]
        assert actor_lr == pytest.approx(reference[k], rel=1e-6, abs=1e-12)
        assert critic_lr == pytest.approx(2 * reference[k], rel=1e-6, abs=1e-12)


def test_logs_and_divergence_guard(data):
    model = attach(
        DQS("DiffusionPolicy", Bandit(), dataset=data, n_action_candidates=2, policy_kwargs=TINY, seed=0),
        data,
    )
    model.train(3, batch_size=32)
    logged = model.logger.name_to_value
    for key in (
        "bc_loss",
        "q_loss",
        "actor_q_loss",
        "mean_q",
        "actor_grad_norm",
        "max_abs_q",
        "learning_rate",
    ):
        assert np.isfinite(logged[f"train/{key}"]), key
    assert model.q_bound_ == pytest.approx(10 * 1000 / (1 - 0.99))
    model.q_bound_ = 1e-6
    with pytest.raises(CriticDivergenceError, match="diverged"):
        model.train(1, batch_size=32)
    with th.no_grad():
        model.critic.weights[-1].fill_(float("nan"))
    model.q_bound_ = 1e9
    with pytest.raises(CriticDivergenceError):
        model.train(1, batch_size=32)


def test_train_needs_dataset_statistics(data):
    model = DQS("DiffusionPolicy", Bandit(), policy_kwargs=TINY)
    with pytest.raises(RuntimeError, match="set_dataset"):
        attach(model, data).train(1, batch_size=8)


def test_max_q_backup_runs(data):
    model = attach(
        DQS(
            "DiffusionPolicy",
            Bandit(),
            dataset=data,
            max_q_backup=True,
            n_backup_samples=3,
            n_action_candidates=2,
            policy_kwargs=TINY,
            seed=0,
        ),
        data,
    )
    model.train(2, batch_size=16)
    assert np.isfinite(model.logger.name_to_value["train/q_loss"])


@pytest.mark.parametrize("max_q_backup", [False, True])
def test_critic_regresses_to_the_ema_chain_target(max_q_backup):
    """One update on a fixed batch: each critic regresses to ``r' + gamma (1 - d) V'(s')``, rebuilt by hand.

    ``r' = r * reward_scale + reward_shift``; ``V'(s') = min_i Q'_i(s', a')`` with a' one draw of the
    EMA denoiser's full chain at the z-scored s'; with the max-Q backup (Diffusion-QL)
    ``V'(s') = min_i max_j Q'_i(s', a'_j)`` over ``n_backup_samples`` draws.
    """
    data = bootstrapped_bandit_data()
    k = 4
    model = attach(
        DQS(
            "DiffusionPolicy",
            Bandit(),
            dataset=data,
            gamma=0.9,
            reward_scale=2.0,
            reward_shift=-0.5,
            max_q_backup=max_q_backup,
            n_backup_samples=k,
            n_action_candidates=2,
            ema_start=10**6,
            policy_kwargs=TINY,
            seed=0,
        ),
        data,
    )
    th.manual_seed(0)
    batch = model.replay_buffer.sample(64)
    assert 10 < int((batch.dones == 0).sum()) < 54  # bootstrapped and terminal rows
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    with th.no_grad():  # EMA denoiser and target critics unlike the online nets, as after some training
        for p in (*model.ema_actor.parameters(), *model.critic_target.parameters()):
            p.add_(0.3 * th.randn_like(p))
        if max_q_backup:  # Q'_2(s, a) = Q'_1(s, -a): the twins cross, so min-of-max and max-of-min differ
            target_critic = model.critic_target
            for p in (*target_critic.weights, *target_critic.biases, *target_critic.ln_weights, *target_critic.ln_biases):
                p[1] = p[0]
            target_critic.weights[0][1, :, 2:] *= -1  # inputs: (s, a), 2 + 2
    # the networks as the update sees them (it moves them afterwards)
    ema_actor, critic, critic_target = (copy.deepcopy(m) for m in (model.ema_actor, model.critic, model.critic_target))

    draws, sample = [], model.diffusion.sample

    def spy_sample(eps_model, s, *args, **kwargs):
        state = th.get_rng_state()
        out = sample(eps_model, s, *args, **kwargs)
        draws.append((eps_model, s.detach().clone(), args, kwargs, state, out.detach().clone()))
        return out

    model.diffusion.sample = spy_sample
    targets = []

    def on_critic(module, args, q):  # y = q - (B / 2) dL/dq for L = sum_i mean_b (q_ib - y_b)^2
        if q.requires_grad and th.equal(args[1], batch.actions):
            q.register_hook(lambda grad: targets.append(q.detach() - grad * q.shape[1] / 2))

    model.critic.register_forward_hook(on_critic)
    model.train(1, batch_size=64)

    # The one full chain drawn in the update (q_guidance "late" draws no other) is the EMA denoiser's at z-scored s'
    assert len(draws) == 1
    eps_model, s_next, args, kwargs, state, a_next = draws[0]
    assert eps_model is model.ema_actor
    mean, std = data.obs_mean, data.obs_std
    th.testing.assert_close(s_next, (batch.next_observations - th.as_tensor(mean)) / th.as_tensor(std))
    th.set_rng_state(state)  # the same draw from a fresh sampler: initial noise N(0, I), no other settings
    fresh = GaussianDiffusion(model.policy.n_diffusion_steps, model.policy.schedule)
    with th.no_grad():
        redrawn = fresh.sample(ema_actor, s_next, n_candidates=k if max_q_backup else None)
    th.testing.assert_close(a_next, redrawn)
    assert a_next.shape == ((64, k, 2) if max_q_backup else (64, 2))

    def target(critic):
        with th.no_grad():
            if max_q_backup:  # (draws, critics, B, 1): max over the draws per critic, then min over the critics
                q = th.stack([critic(s_next, a_next[:, j]) for j in range(k)])
                v = q.amax(dim=0).amin(dim=0)
            else:
                v = critic(s_next, a_next).amin(dim=0)
            return (batch.rewards * 2.0 - 0.5) + (1 - batch.dones) * 0.9 * v

    expected = target(critic_target)
    assert (target(critic) - expected).abs().max() > 1e-3  # tells the target critics from the online ones
    if max_q_backup:  # and min-over-critics-of-max from max-of-min
        q = th.stack([critic_target(s_next, a_next[:, j]) for j in range(k)]).detach()
        swapped = (batch.rewards * 2.0 - 0.5) + (1 - batch.dones) * 0.9 * q.amin(dim=1).amax(dim=0)
        assert (swapped - expected).abs().max() > 1e-3
    assert len(targets) == 1  # the critic's call on the dataset's actions
    y = targets[0]
    assert y.shape == (2, 64, 1)
    for i in range(2):
        th.testing.assert_close(y[i], expected, atol=1e-4, rtol=1e-5)


# -- behaviour --------------------------------------------------------------------------------------
def mode_fractions(model, data, n=1000):
    """Fractions of (EMA) denoiser samples, one per context: in the rewarded half-space, near each mode."""
    th.manual_seed(123)
    samples = model.policy.sample_candidates(th.as_tensor(data.observations[:n]), n_candidates=1)[:, 0]
    better_half = (samples.sum(dim=1) > 0).float().mean().item()
    near_better = ((samples - 0.6).norm(dim=1) < 0.3).float().mean().item()  # scaled mode at +0.6
    near_worse = ((samples + 0.6).norm(dim=1) < 0.3).float().mean().item()
    return better_half, near_better, near_worse


def test_dqs_moves_samples_to_the_better_mode_while_diffusion_bc_keeps_both(data):
    common = {
        "batch_size": 256,
        "learning_rate": 1e-2,
        "critic_learning_rate": 3e-3,
        "ema_start": 0,
        "ema_decay": 0.9,
        "ema_interval": 1,
        "action_noise_scale": 1.0,
        "n_action_candidates": 1,
        "policy_kwargs": {"net_arch": [64, 64], "critic_net_arch": [64, 64]},
        "seed": 0,
    }
    bc = DiffusionBC("DiffusionPolicy", Bandit(), dataset=data, **common).learn(300)
    dqs = DQS("DiffusionPolicy", Bandit(), dataset=data, **common).learn(300)
    bc_half, bc_better, bc_worse = mode_fractions(bc, data)
    dqs_half, dqs_better, dqs_worse = mode_fractions(dqs, data)
    assert 0.35 < bc_half < 0.65 and bc_better > 0.1 and bc_worse > 0.1, (bc_half, bc_better, bc_worse)
    assert dqs_half > 0.8 and dqs_worse < 0.05 and dqs_better > 1.5 * bc_better, (
        dqs_half,
        dqs_better,
        dqs_worse,
    )


# -- save / load ------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [DQS, DiffusionQL, DiffusionBC])
def test_save_load_gives_identical_actions(data, tmp_path, cls):
    model = cls(
        "DiffusionPolicy",
        Bandit(),
        dataset=data,
        n_action_candidates=5,
        batch_size=32,
        ema_start=0,
        policy_kwargs=TINY,
        seed=0,
    )
    model.learn(4)
    model.save(tmp_path / "model")
    loaded = cls.load(tmp_path / "model", device="cpu")
    assert isinstance(loaded.policy, DiffusionPolicy) and loaded.dataset is None
    for name in ("ema_actor", "critic_target", "obs_normalizer"):
        a, b = getattr(model.policy, name).state_dict(), getattr(loaded.policy, name).state_dict()
        assert all(th.equal(a[k], b[k]) for k in a), name
    assert (loaded.reward_scale_, loaded.q_bound_, loaded.q_guidance) == (
        model.reward_scale_,
        model.q_bound_,
        model.q_guidance,
    )
    obs = data.observations[:6]
    th.manual_seed(7)
    expected, _ = model.predict(obs)
    th.manual_seed(7)
    actions, _ = loaded.predict(obs)
    np.testing.assert_array_equal(actions, expected)
    # Training continues from the loaded state (optimizer states, step counter, statistics).
    loaded.set_env(Bandit())
    loaded.learn(2, dataset=data, reset_num_timesteps=False)
    assert loaded._n_updates == 6
