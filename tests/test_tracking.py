"""`--track`: train and finetune runs sent to Weights & Biases in its offline mode, read back with wandb's own reader
(``wandb leet inspect --json``); benchmark passes the flags on to its cells; the logger's output format."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

wandb = pytest.importorskip("wandb", reason="needs the track extra: pip install 'sb3-latent[track]'")

from sb3_latent.cli import main  # noqa: E402
from sb3_latent.zoo import training  # noqa: E402
from sb3_latent.zoo.config import ConfigError  # noqa: E402
from sb3_latent.zoo.tracking import Tracker, TrackSettings, WandbOutputFormat  # noqa: E402

TINY = ["--device", "cpu", "--no-progress", "--eval-episodes", "1",
        "--hyperparams", "batch_size:16", "policy_kwargs:dict(net_arch=[16])"]  # fmt: skip


@pytest.fixture
def offline_wandb(tmp_path, monkeypatch):
    """W&B offline, every file it writes under tmp_path; returns the folder that holds its runs."""
    for var, sub in (("WANDB_DIR", "wandb_dir"), ("WANDB_CACHE_DIR", "cache"), ("WANDB_DATA_DIR", "data"),
                     ("WANDB_ARTIFACT_DIR", "artifacts"), ("WANDB_CONFIG_DIR", "config")):  # fmt: skip
        (tmp_path / sub).mkdir()
        monkeypatch.setenv(var, str(tmp_path / sub))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_CONSOLE", "off")
    wandb.teardown()  # wandb keeps its settings (WANDB_DIR...) for the process: read them again
    yield tmp_path / "wandb_dir" / "wandb"
    wandb.teardown()


def _read_run(run_dir: Path) -> dict:
    """An offline run's records as wandb reads them: config, summary and history merged in order, name, tags."""
    wandb_cli = Path(sys.executable).with_name("wandb")
    done = subprocess.run([str(wandb_cli), "leet", "inspect", "--json", str(run_dir)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"this wandb has no `wandb leet inspect`: {done.stderr.strip()[-200:]}")
    run = {"config": {}, "summary": {}, "history": [], "name": None, "tags": [], "exit_code": None}
    for line in done.stdout.splitlines():
        record = json.loads(line)
        kind, body = record["type"], record.get(record["type"], {})
        if kind == "run":
            run["name"], run["tags"] = body.get("display_name"), body.get("tags", [])
            run["config"].update(body.get("config", {}).get("update", {}))
        elif kind == "config":
            run["config"].update(body.get("update", {}))
        elif kind == "summary":
            run["summary"].update(body.get("update", {}))
        elif kind == "history":
            run["history"].append(body["item"])
        elif kind == "exit":
            run["exit_code"] = body.get("exit_code", 0)
    return run


def _only_run(wandb_root: Path) -> Path:
    (run_dir,) = sorted(wandb_root.glob("offline-run-*"))
    return run_dir


def _evaluations(run_dir: Path) -> dict[int, float]:
    with np.load(run_dir / "evaluations.npz") as ev:
        return {int(t): float(np.mean(s)) for t, s in zip(ev["timesteps"], ev["normalized_scores"], strict=True)}


def test_train_track_sends_scalars_config_summary_and_curve(pendulum_id, tmp_path, offline_wandb):
    argv = ["train", "--algo", "td3bc", "--dataset", pendulum_id, "-f", str(tmp_path / "logs"), "--n-timesteps", "100",
            "--eval-freq", "50", *TINY, "--track", "--wandb-project-name", "sb3l-tests", "--wandb-tags", "tiny", "ci"]  # fmt: skip
    assert main(argv) == 0
    (run_dir,) = (tmp_path / "logs" / "td3bc").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    wb_dir = _only_run(offline_wandb)
    run = _read_run(wb_dir)

    assert run["exit_code"] == 0
    assert run["name"] == f"td3bc/{run_dir.name}" and {"tiny", "ci"} <= set(run["tags"])
    assert run["config"]["alpha"] == 2.5 and run["config"]["batch_size"] == 16  # config.yml
    assert run["config"]["args"]["dataset"] == pendulum_id and run["config"]["args"]["eval_freq"] == 50  # args.yml
    assert run["summary"]["final_normalized_score"] == pytest.approx(summary["final_normalized_score"])
    assert run["summary"]["n_timesteps"] == 100 and run["summary"]["dataset_sha256"] == summary["dataset_sha256"]
    logged = {row["_step"]: row["eval/normalized_score"] for row in run["history"] if "eval/normalized_score" in row}
    assert logged == pytest.approx(_evaluations(run_dir))  # the logger's eval scalars at their gradient steps
    assert any("train/critic_loss" in row for row in run["history"])
    tables = list((wb_dir / "files" / "media" / "table").glob("evaluation_*.table.json"))
    assert len(tables) == 1
    table = json.loads(tables[0].read_text())
    assert table["columns"][:2] == ["timestep", "mean_return"] and [r[0] for r in table["data"]] == [50.0, 100.0]


def test_finetune_track_sends_the_online_run(pendulum_id, tmp_path, offline_wandb):
    source = training.train(algo="td3bc", dataset=pendulum_id, log_folder=str(tmp_path / "logs"), n_timesteps=20,
                            eval_freq=0, eval_episodes=1, device="cpu", no_progress=True, verbose=0,
                            hyperparams={"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"})  # fmt: skip
    argv = ["finetune", "--run", source["run_dir"], "--n-timesteps", "40", "--eval-freq", "20", "--eval-episodes", "1",
            "--device", "cpu", "--no-progress", "--track", "--wandb-group", "ft"]  # fmt: skip
    assert main(argv) == 0
    (run_dir,) = (tmp_path / "logs" / "finetune-td3bc").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    run = _read_run(_only_run(offline_wandb))
    assert run["name"] == f"finetune-td3bc/{run_dir.name}"
    assert run["config"]["args"]["finetune_of"] == "td3bc" and run["config"]["alpha"] == 2.5
    assert run["summary"]["final_normalized_score"] == pytest.approx(summary["final_normalized_score"])
    logged = {row["_step"]: row["eval/normalized_score"] for row in run["history"] if "eval/normalized_score" in row}
    evaluations = _evaluations(run_dir)
    assert logged and set(logged) <= set(evaluations)  # env steps, from progress.csv
    assert all(logged[t] == pytest.approx(evaluations[t]) for t in logged)


def test_benchmark_passes_the_track_flags_to_every_cell(monkeypatch):
    from sb3_latent.benchmark import grid

    class Captured(Exception):
        pass

    def fake_run_grid(specs, datasets, seeds, n_timesteps, log_folder, extra, finetune=None, **kwargs):
        raise Captured(list(extra), finetune)

    monkeypatch.setattr(grid, "run_grid", fake_run_grid)
    argv = ["benchmark", "--algos", "td3bc", "--datasets", "d", "--n-timesteps", "10", "--finetune", "20",
            "--track", "--wandb-project-name", "grid", "--wandb-tags", "a", "b"]  # fmt: skip
    with pytest.raises(Captured) as caught:
        main(argv)
    extra, finetune = caught.value.args
    flags = ["--track", "--wandb-project-name", "grid", "--wandb-tags", "a", "b"]
    assert extra[-len(flags):] == flags and list(finetune.args[-len(flags):]) == flags
    with pytest.raises(Captured) as caught:
        main(argv[: argv.index("--track")])
    assert "--track" not in caught.value.args[0] and "--track" not in caught.value.args[1].args


class _Run:
    def __init__(self):
        self.logged = []

    def log(self, data, step):
        self.logged.append((step, data))


def test_the_output_format_sends_numbers_and_figures_at_the_loggers_step():
    import matplotlib

    matplotlib.use("Agg")
    import torch
    from matplotlib import pyplot as plt
    from stable_baselines3.common.logger import Figure

    run, fig = _Run(), plt.figure()
    WandbOutputFormat(run).write(
        {"a": 1.5, "n": np.int64(3), "t": torch.tensor(2.0), "text": "hello", "skip": 1.0, "fig": Figure(fig, close=True)},
        {"skip": ("wandb",), "a": ("tensorboard",)}, 7,
    )  # fmt: skip
    ((step, data),) = run.logged
    assert step == 7 and set(data) == {"a", "n", "t", "fig"}
    assert data["a"] == 1.5 and data["n"] == 3 and data["t"] == 2.0 and isinstance(data["fig"], wandb.Image)
    plt.close(fig)


def test_track_without_wandb_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)
    with pytest.raises(ConfigError, match=r"sb3-latent\[track\]"):
        Tracker(TrackSettings(), "name", "train")
