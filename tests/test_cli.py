"""The `sb3-latent` command line: train / enjoy / plot, their --help, and their error messages."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest

from sb3_latent.cli import build_parser, main
from tests.conftest import end_stopped_child, start_to_kill_point, wait_for_kill_point

TINY = ["--hyperparams", "batch_size:16", "policy_kwargs:dict(net_arch=[16])"]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("name", ["train", "enjoy", "plot"])
def test_help_lists_every_flag_with_its_default(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    parser = _subparsers()[name]
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        for flag in action.option_strings or [action.metavar]:
            assert flag in text, (name, flag)
        help_text = " ".join((action.help or "").split())
        assert help_text.split(" (")[0] in text
        if not action.required and action.option_strings:
            assert "default:" in (action.help or "") or f"(default: {action.default})" in text, (
                name,
                action.dest,
            )


def test_train_flags_are_the_documented_contract():
    flags = {s for a in _subparsers()["train"]._actions for s in a.option_strings}
    assert flags == {
        "-h",
        "--help",
        "--algo",
        "--dataset",
        "--env",
        "-conf",
        "--conf-file",
        "--n-timesteps",
        "--seed",
        "-f",
        "--log-folder",
        "--eval-freq",
        "--eval-episodes",
        "--device",
        "--num-threads",
        "--hyperparams",
        "-tb",
        "--tensorboard-log",
        "--no-progress",
        "--resume",
        "--exp-id",
        "--keep-checkpoints",
        "--gym-packages",
        "--no-env",
        "--ope",
        "--ope-fraction",
        "--ope-fqe-steps",
        "--select-by",
        # experiment tracking (rl-zoo3's flags)
        "--track",
        "--wandb-project-name",
        "--wandb-entity",
        "--wandb-group",
        "-tags",
        "--wandb-tags",
        # hyperparameter search with Optuna (rl-zoo3's flags)
        "-optimize",
        "--optimize-hyperparameters",
        "--optimize",
        "--n-trials",
        "--max-total-trials",
        "--sampler",
        "--pruner",
        "--n-startup-trials",
        "--n-jobs",
        "--n-evaluations",
        "--storage",
        "--study-name",
    }
    enjoy = {s for a in _subparsers()["enjoy"]._actions for s in a.option_strings}
    assert enjoy == {
        "-h",
        "--help",
        "--algo",
        "--dataset",
        "-f",
        "--log-folder",
        "--exp-id",
        "--n-episodes",
        "--deterministic",
        "--stochastic",
        "--load-best",
        "--load-checkpoint",
        "--load-last-checkpoint",
        "--seed",
        "--device",
        "--render",
        "--record-video",
        "--gym-packages",
    }


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--algo", "nope"], ["argument --algo", "unknown algorithm", "plas, plas_p, dqs", "bc, td3"]),
        (["--algo", "ppo"], ["argument --algo", "on-policy"]),
        (
            ["--algo", "bc", "--device", "gpu"],
            ["argument --device", "invalid choice: 'gpu'", "auto", "cpu", "cuda"],
        ),
        (["--algo", "bc", "--eval-episodes", "0"], ["argument --eval-episodes", "expected an integer >= 1"]),
        (["--algo", "bc", "--n-timesteps", "lots"], ["argument --n-timesteps", "expected an integer >= 0"]),
        (["--algo", "bc", "--hyperparams", "batch_size"], ["argument --hyperparams", "expected key:value"]),
    ],
)
def test_bad_flag_values_name_the_flag_and_the_accepted_values(argv, expected, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--dataset", "me/x-v0", *argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    for part in expected:
        assert part in err, (part, err)


def test_float_step_counts_are_accepted():
    args = build_parser().parse_args(
        ["train", "--algo", "td3", "--dataset", "x/y-v0", "--n-timesteps", "1e5"]
    )
    assert args.n_timesteps == 100_000 and args.algo == "td3"


def test_train_enjoy_plot_end_to_end(pendulum_id, tmp_path, capsys):
    logs = str(tmp_path / "logs")
    code = main(
        [
            "train",
            "--algo",
            "bc",
            "--dataset",
            pendulum_id,
            "-f",
            logs,
            "--n-timesteps",
            "20",
            "--eval-freq",
            "10",
            "--eval-episodes",
            "1",
            "--device",
            "cpu",
            "--no-progress",
            "--seed",
            "2",
            *TINY,
        ]
    )
    assert code == 0
    run = tmp_path / "logs" / "bc" / "test-pendulum-random-v0_1"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["n_timesteps"] == 20 and summary["seed"] == 2
    assert "Log path:" in capsys.readouterr().out

    assert (
        main(
            [
                "enjoy",
                "--algo",
                "bc",
                "--dataset",
                pendulum_id,
                "-f",
                logs,
                "--n-episodes",
                "2",
                "--deterministic",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "episode 1: return" in out and "normalized score" in out and str(run) in out

    png = tmp_path / "curves.png"
    assert main(["plot", logs, "-o", str(png)]) == 0
    assert png.stat().st_size > 1000 and f"Wrote {png}" in capsys.readouterr().out


def test_errors_are_one_line_naming_what_is_wrong(pendulum_id, tmp_path, capsys):
    logs = str(tmp_path / "logs")
    base = [
        "train",
        "--algo",
        "td3",
        "--dataset",
        pendulum_id,
        "-f",
        logs,
        "--n-timesteps",
        "5",
        "--no-progress",
    ]

    assert main([*base, "--hyperparams", "learnin_rate:1e-3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        "sb3-latent train: error: td3: unknown hyperparameter 'learnin_rate' (from --hyperparams)"
    )
    assert "Valid keys:" in err and "learning_rate" in err and "policy_delay" in err

    assert main([*base, "--hyperparams", "normalize:True"]) == 2
    assert "'normalize' (from --hyperparams) is not accepted: VecNormalize" in capsys.readouterr().err

    conf = tmp_path / "td3.yml"
    conf.write_text("default:\n  frame_stack: 4\n")
    assert main([*base, "-conf", str(conf)]) == 2
    assert f"'frame_stack' (from {conf} [default]) is not accepted" in capsys.readouterr().err

    assert main(["train", "--algo", "bc", "--dataset", "me/missing-v0", "-f", logs, "--no-progress"]) == 2
    assert "'me/missing-v0' is not in the local Minari folder" in capsys.readouterr().err

    assert main(["enjoy", "--algo", "bc", "--dataset", pendulum_id, "-f", logs]) == 2
    assert "No run of bc on test/pendulum/random-v0" in capsys.readouterr().err

    assert main(["plot", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "logs" / "td3").exists() or not any((tmp_path / "logs" / "td3").iterdir())


def test_ctrl_c_saves_a_checkpoint_and_resume_continues(pendulum_id, tmp_path):
    """A real SIGINT to a running `sb3-latent train`, then `--resume`."""
    logs = tmp_path / "logs"
    cmd = [
        sys.executable,
        "-c",
        "import sys; from sb3_latent.cli import main; sys.exit(main())",
        "train",
        "--algo",
        "bc",
        "--dataset",
        pendulum_id,
        "-f",
        str(logs),
        "--eval-freq",
        "500",
        "--eval-episodes",
        "1",
        "--device",
        "cpu",
        "--no-progress",
        *TINY,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    checkpoints = logs / "bc" / "test-pendulum-random-v0_1" / "checkpoints"
    # Ctrl-C once the checkpoint at step 500 is written: the child stops itself there and gets SIGINT
    proc = start_to_kill_point([*cmd[3:], "--n-timesteps", "10000000"], env, "after:rl_model_500_steps.zip")
    assert wait_for_kill_point(proc) == str(checkpoints / "rl_model_500_steps.zip")
    end_stopped_child(proc, signal.SIGINT)
    err, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "checkpoint saved to" in err and "--resume --exp-id 1" in err  # this run, not the latest one
    from sb3_latent.offline import latest_checkpoint

    step = int(latest_checkpoint(checkpoints).stem.split("_")[2])
    assert step == 500  # the Ctrl-C checkpoint of the interrupted chunk's end, the same step

    done = subprocess.run(
        [*cmd, "--n-timesteps", str(step + 100), "--resume"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads((checkpoints.parent / "summary.json").read_text())
    assert summary["resumed_from"] == step and summary["n_timesteps"] == step + 100
    assert not (logs / "bc" / "test-pendulum-random-v0_2").exists()


class RenderPointEnv(gym.Env):
    """A 1-D point that renders small RGB frames (no display or GL needed)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}
    observation_space = gym.spaces.Box(-5.0, 5.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = 0.0, 0
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x = float(np.clip(self.x + float(action[0]), -5, 5))
        self.t += 1
        return np.array([self.x], np.float32), -abs(self.x - 3.0), False, False, {}

    def render(self):
        frame = np.zeros((32, 32, 3), np.uint8)
        frame[:, int((self.x + 5) * 3)] = 255
        return frame


def test_enjoy_records_videos_and_explains_a_missing_renderer(minari_root, pendulum_id, tmp_path, capsys):
    pytest.importorskip("moviepy", reason="--record-video needs moviepy (the zoo extra): pip install 'sb3-latent[zoo]'")
    from sb3_latent.collect import BehaviourPolicy, collect

    env_id = "sb3_latent_test/RenderPoint-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point="tests.test_cli:RenderPointEnv", max_episode_steps=10)
    collect(
        env_id, "test/renderpoint/random-v0", [BehaviourPolicy.random(60)], progress_bar=False, overwrite=True
    )
    logs = str(tmp_path / "logs")
    assert (
        main(
            [
                "train",
                "--algo",
                "bc",
                "--dataset",
                "test/renderpoint/random-v0",
                "-f",
                logs,
                "--n-timesteps",
                "5",
                "--eval-episodes",
                "1",
                "--no-progress",
                *TINY,
            ]
        )
        == 0
    )
    videos = tmp_path / "videos"
    assert (
        main(
            [
                "enjoy",
                "--algo",
                "bc",
                "--dataset",
                "test/renderpoint/random-v0",
                "-f",
                logs,
                "--n-episodes",
                "2",
                "--record-video",
                str(videos),
            ]
        )
        == 0
    )
    assert len(list(videos.glob("*.mp4"))) == 2
    capsys.readouterr()

    # Pendulum renders with pygame (not a dependency): without it, a clear error rather than a traceback
    try:
        import pygame  # noqa: F401
    except ImportError:
        assert (
            main(
                [
                    "train",
                    "--algo",
                    "bc",
                    "--dataset",
                    pendulum_id,
                    "-f",
                    logs,
                    "--n-timesteps",
                    "5",
                    "--eval-episodes",
                    "1",
                    "--no-progress",
                    *TINY,
                ]
            )
            == 0
        )
        assert (
            main(
                ["enjoy", "--algo", "bc", "--dataset", pendulum_id, "-f", logs, "--record-video", str(videos)]
            )
            == 2
        )
        assert "--record-video: the env cannot render here" in capsys.readouterr().err


def test_tensorboard_flag(pendulum_id, tmp_path, capsys):
    args = [
        "train",
        "--algo",
        "bc",
        "--dataset",
        pendulum_id,
        "-f",
        str(tmp_path / "logs"),
        "--n-timesteps",
        "10",
        "--eval-freq",
        "5",
        "--eval-episodes",
        "1",
        "--no-progress",
        "-tb",
        str(tmp_path / "tb"),
        *TINY,
    ]
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        assert main(args) == 2
        assert "-tb/--tensorboard-log needs tensorboard: pip install tensorboard" in capsys.readouterr().err
        assert not (tmp_path / "logs").exists()
        return
    assert main(args) == 0
    assert list((tmp_path / "tb" / "bc" / "test-pendulum-random-v0_1").glob("events.out.tfevents.*"))


def _peers_parser() -> argparse.ArgumentParser:
    from sb3_latent.peers.cli import build_parser as peers_parser

    return peers_parser()


NUM_THREADS_COMMANDS = {
    "train": ["train", "--algo", "bc", "--dataset", "x/y-v0"],
    "finetune": ["finetune", "--run", "logs/bc/x-y-v0_1"],
    "benchmark": ["benchmark", "--algos", "bc", "--datasets", "x/y-v0", "--n-timesteps", "10"],
}


@pytest.mark.parametrize("command", sorted(NUM_THREADS_COMMANDS))
def test_num_threads_is_a_flag_of_train_finetune_and_benchmark(command):
    from sb3_latent.benchmark.cli import finetune_plan, grid_call
    from sb3_latent.cli_utils import DEFAULT_NUM_THREADS

    argv = NUM_THREADS_COMMANDS[command]
    assert build_parser().parse_args([*argv, "--num-threads", "3"]).num_threads == 3
    assert build_parser().parse_args([*argv, "--num-threads", "-1"]).num_threads == -1  # torch's default
    default = build_parser().parse_args(argv).num_threads
    if command != "benchmark":
        assert default == DEFAULT_NUM_THREADS
        return
    # each cell's train (and finetune) gets --num-threads: the grid's, else --cpus-per-run
    assert default is None
    extra, _ = grid_call(build_parser().parse_args([*argv, "--cpus-per-run", "2"]))
    assert extra[extra.index("--num-threads") + 1] == "2"
    args = build_parser().parse_args([*argv, "--num-threads", "4", "--finetune", "100"])
    extra, _ = grid_call(args)
    assert extra[extra.index("--num-threads") + 1] == "4"
    plan = finetune_plan(args, [])
    assert plan.args[plan.args.index("--num-threads") + 1] == "4"
    # a peer cell runs `python -m sb3_latent.peers` with the same extra flags
    peer = _peers_parser().parse_args(["--algo", "d3rlpy:iql", "--dataset", "x/y-v0", "--n-timesteps", "1", *extra])
    assert peer.num_threads == 4


@pytest.mark.parametrize("command", sorted(NUM_THREADS_COMMANDS))
@pytest.mark.parametrize("value", ["-5", "two", "1.5"])
def test_a_bad_num_threads_is_one_error_line_exit_2(command, value, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*NUM_THREADS_COMMANDS[command], "--num-threads", value])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --num-threads: expected an integer >= 1, or -1 or 0 for torch's default, got '{value}'" in err


