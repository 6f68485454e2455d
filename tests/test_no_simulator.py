"""From logged arrays to a deployed controller with no simulator: import -> train (--no-env, OPE) -> export.

The whole path through the CLI, as the README's "From logs to a controller" shows it.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from sb3_latent.cli import main
from sb3_latent.ope.signals import SIGNALS
from sb3_latent.zoo.runs import load_run

_CVAE = ["cvae_n_timesteps:20", "cvae_hidden_sizes:[16]"]
_SMALL = ['policy_kwargs:"dict(net_arch=[16])"']
#: every --algo of ours, each at a tiny budget (the hyperparameters beside batch_size:16)
TINY = {
    "bc": [],
    "plas": _CVAE,
    "plas_p": [*_CVAE, "phi:0.05"],
    "dqs": ["n_action_candidates:2"],
    "diffusion_ql": ["n_action_candidates:2"],
    "diffusion_bc": [],
    "td3bc": _SMALL,
    "iql": _SMALL,
}
#: no critic, so no TD error
NO_CRITIC = ("bc", "diffusion_bc")


def _plant_log(n_episodes: int = 10, length: int = 20, seed: int = 0) -> dict[str, np.ndarray]:
    """A logged 'plant': 3-d state, 1-d action, reward -|s_0|; every episode cut by a time limit."""
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    truncations = np.zeros(n, bool)
    truncations[length - 1 :: length] = True
    return dict(observations=obs, actions=rng.uniform(-1, 1, (n, 1)).astype(np.float32),
                rewards=-np.abs(obs[:, 0]), terminations=np.zeros(n, bool), truncations=truncations)  # fmt: skip


def ope_best_step(ope: dict) -> int:
    """The step whose ``select_by`` signal in ``ope.json`` is best (highest, or lowest for an error), by hand; of
    equal values the earliest (a later step must do better to replace it)."""
    signal = ope["select_by"]
    steps, values = [e["timestep"] for e in ope["evaluations"]], [e[signal] for e in ope["evaluations"]]
    return steps[int(np.argmax(values) if SIGNALS[signal] else np.argmin(values))]


@pytest.fixture(scope="module")
def plant_id(minari_root, tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "plant.npz"
    np.savez(path, **_plant_log())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["import", str(path), "--dataset", "plant/log/random-v0", "--action-low", "-1",
                     "--action-high", "1", "--overwrite"]) == 0  # fmt: skip
    return "plant/log/random-v0"


@pytest.mark.parametrize("algo", sorted(TINY))
def test_train_without_an_env_evaluates_and_selects_by_ope(plant_id, tmp_path, algo):
    argv = ["train", "--algo", algo, "--dataset", plant_id, "--n-timesteps", "40", "--eval-freq", "20", "--no-progress",
            "-f", str(tmp_path), "--ope-fqe-steps", "20", "--hyperparams", "batch_size:16", *TINY[algo]]  # fmt: skip
    assert main(argv) == 0
    run = next((tmp_path / algo).iterdir())
    summary = json.loads((run / "summary.json").read_text())
    assert summary["evaluation"] == "ope" and summary["select_by"] == "ope" and summary["final_return"] is None
    assert np.isfinite(summary["final_ope_fqe_value"])
    assert np.isfinite(summary["final_ope_action_distance"])
    assert (summary["final_ope_td_error"] is None) == (algo in NO_CRITIC)
    ope = json.loads((run / "ope.json").read_text())
    assert [e["timestep"] for e in ope["evaluations"]] == [20, 40] and ope["best_timestep"] == summary["ope_best_timestep"]
    assert summary["ope_best_timestep"] == ope_best_step(ope)
    # the held-out episodes are recorded and were not trained on; the OPE-best model is best_model.zip
    split = json.loads((run / "ope_split.json").read_text())
    assert len(split["validation_episodes"]) == 1 and split["n_episodes"] == 10
    assert (run / "best_model.zip").read_bytes() == (run / "ope_best_model.zip").read_bytes()
    assert not (run / "evaluations.npz").exists()


def test_the_trained_controller_exports_and_acts_without_torch(plant_id, tmp_path):
    ort = pytest.importorskip("onnxruntime", reason="needs the export extra: pip install 'sb3-latent[export]'")
    assert main(["train", "--algo", "plas", "--dataset", plant_id, "--n-timesteps", "20", "--eval-freq", "10",
                 "--no-progress", "-f", str(tmp_path), "--ope-fqe-steps", "10", "--hyperparams", "batch_size:16",
                 *TINY["plas"]]) == 0  # fmt: skip
    run = next((tmp_path / "plas").iterdir())
    assert main(["export", str(run), "--format", "onnx", "-o", str(tmp_path / "plant.onnx")]) == 0
    session = ort.InferenceSession(str(tmp_path / "plant.onnx"))
    obs = _plant_log(seed=1)["observations"][:8]
    (actions,) = session.run(None, {session.get_inputs()[0].name: obs})
    loaded = load_run(run, device="cpu")
    expected = loaded.env.decode  # the wrapper's decoder, one observation at a time
    for o, a in zip(obs, actions, strict=True):
        loaded.env.reset()
        loaded.env._observe(o)
        z, _ = loaded.model.predict(o, deterministic=True)
        np.testing.assert_allclose(a, expected(z), atol=1e-5)
    assert actions.shape == (8, 1) and np.all(np.abs(actions) <= 1.0)


def test_checkpoints_of_a_run_without_an_env_are_judged_by_ope(plant_id, tmp_path, capsys):
    assert main(["train", "--algo", "bc", "--dataset", plant_id, "--n-timesteps", "40", "--eval-freq", "20",
                 "--no-progress", "-f", str(tmp_path), "--ope-fqe-steps", "10", "--keep-checkpoints", "1",
                 "--hyperparams", "batch_size:16"]) == 0  # fmt: skip
    run = next((tmp_path / "bc").iterdir())
    best = json.loads((run / "summary.json").read_text())["ope_best_timestep"]
    assert best == ope_best_step(json.loads((run / "ope.json").read_text()))
    kept = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert f"rl_model_{best}_steps.zip" in kept  # pruning keeps the OPE-best checkpoint
    capsys.readouterr()
    assert main(["analyze", "ope", str(run), "--checkpoints", "--fqe-steps", "10", "--out", str(tmp_path / "ope")]) == 0
    table = (tmp_path / "ope" / "ope.md").read_text()
    assert table.count("| checkpoint |") == len(kept) and "| final |" in table


def test_train_leaves_its_args_as_given_and_records_the_settings_it_used(plant_id, tmp_path):
    from dataclasses import replace

    from sb3_latent.zoo.runs import read_yaml
    from sb3_latent.zoo.training import TrainArgs, train

    args = TrainArgs(algo="bc", dataset=plant_id, n_timesteps=20, eval_freq=10, log_folder=str(tmp_path),
                     ope_fqe_steps=10, hyperparams={"batch_size": 16}, no_progress=True, verbose=0)  # fmt: skip
    given = replace(args)
    summary = train(args)
    assert args == given  # the dataset records no env: the run goes --no-env with OPE, a copy of args says so
    saved = read_yaml(Path(summary["run_dir"]) / "args.yml")
    assert (saved["no_env"], saved["ope"], saved["select_by"]) == (True, True, "ope")
    assert summary["evaluation"] == "ope" and summary["select_by"] == "ope"
