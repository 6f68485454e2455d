"""ConditionalVAE and train_cvae: shapes, the reference loss, one-file save/load, training behaviour."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from safetensors import safe_open
from safetensors.torch import save_file
from stable_baselines3.common.logger import Logger

from sb3_latent.data import OfflineData
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.cvae_training import train_cvae


def _toy_data(n: int = 500, seed: int = 0) -> OfflineData:
    """2-D observations; 2-D actions in the Box [0, 4] x [-2, 2], linear in the observation."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    actions = np.stack([2.0 + 1.5 * obs[:, 0], 1.5 * obs[:, 1]], axis=1).astype(np.float32)
    return OfflineData.from_arrays(
        obs + 10.0,  # offset: exercises normalisation
        actions,
        np.zeros(n, np.float32),
        obs + 10.0,
        np.zeros(n, bool),
        np.zeros(n, bool),
        spaces.Box(-20, 20, (2,), np.float32),
        spaces.Box(np.array([0.0, -2.0], np.float32), np.array([4.0, 2.0], np.float32)),
    )


def test_shapes_and_bounds():
    cvae = ConditionalVAE(5, 3, hidden_sizes=(16, 16))
    assert cvae.latent_dim == 6  # 2 * action_dim, as in the reference
    obs, act = th.randn(7, 5), th.rand(7, 3) * 2 - 1
    recon, mean, std = cvae(obs, act)
    assert recon.shape == (7, 3) and mean.shape == (7, 6) and std.shape == (7, 6)
    assert cvae.encode_mean(obs, act).shape == (7, 6)
    decoded = cvae.decode(obs, 100 * th.randn(7, 6))  # z is not clipped, the output is bounded
    assert decoded.shape == (7, 3) and decoded.abs().max() <= 1.0
    assert ConditionalVAE(5, 3, latent_dim=2, max_action=2.0).decode(obs, th.randn(7, 2)).abs().max() <= 2.0


