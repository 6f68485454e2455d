"""Nothing lost on a crash: a real `sb3-latent train` SIGKILLed after a checkpoint and during one resumes
to the same end as an uninterrupted run; files are whole or absent; a corrupt checkpoint is skipped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_latent.atomic import atomic_write, save_model
from sb3_latent.checkpoints import AtomicCheckpointCallback, checkpoints, is_valid_checkpoint, latest_checkpoint
from sb3_latent.zoo import runs

N, FREQ = 300, 50
TRAIN = ["--algo", "bc", "--n-timesteps", str(N), "--eval-freq", str(FREQ), "--eval-episodes", "1", "--no-progress",
         "--hyperparams", "batch_size:32", "policy_kwargs:dict(net_arch=[16])"]  # fmt: skip
#: run in the child: every fsync of a checkpoint's temporary file first marks it and waits to be killed
SLOW_SAVES = """
import os, sys, time
real_fsync = os.fsync
def fsync(fd):
    name = os.readlink(f"/proc/self/fd/{fd}")
    if "rl_model_" in name and name.endswith(".tmp") and "_150_steps" in name:
        open(os.environ["SAVE_MARKER"], "w").write(name)
        time.sleep(60)
    real_fsync(fd)
os.fsync = fsync
from sb3_latent.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _start(args: list[str], env: dict[str, str], code: str | None = None) -> subprocess.Popen:
    head = [sys.executable, "-c", code] if code else [sys.executable, "-m", "sb3_latent"]
    return subprocess.Popen([*head, "train", *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, f"the run ended before {path} appeared: {proc.stderr.read()}"
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


@pytest.fixture
def child_env(pendulum_id, minari_root):
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root), "OMP_NUM_THREADS": "1"}
    return env


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sb3_latent", "train", *args], env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip


def test_sigkill_after_a_checkpoint_and_during_one_resumes_to_the_same_end(pendulum_id, child_env, tmp_path):
    args = [*TRAIN, "--dataset", pendulum_id, "-f", str(tmp_path / "logs")]
    run = tmp_path / "logs" / "bc" / "test-pendulum-random-v0_1"

    # 1. killed after the checkpoint at step 100 was written
    proc = _start(args, child_env)
    _wait_for(run / "checkpoints" / "rl_model_100_steps.zip", proc)
    _kill(proc)
    # 2. resumed, then killed while writing the checkpoint at step 150
    marker = tmp_path / "saving"
    proc = _start([*args, "--resume"], {**child_env, "SAVE_MARKER": str(marker)}, code=SLOW_SAVES)
    _wait_for(marker, proc)
    _kill(proc)
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert "rl_model_150_steps.zip" not in names  # only its temporary file, which nothing reads
    assert all(is_valid_checkpoint(p) for _, p in checkpoints(run / "checkpoints"))
    # 3. resumed to the end
    done = _run([*args, "--resume"], child_env)
    assert done.returncode == 0, done.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["n_timesteps"] == N and summary["resumed_from"] in (100, 150)
    with np.load(run / "evaluations.npz") as ev:
        steps = ev["timesteps"].tolist()
    assert steps == list(range(FREQ, N + 1, FREQ))  # strictly increasing, none duplicated, none missing
    final, _, _ = load_from_zip_file(run / "final_model.zip", device="cpu", print_system_info=False)
    # an uninterrupted run makes exactly N updates
    straight = _run([*TRAIN, "--dataset", pendulum_id, "-f", str(tmp_path / "straight")], child_env)
    assert straight.returncode == 0, straight.stderr
    reference, _, _ = load_from_zip_file(tmp_path / "straight" / "bc" / run.name / "final_model.zip", device="cpu",
                                         print_system_info=False)  # fmt: skip
    assert final["_n_updates"] == reference["_n_updates"] == N
    assert len(checkpoints(run / "checkpoints")) <= 3 + 1  # --keep-checkpoints 3, plus the best one


def test_a_truncated_newest_checkpoint_is_skipped_with_a_warning(tmp_path):
    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", "Pendulum-v1", buffer_size=1, policy_kwargs={"net_arch": [8]})
    good = save_model(model, tmp_path / "rl_model_10_steps.zip")
    bad = tmp_path / "rl_model_20_steps.zip"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])  # what a kill mid-write of model.save leaves
    assert is_valid_checkpoint(good) and not is_valid_checkpoint(bad)
    with pytest.warns(UserWarning, match="Skipping .*rl_model_20_steps.zip"):
        assert latest_checkpoint(tmp_path) == good
    with zipfile.ZipFile(tmp_path / "rl_model_30_steps.zip", "w") as z:
        z.writestr("data", "{}")  # a zip, but not a model
    with pytest.warns(UserWarning) as caught:
        assert latest_checkpoint(tmp_path) == good
    assert ["rl_model_30" in str(w.message) for w in caught] == [True, False]


def test_an_interrupted_write_leaves_the_previous_file(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("old")

    def crash(f):
        f.write(b"half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_write(target, crash)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_pruning_keeps_the_newest_and_the_best(tmp_path):
    for step in (10, 20, 30, 40, 50):
        (tmp_path / f"rl_model_{step}_steps.zip").write_bytes(b"")
    callback = AtomicCheckpointCallback(10, str(tmp_path), keep=2, best_step=lambda: 20)
    deleted = callback.prune()
    assert sorted(p.name for p in deleted) == ["rl_model_10_steps.zip", "rl_model_30_steps.zip"]
    assert [s for s, _ in checkpoints(tmp_path)] == [20, 40, 50]


def test_run_numbers_never_collide(tmp_path, monkeypatch):
    # Another process created _2 between our listing and our mkdir: we take _3
    real = runs.run_ids
    monkeypatch.setattr(runs, "run_ids", lambda *a: [1])
    (tmp_path / "bc" / "d-v0_1").mkdir(parents=True)
    (tmp_path / "bc" / "d-v0_2").mkdir()
    assert runs.new_run_dir(tmp_path, "bc", "d-v0").name == "d-v0_3"
    monkeypatch.setattr(runs, "run_ids", real)
    assert runs.new_run_dir(tmp_path, "bc", "d-v0").name == "d-v0_4"


def test_a_run_killed_before_its_config_was_written_starts_again(pendulum_id, tmp_path):
    from sb3_latent.zoo.training import train

    empty = runs.new_run_dir(tmp_path, "bc", pendulum_id)  # what a kill right after the mkdir leaves
    summary = train(algo="bc", dataset=pendulum_id, log_folder=str(tmp_path), n_timesteps=10, eval_freq=5,
                    eval_episodes=1, resume=True, no_progress=True, verbose=0, device="cpu")  # fmt: skip
    assert summary["run_dir"] == str(empty) and summary["n_timesteps"] == 10 and summary["resumed_from"] is None
    assert runs.run_ids(tmp_path, "bc", pendulum_id) == [1]


def test_resume_takes_the_run_named_by_exp_id(pendulum_id, tmp_path, monkeypatch):
    from sb3_latent.zoo import training

    common = dict(algo="bc", dataset=pendulum_id, log_folder=str(tmp_path), eval_freq=5, eval_episodes=1,
                  no_progress=True, verbose=0, device="cpu")  # fmt: skip
    first = training.train(n_timesteps=10, **common)
    stopped = runs.new_run_dir(tmp_path, "bc", pendulum_id)  # run 2, killed at its very start
    assert training.train(n_timesteps=10, resume=True, exp_id=1, **common)["run_dir"] == first["run_dir"]
    assert training.train(n_timesteps=10, resume=True, exp_id=2, **common)["run_dir"] == str(stopped)
