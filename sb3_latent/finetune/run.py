"""``sb3-latent finetune`` as a Python function: a ``train`` run folder -> a fine-tune run folder.

A run goes to ``LOG_DIR/finetune-ALGO/<dataset slug>_<N>/`` (LOG_DIR: the source run's, or
``-f``) and is laid out as a ``train`` run (:mod:`sb3_latent.zoo.runs`): ``args.yml``,
``config.yml`` (the source run's, so :func:`~sb3_latent.zoo.runs.load_run`, ``enjoy``-style
loading and ``export`` work on it), ``finetune.yml`` (the fine-tuning settings), ``progress.csv``,
``evaluations.npz`` (timesteps are env steps, the first row at step 0 is the offline score),
``best_model.zip``, ``final_model.zip``, ``checkpoints/``, the online transitions (``online/``,
and the Minari dataset ``online_dataset/``) and ``summary.json``. PLAS runs copy their CVAE.
"""

from __future__ import annotations

import importlib.util
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.atomic import atomic_copy, atomic_write_text, save_model
from sb3_latent.data import load
from sb3_latent.evaluation import vec_env
from sb3_latent.finetune.loop import finetune
from sb3_latent.finetune.online_data import ONLINE_DATASET_DIR, online_dataset_id
from sb3_latent.finetune.settings import FinetuneSettings
from sb3_latent.offline import latest_checkpoint
from sb3_latent.plas.agent import CVAE_FILE
from sb3_latent.zoo.config import ConfigError, to_yaml_value
from sb3_latent.zoo.registry import get_algo
from sb3_latent.zoo.runs import (
    CHECKPOINT_DIR,
    EVALUATIONS,
    FINAL_MODEL,
    SUMMARY_FILE,
    load_run,
    make_logger,
    new_run_dir,
    parse_hyperparams,
    read_yaml,
    run_env,
    run_folder,
    run_ids,
    write_yaml,
)
from sb3_latent.zoo.tracking import attach as attach_reporters

#: the fine-tuning settings of a run (:class:`FinetuneSettings` fields as given)
FINETUNE_FILE = "finetune.yml"
#: the share of the online budget in which ``summary.json``'s ``dip_*`` looks for the lowest evaluation
DIP_WINDOW = 0.25


@dataclass
class FinetuneArgs:
    """The arguments of ``sb3-latent finetune`` (saved in the run's ``args.yml``)."""

    run: str
    n_timesteps: int | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)
    log_folder: str | None = None
    resume: bool = False
    exp_id: int = 0
    seed: int | None = None
    eval_freq: int = 5_000
    eval_episodes: int = 10
    keep_checkpoints: int | None = 3
    device: str = "auto"
    tensorboard_log: str | None = None
    no_progress: bool = False
    verbose: int = 1