def test_architecture_is_the_reference():
    cvae = ConditionalVAE(11, 3)
    linears = [m for m in cvae.encoder if isinstance(m, th.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(14, 750), (750, 750)]
    assert (cvae.mean_head.in_features, cvae.mean_head.out_features) == (750, 6)
    decoder = [m for m in cvae.decoder if isinstance(m, th.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in decoder] == [(17, 750), (750, 750), (750, 3)]


def test_log_std_is_clamped():
    cvae = ConditionalVAE(2, 1, hidden_sizes=(8,))
    with th.no_grad():
        cvae.log_std_head.bias.fill_(100.0)
        _, std = cvae.encode(th.zeros(1, 2), th.zeros(1, 1))
        assert th.allclose(std, th.full_like(std, float(np.exp(15.0))))
        cvae.log_std_head.bias.fill_(-100.0)
        _, std = cvae.encode(th.zeros(1, 2), th.zeros(1, 1))
        assert th.allclose(std, th.full_like(std, float(np.exp(-4.0))))


def test_loss_is_recon_plus_half_kl():
    cvae = ConditionalVAE(3, 2, hidden_sizes=(8, 8))
    obs, act = th.randn(10, 3), th.rand(10, 2) * 2 - 1
    th.manual_seed(1)
    total, recon_loss, kl_loss = cvae.loss(obs, act)
    th.manual_seed(1)
    recon, mean, std = cvae(obs, act)
    assert th.allclose(recon_loss, ((recon - act) ** 2).mean())
    expected_kl = -0.5 * (1 + th.log(std**2) - mean**2 - std**2).mean()
    assert th.allclose(kl_loss, expected_kl)
    assert th.allclose(total, recon_loss + 0.5 * kl_loss)


def test_observation_normalisation():
    cvae = ConditionalVAE(
        2, 1, hidden_sizes=(8,), obs_mean=np.array([10.0, -10.0]), obs_std=np.array([2.0, 4.0])
    )
    reference = ConditionalVAE(2, 1, hidden_sizes=(8,))
    reference.load_state_dict({**cvae.state_dict(), "obs_mean": th.zeros(2), "obs_std": th.ones(2)})
    z, raw = th.randn(4, 2), th.randn(4, 2) * 3 + th.tensor([10.0, -10.0])
    normalized = (raw - th.tensor([10.0, -10.0])) / th.tensor([2.0, 4.0])
    assert th.allclose(cvae.decode(raw, z), reference.decode(normalized, z))


def test_save_load_one_file(tmp_path):
    cvae = ConditionalVAE(
        4, 2, latent_dim=3, hidden_sizes=(16, 8), obs_mean=np.arange(4.0), obs_std=np.ones(4) * 2
    )
    path = tmp_path / "cvae.safetensors"
    cvae.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cvae.safetensors"]
    with safe_open(str(path), framework="pt") as f:
        config = json.loads(f.metadata()["config"])
    assert config == {
        "obs_dim": 4,
        "action_dim": 2,
        "latent_dim": 3,
        "hidden_sizes": [16, 8],
        "max_action": 1.0,
    }

    loaded = ConditionalVAE.load(path)
    assert loaded.path == str(path.resolve())
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    obs, act, z = th.randn(5, 4), th.rand(5, 2), th.randn(5, 3)
    with th.no_grad():
        assert th.equal(loaded.decode(obs, z), cvae.decode(obs, z))
        assert th.equal(loaded.encode_mean(obs, act), cvae.encode_mean(obs, act))
    assert th.equal(loaded.obs_mean, cvae.obs_mean)


def test_load_rejects_other_files(tmp_path):
    path = tmp_path / "other.safetensors"
    save_file({"x": th.zeros(2)}, str(path))
    with pytest.raises(ValueError, match="not a ConditionalVAE"):
        ConditionalVAE.load(path)


def test_train_cvae_learns_and_logs(tmp_path):
    data = _toy_data()
    logger = Logger(folder=str(tmp_path), output_formats=[])
    recorded: dict[str, list[float]] = {}
    original_record = logger.record

    def record(key, value, exclude=None):
        recorded.setdefault(key, []).append(value)
        original_record(key, value, exclude)

    logger.record = record  # type: ignore[method-assign]
    cvae = train_cvae(
        data,
        n_steps=400,
        learning_rate=3e-3,
        hidden_sizes=(32, 32),
        normalize_observations=True,
        seed=0,
        progress_bar=False,
        logger=logger,
        log_interval=100,
        device="cpu",
    )
    assert len(recorded["cvae/recon_loss"]) == 4 and len(recorded["cvae/kl_loss"]) == 4
    assert recorded["cvae/recon_loss"][-1] < 0.25 * recorded["cvae/recon_loss"][0]
    assert not cvae.training and not any(p.requires_grad for p in cvae.parameters())
    np.testing.assert_allclose(cvae.obs_mean.numpy(), data.obs_mean, rtol=1e-6)
    np.testing.assert_allclose(cvae.obs_std.numpy(), data.obs_std, rtol=1e-6)
    # Reconstruction through the encoder mean, in scaled action units
    obs, scaled = th.as_tensor(data.observations), th.as_tensor(data.scaled_actions())
    with th.no_grad():
        recon = cvae.decode(obs, cvae.encode_mean(obs, scaled))
    assert ((recon - scaled) ** 2).mean() < 0.02


def test_train_cvae_is_seeded():
    data = _toy_data(100)
    kwargs = {"n_steps": 20, "hidden_sizes": (8,), "seed": 3, "progress_bar": False, "device": "cpu"}
    a, b = train_cvae(data, **kwargs), train_cvae(data, **kwargs)
    assert all(th.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=False))


def test_train_cvae_stops_on_nan():
    bad = SimpleNamespace(
        observations=np.full((10, 2), np.nan, np.float32),
        actions=np.zeros((10, 1), np.float32),
        action_space=spaces.Box(-1, 1, (1,)),
        scaled_actions=lambda: np.zeros((10, 1), np.float32),
    )
    with pytest.raises(FloatingPointError, match=r"step 1 .*lower learning_rate"):
        train_cvae(bad, n_steps=5, hidden_sizes=(8,), progress_bar=False, device="cpu")


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
def test_train_cvae_on_cuda():
    cvae = train_cvae(_toy_data(100), n_steps=20, hidden_sizes=(8,), progress_bar=False, device="cuda")
    assert cvae.obs_mean.device.type == "cuda"


def _v1_file(cvae: ConditionalVAE, path) -> None:
    """Write ``cvae`` as format 1 did: the statistics as top-level ``obs_mean`` / ``obs_std`` tensors."""
    old_names = {"obs_normalizer.mean": "obs_mean", "obs_normalizer.std": "obs_std"}
    tensors = {old_names.get(k, k): v.detach().clone().contiguous() for k, v in cvae.state_dict().items()}
    assert {"obs_mean", "obs_std"} <= set(tensors) and not any(k.startswith("obs_normalizer") for k in tensors)
    metadata = {"format": "sb3_latent.ConditionalVAE", "format_version": "1", "config": json.dumps(cvae.config)}
    save_file(tensors, str(path), metadata=metadata)


def test_format_1_files_load_exactly(tmp_path):
    th.manual_seed(0)
    cvae = ConditionalVAE(4, 2, hidden_sizes=(16, 8), obs_mean=np.arange(4.0) - 1.5, obs_std=np.arange(1.0, 5.0))
    _v1_file(cvae, tmp_path / "v1.safetensors")
    loaded = ConditionalVAE.load(tmp_path / "v1.safetensors")
    assert th.equal(loaded.obs_mean, cvae.obs_mean) and th.equal(loaded.obs_std, cvae.obs_std)
    obs, act, z = th.randn(6, 4) * 3, th.rand(6, 2) * 2 - 1, th.randn(6, 4)
    with th.no_grad():
        assert th.equal(loaded.decode(obs, z), cvae.decode(obs, z))
        assert th.equal(loaded.encode_mean(obs, act), cvae.encode_mean(obs, act))
    # saving again writes the current format, under the normaliser's names
    loaded.save(tmp_path / "v2.safetensors")
    with safe_open(str(tmp_path / "v2.safetensors"), framework="pt") as f:
        assert f.metadata()["format_version"] == "2"
        assert {"obs_normalizer.mean", "obs_normalizer.std"} <= set(f.keys()) and "obs_mean" not in f.keys()


def test_old_statistics_keys_load_inside_a_parent_module():
    from sb3_latent.plas.decoding import LatentActionDecoder

    cvae = ConditionalVAE(3, 1, hidden_sizes=(8,), obs_mean=np.ones(3), obs_std=np.full(3, 2.0))
    old_state = {
        k.replace("obs_normalizer.mean", "obs_mean").replace("obs_normalizer.std", "obs_std"): v
        for k, v in LatentActionDecoder(cvae).state_dict().items()
    }
    assert "cvae.obs_mean" in old_state  # e.g. a PLAS policy saved before format 2
    target = LatentActionDecoder(ConditionalVAE(3, 1, hidden_sizes=(8,)))
    target.load_state_dict(old_state)
    assert th.equal(target.cvae.obs_mean, cvae.obs_mean) and th.equal(target.cvae.obs_std, cvae.obs_std)


def test_newer_format_is_refused(tmp_path):
    cvae = ConditionalVAE(2, 1, hidden_sizes=(8,))
    metadata = {"format": "sb3_latent.ConditionalVAE", "format_version": "99", "config": json.dumps(cvae.config)}
    save_file({k: v.contiguous() for k, v in cvae.state_dict().items()}, str(tmp_path / "f.safetensors"), metadata=metadata)
    with pytest.raises(ValueError, match="format 99.*upgrade sb3-latent"):
        ConditionalVAE.load(tmp_path / "f.safetensors")


def test_the_cvae_normalises_with_the_one_obs_normalizer():
    from sb3_latent.data import ObsNormalizer as DataObsNormalizer
    from sb3_latent.models.normalization import ObsNormalizer

    assert DataObsNormalizer is ObsNormalizer
    cvae = ConditionalVAE(2, 1, hidden_sizes=(8,))
    assert isinstance(cvae.obs_normalizer, ObsNormalizer)
    cvae.set_observation_stats(np.array([1.0, 2.0]), np.array([2.0, 4.0]))
    assert th.equal(cvae.normalize(th.tensor([[3.0, 6.0]])), th.tensor([[1.0, 1.0]]))
    with pytest.raises(RuntimeError):
        cvae.set_observation_stats(np.zeros(3), np.ones(3))
