"""``sb3-latent train`` as a Python function: config -> run folder -> :func:`sb3_latent.train_offline`.

:func:`train` merges the zoo config with the command line, builds the model through the
``--algo`` registry, and hands the run folder's paths (checkpoints, evaluations, best model) to
the one training loop, :func:`sb3_latent.offline.train_offline`, which also owns the Ctrl-C
checkpoint and resuming. The benchmark and the analyses call :func:`train` too.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.atomic import atomic_copy, atomic_write_text, remove_stale_temp_files, save_model
from sb3_latent.data import load
from sb3_latent.data.suites import dataset_sha256
from sb3_latent.evaluation import vec_env
from sb3_latent.offline import latest_checkpoint, train_offline_until
from sb3_latent.ope.callback import OPE_BEST_MODEL
from sb3_latent.ope.split import write_split
from sb3_latent.registration import register_env_packages, resolve_env_id
from sb3_latent.zoo.algos import Algo
from sb3_latent.zoo.config import ConfigError, default_config_path, load_config_file, select_entry, to_yaml_value
from sb3_latent.zoo.registry import get_algo
from sb3_latent.zoo.runs import (
    BEST_MODEL,
    CHECKPOINT_DIR,
    CVAE_CACHE_DIR,
    EVALUATIONS,
    FINAL_MODEL,
    SUMMARY_FILE,
    make_logger,
    new_run_dir,
    parse_hyperparams,
    read_yaml,
    run_folder,
    write_yaml,
)
from sb3_latent.zoo.selection import SELECT_BY, ope_callback, ope_summary, split_for_ope
from sb3_latent.zoo.tracking import attach as attach_reporters


@dataclass
class TrainArgs:
    """The arguments of ``sb3-latent train`` (saved as ``args.yml``)."""

    algo: str
    dataset: str
    env: str | None = None
    conf_file: str | None = None
    n_timesteps: int | None = None
    seed: int = 0
    log_folder: str = "logs"
    eval_freq: int = 5_000
    eval_episodes: int = 10
    device: str = "auto"
    hyperparams: dict[str, Any] = field(default_factory=dict)
    tensorboard_log: str | None = None
    no_progress: bool = False
    resume: bool = False
    exp_id: int = 0
    keep_checkpoints: int | None = 3
    gym_packages: list[str] = field(default_factory=list)
    no_env: bool = False
    ope: bool = False
    ope_fraction: float = 0.1
    ope_fqe_steps: int = 2_000
    select_by: str = "eval"
    verbose: int = 1


def merged_hyperparams(args: TrainArgs, algo: Algo) -> tuple[dict[str, Any], dict[str, str], str]:
    """Raw hyperparameters: the config entry, then ``--hyperparams``, then ``--n-timesteps``.

    :return: (raw values, key -> where it came from, a description of the entry used)
    """
    path = Path(args.conf_file) if args.conf_file else default_config_path(algo.name)
    if path is None:
        raw, entry = {}, f"no zoo_configs/{algo.name}.yml: the algorithm's own defaults"
        sources: dict[str, str] = {}
    else:
        key, raw = select_entry(load_config_file(path), args.dataset, str(path))
        entry = f"{path} [{key}]"
        sources = {k: entry for k in raw}
    for k, v in (args.hyperparams or {}).items():
        raw[k] = v
        sources[k] = "--hyperparams"
    if args.n_timesteps is not None:
        if args.n_timesteps < 0:
            raise ConfigError(f"--n-timesteps must be >= 0, got {args.n_timesteps}.")
        raw["n_timesteps"] = int(args.n_timesteps)
        sources["n_timesteps"] = "--n-timesteps"
    return raw, sources, entry


def _extra_callbacks(spec: Any) -> list:
    if not spec:
        return []
    try:
        from rl_zoo3.utils import get_callback_list
    except ImportError as exc:  # pragma: no cover - rl_zoo3 is installed with the [zoo] extra
        raise ConfigError("The 'callback' key uses rl_zoo3's syntax: pip install 'sb3-latent[zoo]'.") from exc
    return get_callback_list({"callback": spec})


def _summary(
    args: TrainArgs,
    algo: Algo,
    model: Any,
    env_name: str,
    run_dir: Path,
    wall_s: float,
    info: dict[str, Any],
    artifacts: dict[str, str],
    resumed_from: int | None,
) -> dict[str, Any]:
    import stable_baselines3
    import torch

    import sb3_latent

    timesteps, results, normalized, successes = [], [], [], []
    if (run_dir / EVALUATIONS).is_file():
        with np.load(run_dir / EVALUATIONS) as ev:
            timesteps = [int(t) for t in ev["timesteps"]]
            results = [float(np.mean(r)) for r in ev["results"]]
            if "normalized_scores" in ev:
                normalized = [float(np.mean(r)) for r in ev["normalized_scores"]]
            if "successes" in ev:  # goal envs: the fraction of evaluation episodes that succeeded
                successes = [float(np.mean(r)) for r in ev["successes"]]
    stats = getattr(model, "offline_stats", {}) or {}
    summary = {
        "algo": algo.name,
        "dataset": args.dataset,
        "env": env_name,
        "seed": args.seed,
        "n_timesteps": int(model.num_timesteps),
        "final_normalized_score": normalized[-1] if normalized else None,
        "best_normalized_score": max(normalized) if normalized else None,
        "final_return": results[-1] if results else None,
        "best_return": max(results) if results else None,
        "evaluation": ("ope" if args.no_env else "rollouts + ope") if args.ope else "rollouts",
        "select_by": args.select_by,
        "final_success_rate": successes[-1] if successes else None,
        "best_success_rate": max(successes) if successes else None,
        "gradient_steps_per_s": stats.get("gradient_steps_per_s"),
        "wall_s": wall_s,
        "package_version": sb3_latent.__version__,
        "n_eval_episodes": args.eval_episodes,
        "eval_timesteps": timesteps,
        "resumed_from": resumed_from,
        "device": str(model.device),
        "torch_threads": torch.get_num_threads(),
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,  # this process, KiB on Linux
        "run_dir": str(run_dir),
        "final_model": FINAL_MODEL,
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        **{k: v for k, v in info.items() if k.startswith("cvae_") or k == "max_latent_action"},  # PLAS: its box
        **artifacts,
    }
    return summary


def _finish_message(run_dir: Path, summary: dict[str, Any]) -> str:
    """The run's last line: its final (and best) evaluation, whichever evaluation it had."""
    if summary["final_return"] is None:
        text = f"Finished {run_dir} ({summary['n_timesteps']} gradient steps, no evaluation rollouts)"
    else:
        text = f"Finished {run_dir}: final return {summary['final_return']:.1f}"
        if summary["final_normalized_score"] is not None:
            text += f", normalized score {summary['final_normalized_score']:.1f} (best {summary['best_normalized_score']:.1f})"
    best, final = summary.get("best_normalized_score"), summary.get("final_normalized_score")
    if best is not None and final is not None and best - final >= 5.0 and final < 0.75 * best:
        # offline policies can collapse late; the evaluation callback kept the best one
        text += (f". The final evaluation is far below the best ({best:.1f}): {BEST_MODEL} holds the best "
                 "model (`sb3-latent export RUN --model best` exports it)")  # fmt: skip
    if summary.get("final_ope_fqe_value") is not None:
        low, high = summary.get("final_ope_fqe_value_low"), summary.get("final_ope_fqe_value_high")
        interval = f" [{low:.1f}, {high:.1f}]" if low is not None and high is not None else ""
        text += (f"; OPE (FQE) values the final policy at {summary['final_ope_fqe_value']:.1f}{interval} (discounted, "
                 f"at the episode starts), the best at step {summary['ope_best_timestep']}")  # fmt: skip
    return text + "."


