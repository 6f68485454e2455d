"""Goal envs end to end: record a gymnasium-robotics PointMaze dataset with `sb3-latent collect`, train PLAS
and DQS on it with `sb3-latent train`, and read the success rate from the run folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import minari
import numpy as np
import pytest

from sb3_latent.cli import main

pytest.importorskip("gymnasium_robotics", reason="the mazes need gymnasium-robotics: pip install 'sb3-latent[robotics]'")

MAZE = "test/pointmaze/umaze-random-v0"
TINY = {
    "plas": ["batch_size:16", "policy_kwargs:dict(net_arch=[16])", "cvae_n_timesteps:20", "cvae_hidden_sizes:[16, 16]"],
    "dqs": [
        "batch_size:16",
        "n_action_candidates:2",
        "critic_layer_norm:False",
        "policy_kwargs:dict(net_arch=[16, 16], critic_net_arch=[16, 16])",
    ],
}


@pytest.fixture(scope="module")
def maze_id(minari_root):
    """400 random PointMaze_UMaze-v3 steps (a 300-step episode and a cut one), recorded by a fresh interpreter:
    nothing imported gymnasium_robotics there, so `collect` has to (the env id is not known to Gymnasium before)."""
    cmd = [sys.executable, "-m", "sb3_latent", "collect", "--env", "PointMaze_UMaze-v3", "--dataset", MAZE]
    cmd += ["--policy", "random:400", "--seed", "3", "--no-progress", "--overwrite", "--flush-steps", "150"]
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root)}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert f"recorded {MAZE}: 2 episodes, 400 steps" in proc.stdout
    return MAZE


def test_a_maze_dataset_records_its_env_without_a_module_prefix(maze_id, minari_root, capsys):
    assert minari.load_dataset(maze_id).env_spec.id == "PointMaze_UMaze-v3"
    prefixed = "test/pointmaze/prefixed-v0"
    argv = ["collect", "--env", "gymnasium_robotics:PointMaze_UMaze-v3", "--dataset", prefixed]
    assert main([*argv, "--policy", "random:50", "--no-progress"]) == 0
    ds = minari.load_dataset(prefixed)
    assert ds.env_spec.id == "PointMaze_UMaze-v3" and ds.total_steps == 50
    assert ds.recover_environment(eval_env=True).spec.id == "PointMaze_UMaze-v3"


@pytest.mark.parametrize("algo", ["plas", "dqs"])
def test_plas_and_dqs_train_on_a_maze_and_report_a_success_rate(maze_id, algo, tmp_path, capsys):
    logs = str(tmp_path / "logs")
    env = ["--env", "gymnasium_robotics:PointMaze_UMaze-v3"] if algo == "plas" else []  # the module-prefixed id too
    argv = ["train", "--algo", algo, "--dataset", maze_id, *env, "-f", logs, "--n-timesteps", "10", "--eval-freq", "0"]
    argv += ["--eval-episodes", "2", "--device", "cpu", "--no-progress", "--hyperparams", *TINY[algo]]
    assert main(argv) == 0, capsys.readouterr().err
    (run,) = (tmp_path / "logs" / algo).glob("test-pointmaze-umaze-random-v0_*")
    summary = json.loads((run / "summary.json").read_text())
    with np.load(run / "evaluations.npz") as ev:
        successes = ev["successes"]
    assert successes.shape == (1, 2) and set(np.unique(successes)) <= {0, 1}  # one (final) evaluation of 2 episodes
    # the rate is the share of the evaluation's episodes that ended in the goal
    assert isinstance(summary["final_success_rate"], float) and summary["final_success_rate"] == successes[-1].mean()
    assert summary["best_success_rate"] == successes.mean(axis=1).max()
    assert main(["enjoy", "--algo", algo, "--dataset", maze_id, "-f", logs, "--n-episodes", "1"]) == 0


def test_train_with_an_unknown_env_or_module_is_one_line_with_exit_code_2(maze_id, tmp_path, capsys):
    base = ["train", "--algo", "bc", "--dataset", maze_id, "-f", str(tmp_path / "logs"), "--no-progress"]
    for extra, expected in [
        (["--env", "PointMaze_Nowhere-v3"], "env id 'PointMaze_Nowhere-v3' is not registered"),
        (["--gym-packages", "nope_mod"], "--gym-packages nope_mod: no module named 'nope_mod'"),
    ]:
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("sb3-latent train: error: ") and expected in err and err.count("\n") == 1, err
    assert not (tmp_path / "logs").exists()
