"""``max_latent_action: auto``: the latent box read off the data's encoder means, kept with the run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th

import sb3_latent.data as sd
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas import make_plas
from sb3_latent.plas.latent_box import AUTO_QUANTILE, LATENT_BOX_FILE, data_latent_bound, read_latent_box

TINY_CVAE = {"n_steps": 50, "hidden_sizes": [16], "batch_size": 32}
TINY_TD3 = {"batch_size": 32, "policy_kwargs": {"net_arch": [16]}}


@pytest.fixture(scope="module")
def data(pendulum_id):
    return sd.load(pendulum_id)


def test_the_bound_holds_the_quantile_of_every_dimensions_reach():
    """99 % of the transitions have every |mu_j| at or below the bound: the quantile of max_j |mu_j|."""
    th.manual_seed(0)
    cvae = ConditionalVAE(3, 2, latent_dim=4, hidden_sizes=(8,))
    obs = np.random.default_rng(0).normal(size=(2_000, 3)).astype(np.float32)
    actions = np.random.default_rng(1).uniform(-1, 1, size=(2_000, 2)).astype(np.float32)
    with th.no_grad():
        reach = cvae.encode_mean(th.as_tensor(obs), th.as_tensor(actions)).abs().amax(dim=1).numpy()
    bound = data_latent_bound(cvae, obs, actions)
    assert bound == pytest.approx(np.quantile(reach, AUTO_QUANTILE), abs=1e-3)
    assert np.mean(reach <= bound + 1e-3) >= AUTO_QUANTILE > np.mean(reach <= 0.9 * bound)
    assert data_latent_bound(cvae, obs, actions, quantile=0.5) < bound
    with pytest.raises(ValueError, match="quantile"):
        data_latent_bound(cvae, obs, actions, quantile=1.5)


def test_make_plas_acts_in_the_box_it_read_off_the_data(data, tmp_path):
    setup = make_plas(data, cache_dir=tmp_path / "cache", cvae_kwargs=TINY_CVAE, cvae_dir=tmp_path / "run",
                      max_latent_action="auto", seed=0, device="cpu", **TINY_TD3)  # fmt: skip
    cvae = ConditionalVAE.load(tmp_path / "run" / "cvae.safetensors")
    expected = data_latent_bound(cvae, data.observations, data.scaled_actions())
    assert setup.info["max_latent_action"] == expected == read_latent_box(tmp_path / "run")
    np.testing.assert_allclose(setup.model.action_space.high, expected, rtol=1e-6)
    assert json.loads((tmp_path / "run" / LATENT_BOX_FILE).read_text())["quantile"] == AUTO_QUANTILE


def test_a_trained_auto_run_loads_back_in_its_own_box(pendulum_id, tmp_path):
    from sb3_latent.zoo import training
    from sb3_latent.zoo.runs import load_run

    summary = training.train(algo="plas", dataset=pendulum_id, log_folder=str(tmp_path), n_timesteps=20, eval_freq=0,
                             eval_episodes=1, device="cpu", no_progress=True, verbose=0,
                             hyperparams={"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])",
                                          "cvae_n_timesteps": 20, "cvae_hidden_sizes": [16, 16],
                                          "max_latent_action": "auto"})  # fmt: skip
    bound = read_latent_box(summary["run_dir"])
    assert summary["max_latent_action"] == bound  # the summary says which box the run acted in
    loaded = load_run(summary["run_dir"], device="cpu")
    np.testing.assert_allclose(loaded.model.action_space.high, bound, rtol=1e-6)
    (tmp_path / "gone").mkdir()
    with pytest.raises(FileNotFoundError, match="max_latent_action:B"):
        read_latent_box(tmp_path / "gone")