def _check_selection(args: TrainArgs) -> TrainArgs:
    """Without an env, OPE is the evaluation and picks the best model; ``--select-by ope`` needs OPE on.

    :return: ``args`` with the OPE settings that follow (a copy; ``args`` is not changed).
    """
    if args.select_by not in SELECT_BY:
        raise ConfigError(f"--select-by must be one of {', '.join(SELECT_BY)}, got {args.select_by!r}.")
    if args.no_env:
        args = replace(args, ope=True, select_by="ope")
    elif args.select_by == "ope" and not args.ope:
        args = replace(args, ope=True)
    if args.ope and not 0 < args.ope_fraction < 1:
        raise ConfigError(f"--ope-fraction must be in (0, 1), got {args.ope_fraction}.")
    if args.ope and args.ope_fqe_steps < 1:
        raise ConfigError(f"--ope-fqe-steps must be >= 1, got {args.ope_fqe_steps}.")
    return args


def _env_args(args: TrainArgs, data: Any) -> TrainArgs:
    """A dataset that records no env (``sb3-latent import``) trains with ``--no-env`` by itself."""
    if not args.no_env and args.env is None and not data.has_env:
        print(f"{args.dataset} records no env: training with --no-env (evaluated by OPE, no rollouts).")
        return replace(args, no_env=True)
    return args


