"""The CVAE report and PLAS's latent-box logs, on data with a known answer.

One-mode data (the action a smooth function of the state, plus noise 0.05) needs no latent: a
CVAE fitted to it uses no latent dimension and decodes its whole box onto the data's actions.
A two-mode mixture (the action +0.6 or -0.6, by a coin flip) needs one: the fitted CVAE uses
one dimension, and the box decodes it between the modes are off the data's support; a CVAE
whose posterior collapsed (KL weight 5) decodes every latent to the mixture's mean.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from gymnasium import spaces

from sb3_latent import train_offline
from sb3_latent.analysis import cli as analysis_cli
from sb3_latent.analysis.cvae_report import (
    OFF_SUPPORT_SHARE_THRESHOLD,
    cvae_table,
    cvae_warning,
    data_report,
    write_cvae_report,
)
from sb3_latent.data import from_arrays
from sb3_latent.plas import make_plas
from sb3_latent.plas.cvae_training import train_cvae
from sb3_latent.plas.decoding import MAX_LATENT_ACTION
from sb3_latent.plas.diagnostics import latent_diagnostics
from sb3_latent.plas.pipeline import warn_on_cvae

CVAE = {"batch_size": 256, "learning_rate": 1e-3, "hidden_sizes": (64, 64), "seed": 0, "device": "cpu",
        "progress_bar": False}  # fmt: skip
PLAS_KEYS = ("plas/latent_edge_share", "plas/latent_norm", "plas/q_pi_minus_data", "plas/q_mean", "plas/q_bound")


def make_data(two_mode: bool, n: int = 4000, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    if two_mode:
        act = 0.6 * rng.choice([-1.0, 1.0], size=(n, 1)) * np.ones((n, 2))
    else:
        act = np.stack([0.5 * np.sin(2 * obs[:, 0]), 0.4 * obs[:, 1]], 1)
    act = np.clip(act + 0.05 * rng.standard_normal((n, 2)), -1, 1).astype(np.float32)
    rewards = rng.uniform(0, 1, n).astype(np.float32)
    ends = np.zeros(n, bool)
    ends[99::100] = True
    box = spaces.Box(-1, 1, (3,), np.float32)
    return from_arrays(obs, act, rewards, np.zeros(n, bool), ends, next_observations=obs[::-1].copy(),
                       action_space=spaces.Box(-1, 1, (2,), np.float32), observation_space=box,
                       dataset_id="test/modes-v0")  # fmt: skip


@pytest.fixture(scope="module")
def one_mode():
    return make_data(two_mode=False)


@pytest.fixture(scope="module")
def two_mode():
    return make_data(two_mode=True)


@pytest.fixture(scope="module")
def reports(one_mode, two_mode):
    """name -> (CVAE, report): one-mode and mixture fitted for 1,500 steps, the mixture for 200, collapsed."""
    fits = {"one": (one_mode, 1500, 0.5), "two": (two_mode, 1500, 0.5), "two_short": (two_mode, 200, 0.5),
            "collapsed": (two_mode, 1500, 5.0)}  # fmt: skip
    out = {}
    for name, (data, steps, kl_weight) in fits.items():
        cvae = train_cvae(data, n_steps=steps, kl_weight=kl_weight, **CVAE)
        out[name] = (cvae, data_report(cvae, data, max_latent_action=2.0))
    return out


def test_one_mode_needs_no_latent_and_its_box_stays_on_the_data(reports):
    r = reports["one"][1]
    assert r.active_dims_kl == 0 and r.active_dims_var == 0 and r.kl_total < 0.01
    assert r.mean_recon_ratio < 0.3  # the noise (0.05) against stds of 0.24 and 0.39
    assert r.support["uniform"]["off_support"] == 0.0 and r.support["corners"]["off_support"] == 0.0
    # decodes of the box are as close to the data as the data's own actions
    assert r.support["uniform"]["median"] < 1.5 * r.support["data"]["median"]
    assert r.beyond_bound_share == 0.0 and cvae_warning(r) is None


def test_the_mixture_uses_one_latent_and_its_box_decodes_between_the_modes(reports):
    one, two = reports["one"][1], reports["two"][1]
    assert two.active_dims_kl == 1 and two.active_dims_var == 1 and 0.3 < two.kl_total < 2.0
    assert two.mean_recon_ratio < 0.2  # the latent tells the modes apart
    # the tail of the box's decodes lies between the modes, far from either
    assert two.support["uniform"]["p90"] > 2 * one.support["uniform"]["p90"]
    assert two.support["uniform"]["off_support"] > 0.02 > one.support["uniform"]["off_support"]
    # one re-encoding pulls the decodes back towards a mode
    assert two.support["reencoded"]["off_support"] < two.support["uniform"]["off_support"]


def test_the_warning_separates_a_fitted_mixture_from_an_undertrained_or_collapsed_one(reports):
    fitted, short, collapsed = (reports[k][1] for k in ("two", "two_short", "collapsed"))
    assert fitted.off_support_share < OFF_SUPPORT_SHARE_THRESHOLD < short.off_support_share
    assert cvae_warning(fitted) is None
    assert "box decodes" in cvae_warning(short) and "sb3-latent analyze cvae" in cvae_warning(short)
    # collapsed: every decode is the mixture's mean, one action std from both modes
    assert collapsed.off_support_share > 0.9 and collapsed.support["uniform"]["median"] > 0.8
    assert collapsed.mean_recon_ratio > 0.9 and collapsed.active_dims_kl == 0


def test_report_files_table_and_cli(reports, two_mode, tmp_path, capsys, monkeypatch):
    cvae, report = reports["two_short"]
    files = write_cvae_report(report, tmp_path / "out", dataset="test/modes-v0")
    saved = json.loads((tmp_path / "out" / "cvae_report.json").read_text())
    assert saved["active_dims_kl"] == 1 and saved["warning"] == cvae_warning(report)
    assert saved["support"]["uniform"]["off_support"] == pytest.approx(report.support["uniform"]["off_support"])
    assert (tmp_path / "out" / "cvae_report.png").stat().st_size > 10_000 and files["png"].endswith(".png")
    assert "| uniform box draws |" in cvae_table(report) and "latent dims in use 1/4" in cvae_table(report)

    # `analyze cvae --cvae PATH --dataset ID`, the dataset loaded as sb3_latent.data.load would
    cvae.save(tmp_path / "cvae.safetensors")
    monkeypatch.setattr("sb3_latent.data.load", lambda dataset_id: two_mode)
    parser = __import__("argparse").ArgumentParser()
    analysis_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["analyze", "cvae", "--cvae", str(tmp_path / "cvae.safetensors"),
                              "--dataset", "test/modes-v0", "--out", str(tmp_path / "cli")])  # fmt: skip
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "Warning: PLAS: the CVAE decodes its latent box outside the data" in printed
    saved = json.loads((tmp_path / "cli" / "cvae_report.json").read_text())
    assert saved["active_dims_kl"] == 1
    # a CVAE file has no run to read its box from: PLAS's default box, not the reference code's 2.0
    assert saved["max_latent_action"] == MAX_LATENT_ACTION == 1.0
    assert f"(latent bound {MAX_LATENT_ACTION:g})" in printed


def test_make_plas_warns_once_on_a_cvae_that_fails(reports, two_mode, one_mode, capsys):
    assert warn_on_cvae(reports["one"][0], one_mode, 2.0) is None
    assert capsys.readouterr().err == ""
    message = warn_on_cvae(reports["collapsed"][0], two_mode, 2.0)
    err = capsys.readouterr().err
    assert message is not None and err.count("\n") == 1 and err.startswith("Warning: PLAS: the CVAE")


@pytest.mark.parametrize("variant", ["stock", "reference"])
def test_plas_logs_what_td3_does_in_the_box(one_mode, tmp_path, variant):
    from stable_baselines3.common.logger import configure

    setup = make_plas(one_mode, variant=variant, env=one_mode.spaces_env(), cache_dir=tmp_path / "cache", seed=0, device="cpu",
                      cvae_kwargs={"n_steps": 200, "hidden_sizes": [32], "batch_size": 128},
                      batch_size=64, policy_kwargs={"net_arch": [32]})  # fmt: skip
    setup.model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    train_offline(setup.model, setup.buffer, 300, progress_bar=False, log_interval=100)
    setup.model.logger.close()
    with open(tmp_path / "log" / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    for row in rows:
        values = {k: float(row[k]) for k in PLAS_KEYS}
        assert all(np.isfinite(v) for v in values.values())
        assert 0.0 <= values["plas/latent_edge_share"] <= 1.0
        assert 0.0 < values["plas/latent_norm"] <= 2.0 * np.sqrt(4) + 1e-6  # within the box of 4 latents
    # r_max / (1 - gamma): rewards below 1, gamma 0.99
    r_max = float(one_mode.rewards.max())
    assert float(rows[0]["plas/q_bound"]) == pytest.approx(r_max / (1 - 0.99), rel=1e-5)

    # the figures are those of the batch: recomputed by hand on one
    obs = setup.buffer.observations[:64, 0]
    import torch as th

    policy = setup.model.policy
    values = latent_diagnostics(policy, th.as_tensor(obs), th.as_tensor(setup.buffer.actions[:64, 0]),
                                th.as_tensor(setup.buffer.env_actions[:64, 0]), latent_dim=4)  # fmt: skip
    with th.no_grad():
        pi = policy.actor(th.as_tensor(obs))
        q_pi = policy.critic.q1_forward(th.as_tensor(obs), pi)
        q_a = policy.critic.q1_forward_env_actions(th.as_tensor(obs), th.as_tensor(setup.buffer.env_actions[:64, 0]))
    assert values["plas/q_pi_minus_data"] == pytest.approx(float((q_pi - q_a).mean()), abs=1e-5)
    assert values["plas/latent_edge_share"] == pytest.approx(float((pi.abs() > 0.95).float().mean()))


def test_analyze_cvae_on_a_plas_run_folder(pendulum_id, tmp_path, capsys):
    from sb3_latent.zoo import training

    summary = training.train(algo="plas", dataset=pendulum_id, log_folder=str(tmp_path), n_timesteps=20, eval_freq=0,
                             eval_episodes=1, device="cpu", no_progress=True, verbose=0,
                             hyperparams={"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])",
                                          "cvae_n_timesteps": 20, "cvae_hidden_sizes": [16, 16],
                                          "max_latent_action": 1.5})  # fmt: skip
    run = summary["run_dir"]
    parser = __import__("argparse").ArgumentParser()
    analysis_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["analyze", "cvae", run, "--n-states", "50", "--n-draws", "8"])
    assert args.func(args) == 0
    saved = json.loads(open(f"{run}/cvae_report.json").read())
    assert saved["max_latent_action"] == 1.5 and saved["dataset"] == pendulum_id and saved["latent_dim"] == 2
    assert len(saved["recon_ratio"]) == 1 and saved["n_states"] == 50
    assert "| data's own actions |" in capsys.readouterr().out
    args = parser.parse_args(["analyze", "cvae", run, "--n-states", "50", "--n-draws", "8", "--max-latent-action", "0.5",
                              "--out", str(tmp_path / "half")])  # fmt: skip
    assert args.func(args) == 0  # the run's bound overridden: the box measured at 0.5
    assert json.loads((tmp_path / "half" / "cvae_report.json").read_text())["max_latent_action"] == 0.5


def test_the_warning_reads_box_decodes_above_the_datas_own_floor():
    """Logged actions lie off the support of nearby states too: the box is judged against that floor."""
    from types import SimpleNamespace

    from sb3_latent.analysis.cvae_report import cvae_warning

    def report(box: float, data: float) -> SimpleNamespace:
        support = {"data": {"off_support": data}, "uniform": {"off_support": box}, "corners": {"off_support": box}}
        return SimpleNamespace(support=support, off_support_share=box, excess_off_support_share=box - data,
                               mean_recon_ratio=0.4)  # fmt: skip

    assert cvae_warning(report(box=0.11, data=0.12)) is None  # Walker2d medium-expert's figures: no warning
    text = cvae_warning(report(box=0.30, data=0.12))
    assert text is not None and "30 % of box decodes" in text and "12 % of the data's own actions" in text
