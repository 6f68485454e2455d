"""One d3rlpy run on our data, budget and evaluation, into an ordinary run folder (``python -m sb3_latent.peers``).

:func:`train_d3rlpy` builds d3rlpy's algorithm (:func:`~sb3_latent.peers.d3rlpy_settings.peer_settings`), trains it with d3rlpy's own
update (``algo.update(batch)``, d3rlpy's ``fit`` loop without its logging) on
:func:`~sb3_latent.peers.d3rlpy_data.to_mdp_dataset`, its mini-batches drawn uniformly as d3rlpy's
``sample_transition_batch`` draws them but gathered from a
:class:`~sb3_latent.peers.d3rlpy_data.TransitionTable` (1.2-1.35x d3rlpy's TD3+BC steps/s on the CPU), and evaluates it every
``eval_freq`` gradient steps and at the end with our :class:`~sb3_latent.evaluation.OfflineEvalCallback`
(through :class:`D3rlpyModel`, SB3's ``predict`` over d3rlpy's), in the env and with the seeds our
runs use. The run folder is ``LOG_DIR/d3rlpy_NAME/<dataset slug>_<N>/`` with ``args.yml``,
``config.yml`` (the settings and where each came from), ``d3rlpy_config.json`` (d3rlpy's own
serialisation, ``LearnableConfig.deserialize``), ``progress.csv``, ``evaluations.npz``,
``final_model.d3`` (``d3rlpy.load_learnable``) and ``summary.json`` with our keys.

Its settings (d3rlpy's defaults, except the batch size, the budget and the paper's preprocessing) are
:func:`~sb3_latent.peers.d3rlpy_settings.peer_settings`'s.
"""

from __future__ import annotations

import json
import math
import os
import platform
import resource
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.atomic import atomic_path, atomic_write_text
from sb3_latent.data import load
from sb3_latent.data.suites import dataset_sha256
from sb3_latent.evaluation import OfflineEvalCallback, vec_env
from sb3_latent.peers import folder_name
from sb3_latent.peers.d3rlpy_data import TransitionTable, import_d3rlpy, to_mdp_dataset
from sb3_latent.peers.d3rlpy_settings import PEERS, PeerAlgo, PeerSettings, peer_name, peer_settings
from sb3_latent.zoo.config import ConfigError, to_yaml_value
from sb3_latent.zoo.runs import EVALUATIONS, SUMMARY_FILE, make_logger, new_run_dir, write_yaml

#: the model file of a finished peer run (``d3rlpy.load_learnable(path)``)
FINAL_MODEL = "final_model.d3"


class D3rlpyModel:
    """A trained d3rlpy algorithm as far as SB3's evaluation and :class:`OfflineEvalCallback` use a model.

    ``predict(obs, deterministic=True)`` is SB3's signature: (obs_dim,) or (n_envs, obs_dim) float
    observations -> actions of the same batch shape in env units (d3rlpy's ``predict``, its greedy
    action; ``sample_action`` when not deterministic), clipped to the action space as SB3's policies
    clip. ``num_timesteps`` (gradient steps so far), ``logger`` and ``get_env`` are what the callback reads.
    """

    def __init__(self, algo: Any, action_space: Any, logger: Any = None, env: Any = None, verbose: int = 0):
        self.algo = algo
        self.action_space = action_space
        self.logger = logger
        self.verbose = verbose
        self.num_timesteps = 0
        self._env = env

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Actions for ``observation`` (one or a batch); returns ``(actions, state)`` as SB3's ``predict``."""
        obs = np.asarray(observation, dtype=np.float32)
        single = obs.ndim == 1
        batch = obs.reshape(1, -1) if single else obs.reshape(obs.shape[0], -1)
        actions = self.algo.predict(batch) if deterministic else self.algo.sample_action(batch)
        actions = np.clip(np.asarray(actions, dtype=np.float32), self.action_space.low, self.action_space.high)
        return (actions[0] if single else actions), state

    def get_env(self) -> Any:
        """The env the callback compares the eval env with (no training env offline: the eval env)."""
        return self._env

    def get_vec_normalize_env(self) -> None:
        return None


def _device(device: str) -> str:
    """Our ``--device`` (auto, cpu, cuda, cuda:N) as d3rlpy's device string."""
    import torch

    if device == "auto":
        return "cuda:0" if torch.cuda.is_available() else "cpu:0"
    return f"{device}:0" if device in ("cpu", "cuda") else device


def _record_losses(logger: Any, losses: dict[str, list[float]]) -> None:
    for key, values in losses.items():
        logger.record(f"train/{key}", float(np.mean(values)))
    losses.clear()