def _model_env(args: TrainArgs, data: Any, env_kwargs: dict[str, Any]) -> tuple[Any, str]:
    """The env the model is built on and its name: the dataset's env, or its spaces alone (``--no-env``)."""
    if args.no_env:
        if args.env is not None or env_kwargs:
            raise ConfigError("--no-env trains without an env: drop --env and the env_kwargs key.")
        return data.spaces_env(), "none (spaces only)"
    env = data.make_env(env_id=args.env, **env_kwargs)
    return env, args.env or (env.spec.id if env.spec is not None else "unknown")


def _check_options(args: TrainArgs) -> None:
    if args.eval_episodes < 1:
        raise ConfigError(f"--eval-episodes must be >= 1, got {args.eval_episodes}.")
    if args.tensorboard_log:
        try:
            from torch.utils.tensorboard import SummaryWriter  # noqa: F401
        except ImportError:
            raise ConfigError("-tb/--tensorboard-log needs tensorboard: pip install tensorboard") from None


@dataclass
class _Plan:
    """Where a run starts: its arguments as they apply, its checked hyperparameters, its folder and checkpoint."""

    args: TrainArgs
    hyperparams: dict[str, Any]
    #: the config entry used (``args.yml``'s ``config_entry``)
    entry: str
    #: None: a new folder, made once the config, the data and the env are known to be good
    run_dir: Path | None = None
    #: the checkpoint a resumed run continues from (None: it starts at step 0)
    checkpoint: Path | None = None


def _plan(args: TrainArgs, algo: Algo) -> _Plan | dict[str, Any]:
    """A new run's plan, or with ``--resume`` the latest run's (a finished run: its summary, nothing to do)."""
    run_dir = None
    if args.resume:
        run_dir = run_folder(args.log_folder, algo.name, args.dataset, args.exp_id)
        if (run_dir / SUMMARY_FILE).is_file():
            summary = json.loads((run_dir / SUMMARY_FILE).read_text())
            print(f"{run_dir} finished ({summary['n_timesteps']} gradient steps): nothing to resume.")
            return summary
        if (run_dir / "args.yml").is_file() and (run_dir / "config.yml").is_file():
            return _resume_plan(args, algo, run_dir)
        # killed between creating the folder and writing its config: nothing to continue from
        print(f"{run_dir} was stopped before its config was written: starting it from step 0.")
        args = replace(args, resume=False)
    raw, sources, entry = merged_hyperparams(args, algo)
    return _Plan(args, algo.check(raw, sources), entry, run_dir)


def _resume_plan(args: TrainArgs, algo: Algo, run_dir: Path) -> _Plan:
    """``--resume``: the run's saved config and protocol, and its latest checkpoint (None when it has none yet)."""
    saved_args = read_yaml(run_dir / "args.yml")
    raw = read_yaml(run_dir / "config.yml")
    if args.hyperparams or args.conf_file:
        # The first command line again plus --resume is fine; a changed value is not
        given, _, _ = merged_hyperparams(args, algo)
        changed = sorted(
            k for k in set(given) | set(raw) if k != "n_timesteps" and to_yaml_value(given.get(k)) != raw.get(k)
        )
        if changed:
            raise ConfigError(
                f"--resume continues with {run_dir / 'config.yml'}; --hyperparams / -conf cannot change "
                f"{', '.join(changed)} (start a new run instead)."
            )
    if args.n_timesteps is not None:
        raw["n_timesteps"] = int(args.n_timesteps)
    args = _saved_protocol(args, saved_args)
    hp = algo.check(raw)
    checkpoint = latest_checkpoint(run_dir / CHECKPOINT_DIR)
    if checkpoint is None:
        print(f"{run_dir} has no checkpoint yet: training it again from step 0.")
    return _Plan(args, hp, saved_args.get("config_entry", "config.yml"), run_dir, checkpoint)


def _saved_protocol(args: TrainArgs, saved: dict[str, Any]) -> TrainArgs:
    """``args`` with the run's own protocol: same seed, env and evaluation (``evaluations.npz`` rows keep one width)."""
    return replace(
        args,
        seed=saved.get("seed", args.seed),
        env=saved.get("env"),
        no_env=bool(saved.get("no_env", args.no_env)),
        **{key: saved.get(key, getattr(args, key)) for key in ("ope", "ope_fraction", "ope_fqe_steps", "select_by")},
        gym_packages=list(saved.get("gym_packages") or args.gym_packages),
        eval_freq=int(saved.get("eval_freq", args.eval_freq)),
        eval_episodes=int(saved.get("eval_episodes", args.eval_episodes)),
        tensorboard_log=args.tensorboard_log or saved.get("tensorboard_log"),
    )


