"""Shared fixtures: every test works in its own temporary MINARI_DATASETS_PATH with small recorded datasets."""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

# Tiny test networks run fastest on one thread, and spinning OpenMP threads stall each other
# when the machine is shared; set before torch starts its thread pool.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from gymnasium import spaces  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.logger import Logger  # noqa: E402

from sb3_latent.data import OfflineData  # noqa: E402
from tests import envs  # noqa: E402

torch.set_num_threads(1)
envs.register()


@pytest.fixture(scope="session", autouse=True)
def _private_tempdir():
    """One temporary folder for the session, removed at its end: SB3 makes an ``SB3-<date>`` logger folder
    per ``learn()`` without a log path and gymnasium-robotics writes maze XML files there, thousands of them
    per suite. A short path, because Ray's sockets live under it too (at most 107 characters)."""
    path = tempfile.mkdtemp(prefix="sb3l-tests-")
    old_env, old_tempdir = os.environ.get("TMPDIR"), tempfile.tempdir
    os.environ["TMPDIR"], tempfile.tempdir = path, path  # subprocesses read TMPDIR, this process tempfile.tempdir
    yield path
    tempfile.tempdir = old_tempdir
    if old_env is None:
        os.environ.pop("TMPDIR", None)
    else:
        os.environ["TMPDIR"] = old_env
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="session")
def minari_root(tmp_path_factory):
    """A private Minari datasets folder for the whole session."""
    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    yield root
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


def _record(dataset_id, env_id, policies, **kwargs):
    from sb3_latent.collect import collect

    collect(env_id, dataset_id, policies, progress_bar=False, overwrite=True, **kwargs)
    return dataset_id


@pytest.fixture(scope="session")
def pendulum_id(minari_root):
    """Pendulum-v1, 600 random steps (3 episodes, all truncated by the time limit), with ref scores."""
    from sb3_latent.collect import BehaviourPolicy

    return _record(
        "test/pendulum/random-v0", "Pendulum-v1", [BehaviourPolicy.random(600)], ref_min_score=-1500.0, ref_max_score=-150.0
    )


@pytest.fixture(scope="session")
def hopper_id(minari_root):
    """Hopper-v5 with a 25-step limit: a mix of terminated and truncated episodes, two behaviour components."""
    from sb3_latent.collect import BehaviourPolicy

    return _record(
        "test/hopper/mixed-v0",
        "Hopper-v5",
        [BehaviourPolicy.random(300), BehaviourPolicy("random", 200, noise_std=0.2, epsilon=0.1)],
        env_kwargs={"max_episode_steps": 25},
    )


@pytest.fixture(scope="session")
def dict_id(minari_root):
    """The Dict-observation DictPoint env of tests/envs.py, 200 random steps."""
    from sb3_latent.collect import BehaviourPolicy

    return _record("test/dictpoint/random-v0", "sb3_latent_test/DictPoint-v0", [BehaviourPolicy.random(200)])


# -- the contract rows, read from the --algo registry (tests/test_contract.py, tests/test_registry.py) ----------
#: SB3's algorithms trained offline as they are, by their SB3 name, beside the registry's entries
SB3_ROWS = ("sac", "ddpg")


class StepCounter(gym.Wrapper):
    """Counts ``step`` calls: offline training makes none."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.steps = 0

    def step(self, action):
        self.steps += 1
        return super().step(action)


@dataclasses.dataclass
class Built:
    """A model ready to train, as the registry builds it."""

    model: Any  # an SB3 OffPolicyAlgorithm
    env: gym.Env  # the env it acts in (PLAS: the latent wrapper)
    buffer: Any  # what train_offline trains it on


def contract_rows(names: list[str] | None = None) -> dict[str, tuple[str, dict[str, Any]]]:
    """Row name -> (``--algo`` name, hyperparameters): every registry entry's ``contract_settings``."""
    from sb3_latent.zoo.registry import ALGOS, get_algo

    rows: dict[str, tuple[str, dict[str, Any]]] = {}
    for algo in names if names is not None else [*ALGOS, *SB3_ROWS]:
        for row, hyperparams in get_algo(algo).contract_settings().items():
            rows[row] = (algo, hyperparams)
    return rows