def train_d3rlpy(
    algo: str,
    dataset: str,
    n_timesteps: int,
    seed: int = 0,
    log_folder: str = "logs",
    eval_freq: int = 5_000,
    eval_episodes: int = 10,
    device: str = "auto",
    hyperparams: dict[str, Any] | None = None,
    no_progress: bool = False,
    verbose: int = 1,
) -> dict[str, Any]:
    """Train ``algo`` (``d3rlpy:NAME``) on ``dataset`` for ``n_timesteps`` gradient steps; returns ``summary.json``'s content.

    The arguments are ``sb3-latent train``'s. Evaluations: every ``eval_freq`` gradient steps (0:
    only at the end) and after the last, ``eval_episodes`` episodes each, deterministic, in
    ``data.make_env()`` seeded ``seed + 10_000`` as our runs.
    """
    import sb3_latent

    start = time.perf_counter()
    name = peer_name(algo)
    d3rlpy = import_d3rlpy()
    if n_timesteps < 0:
        raise ConfigError(f"--n-timesteps must be >= 0, got {n_timesteps}.")
    if eval_episodes < 1:
        raise ConfigError(f"--eval-episodes must be >= 1, got {eval_episodes}.")
    data = load(dataset)
    if not data.has_env:
        raise ConfigError(f"{dataset} records no env: d3rlpy peers are evaluated by rollouts, so they need one.")
    settings = peer_settings(name, data, n_timesteps, hyperparams)
    eval_env = vec_env(data.make_env(), seed + 10_000)
    env_name = eval_env.envs[0].spec.id if eval_env.envs[0].spec is not None else "unknown"  # type: ignore[attr-defined]

    run_dir = new_run_dir(log_folder, folder_name(algo), dataset)
    args = {"algo": algo, "dataset": dataset, "n_timesteps": n_timesteps, "seed": seed, "log_folder": log_folder,
            "eval_freq": eval_freq, "eval_episodes": eval_episodes, "device": device, "env_id": env_name,
            "hyperparams": {k: to_yaml_value(v) for k, v in (hyperparams or {}).items()},
            "package_version": sb3_latent.__version__}  # fmt: skip
    _write_run_files(run_dir, args, name, settings)

    d3rlpy.seed(seed)
    mdp = to_mdp_dataset(data)
    model = settings.config.create(device=_device(device))
    model.build_with_dataset(mdp)
    peer = D3rlpyModel(model, data.action_space, make_logger(run_dir, verbose, None), eval_env, verbose)
    callback = OfflineEvalCallback(
        eval_env,
        score_fn=data.normalized_score if data.has_ref_scores else None,
        n_eval_episodes=eval_episodes,
        eval_freq=max(eval_freq, 0),
        log_path=str(run_dir),
        deterministic=True,
        verbose=verbose,
    )
    callback.init_callback(peer)  # type: ignore[arg-type]
    # Cal-QL-like algorithms read returns-to-go from the batch's transitions: d3rlpy's own sampler for them
    sample = mdp.sample_transition_batch if model.need_returns_to_go else TransitionTable(mdp).sample
    train_s = _fit(peer, callback, sample, settings, eval_freq, no_progress, algo)
    callback.evaluate_now()  # the final model (nothing when the last step was evaluated)
    with atomic_path(run_dir / FINAL_MODEL) as tmp:
        model.save(str(tmp))
    peer.logger.close()

    summary = _summary(args, name, settings, run_dir, data, train_s, time.perf_counter() - start, d3rlpy.__version__)
    atomic_write_text(run_dir / SUMMARY_FILE, json.dumps(summary, indent=2))
    if verbose and summary["final_return"] is not None:
        normalized = summary["final_normalized_score"]
        score = f", normalized score {normalized:.1f} (best {summary['best_normalized_score']:.1f})" if normalized is not None else ""
        print(f"Finished {run_dir}: final return {summary['final_return']:.1f}{score}.")
    return summary


def _write_run_files(run_dir: Path, args: dict[str, Any], name: str, settings: PeerSettings) -> None:
    """``args.yml``, ``config.yml`` (the settings and where each came from) and d3rlpy's own ``d3rlpy_config.json``."""
    write_yaml(run_dir / "args.yml", args)
    write_yaml(run_dir / "config.yml", {"d3rlpy_config": PEERS[name].config_class, **settings.sources})
    atomic_write_text(run_dir / "d3rlpy_config.json", settings.config.serialize())
    print(f"Log path: {run_dir}")