def _load_dataset(args: TrainArgs) -> Any:
    if args.env:  # modules that register envs first (gymnasium-robotics, --gym-packages, MODULE:ENV_ID)
        resolve_env_id(args.env, args.gym_packages)
    else:
        register_env_packages(args.gym_packages)
    return load(args.dataset)


def _folder_and_split(args: TrainArgs, algo: Algo, data: Any, run_dir: Path | None) -> tuple[Path, Any, Any]:
    """The run's folder, the data the model trains on and (with OPE) the held-out validation episodes.

    The model never sees the held-out episodes; a resumed run keeps the split its folder records.
    """
    train_source, validation = data, None
    if args.ope:
        train_source, validation, split_info = split_for_ope(data, run_dir if args.resume else None,
                                                             args.ope_fraction, args.seed)  # fmt: skip
    if run_dir is None:
        run_dir = new_run_dir(args.log_folder, algo.name, args.dataset)
    if validation is not None:
        write_split(run_dir, split_info)
    return run_dir, train_source, validation


def _write_config(run_dir: Path, plan: _Plan, args: TrainArgs, env_name: str) -> None:
    """A run starting at step 0 writes ``config.yml`` and ``args.yml``; a resumed one keeps its own."""
    if plan.checkpoint is not None:
        print(f"Resuming {run_dir} from {plan.checkpoint.name}")
        return
    write_yaml(run_dir / "config.yml", {k: to_yaml_value(v) for k, v in plan.hyperparams.items()})
    args_out = {k: to_yaml_value(v) for k, v in asdict(args).items()}
    args_out.update(config_entry=plan.entry, env_id=env_name, package_version=__import__("sb3_latent").__version__)
    write_yaml(run_dir / "args.yml", args_out)
    print(f"Log path: {run_dir}")


@dataclass
class _Run:
    """A run once its model exists: what its training and its summary read."""

    args: TrainArgs
    algo: Algo
    #: parsed hyperparameters
    hyperparams: dict[str, Any]
    data: Any
    run_dir: Path
    env_name: str
    model: Any
    train_data: Any
    #: the env the model acts in (PLAS: its latent wrapper)
    model_env: Any
    info: dict[str, Any]
    #: the checkpoint's step (None: the run started at step 0)
    resumed_from: int | None


def _make_model(
    args: TrainArgs, algo: Algo, hyperparams: dict[str, Any], train_source: Any, base_env: Any, run_dir: Path,
    checkpoint: Path | None,
) -> tuple[Any, Any, Any, dict[str, Any], int | None]:  # fmt: skip
    """``(model, training data, env it acts in, build info, step resumed from)``: a new model, or the checkpoint's."""
    if checkpoint is not None:
        model, model_env = algo.load(checkpoint, base_env, run_dir, hyperparams, device=args.device)
        train_data = algo.resume_data(model, train_source, model_env, hyperparams)
        remove_stale_temp_files(run_dir)  # summary / evaluations / best model writes a kill cut short
        return model, train_data, model_env, {}, int(model.num_timesteps)
    try:
        built = algo.build(
            hyperparams,
            train_source,
            base_env,
            device=args.device,
            seed=args.seed,
            verbose=args.verbose,
            run_dir=run_dir,
            cache_dir=Path(os.environ.get("SB3_LATENT_CVAE_CACHE") or Path(args.log_folder) / CVAE_CACHE_DIR),
            progress_bar=not args.no_progress,
        )
    except BaseException:
        if not args.resume:  # no half-made run folder for --resume to find
            shutil.rmtree(run_dir, ignore_errors=True)
        raise
    return built.model, built.train_data, built.eval_env, built.info, None


def _set_logger(run: _Run) -> None:
    tb_dir = Path(run.args.tensorboard_log) / run.algo.name / run.run_dir.name if run.args.tensorboard_log else None
    run.model.set_logger(make_logger(run.run_dir, run.args.verbose, tb_dir, keep_until=run.resumed_from))
    attach_reporters(run.model.logger, run.run_dir)  # --track's W&B run, --optimize's trial (sb3_latent.zoo.tracking)