def build_row(
    row: str, data: Any, env: gym.Env, seed: int, folder: Path, overrides: dict[str, Any] | None = None
) -> Built:
    """Contract row ``row``'s model on ``env``, built by its registry entry (PLAS's CVAE cached in ``folder``),
    with ``overrides`` (raw config values, e.g. ``{"learning_rate": "lin_1e-3"}``) over the row's hyperparameters."""
    from sb3_latent.zoo.config import parse_value
    from sb3_latent.zoo.registry import get_algo

    algo, hyperparams = contract_rows()[row]
    hyperparams = {**hyperparams, **(overrides or {})}
    spec = get_algo(algo)
    parsed = {k: parse_value(k, v) for k, v in spec.check(dict(hyperparams)).items()}
    run_dir = folder / f"{row}-{seed}-{len(list(folder.iterdir()))}"
    run_dir.mkdir()
    built = spec.build(parsed, data, env, device="cpu", seed=seed, run_dir=run_dir, cache_dir=folder / "cvae_cache")
    return Built(built.model, built.eval_env, built.train_data)


def learners(model) -> list[str]:
    """The policy modules training changes: the actor, the critic where the model trains one, the value net."""
    names = ["actor"]
    if getattr(model.policy, "critic", None) is not None and getattr(model, "trains_critic", True):
        names.append("critic")
    if getattr(model.policy, "value", None) is not None:
        names.append("value")
    return names


# -- a child `sb3-latent` process that stops itself at a known point, for the kill tests ------------------------
#: run in the child: ``KILL_POINT=after:<checkpoint file name>`` stops the process once that checkpoint is saved,
#: ``KILL_POINT=during:<checkpoint file name>`` once its temporary file is written, before the fsync and rename.
#: Either way the child prints ``KILL_POINT_LINE`` and stops itself (SIGSTOP), so the parent kills it there.
KILL_POINT_CHILD = """
import os, signal, sys
from pathlib import Path

point, name = os.environ["KILL_POINT"].split(":", 1)

stopped = []

def stop(where):
    if not stopped:  # once: a Ctrl-C checkpoint may rewrite the same file
        stopped.append(where)
        print(f"{KILL_POINT_LINE} {where}", flush=True)
        os.kill(os.getpid(), signal.SIGSTOP)

if point == "after":
    import sb3_latent.checkpoints as checkpoints
    real_save = checkpoints.save_model
    def save_model(model, path, *args, **kwargs):
        saved = real_save(model, path, *args, **kwargs)
        if Path(path).name == name:
            stop(saved)
        return saved
    checkpoints.save_model = save_model
else:
    real_fsync = os.fsync
    def fsync(fd):
        path = os.readlink(f"/proc/self/fd/{fd}")
        if name in path and path.endswith(".tmp"):
            stop(path)
        real_fsync(fd)
    os.fsync = fsync

from sb3_latent.cli import main
sys.exit(main(sys.argv[1:]))
"""
KILL_POINT_LINE = "KILL POINT REACHED"


