"""The fused twin critic (one batched GEMM per layer, the CUDA default) against the loop of F.linear, on the CPU."""

from __future__ import annotations

import pytest
import torch as th

from sb3_latent.dqs.policies import TwinCritic

OBS_DIM, ACT_DIM = 17, 6  # HalfCheetah


def _pair(layer_norm: bool, n_critics: int = 2, hidden=(256, 256, 256)) -> tuple[TwinCritic, TwinCritic]:
    th.manual_seed(0)
    loop = TwinCritic(OBS_DIM, ACT_DIM, hidden, layer_norm=layer_norm, n_critics=n_critics, fused=False)
    if layer_norm:  # LayerNorm weights away from their (1, 0) initialisation: the affine part counts too
        with th.no_grad():
            for p in [*loop.ln_weights, *loop.ln_biases]:
                p.uniform_(0.5, 1.5)
    fused = TwinCritic(OBS_DIM, ACT_DIM, hidden, layer_norm=layer_norm, n_critics=n_critics, fused=True)
    fused.load_state_dict(loop.state_dict())
    return loop, fused


def _values_and_grads(critic: TwinCritic, obs: th.Tensor, act: th.Tensor, weights: th.Tensor):
    obs, act = obs.clone().requires_grad_(True), act.clone().requires_grad_(True)
    q = critic(obs, act)
    (q * weights).sum().backward()
    return q.detach(), {name: p.grad for name, p in critic.named_parameters()}, obs.grad, act.grad


@pytest.mark.parametrize("layer_norm", [True, False], ids=["layer_norm", "mish"])
@pytest.mark.parametrize("n_critics", [2, 3])
def test_fused_and_loop_critics_give_the_same_values_and_gradients(layer_norm, n_critics):
    loop, fused = _pair(layer_norm, n_critics)
    th.manual_seed(1)
    obs, act = th.randn(256, OBS_DIM), th.rand(256, ACT_DIM) * 2 - 1
    weights = th.randn(n_critics, 256, 1)  # a different loss weight per critic and row
    q_loop, g_loop, obs_loop, act_loop = _values_and_grads(loop, obs, act, weights)
    q_fused, g_fused, obs_fused, act_fused = _values_and_grads(fused, obs, act, weights)

    assert q_loop.shape == (n_critics, 256, 1)
    assert not th.allclose(q_loop[0], q_loop[1])  # the critics are distinct networks
    th.testing.assert_close(q_fused, q_loop, rtol=1e-5, atol=1e-5)
    assert g_fused.keys() == g_loop.keys() and len(g_loop) == (14 if layer_norm else 8)
    for name in g_loop:
        assert g_loop[name].abs().max() > 0, name
        th.testing.assert_close(g_fused[name], g_loop[name], rtol=1e-4, atol=1e-5, msg=name)
    th.testing.assert_close(obs_fused, obs_loop, rtol=1e-4, atol=1e-6)
    th.testing.assert_close(act_fused, act_loop, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("fused, calls", [(True, 4), (False, 0), (None, 0)])
def test_each_setting_takes_its_own_path_on_the_cpu(fused, calls, monkeypatch):
    """fused=True runs one baddbmm per layer (3 hidden + output); the loop and the CPU default run none."""
    seen = []
    baddbmm = th.baddbmm
    monkeypatch.setattr(th, "baddbmm", lambda *a, **k: seen.append(1) or baddbmm(*a, **k))
    critic = TwinCritic(OBS_DIM, ACT_DIM, fused=fused)
    assert critic(th.randn(8, OBS_DIM), th.randn(8, ACT_DIM)).shape == (2, 8, 1)
    assert len(seen) == calls


def test_q_min_is_the_same_on_both_paths():
    loop, fused = _pair(layer_norm=True)
    obs, act = th.randn(64, OBS_DIM), th.rand(64, ACT_DIM) * 2 - 1
    th.testing.assert_close(fused.q_min(obs, act), loop.q_min(obs, act), rtol=1e-5, atol=1e-5)
    th.testing.assert_close(loop.q_min(obs, act), loop(obs, act).amin(dim=0))


def test_dqs_trains_alike_on_both_paths():
    """A few DQS gradient steps from the same seed move the critic alike, fused or not.

    The critic learns by SGD here: its updates are proportional to the gradients, so a path that
    differed by a tenth of a percent would show (Adam's normalised first steps would hide it).
    """
    import numpy as np
    from gymnasium import spaces

    from sb3_latent.data import OfflineData
    from sb3_latent.dqs import DQS

    rng = np.random.default_rng(0)
    n = 400
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    ends = np.arange(n) % 50 == 49
    data = OfflineData.from_arrays(obs, rng.uniform(-1, 1, (n, 2)), rng.normal(size=n), np.roll(obs, -1, 0),
                                   np.zeros(n, bool), ends, spaces.Box(-np.inf, np.inf, (3,), np.float32),
                                   spaces.Box(-1, 1, (2,), np.float32))  # fmt: skip
    env = data.spaces_env()

    def model(**policy_kwargs) -> DQS:
        policy_kwargs = {"net_arch": [32, 32], "critic_net_arch": [32, 32], "critic_optimizer_class": th.optim.SGD,
                         **policy_kwargs}  # fmt: skip
        return DQS(env=env, dataset=data, batch_size=32, seed=0, device="cpu", n_action_candidates=2,
                   learning_rate=0.05, policy_kwargs=policy_kwargs)  # fmt: skip

    start = {k: v.clone() for k, v in model().critic.state_dict().items()}
    moves = []
    for fused in (False, True):
        dqs = model(fused_critic=fused)
        assert dqs.critic.fused is fused
        dqs.learn(5)
        moves.append({k: v - start[k] for k, v in dqs.critic.state_dict().items()})
    for name, move in moves[0].items():
        assert move.abs().max() > 1e-4, f"{name} did not train"
        assert (moves[1][name] - move).abs().max() <= 1e-4 * move.abs().max(), name