def _train_model(run: _Run, validation: Any, env_kwargs: dict[str, Any]) -> Any:
    """Train (or go on training) the model up to ``n_timesteps``; returns the OPE callback (None without OPE)."""
    args, run_dir = run.args, run.run_dir
    eval_env = None
    if not args.no_env:
        eval_env = run.algo.wrap_env(run.data.make_env(env_id=args.env, **env_kwargs), run_dir, run.hyperparams)
    callbacks = _extra_callbacks(run.hyperparams.get("callback"))
    ope = None
    if validation is not None:
        ope = ope_callback(run.algo, run.hyperparams, run.data, validation, run_dir, run.model_env,
                           max(args.eval_freq, 0), args.ope_fqe_steps, args.verbose)  # fmt: skip
        if run.resumed_from is not None:
            ope.restore(run.resumed_from)
        callbacks.append(ope)
    train_offline_until(
        run.model,
        run.train_data,
        int(run.hyperparams["n_timesteps"]),
        resumed=run.resumed_from is not None,
        eval_env=None if eval_env is None else vec_env(eval_env, args.seed + 10_000),
        eval_freq=max(args.eval_freq, 0),  # 0: only the final evaluation
        n_eval_episodes=args.eval_episodes,
        callback=callbacks,
        progress_bar=not args.no_progress,
        log_interval=args.eval_freq if 0 < args.eval_freq < 1000 else 1000,
        checkpoint_dir=run_dir / CHECKPOINT_DIR,
        checkpoint_freq=args.eval_freq if args.eval_freq > 0 else 10_000,
        best_model_save_path=run_dir if args.select_by == "eval" else None,
        eval_log_path=run_dir,
        tb_log_name=run_dir.name,
        final_evaluation=True,
        keep_checkpoints=args.keep_checkpoints,
        best_step=None if ope is None or args.select_by != "ope" else (lambda: ope.best_timestep),
    )
    return ope


def _finish(run: _Run, ope: Any, start: float) -> dict[str, Any]:
    """Save the final model and its artifacts, write ``summary.json``, say how the run ended."""
    run_dir, model = run.run_dir, run.model
    if ope is not None:
        ope.evaluate_now()  # the final model too (nothing when the last step was evaluated)
        if run.args.select_by == "ope" and ope.best_timestep is not None:
            atomic_copy(run_dir / OPE_BEST_MODEL, run_dir / BEST_MODEL)
    save_model(model, run_dir / FINAL_MODEL)
    artifacts = run.algo.save_artifacts(model, run.model_env, run_dir)
    model.logger.close()
    summary = _summary(run.args, run.algo, model, run.env_name, run_dir, time.perf_counter() - start, run.info,
                       artifacts, run.resumed_from)  # fmt: skip
    summary["dataset_sha256"] = dataset_sha256(run.data)  # the whole dataset, the OPE split's held-out part included
    if ope is not None:
        summary.update(ope_summary(ope, run_dir))
    atomic_write_text(run_dir / SUMMARY_FILE, json.dumps(summary, indent=2))
    if run.args.verbose:
        print(_finish_message(run_dir, summary))
    return summary


def train(args: TrainArgs | None = None, **kwargs: Any) -> dict[str, Any]:
    """Train one run (or ``resume=True``: continue the latest one) and return its ``summary.json`` content.

    Keyword arguments are :class:`TrainArgs` fields: ``train(algo="bc", dataset="sb3-latent/hopper/mixed-v0")``.
    Ctrl-C saves a checkpoint in the run's ``checkpoints/`` and re-raises ``KeyboardInterrupt``.
    """
    args = args or TrainArgs(**kwargs)
    start = time.perf_counter()
    algo = get_algo(args.algo)
    _check_options(args)
    plan = _plan(args, algo)
    if not isinstance(plan, _Plan):  # --resume of a finished run: its summary
        return plan
    args, hyperparams = plan.args, parse_hyperparams(plan.hyperparams)
    env_kwargs = dict(hyperparams.get("env_kwargs") or {})
    data = _load_dataset(args)
    args = _env_args(args, data)
    base_env, env_name = _model_env(args, data, env_kwargs)
    args = _check_selection(args)
    run_dir, train_source, validation = _folder_and_split(args, algo, data, plan.run_dir)
    _write_config(run_dir, plan, args, env_name)
    made = _make_model(args, algo, hyperparams, train_source, base_env, run_dir, plan.checkpoint)
    run = _Run(args, algo, hyperparams, data, run_dir, env_name, *made)
    _set_logger(run)
    ope = _train_model(run, validation, env_kwargs)
    return _finish(run, ope, start)