def start_to_kill_point(argv: list[str], env: dict[str, str], kill_point: str) -> subprocess.Popen:
    """``sb3-latent *argv`` in a child that stops itself at ``kill_point`` (see :data:`KILL_POINT_CHILD`); its
    stderr goes to its stdout, which :func:`wait_for_kill_point` reads (so neither pipe fills and blocks it)."""
    code = KILL_POINT_CHILD.replace("{KILL_POINT_LINE}", KILL_POINT_LINE)
    return subprocess.Popen([sys.executable, "-c", code, *argv], env={**env, "KILL_POINT": kill_point},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip


def wait_for_kill_point(proc: subprocess.Popen) -> str:
    """Blocks until the child prints that it stopped at its kill point (no clock); returns where it stopped."""
    seen = []
    for line in proc.stdout:
        if line.startswith(KILL_POINT_LINE):
            # the line comes just before the child's SIGSTOP: wait until it has stopped, so no signal beats it
            _, status = os.waitpid(proc.pid, os.WUNTRACED)
            assert os.WIFSTOPPED(status), f"the child did not stop at its kill point (status {status})"
            return line[len(KILL_POINT_LINE) :].strip()
        seen.append(line)
    proc.wait()
    raise AssertionError(f"the child ended (exit code {proc.returncode}) before its kill point: {''.join(seen)}")


def end_stopped_child(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    """Sends ``sig`` to a child stopped at its kill point (and SIGCONT, so a signal it handles is handled)."""
    proc.send_signal(sig)
    if sig != signal.SIGKILL:
        proc.send_signal(signal.SIGCONT)


# -- shared by several test modules -----------------------------------------------------------------------------
#: tiny networks and budgets per algorithm kind, so a whole ``sb3-latent train`` run takes a second or two
ZOO_TINY = {
    "bc": {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"},
    "td3": {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"},
    "sac": {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"},
    "plas": {
        "batch_size": 16,
        "policy_kwargs": "dict(net_arch=[16])",
        "cvae_n_timesteps": 20,
        "cvae_hidden_sizes": [16, 16],
    },
    # critic_layer_norm off: with 2 threads on a busy 2-core machine torch's CPU layer_norm stalls ~7 ms a call
    "dqs": {
        "batch_size": 16,
        "n_action_candidates": 2,
        "critic_layer_norm": False,
        "policy_kwargs": "dict(net_arch=[16, 16], critic_net_arch=[16, 16])",
    },
}
ZOO_TINY["plas_p"] = ZOO_TINY["plas"]
ZOO_TINY["diffusion_ql"] = ZOO_TINY["diffusion_bc"] = ZOO_TINY["dqs"]


class Interrupt(BaseCallback):
    """A real Ctrl-C (SIGINT to this process) at gradient step ``at``."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        return True


def log_arrays(n=12, obs_dim=3, seed=0, ends=(3, 7)):
    """n random steps; episodes end at ends[0] (terminated), ends[1] (truncated) and n-1 (terminated)."""
    rng = np.random.default_rng(seed)
    term, trunc = np.zeros(n, bool), np.zeros(n, bool)
    term[[ends[0], n - 1]] = True
    trunc[ends[1]] = True
    return dict(
        observations=rng.normal(size=(n, obs_dim)),
        actions=rng.uniform(-1, 1, size=(n, 2)),
        rewards=rng.normal(size=n),
        terminations=term,
        truncations=trunc,
    )


# A contextual bandit for the algorithms' updates (tests/test_dqs.py, tests/test_td3bc_iql.py)
class Bandit(gym.Env):
    """One-step task: context s in [-1, 1]^2, action in [-2, 2]^2, reward 1 if a1 + a2 > 0."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-2.0, 2.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), float(np.sum(action) > 0), True, False, {}


def bandit_data(n=2000, seed=0):
    """Half the actions near (+1.2, +1.2) (reward 1), half near (-1.2, -1.2) (reward 0)."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    good = rng.integers(0, 2, n).astype(bool)
    actions = (np.where(good[:, None], 1.2, -1.2) + 0.1 * rng.standard_normal((n, 2))).astype(np.float32)
    return OfflineData.from_arrays(
        obs,
        actions,
        good.astype(np.float32),
        obs,
        np.ones(n, bool),
        np.zeros(n, bool),
        Bandit.observation_space,
        Bandit.action_space,
    )


def attach(model, data):
    """What train_offline does before train(): the buffer and a silent logger."""
    model.replay_buffer = data.to_replay_buffer(device="cpu")
    model.set_logger(Logger(None, []))
    return model


def bootstrapped_bandit_data(n=512, seed=1):
    """The bandit with a successor context and two thirds of the steps not terminal (a third truncated)."""
    rng = np.random.default_rng(seed)
    data = bandit_data(n, seed)
    kind = rng.integers(0, 3, n)  # 0 terminated, 1 truncated, 2 neither
    return OfflineData.from_arrays(
        data.observations,
        data.actions,
        data.rewards,
        rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        kind == 0,
        kind == 1,
        Bandit.observation_space,
        Bandit.action_space,
    )
