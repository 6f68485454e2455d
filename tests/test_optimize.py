"""`sb3-latent train --optimize`: the search spaces, two workers on one SQLite study, the report and its zoo entry,
a study stopped by Ctrl-C and continued, the OPE objective without an env, and pruning."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

optuna = pytest.importorskip("optuna", reason="needs the optimize extra: pip install 'sb3-latent[optimize]'")

from sb3_latent.cli import main  # noqa: E402
from sb3_latent.zoo.config import load_config_file, select_entry  # noqa: E402
from sb3_latent.zoo.hyperparams_opt import HYPERPARAMS_SAMPLER  # noqa: E402
from sb3_latent.zoo.optimize import TrialReporter  # noqa: E402
from sb3_latent.zoo.registry import get_algo  # noqa: E402
from sb3_latent.zoo.training import TrainArgs, merged_hyperparams  # noqa: E402

#: tiny TD3+BC trials: 100 gradient steps, evaluated at 50 and 100 on one Pendulum episode
TINY = ["--n-timesteps", "100", "--n-evaluations", "2", "--eval-episodes", "1", "--device", "cpu", "--no-progress",
        "--hyperparams", "batch_size:16", "policy_kwargs:dict(net_arch=[16])"]  # fmt: skip


def _study_argv(dataset: str, log_folder: Path, storage: str, n_trials: int, *extra: str) -> list[str]:
    return ["train", "--algo", "td3bc", "--dataset", dataset, "-f", str(log_folder), *TINY, "--optimize",
            "--n-trials", str(n_trials), "--sampler", "random", "--storage", storage, "--study-name", "tiny", *extra]  # fmt: skip


@pytest.fixture(scope="module")
def two_workers(pendulum_id, tmp_path_factory):
    """A study of 2 + 2 trials run by two `sb3-latent train --optimize` processes at once on one SQLite file."""
    root = tmp_path_factory.mktemp("study")
    storage = f"sqlite:///{root / 'study.db'}"
    argv = _study_argv(pendulum_id, root / "logs", storage, 2, "--pruner", "none")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    workers = [subprocess.Popen([sys.executable, "-m", "sb3_latent", *argv], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True) for _ in range(2)]  # fmt: skip
    outputs = [w.communicate(timeout=600)[0] for w in workers]
    for w, out in zip(workers, outputs, strict=True):
        assert w.returncode == 0, out
    return root, storage, pendulum_id


def test_every_algorithm_has_a_search_space_of_its_own_keys():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for name, sample in HYPERPARAMS_SAMPLER.items():
        algo = get_algo(name)
        config, _, _ = merged_hyperparams(TrainArgs(algo=name, dataset="sb3-latent/hopper/mixed-v0"), algo)
        params = sample(study.ask(), config)
        algo.check({**config, **params})  # the zoo's own checks: every key is the algorithm's, every value valid
    expected = {
        "plas": {"cvae_hidden_sizes", "cvae_n_timesteps", "cvae_learning_rate", "max_latent_action", "learning_rate",
                 "policy_kwargs"},
        "dqs": {"eta", "n_diffusion_steps", "n_action_candidates", "learning_rate"},
        "td3bc": {"alpha", "learning_rate"},
        "iql": {"expectile", "temperature", "learning_rate"},
    }  # fmt: skip
    for name, keys in expected.items():
        config, _, _ = merged_hyperparams(TrainArgs(algo=name, dataset="sb3-latent/hopper/mixed-v0"), get_algo(name))
        assert set(HYPERPARAMS_SAMPLER[name](study.ask(), config)) == keys
    plas = HYPERPARAMS_SAMPLER["plas"](study.ask(), {"n_timesteps": 1000, "policy_kwargs": "dict(net_arch=[400, 300])"})
    assert plas["policy_kwargs"]["net_arch"] == [400, 300] and "actor_lr_scale" in plas["policy_kwargs"]
    assert 250 <= plas["cvae_n_timesteps"] <= 2000  # a factor of the budget being tuned


def test_two_workers_share_one_sqlite_study(two_workers):
    root, storage, _ = two_workers
    study = optuna.load_study(study_name="tiny", storage=storage)
    trials = study.get_trials()
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]  # none lost, none counted twice
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    workers = [t.user_attrs["worker"] for t in trials]
    assert len(set(workers)) == 2 and all(workers.count(w) == 2 for w in workers)
    run_dirs = [Path(t.user_attrs["run_dir"]) for t in trials]
    assert len(set(run_dirs)) == 4
    for t, run_dir in zip(trials, run_dirs, strict=True):
        summary = json.loads((run_dir / "summary.json").read_text())
        assert t.value == pytest.approx(summary["final_normalized_score"])
        assert summary["n_timesteps"] == 100 and summary["eval_timesteps"] == [50, 100]
        assert sorted(t.intermediate_values) == [50, 100]  # each evaluation reported to the trial
        assert yaml.safe_load((run_dir / "config.yml").read_text())["alpha"] == pytest.approx(t.params["alpha"])
    assert len({t.params["alpha"] for t in trials}) == 4  # unseeded samplers: the workers draw apart


def test_the_study_report_names_the_best_trial_and_writes_its_zoo_entry(two_workers):
    root, storage, dataset = two_workers
    study = optuna.load_study(study_name="tiny", storage=storage)
    out = root / "logs" / "optuna" / "tiny"
    report = json.loads((out / "report.json").read_text())
    assert report["n_trials"] == 4 and report["states"] == {"COMPLETE": 4}
    assert report["best_trial"]["number"] == study.best_trial.number
    assert set(report["importances"]) == {"alpha", "learning_rate"}
    assert "## Best trial" in (out / "report.md").read_text()
    for name in ("optimization_history", "intermediate_values", "param_importances", "slice"):
        assert (out / "plots" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"

    path = out / "best_td3bc.yml"
    key, entry = select_entry(load_config_file(path), dataset, str(path))  # pastes into zoo_configs/td3bc.yml
    assert key == dataset
    get_algo("td3bc").check(dict(entry))
    assert entry["alpha"] == pytest.approx(study.best_trial.params["alpha"], rel=1e-3)
    assert entry["policy_kwargs"] == "dict(net_arch=[16])" and entry["batch_size"] == 16 and entry["n_timesteps"] == 100


def test_a_study_stopped_by_ctrl_c_continues_with_its_finished_trials(pendulum_id, tmp_path, monkeypatch):
    from sb3_latent.zoo import training

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    real_train, calls = training.train, []

    def interrupted_second(args):
        calls.append(args)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_train(args)

    monkeypatch.setattr(training, "train", interrupted_second)
    assert main(_study_argv(pendulum_id, tmp_path / "logs", storage, 3, "--pruner", "none")) == 130
    first = optuna.load_study(study_name="tiny", storage=storage).get_trials()
    assert [t.state.name for t in first] == ["COMPLETE", "FAIL"]
    assert json.loads((tmp_path / "logs" / "optuna" / "tiny" / "report.json").read_text())["states"] == {
        "COMPLETE": 1, "FAIL": 1}  # fmt: skip

    monkeypatch.setattr(training, "train", real_train)
    assert main(_study_argv(pendulum_id, tmp_path / "logs", storage, 1, "--pruner", "none")) == 0
    again = optuna.load_study(study_name="tiny", storage=storage).get_trials()
    assert [t.state.name for t in again] == ["COMPLETE", "FAIL", "COMPLETE"]
    assert (again[0].value, again[0].params) == (first[0].value, first[0].params)

    # the same study name for another algorithm is refused
    argv = _study_argv(pendulum_id, tmp_path / "logs", storage, 1)
    argv[argv.index("td3bc")] = "bc"
    assert main(argv) == 2


def test_without_an_env_the_objective_is_the_ope_estimate(pendulum_id, tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    argv = _study_argv(pendulum_id, tmp_path / "logs", storage, 1, "--no-env", "--ope-fqe-steps", "20",
                       "--ope-fraction", "0.34")  # one of the 3 episodes held out
    assert main(argv) == 0
    (trial,) = optuna.load_study(study_name="tiny", storage=storage).get_trials()
    summary = json.loads((Path(trial.user_attrs["run_dir"]) / "summary.json").read_text())
    assert summary["evaluation"] == "ope" and summary["final_return"] is None
    key = trial.user_attrs["objective_key"]
    assert key == "final_ope_fqe_value"
    assert trial.value == pytest.approx(summary[key])
    assert sorted(trial.intermediate_values) == [50, 100]


class _Trial:
    def __init__(self, prune: bool):
        self.reports, self.prune = [], prune

    def report(self, value, step):
        self.reports.append((step, value))

    def should_prune(self):
        return self.prune


def test_the_reporter_reports_each_evaluation_and_prunes_before_the_last():
    trial = _Trial(prune=False)
    reporter = TrialReporter(trial, "rollouts", n_timesteps=100)
    reporter.write({"train/critic_loss": 1.0}, {}, 10)
    reporter.write({"eval/mean_reward": -900.0, "eval/normalized_score": 40.0}, {}, 50)
    reporter.write({"eval/mean_reward": -800.0, "eval/normalized_score": 45.0}, {}, 100)
    assert trial.reports == [(50, 40.0), (100, 45.0)]

    trial = _Trial(prune=True)
    reporter = TrialReporter(trial, "rollouts", n_timesteps=100)
    with pytest.raises(optuna.TrialPruned):
        reporter.write({"eval/normalized_score": 40.0}, {}, 50)
    reporter.write({"eval/normalized_score": 45.0}, {}, 100)  # the final evaluation is the result, never pruned
    # without reference scores the return is the objective
    trial = _Trial(prune=False)
    TrialReporter(trial, "rollouts", n_timesteps=100).write({"eval/mean_reward": -900.0}, {}, 50)
    assert trial.reports == [(50, -900.0)]


def test_workers_write_the_report_in_turn_so_the_last_one_sees_every_finished_trial(tmp_path):
    import threading

    from filelock import FileLock

    from sb3_latent.zoo.optimize import write_report

    study = optuna.create_study(direction="maximize")
    study.add_trial(optuna.trial.create_trial(params={}, distributions={}, value=1.0))
    running = study.ask()  # another worker's trial, not finished yet
    done = threading.Event()
    with FileLock(str(tmp_path / ".report.lock")):  # that worker is writing its report
        writer = threading.Thread(target=lambda: (write_report(study, tmp_path, "sqlite:///x.db"), done.set()))
        writer.start()
        assert not done.wait(1.0)  # this worker waits its turn: it has not read the storage yet
        study.tell(running, 2.0)  # the other worker's trial finishes before it lets go
    writer.join(timeout=60)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["states"] == {"COMPLETE": 2} and report["best_trial"]["number"] == 1
