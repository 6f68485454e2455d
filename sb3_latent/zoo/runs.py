"""Run folders as rl-baselines3-zoo lays them out: ``LOG_DIR/ALGO/<dataset slug>_<N>/``.

A run folder holds ``config.yml`` (the merged hyperparameters, as written), ``args.yml`` (the
command's arguments), the SB3 logger's ``progress.csv`` (and tensorboard events with ``-tb``),
``evaluations.npz`` (EvalCallback's format, plus ``normalized_scores``), ``best_model.zip``,
``final_model.zip``, ``checkpoints/rl_model_<N>_steps.zip`` and, once training finished,
``summary.json``. PLAS runs add their CVAE (``cvae.safetensors``) and the deployable ``agent/``.

This module finds, names, writes and loads them; :mod:`sb3_latent.zoo.training` fills them.
"""

from __future__ import annotations

import csv
import glob
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import yaml
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, Logger, make_output_format

from sb3_latent.atomic import atomic_write_text
from sb3_latent.checkpoints import CHECKPOINT_DIR, checkpoint_path, checkpoints
from sb3_latent.data import dataset_env, dataset_score_fn, dataset_spaces_env
from sb3_latent.offline import latest_checkpoint
from sb3_latent.zoo.config import ConfigError, parse_value
from sb3_latent.zoo.registry import get_algo

SUMMARY_FILE = "summary.json"
EVALUATIONS = "evaluations.npz"
FINAL_MODEL = "final_model.zip"
BEST_MODEL = "best_model.zip"
CVAE_CACHE_DIR = "cvae_cache"
#: ``sb3-latent finetune`` writes its runs of ALGO to ``LOG_DIR/finetune-ALGO/``
FINETUNE_PREFIX = "finetune-"


def dataset_slug(dataset_id: str) -> str:
    """``mujoco/hopper/medium-v0`` -> ``mujoco-hopper-medium-v0`` (one folder name)."""
    return dataset_id.strip("/").replace("/", "-")


def algo_folder(algo: str) -> str:
    """The folder under LOG_DIR of ``algo``'s runs: its registry name, or ``finetune-ALGO`` for fine-tuning runs."""
    source = algo.removeprefix(FINETUNE_PREFIX)
    name = get_algo(source).name
    return FINETUNE_PREFIX + name if source != algo else name


def run_ids(log_folder: str | Path, algo: str, dataset_id: str) -> list[int]:
    """The N of every ``LOG_DIR/ALGO/<slug>_<N>`` folder, sorted (rl-zoo's ``get_latest_run_id`` rule)."""
    slug = dataset_slug(dataset_id)
    ids = []
    for path in glob.glob(os.path.join(glob.escape(str(Path(log_folder) / algo)), glob.escape(slug) + "_[0-9]*")):
        name = os.path.basename(path)
        suffix = name[len(slug) + 1 :]
        if name.startswith(slug + "_") and suffix.isdigit() and os.path.isdir(path):
            ids.append(int(suffix))
    return sorted(ids)


def run_folder(log_folder: str | Path, algo: str, dataset_id: str, exp_id: int = 0) -> Path:
    """The folder of run ``exp_id`` (0: the latest) of ``algo`` on ``dataset_id``."""
    ids = run_ids(log_folder, algo, dataset_id)
    base = Path(log_folder) / algo
    if not ids:
        raise ConfigError(
            f"No run of {algo} on {dataset_id} in {base}/ ({dataset_slug(dataset_id)}_<N>): "
            f"train one with `sb3-latent train --algo {algo} --dataset {dataset_id} -f {log_folder}`."
        )
    exp = ids[-1] if exp_id == 0 else exp_id
    if exp not in ids:
        raise ConfigError(f"--exp-id {exp_id}: no run {base / f'{dataset_slug(dataset_id)}_{exp_id}'}; runs: {ids}.")
    return base / f"{dataset_slug(dataset_id)}_{exp}"


def new_run_dir(log_folder: str | Path, algo: str, dataset_id: str) -> Path:
    """Create ``LOG_DIR/ALGO/<slug>_<N>`` with N one more than the latest run's.

    ``mkdir`` is atomic: two runs starting together (seeds of one grid) never get the same N;
    the one that loses the race takes the next number.
    """
    base = Path(log_folder) / algo
    base.mkdir(parents=True, exist_ok=True)
    n = max(run_ids(log_folder, algo, dataset_id), default=0) + 1
    while True:
        run_dir = base / f"{dataset_slug(dataset_id)}_{n}"
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            n += 1


def read_yaml(path: Path) -> dict[str, Any]:
    return yaml.safe_load(path.read_text()) or {}


def write_yaml(path: Path, content: dict[str, Any]) -> None:
    atomic_write_text(path, yaml.safe_dump(content, sort_keys=True, default_flow_style=None))


class ResumableCSVOutputFormat(CSVOutputFormat):
    """SB3's CSV writer that keeps an existing ``progress.csv`` (rows up to ``keep_until`` steps) and appends."""

    def __init__(self, filename: str, keep_until: int | None = None):
        rows: list[dict[str, str]] = []
        keys: list[str] = []
        if keep_until is not None and os.path.isfile(filename):
            with open(filename, newline="") as f:
                reader = csv.DictReader(f)
                keys = list(reader.fieldnames or [])
                for row in reader:
                    step = row.get("time/total_timesteps") or ""
                    try:
                        if float(step) > keep_until:
                            continue
                    except ValueError:
                        pass
                    rows.append(row)
        super().__init__(filename)
        if keys:
            self.keys = keys
            writer = csv.DictWriter(self.file, fieldnames=keys, lineterminator="\n")
            writer.writeheader()
            writer.writerows(rows)
            self.file.flush()