def test_num_threads_sets_torch_threads_before_training_and_the_summary_records_them(pendulum_id, tmp_path):
    import torch

    before = torch.get_num_threads()
    try:
        argv = ["train", "--algo", "bc", "--dataset", pendulum_id, "-f", str(tmp_path / "logs"), "--n-timesteps", "5",
                "--eval-freq", "0", "--eval-episodes", "1", "--device", "cpu", "--no-progress", *TINY]  # fmt: skip
        assert main([*argv, "--num-threads", "2"]) == 0
        summary = json.loads((tmp_path / "logs" / "bc" / "test-pendulum-random-v0_1" / "summary.json").read_text())
        assert summary["torch_threads"] == 2 == torch.get_num_threads()
        torch.set_num_threads(3)
        assert main([*argv, "--num-threads", "0"]) == 0  # torch's default: left as it is
        summary = json.loads((tmp_path / "logs" / "bc" / "test-pendulum-random-v0_2" / "summary.json").read_text())
        assert summary["torch_threads"] == 3
    finally:
        torch.set_num_threads(before)


def test_the_ctrl_c_hint_names_the_run_made_even_beside_other_seeds(tmp_path):
    """In a seed grid `--resume` alone takes the latest run: the hint's --exp-id is the interrupted one's."""
    from sb3_latent.cli_utils import RunWatch

    base = tmp_path / "bc"

    def make(n: int, seed: int) -> None:
        (base / f"x-y-v0_{n}").mkdir(parents=True)
        (base / f"x-y-v0_{n}" / "args.yml").write_text(f"seed: {seed}\n")

    make(1, 0)
    watch, other = RunWatch(tmp_path, "bc", "x/y-v0", seed=1), RunWatch(tmp_path, "bc", "x/y-v0", seed=2)
    assert watch.exp_id() is None and watch.exp_id_flag() == ""  # stopped before its folder was made
    make(2, 1)
    make(3, 2)  # another seed's run, started at the same time
    assert watch.exp_id_flag() == " --exp-id 2" and other.exp_id() == 3
    assert RunWatch(tmp_path, "bc", "x/y-v0", resume=True).exp_id() == 3  # --resume: the latest
    assert RunWatch(tmp_path, "bc", "x/y-v0", resume=True, exp_id=1).exp_id() == 1


def test_the_finetune_ctrl_c_hint_names_the_fine_tune_it_was(tmp_path, monkeypatch, capsys):
    import sb3_latent.finetune.run as finetune_module

    source = tmp_path / "bc" / "x-y-v0_1"
    source.mkdir(parents=True)
    (source / "args.yml").write_text("algo: bc\ndataset: x/y-v0\nseed: 0\n")
    (tmp_path / "finetune-bc" / "x-y-v0_1").mkdir(parents=True)  # an earlier fine-tune of the run

    def interrupted(args):
        (tmp_path / "finetune-bc" / "x-y-v0_2").mkdir()
        raise KeyboardInterrupt

    monkeypatch.setattr(finetune_module, "finetune_run", interrupted)
    assert main(["finetune", "--run", str(source), "--n-timesteps", "10", "--device", "cpu"]) == 130
    assert f"sb3-latent finetune --run {source} --resume --exp-id 2" in capsys.readouterr().err