def _read_run(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    if not ((path / "args.yml").is_file() and (path / "config.yml").is_file()):
        raise ConfigError(f"{path} is not a run folder of `sb3-latent train` (no args.yml / config.yml).")
    saved, raw = read_yaml(path / "args.yml"), read_yaml(path / "config.yml")
    if saved.get("no_env"):
        raise ConfigError(f"{path} was trained without an env (--no-env): fine-tuning steps the env, so it needs one.")
    return saved, raw


def _resume_folder(args: FinetuneArgs, folder_algo: str, dataset: str) -> tuple[Path | None, Path | None]:
    """(the run folder to continue, its newest checkpoint); (None, None): start a new run."""
    log_folder = args.log_folder or "."
    if not run_ids(log_folder, folder_algo, dataset):
        raise ConfigError(f"No fine-tune of {args.run} in {Path(log_folder) / folder_algo}/ to resume: start one with "
                          f"`sb3-latent finetune --run {args.run} --n-timesteps N`.")  # fmt: skip
    run_dir = run_folder(log_folder, folder_algo, dataset, args.exp_id)
    if not ((run_dir / "args.yml").is_file() and (run_dir / FINETUNE_FILE).is_file()):
        print(f"{run_dir} was stopped before its config was written: starting it from step 0.")
        return run_dir, None
    saved = read_yaml(run_dir / "args.yml")
    given = {k: to_yaml_value(v) for k, v in args.hyperparams.items()}
    changed = sorted(k for k, v in given.items() if saved.get("hyperparams", {}).get(k) != v)
    if changed:
        raise ConfigError(f"--resume continues with {run_dir / FINETUNE_FILE}; --hyperparams cannot change "
                          f"{', '.join(changed)} (start a new run instead).")  # fmt: skip
    args.hyperparams = dict(saved.get("hyperparams") or {})
    args.seed, args.eval_freq = saved.get("seed", args.seed), int(saved.get("eval_freq", args.eval_freq))
    args.eval_episodes = int(saved.get("eval_episodes", args.eval_episodes))
    args.n_timesteps = args.n_timesteps if args.n_timesteps is not None else saved.get("n_timesteps")
    args.tensorboard_log = args.tensorboard_log or saved.get("tensorboard_log")
    checkpoint = latest_checkpoint(run_dir / CHECKPOINT_DIR)
    if checkpoint is None:
        print(f"{run_dir} has no checkpoint yet: fine-tuning it again from step 0.")
    return run_dir, checkpoint


def _evaluations(run_dir: Path) -> dict[str, list[float]]:
    """Mean return (and normalized score) of each row of ``evaluations.npz``, with its env step."""
    if not (run_dir / EVALUATIONS).is_file():
        return {}
    with np.load(run_dir / EVALUATIONS) as ev:
        keys = {"timesteps": "timesteps", "results": "return", "normalized_scores": "normalized_score"}
        return {name: [float(np.mean(r)) for r in ev[key]] for key, name in keys.items() if key in ev}


def early_dip(
    timesteps: Sequence[int], values: Sequence[float], n_timesteps: int, window: float = DIP_WINDOW
) -> float | None:
    """How far the score first falls once online: the lowest evaluation early in the run minus the offline one.

    :param timesteps: env step of each evaluation, the offline one (step 0) first.
    :param values: the mean score (return or normalized score) of each evaluation.
    :param n_timesteps: the run's online budget, env steps.
    :param window: the share of the budget looked at: evaluations at ``0 < step <= window * n_timesteps``.
    :return: their minimum minus ``values[0]`` (negative: fine-tuning first lost part of the offline
        score); None without an evaluation at step 0 or one inside the window.
    """
    if not len(values) or timesteps[0] != 0:
        return None
    early = [v for t, v in zip(timesteps, values, strict=True) if 0 < t <= window * n_timesteps]
    return min(early) - values[0] if early else None


def _scores(ev: dict[str, list[float]], n_timesteps: int) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for name in ("return", "normalized_score"):
        values = ev.get(name, [])
        starts = bool(values) and ev["timesteps"][0] == 0
        out.update({f"offline_{name}": values[0] if starts else None, f"final_{name}": values[-1] if values else None,
                    f"best_{name}": max(values, default=None), f"min_{name}": min(values, default=None),
                    f"dip_{name}": early_dip(ev["timesteps"], values, n_timesteps) if values else None})  # fmt: skip
    return out


def _new_run(
    args: FinetuneArgs, source: Path, source_args: dict[str, Any], raw: dict[str, Any], settings: FinetuneSettings,
    seed: int, run_dir: Path | None,
) -> tuple[Path, Any, Any, str]:  # fmt: skip
    """Load the source run's model, then make the run folder (or reuse ``run_dir``) and write its config.

    :return: (the run folder, the model, the env it acts in, the ``--algo`` that loads the run's models)
    """
    loaded = load_run(source, device=args.device)
    settings.resolved(loaded.model, from_bc=loaded.algo == "bc")  # settings the model cannot take: before any folder
    source_algo, dataset = str(source_args.get("finetune_of") or loaded.algo), loaded.dataset
    run_dir = run_dir or new_run_dir(str(args.log_folder), f"finetune-{source_algo}", dataset)
    write_yaml(run_dir / "config.yml", raw)
    if (source / CVAE_FILE).is_file():
        atomic_copy(source / CVAE_FILE, run_dir / CVAE_FILE)
    write_yaml(run_dir / FINETUNE_FILE, {k: to_yaml_value(v) for k, v in args.hyperparams.items()})
    saved = {k: to_yaml_value(v) for k, v in asdict(args).items()}
    loading_algo = "td3" if loaded.algo == "bc" else loaded.algo  # BC goes online as a TD3 (finetune.adapt)
    saved.update(algo=loading_algo, finetune_of=source_algo, dataset=dataset, env=source_args.get("env"), seed=seed,
                 env_id=source_args.get("env_id"), source_run=str(source), package_version=__import__("sb3_latent").__version__)  # fmt: skip
    write_yaml(run_dir / "args.yml", saved)
    print(f"Log path: {run_dir}")
    return run_dir, loaded.model, loaded.env, loading_algo


def finetune_run(args: FinetuneArgs | None = None, **kwargs: Any) -> dict[str, Any]:
    """Fine-tune the model of a ``train`` run folder (or ``resume=True``: continue the latest fine-tune of it).

    Keyword arguments are :class:`FinetuneArgs` fields. Returns the ``summary.json`` content;
    Ctrl-C saves a checkpoint and re-raises ``KeyboardInterrupt``.
    """
    args = args or FinetuneArgs(**kwargs)
    begin = time.perf_counter()
    source = Path(args.run)
    source_args, raw = _read_run(source)
    source_algo = str(source_args.get("finetune_of") or source_args["algo"])
    dataset = str(source_args["dataset"])
    folder_algo = f"finetune-{source_algo}"
    args.log_folder = args.log_folder or str(source.parent.parent)
    if args.eval_episodes < 1:
        raise ConfigError(f"--eval-episodes must be >= 1, got {args.eval_episodes}.")
    if args.tensorboard_log and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError("-tb/--tensorboard-log needs tensorboard: pip install tensorboard")
    run_dir, checkpoint = _resume_folder(args, folder_algo, dataset) if args.resume else (None, None)
    if run_dir is not None and (run_dir / SUMMARY_FILE).is_file():
        summary = json.loads((run_dir / SUMMARY_FILE).read_text())
        print(f"{run_dir} finished ({summary['n_timesteps']} env steps): nothing to resume.")
        return summary
    settings = FinetuneSettings.from_dict(dict(args.hyperparams))
    if args.n_timesteps is None:
        raise ConfigError("--n-timesteps is required: the env steps to fine-tune for.")
    seed = int(source_args.get("seed", 0) if args.seed is None else args.seed)
    hp = parse_hyperparams(raw)
    env_kwargs = dict(hp.get("env_kwargs") or {})
    if checkpoint is None:
        run_dir, model, env, loading_algo = _new_run(args, source, source_args, raw, settings, seed, run_dir)
    else:
        assert run_dir is not None
        print(f"Resuming {run_dir} from {checkpoint.name}")
        loading_algo = str(read_yaml(run_dir / "args.yml")["algo"])
        model, env = get_algo(loading_algo).load(checkpoint, run_env(source_args, **env_kwargs), run_dir, hp, device=args.device)
    spec = get_algo(loading_algo)
    _, own = get_algo(source_algo).split(hp)
    data = get_algo(source_algo).prepare_data(load(dataset), own)
    resumed_from = None if checkpoint is None else int(model.num_timesteps)
    tb_dir = Path(args.tensorboard_log) / folder_algo / run_dir.name if args.tensorboard_log else None
    model.set_logger(make_logger(run_dir, args.verbose, tb_dir, keep_until=resumed_from))
    attach_reporters(model.logger, run_dir)  # --track's W&B run (sb3_latent.zoo.tracking)
    eval_env = spec.wrap_env(run_env(source_args, **env_kwargs), run_dir, hp)
    model = finetune(
        model, env, data, int(args.n_timesteps), settings, eval_env=vec_env(eval_env, seed + 10_000),
        eval_freq=args.eval_freq, n_eval_episodes=args.eval_episodes, save_dir=run_dir,
        checkpoint_freq=args.eval_freq if args.eval_freq > 0 else 10_000, keep_checkpoints=args.keep_checkpoints,
        resume=checkpoint is not None, progress_bar=not args.no_progress, seed=seed, tb_log_name=run_dir.name,
    )  # fmt: skip
    save_model(model, run_dir / FINAL_MODEL)
    artifacts = spec.save_artifacts(model, env, run_dir)
    model.logger.close()
    stats = model.finetune_stats  # type: ignore[attr-defined]
    ev = _evaluations(run_dir)
    summary = {
        "algo": folder_algo, "finetune_of": source_algo, "model_algo": loading_algo, "source_run": str(source),
        "dataset": dataset, "env": source_args.get("env_id"), "seed": seed, "n_timesteps": int(model.num_timesteps),
        "gradient_steps": stats["gradient_steps"], **_scores(ev, int(model.num_timesteps)),
        "eval_timesteps": [int(t) for t in ev.get("timesteps", [])],
        "n_eval_episodes": args.eval_episodes, "online_transitions": stats["online_transitions"],
        "online_episodes": stats["online_episodes"], "offline_transitions": stats["offline_transitions"],
        "online_dataset": ONLINE_DATASET_DIR, "online_dataset_id": online_dataset_id(run_dir),
        "settings": {k: to_yaml_value(v) for k, v in stats["settings"].items()}, "resumed_from": resumed_from,
        "wall_s": time.perf_counter() - begin, "device": str(model.device), "run_dir": str(run_dir),
        "final_model": FINAL_MODEL, "package_version": __import__("sb3_latent").__version__, **artifacts,
    }  # fmt: skip
    atomic_write_text(run_dir / SUMMARY_FILE, json.dumps(summary, indent=2))
    if args.verbose:
        print(_finish_message(run_dir, summary))
    return summary


def _finish_message(run_dir: Path, summary: dict[str, Any]) -> str:
    """The run's last line: the offline score, the final one and the lowest along the way."""
    key = "normalized_score" if summary["final_normalized_score"] is not None else "return"
    if summary[f"final_{key}"] is None:
        return f"Finished {run_dir} ({summary['n_timesteps']} env steps)."
    start = summary[f"offline_{key}"]
    text = f"Finished {run_dir} ({summary['n_timesteps']} env steps): {key.replace('_', ' ')} "
    text += "" if start is None else f"{start:.1f} offline -> "
    return text + f"{summary[f'final_{key}']:.1f} (lowest {summary[f'min_{key}']:.1f}, best {summary[f'best_{key}']:.1f})."