def make_logger(run_dir: Path, verbose: int, tensorboard_dir: Path | None, keep_until: int | None = None) -> Logger:
    formats = [ResumableCSVOutputFormat(str(run_dir / "progress.csv"), keep_until)]
    if verbose:
        formats.insert(0, HumanOutputFormat(sys.stdout))
    if tensorboard_dir is not None:
        tensorboard_dir.mkdir(parents=True, exist_ok=True)
        formats.append(make_output_format("tensorboard", str(tensorboard_dir)))
    return Logger(folder=str(run_dir), output_formats=formats)  # type: ignore[arg-type]


def parse_hyperparams(raw: dict[str, Any]) -> dict[str, Any]:
    """YAML values (``"dict(net_arch=[64])"``, ``lin_3e-4``) -> Python objects."""
    return {k: parse_value(k, v) for k, v in raw.items()}


def model_path(run_dir: Path) -> Path:
    """The final model, else the latest checkpoint of an interrupted run."""
    if (run_dir / FINAL_MODEL).is_file():
        return run_dir / FINAL_MODEL
    checkpoint = latest_checkpoint(run_dir / CHECKPOINT_DIR)
    if checkpoint is None:
        raise ConfigError(f"{run_dir} holds no model ({FINAL_MODEL}) nor checkpoint yet.")
    return checkpoint


def best_model_path(run_dir: Path) -> Path:
    """The run's best model, ``best_model.zip`` (written at each evaluation that beat the previous ones)."""
    if not (run_dir / BEST_MODEL).is_file():
        raise ConfigError(
            f"{run_dir} has no {BEST_MODEL} (no evaluation yet): drop --load-best to take the final model."
        )
    return run_dir / BEST_MODEL


def checkpoint_model_path(run_dir: Path, step: int | None = None) -> Path:
    """The checkpoint at gradient (fine-tuning: env) step ``step``; None: the latest valid one."""
    if step is None:
        path = latest_checkpoint(run_dir / CHECKPOINT_DIR)
        if path is None:
            raise ConfigError(f"{run_dir / CHECKPOINT_DIR} holds no checkpoint.")
        return path
    path = checkpoint_path(run_dir / CHECKPOINT_DIR, step)
    if not path.is_file():
        steps = [s for s, _ in checkpoints(run_dir / CHECKPOINT_DIR)]
        raise ConfigError(f"--load-checkpoint {step}: no {path}; checkpoints at steps: {steps or 'none'}.")
    return path


@dataclass
class LoadedRun:
    """A run folder loaded back: the model, the env it acts in (PLAS: the latent wrapper) and its metadata."""

    run_dir: Path
    algo: str
    dataset: str
    model: Any
    env: gym.Env
    hyperparams: dict[str, Any]
    saved_args: dict[str, Any]
    score_fn: Any

    @property
    def seed(self) -> int:
        return int(self.saved_args.get("seed", 0))


def run_env(saved_args: dict[str, Any], **env_kwargs: Any) -> gym.Env:
    """The env a run's model was built on, from its ``args.yml``: the dataset's (or ``--env``), or its spaces alone."""
    dataset = str(saved_args["dataset"])
    if saved_args.get("no_env"):
        return dataset_spaces_env(dataset)
    return dataset_env(dataset, saved_args.get("env"), **env_kwargs)


def load_run(
    run_dir: str | Path,
    device: str = "auto",
    env_kwargs: dict[str, Any] | None = None,
    env_hook: Any = None,
    model_file: str | Path | None = None,
) -> LoadedRun:
    """Load a ``train`` (or ``finetune``) run folder: its final model (else last checkpoint) in its own env.

    :param env_kwargs: extra ``gym.make`` arguments (e.g. ``render_mode``).
    :param env_hook: ``env -> env`` applied to the dataset's env before the algorithm's own
        wrapper (e.g. ``RecordVideo``, so the video shows the raw env).
    :param model_file: the model zip to load instead (:func:`best_model_path`, :func:`checkpoint_model_path`).
    """
    run = Path(run_dir)
    if not (run / "args.yml").is_file() or not (run / "config.yml").is_file():
        raise ConfigError(f"{run} is not a run folder of `sb3-latent train` (no args.yml / config.yml).")
    saved_args = read_yaml(run / "args.yml")
    hp = parse_hyperparams(read_yaml(run / "config.yml"))
    spec = get_algo(str(saved_args["algo"]))
    kwargs = {**dict(hp.get("env_kwargs") or {}), **(env_kwargs or {})}
    dataset = str(saved_args["dataset"])
    env = run_env(saved_args, **kwargs)
    if env_hook is not None:
        env = env_hook(env)
    model, env = spec.load(Path(model_file) if model_file else model_path(run), env, run, hp, device=device)
    score_fn = dataset_score_fn(dataset)
    return LoadedRun(run, spec.name, str(saved_args["dataset"]), model, env, hp, saved_args, score_fn)


def find_runs(paths: Sequence[str | Path]) -> list[Path]:
    """Run folders (holding ``evaluations.npz``) at or below each path."""
    runs: list[Path] = []
    for path in map(Path, paths):
        if not path.exists():
            raise ConfigError(f"{path} does not exist.")
        found = (
            [path] if (path / "evaluations.npz").is_file() else sorted(p.parent for p in path.rglob("evaluations.npz"))
        )
        runs += [r for r in found if r not in runs]
    if not runs:
        raise ConfigError(f"No run folder with an evaluations.npz under {', '.join(map(str, paths))}.")
    return runs