def _fit(
    peer: D3rlpyModel, callback: OfflineEvalCallback, sample: Any, settings: PeerSettings, eval_freq: int,
    no_progress: bool, desc: str,
) -> float:  # fmt: skip
    """d3rlpy's update on ``sample(batch_size)`` batches for every step, logged and evaluated as our runs are.

    :return: the seconds spent in d3rlpy's update.
    """
    from tqdm.auto import tqdm

    model = peer.algo
    log_interval = eval_freq if 0 < eval_freq < 1000 else 1000
    batch_size = settings.config.batch_size
    losses: dict[str, list[float]] = defaultdict(list)
    train_s = 0.0
    with tqdm(total=settings.total_steps, disable=no_progress, desc=desc) as bar:
        for step in range(1, settings.total_steps + 1):
            t0 = time.perf_counter()
            for key, value in model.update(sample(batch_size)).items():
                losses[key].append(float(value))
            train_s += time.perf_counter() - t0
            bar.update(1)
            peer.num_timesteps = step - settings.warmup_steps  # PLAS: the VAE warm-up counts from below 0
            if peer.num_timesteps <= 0:
                continue
            evaluating = eval_freq > 0 and peer.num_timesteps % eval_freq == 0
            if evaluating or peer.num_timesteps % log_interval == 0:
                _record_losses(peer.logger, losses)
                peer.logger.record("time/gradient_steps_per_s", step / train_s if train_s > 0 else math.nan)
                if evaluating:
                    callback.evaluate_now()  # records eval/*, then dumps the logger at this step
                else:
                    peer.logger.record("time/total_timesteps", peer.num_timesteps, exclude="tensorboard")
                    peer.logger.dump(peer.num_timesteps)
    peer.num_timesteps = settings.n_timesteps
    if losses:
        _record_losses(peer.logger, losses)
    return train_s


def _summary(
    args: dict[str, Any], name: str, settings: PeerSettings, run_dir: Path, data: Any, train_s: float, wall_s: float,
    d3rlpy_version: str,
) -> dict[str, Any]:  # fmt: skip
    """``summary.json``: our runs' keys, from ``evaluations.npz``, plus the peer's library, algorithm and settings."""
    import torch

    import sb3_latent

    timesteps, results, normalized, successes = _evaluations(run_dir)
    return {
        "algo": args["algo"],
        "dataset": args["dataset"],
        "env": args["env_id"],
        "seed": args["seed"],
        "n_timesteps": settings.n_timesteps,
        "final_normalized_score": normalized[-1] if normalized else None,
        "best_normalized_score": max(normalized) if normalized else None,
        "final_return": results[-1] if results else None,
        "best_return": max(results) if results else None,
        "evaluation": "rollouts",
        "select_by": "eval",
        "final_success_rate": successes[-1] if successes else None,
        "best_success_rate": max(successes) if successes else None,
        "gradient_steps_per_s": settings.total_steps / train_s if train_s > 0 else None,
        "gradient_steps": settings.total_steps,
        "warmup_steps": settings.warmup_steps,
        "batch_size": settings.config.batch_size,
        "wall_s": wall_s,
        "package_version": sb3_latent.__version__,
        "n_eval_episodes": args["eval_episodes"],
        "eval_timesteps": timesteps,
        "resumed_from": None,
        "device": _device(args["device"]),
        "torch_threads": torch.get_num_threads(),
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "run_dir": str(run_dir),
        "final_model": FINAL_MODEL,
        "peer": {"library": "d3rlpy", "algo": PEERS[name].config_class.removesuffix("Config"),
                 "settings": settings.sources},  # fmt: skip
        "versions": {"d3rlpy": d3rlpy_version, "torch": torch.__version__, "python": platform.python_version()},
        "dataset_sha256": dataset_sha256(data),
    }


def _evaluations(run_dir: Path) -> tuple[list[int], list[float], list[float], list[float]]:
    """Steps, mean return, mean normalized score and success rate of each row of ``evaluations.npz``."""
    path = run_dir / EVALUATIONS
    if not os.path.isfile(path):
        return [], [], [], []
    with np.load(path) as ev:
        timesteps = [int(t) for t in ev["timesteps"]]
        results = [float(np.mean(r)) for r in ev["results"]]
        normalized = [float(np.mean(r)) for r in ev["normalized_scores"]] if "normalized_scores" in ev else []
        successes = [float(np.mean(r)) for r in ev["successes"]] if "successes" in ev else []
    return timesteps, results, normalized, successes


__all__ = ["FINAL_MODEL", "PEERS", "D3rlpyModel", "PeerAlgo", "PeerSettings", "peer_name", "peer_settings", "train_d3rlpy"]
