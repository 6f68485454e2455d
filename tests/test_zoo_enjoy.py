"""``sb3-latent enjoy`` as rl-zoo's: deterministic by default, the run's own evaluation replayed, its models and fine-tunes.

Every algorithm of tests/test_contract.py (the PLAS variants as the zoo's ``plas`` and ``plas_p``)
trains a tiny run evaluated twice (steps 10 and 20, two Pendulum episodes each); ``enjoy``'s
default rollout then returns exactly the final evaluation's episodes (``summary.json``'s
``final_return``), ``--load-best`` the best one's and ``--load-checkpoint 10`` the first one's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_latent.cli import main
from sb3_latent.finetune.run import finetune_run
from sb3_latent.zoo import rollout, training
from tests.conftest import ZOO_TINY as TINY
from tests.conftest import Interrupt

MLP = {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"}
#: zoo algorithm -> tiny hyperparameters, one per algorithm of the contract tests
ALGOS = {
    "bc": MLP,
    "td3bc": MLP,
    "iql": MLP,
    "td3": MLP,
    "sac": MLP,
    "ddpg": MLP,
    "dqs": TINY["dqs"],
    "diffusion_ql": TINY["dqs"],
    "diffusion_bc": TINY["dqs"],
    "plas": TINY["plas"],
    "plas_p": TINY["plas"],
}
EVAL_EPISODES = 2


def _train(algo: str, log_folder: Path, dataset: str, **kwargs) -> dict:
    kwargs = {"n_timesteps": 20, "eval_freq": 10, **kwargs}
    return training.train(algo=algo, dataset=dataset, log_folder=str(log_folder), eval_episodes=EVAL_EPISODES,
                          device="cpu", hyperparams=dict(ALGOS[algo]), no_progress=True, verbose=0, **kwargs)  # fmt: skip


@pytest.fixture(scope="module")
def trained(pendulum_id, tmp_path_factory):
    """algo -> (the log folder, the summary) of its tiny run, trained once for the module."""
    logs, made = tmp_path_factory.mktemp("logs"), {}

    def get(algo: str) -> tuple[Path, dict]:
        if algo not in made:
            made[algo] = (logs, _train(algo, logs, pendulum_id))
        return made[algo]

    return get


def _evaluations(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(Path(run_dir) / "evaluations.npz") as ev:
        return {k: ev[k] for k in ev.files}


@pytest.mark.parametrize("algo", list(ALGOS))
def test_enjoy_replays_the_runs_own_evaluations(algo, trained, pendulum_id):
    logs, summary = trained(algo)
    ev = _evaluations(summary["run_dir"])
    assert ev["timesteps"].tolist() == [10, 20]

    final = rollout.enjoy(algo, pendulum_id, log_folder=str(logs), device="cpu")
    assert final.mean_return == summary["final_return"]
    assert (
        final.returns.tolist() == ev["results"][-1].tolist() and final.lengths.tolist() == ev["ep_lengths"][-1].tolist()
    )
    assert final.mean_normalized_score == pytest.approx(summary["final_normalized_score"], rel=1e-12)

    best = rollout.enjoy(algo, pendulum_id, log_folder=str(logs), device="cpu", load_best=True)
    assert best.mean_return == summary["best_return"]
    first = rollout.enjoy(algo, pendulum_id, log_folder=str(logs), device="cpu", load_checkpoint=10)
    assert first.returns.tolist() == ev["results"][0].tolist()


def test_fresh_episodes_with_a_seed(trained, pendulum_id, capsys):
    logs, summary = trained("bc")
    replayed = rollout.enjoy("bc", pendulum_id, log_folder=str(logs), device="cpu")
    out = capsys.readouterr().out
    assert "evaluation at step 20: env seeded 10000, after the 3 resets of the evaluations before it" in out
    # the final evaluation's episodes are not the first ones of its env: the resets before them count
    fresh = rollout.enjoy("bc", pendulum_id, log_folder=str(logs), device="cpu", seed=10_000, n_episodes=3)
    assert "env seeded 10000)" in capsys.readouterr().out
    assert len(fresh.returns) == 3 and fresh.returns[:2].tolist() != replayed.returns.tolist()


def test_a_resumed_run_is_replayed_from_its_resume(pendulum_id, tmp_path, monkeypatch):
    # the resumed process seeds a new evaluation env: its evaluations count from the resume
    with monkeypatch.context() as mp, pytest.raises(KeyboardInterrupt):
        mp.setattr(training, "_extra_callbacks", lambda spec: [Interrupt(15)])
        _train("bc", tmp_path, pendulum_id, n_timesteps=40)
    summary = training.train(algo="bc", dataset=pendulum_id, log_folder=str(tmp_path), device="cpu",
                             no_progress=True, verbose=0, resume=True)  # fmt: skip
    assert summary["resumed_from"] == 20 and summary["eval_timesteps"] == [10, 20, 30, 40]
    result = rollout.enjoy("bc", pendulum_id, log_folder=str(tmp_path), device="cpu")
    assert result.mean_return == summary["final_return"]
    ev = _evaluations(summary["run_dir"])
    for step, row in ((20, 1), (30, 2)):  # the checkpoint at 10 is pruned (the newest 3 kept)
        again = rollout.enjoy("bc", pendulum_id, log_folder=str(tmp_path), device="cpu", load_checkpoint=step)
        assert again.returns.tolist() == ev["results"][row].tolist(), step


def test_enjoy_opens_finetuning_runs(trained, pendulum_id, tmp_path, capsys):
    logs, source = trained("bc")
    summary = finetune_run(run=source["run_dir"], n_timesteps=40, log_folder=str(tmp_path), eval_freq=20,
                           eval_episodes=EVAL_EPISODES, device="cpu", no_progress=True, verbose=0)  # fmt: skip
    assert summary["eval_timesteps"] == [0, 20, 40]
    ev = _evaluations(summary["run_dir"])
    # online, SB3 evaluates at a step before that step's gradient update: the checkpoint saved with the
    # final evaluation is the policy it scored, final_model.zip has one update more
    scored = rollout.enjoy("finetune-bc", pendulum_id, log_folder=str(tmp_path), device="cpu", load_checkpoint=40)
    assert scored.mean_return == summary["final_return"]
    final = rollout.enjoy("finetune-bc", pendulum_id, log_folder=str(tmp_path), device="cpu")
    assert final.lengths.tolist() == ev["ep_lengths"][-1].tolist()
    best = rollout.enjoy("finetune-bc", pendulum_id, log_folder=str(tmp_path), device="cpu", load_best=True)
    assert best.mean_return == summary["best_return"]
    capsys.readouterr()
    assert main(["enjoy", "--algo", "finetune-bc", "--dataset", pendulum_id, "-f", str(tmp_path),
                 "--load-checkpoint", "20", "--device", "cpu"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert f"finetune-bc/{Path(summary['run_dir']).name}/checkpoints/rl_model_20_steps.zip" in out
    assert f"return {ev['results'][1].mean():.1f} +/-" in out.splitlines()[-1]


def _enjoy_cli(logs: Path, dataset: str, *flags: str) -> list[str]:
    return ["enjoy", "--algo", "sac", "--dataset", dataset, "-f", str(logs), "--device", "cpu", *flags]


def test_cli_is_deterministic_by_default_and_samples_with_stochastic(trained, pendulum_id, capsys):
    logs, summary = trained("sac")
    capsys.readouterr()
    assert main(_enjoy_cli(logs, pendulum_id)) == 0
    default = capsys.readouterr().out
    assert "final_model.zip (deterministic actions;" in default
    assert f"return {summary['final_return']:.1f} +/-" in default.splitlines()[-1]
    assert main(_enjoy_cli(logs, pendulum_id, "--deterministic")) == 0  # rl-zoo's flag, the default already
    assert capsys.readouterr().out == default
    th.manual_seed(0)
    assert main(_enjoy_cli(logs, pendulum_id, "--stochastic")) == 0
    sampled = capsys.readouterr().out
    assert "(stochastic actions;" in sampled and sampled.splitlines()[-1] != default.splitlines()[-1]
    assert main(_enjoy_cli(logs, pendulum_id, "--load-best", "--n-episodes", "1")) == 0
    out = capsys.readouterr().out
    assert "best_model.zip (deterministic actions;" in out and "over 1 episodes" in out


def test_cli_bad_input_is_one_line_and_exit_code_2(trained, pendulum_id, tmp_path, capsys):
    logs, _ = trained("sac")
    bad = {
        ("--load-checkpoint", "7"): "--load-checkpoint 7: no ",
        ("--algo", "finetune-sac"): "No fine-tuning run of sac",
        ("--exp-id", "9"): "--exp-id 9: no run",
    }
    if not th.cuda.is_available():
        bad[("--device", "cuda")] = "CUDA is not available"
    capsys.readouterr()
    for flags, message in bad.items():
        assert main(_enjoy_cli(logs, pendulum_id, *flags)) == 2, flags
        err = capsys.readouterr().err
        assert err.startswith("sb3-latent enjoy: error:") and message in err and err.count("\n") == 1, err
    assert main(_enjoy_cli(logs, pendulum_id, "--load-checkpoint", "7")) == 2
    assert "checkpoints at steps: [10, 20]" in capsys.readouterr().err
    for flags in (("--load-best", "--load-checkpoint", "10"), ("--stochastic", "--deterministic")):
        with pytest.raises(SystemExit) as exc:
            main(_enjoy_cli(logs, pendulum_id, *flags))
        assert exc.value.code == 2
    empty = tmp_path / "sac" / "test-pendulum-random-v0_1"
    empty.mkdir(parents=True)
    assert main(_enjoy_cli(tmp_path, pendulum_id, "--load-best")) == 2
    assert "has no best_model.zip" in capsys.readouterr().err


def test_a_video_holds_exactly_the_replayed_episodes(minari_root, tmp_path):
    pytest.importorskip("moviepy", reason="--record-video needs moviepy (the zoo extra): pip install 'sb3-latent[zoo]'")
    import gymnasium as gym

    from sb3_latent.collect import BehaviourPolicy, collect

    env_id = "sb3_latent_test/RenderPoint-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point="tests.test_cli:RenderPointEnv", max_episode_steps=10)
    dataset = "test/renderpoint/random-v0"
    collect(env_id, dataset, [BehaviourPolicy.random(60)], progress_bar=False, overwrite=True)
    summary = _train("bc", tmp_path / "logs", dataset, n_timesteps=10, eval_freq=5)
    videos = tmp_path / "videos"
    result = rollout.enjoy("bc", dataset, log_folder=str(tmp_path / "logs"), device="cpu", record_video=str(videos))
    assert result.mean_return == summary["final_return"]
    # the resets of the evaluation before it are made below the video wrapper: no clip of theirs
    names = sorted(p.name for p in videos.glob("*.mp4"))
    assert names == [f"bc-{Path(summary['run_dir']).name}-episode-{i}.mp4" for i in range(EVAL_EPISODES)]
