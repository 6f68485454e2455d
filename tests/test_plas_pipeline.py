"""``make_plas``: PLAS on a dataset in one call, with the CVAE trained once per (data, settings)."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3 import TD3

import sb3_latent.data as sd
from sb3_latent import train_offline
from sb3_latent.plas import PLAS, LatentActionWrapper, load_plas, make_plas
from sb3_latent.plas.cache import cvae_cache_key, cvae_settings

TINY_CVAE = {"n_steps": 50, "hidden_sizes": [16], "batch_size": 32}
TINY_TD3 = {"batch_size": 32, "policy_kwargs": {"net_arch": [16]}}


@pytest.fixture(scope="module")
def data(pendulum_id):
    return sd.load(pendulum_id)


def test_the_cvae_is_trained_once_then_reused(data, tmp_path):
    first = make_plas(data, cache_dir=tmp_path, cvae_kwargs=TINY_CVAE, seed=0, device="cpu", **TINY_TD3)
    second = make_plas(data, cache_dir=tmp_path, cvae_kwargs=TINY_CVAE, seed=0, device="cpu", **TINY_TD3)
    assert first.info["cvae_cached"] is False and second.info["cvae_cached"] is True
    assert first.info["cvae_path"] == second.info["cvae_path"]
    key = cvae_cache_key(data, cvae_settings(**TINY_CVAE))
    assert (tmp_path / key / "cvae.safetensors").is_file() and (tmp_path / key / "cvae.json").is_file()
    other = make_plas(data, cache_dir=tmp_path, cvae_kwargs={**TINY_CVAE, "seed": 1}, device="cpu", **TINY_TD3)
    assert other.info["cvae_cached"] is False and other.info["cvae_path"] != first.info["cvae_path"]


@pytest.mark.parametrize(
    "variant, phi, cls, latent_dim",
    [("stock", 0.0, TD3, 2), ("reference", 0.0, PLAS, 2), ("latent_critic", 0.0, TD3, 2), ("stock", 0.1, TD3, 3)],
)
def test_variants_build_the_right_model(data, tmp_path, variant, phi, cls, latent_dim):
    setup = make_plas(data, variant=variant, phi=phi, cache_dir=tmp_path, cvae_kwargs=TINY_CVAE, device="cpu", **TINY_TD3)
    assert type(setup.model) is cls and isinstance(setup.env, LatentActionWrapper)
    assert setup.model.action_space.shape == (latent_dim,) == setup.buffer.action_space.shape
    assert setup.model.policy.critic_input == ("latent" if variant == "latent_critic" else "decoded")
    assert setup.buffer.size() == len(data) and setup.model.replay_buffer.buffer_size == 1


def test_cvae_dir_copy_survives_the_cache_and_loads_back(data, tmp_path):
    setup = make_plas(data, cache_dir=tmp_path / "cache", cvae_kwargs=TINY_CVAE, cvae_dir=tmp_path / "run",
                      seed=0, device="cpu", **TINY_TD3)  # fmt: skip
    assert setup.env.cvae_path == str((tmp_path / "run" / "cvae.safetensors").resolve())
    train_offline(setup.model, setup.buffer, 5, progress_bar=False)
    setup.model.save(tmp_path / "run" / "model")
    for f in (tmp_path / "cache").rglob("*"):
        if f.is_file():
            f.unlink()
    model, env = load_plas(tmp_path / "run" / "model.zip", data.make_env(), tmp_path / "run" / "cvae.safetensors",
                           device="cpu")  # fmt: skip
    obs = data.observations[:16]
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], setup.model.predict(obs, deterministic=True)[0])
    assert env.action_space == setup.env.action_space


def test_bad_arguments_say_what_to_do(data, tmp_path):
    with pytest.raises(ValueError, match="variant must be one of"):
        make_plas(data, variant="fast", cache_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown CVAE settings"):
        make_plas(data, cache_dir=tmp_path, cvae_kwargs={"n_stepz": 5})
    with pytest.raises(ValueError, match="a trained cvae was given"):
        make_plas(data, cvae=tmp_path / "x.safetensors", cvae_kwargs=TINY_CVAE)


@pytest.mark.parametrize("phi", [0.0, 0.1])
def test_precomputed_decoded_actions_give_the_same_critic_loss_and_gradients(data, tmp_path, phi):
    """The stock critic's D(s, z) of buffer latents comes from the buffer, not a decoder pass.

    Same values to float rounding (the buffer decodes in chunks of 65,536, the critic in batches),
    so the same TD3 critic loss and gradients. (Whole training runs then differ by Adam's sign-like
    first steps on near-zero gradients, which amplify 1e-7 differences: not compared.)
    """
    setup = make_plas(data, phi=phi, cache_dir=tmp_path, cvae_kwargs=TINY_CVAE, seed=0, device="cpu", **TINY_TD3)
    critic, buffer = setup.model.critic, setup.buffer
    obs, latents = buffer._tensors["observations"], buffer._tensors["actions"]
    np.testing.assert_allclose(buffer._tensors["decoded_actions"].numpy(),
                               critic.decoder.from_scaled(obs, latents).numpy(), atol=1e-6)  # fmt: skip
    batch = buffer.sample(64)
    assert batch.actions.decoded.shape == (64, data.action_space.shape[0])  # carried by the sampled latents
    assert not hasattr(batch.actions.clone(), "decoded")  # an actor's (new) latents are decoded live

    def loss_and_grads(actions):
        critic.zero_grad()
        loss = sum(((q - batch.rewards) ** 2).mean() for q in critic(batch.observations, actions))
        loss.backward()
        return loss.item(), [p.grad.clone() for p in critic.parameters()]

    (loss_pre, grads_pre), (loss_live, grads_live) = loss_and_grads(batch.actions), loss_and_grads(batch.actions.clone())
    assert loss_pre == pytest.approx(loss_live, rel=1e-6)
    for g_pre, g_live in zip(grads_pre, grads_live, strict=True):
        np.testing.assert_allclose(g_pre.numpy(), g_live.numpy(), rtol=1e-4, atol=1e-6)
