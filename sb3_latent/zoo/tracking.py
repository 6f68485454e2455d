"""Experiment tracking with Weights & Biases: ``--track`` on ``train``, ``finetune`` and ``benchmark``.

The flags are rl-zoo3's (``--track``, ``--wandb-project-name``, ``--wandb-entity``, ``--wandb-group``,
``--wandb-tags``). A tracked command opens one W&B run per run folder and sends it

- the SB3 logger's scalars as they are dumped (:class:`WandbOutputFormat`, an SB3 output format next
  to ``progress.csv``'s), at the logger's step: gradient steps offline, env steps when fine-tuning;
- the config: the run's ``config.yml`` (the hyperparameters) at the top level, ``args.yml`` under ``args``;
- the summary: ``summary.json``;
- the evaluation curve: ``evaluations.npz`` as the table ``evaluation`` and its line plot ``evaluation_curve``.

W&B's own settings work as usual: ``WANDB_MODE=offline`` writes the run under ``WANDB_DIR/wandb/`` for a
later ``wandb sync``. The output formats reach the model's logger through :func:`attach`, which
``sb3_latent.zoo.training.train`` calls once the logger is made: :func:`reporting` registers a factory of
output formats for the code it wraps (per thread, so parallel Optuna trials keep their own).
"""

from __future__ import annotations

import argparse
import contextvars
import json
import numbers
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.logger import Figure, Image, KVWriter, Logger

from sb3_latent.zoo.config import ConfigError

#: the flags :func:`add_track_arguments` adds, with whether each takes values
TRACK_FLAGS = {"--track": False, "--wandb-project-name": True, "--wandb-entity": True, "--wandb-group": True,
               "--wandb-tags": True}  # fmt: skip
DEFAULT_PROJECT = "sb3-latent"

_reporters: contextvars.ContextVar[tuple[Callable[[Path], KVWriter], ...]] = contextvars.ContextVar(
    "sb3_latent_reporters", default=()
)


def add_track_arguments(p: argparse.ArgumentParser) -> None:
    """rl-zoo3's W&B flags."""
    p.add_argument("--track", action="store_true", help="track the run with Weights & Biases (pip install 'sb3-latent[track]')")
    p.add_argument("--wandb-project-name", default=DEFAULT_PROJECT, metavar="NAME", help="the W&B project")
    p.add_argument("--wandb-entity", default=None, metavar="ENTITY", help="the W&B entity (team) (default: yours)")
    p.add_argument("--wandb-group", default=None, metavar="GROUP", help="the W&B group of the run (default: none)")
    p.add_argument(
        "-tags", "--wandb-tags", nargs="+", default=[], metavar="TAG", help="tags of the W&B run (default: none)"
    )


def track_argv(args: argparse.Namespace) -> list[str]:
    """The :func:`add_track_arguments` flags given, as command-line words to pass on to a child command."""
    if not getattr(args, "track", False):
        return []
    argv = ["--track", "--wandb-project-name", args.wandb_project_name]
    if args.wandb_entity:
        argv += ["--wandb-entity", args.wandb_entity]
    if args.wandb_group:
        argv += ["--wandb-group", args.wandb_group]
    if args.wandb_tags:
        argv += ["--wandb-tags", *args.wandb_tags]
    return argv


@dataclass
class TrackSettings:
    """Where a tracked run goes."""

    project: str = DEFAULT_PROJECT
    entity: str | None = None
    group: str | None = None
    tags: list[str] = field(default_factory=list)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> TrackSettings | None:
        """The settings of ``--track``; None without it."""
        if not getattr(args, "track", False):
            return None
        return cls(args.wandb_project_name, args.wandb_entity, args.wandb_group, list(args.wandb_tags))


def _import_wandb() -> Any:
    try:
        import wandb
    except ImportError:
        raise ConfigError("--track needs Weights & Biases: pip install 'sb3-latent[track]' (or pip install wandb)") from None
    return wandb


def _scalar(value: Any) -> float | int | None:
    """A logged number (Python, numpy or a 0-d torch tensor) as a Python number; None for anything else."""
    if isinstance(value, (bool, np.bool_, numbers.Integral)):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    if getattr(value, "ndim", None) == 0 and hasattr(value, "item"):
        return value.item()
    return None


class WandbOutputFormat(KVWriter):
    """An SB3 logger output format that sends each dump to a W&B run, at the logger's step.

    Numbers go as they are, :class:`~stable_baselines3.common.logger.Figure` and ``Image`` as ``wandb.Image``;
    text, videos and ``HParam`` are left to the other formats. A key excluded for ``"wandb"`` is skipped.
    """

    def __init__(self, run: Any):
        self.run = run

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        wandb = _import_wandb()
        data: dict[str, Any] = {}
        for key, value in key_values.items():
            excluded = key_excluded.get(key) or ()
            if "wandb" in excluded:
                continue
            if isinstance(value, Figure):
                data[key] = wandb.Image(value.figure)
            elif isinstance(value, Image):
                data[key] = wandb.Image(value.image)
            elif (number := _scalar(value)) is not None:
                data[key] = number
        if data:
            self.run.log(data, step=int(step))

    def close(self) -> None:
        """Nothing: the W&B run outlives the logger (the summary comes after ``logger.close()``)."""


@contextmanager
def reporting(factory: Callable[[Path], KVWriter]) -> Iterator[None]:
    """While inside, every run that :func:`attach` sees gets ``factory(run_dir)`` as one more output format."""
    token = _reporters.set((*_reporters.get(), factory))
    try:
        yield
    finally:
        _reporters.reset(token)


def attach(logger: Logger, run_dir: Path) -> None:
    """Add the output formats of the active :func:`reporting` blocks to ``logger`` (the run folder ``run_dir``)."""
    for factory in _reporters.get():
        logger.output_formats.append(factory(Path(run_dir)))


def _read_yaml(path: Path) -> dict[str, Any]:
    from sb3_latent.zoo.runs import read_yaml

    return read_yaml(path) if path.is_file() else {}


def run_config(run_dir: Path) -> dict[str, Any]:
    """A run folder's config for W&B: ``config.yml``'s keys, ``args.yml`` under ``args`` (``finetune.yml``'s
    settings under ``finetune``)."""
    config = dict(_read_yaml(run_dir / "config.yml"))
    config["args"] = _read_yaml(run_dir / "args.yml")
    if (run_dir / "finetune.yml").is_file():
        config["finetune"] = _read_yaml(run_dir / "finetune.yml")
    config["run_dir"] = str(run_dir)
    return config


def evaluation_rows(run_dir: Path) -> tuple[list[str], list[list[float]]]:
    """``evaluations.npz`` as table rows: step, mean and std return (and normalized score, success rate)."""
    path = run_dir / "evaluations.npz"
    if not path.is_file():
        return [], []
    with np.load(path) as ev:
        columns = ["timestep", "mean_return", "std_return"]
        series = [ev["timesteps"].astype(float), ev["results"].mean(axis=1), ev["results"].std(axis=1)]
        for key, name in (("normalized_scores", "normalized_score"), ("successes", "success_rate")):
            if key in ev and len(ev[key]) == len(ev["timesteps"]):
                columns.append(name)
                series.append(np.asarray(ev[key], dtype=float).mean(axis=1))
    return columns, [[float(x) for x in row] for row in zip(*series, strict=True)]


class Tracker:
    """One W&B run of one run folder: :meth:`output_format` streams the logger, :meth:`finish` adds the summary.

    :param settings: the project, entity, group and tags.
    :param name: the W&B run's name until the run folder is known (then ``ALGO/<run folder>``).
    :param job_type: ``train``, ``finetune`` or ``optimize``.
    :param config: the config to start with (the command's arguments); the run folder's is added later.
    """

    def __init__(self, settings: TrackSettings, name: str, job_type: str, config: dict[str, Any] | None = None):
        import stable_baselines3

        wandb = _import_wandb()
        tags = [*settings.tags, f"sb3-v{stable_baselines3.__version__}"]
        self.run = wandb.init(
            project=settings.project, entity=settings.entity, group=settings.group, tags=tags, name=name,
            job_type=job_type, config=config or {}, reinit="create_new",  # several runs at once: Optuna's threads
        )  # fmt: skip
        self.run_dir: Path | None = None
        self.finished = False

    def set_run_dir(self, run_dir: Path) -> None:
        """Name the W&B run after its run folder and add the folder's config."""
        self.run_dir = Path(run_dir)
        self.run.name = f"{self.run_dir.parent.name}/{self.run_dir.name}"
        self.run.config.update(run_config(self.run_dir), allow_val_change=True)

    def output_format(self, run_dir: Path) -> WandbOutputFormat:
        """The output format for the run folder's logger (a :func:`reporting` factory)."""
        self.set_run_dir(run_dir)
        return WandbOutputFormat(self.run)

    def finish(self, summary: dict[str, Any] | None = None, exit_code: int = 0) -> None:
        """The evaluation curve and ``summary`` (default: the run folder's ``summary.json``), then close the run."""
        wandb = _import_wandb()
        try:
            if self.run_dir is None and summary and summary.get("run_dir"):  # a finished run that train() returned
                self.set_run_dir(Path(summary["run_dir"]))
            if summary is None and self.run_dir is not None and (self.run_dir / "summary.json").is_file():
                summary = json.loads((self.run_dir / "summary.json").read_text())
            if self.run_dir is not None:
                self.run.config.update(run_config(self.run_dir), allow_val_change=True)  # resumed runs: the saved args
                columns, rows = evaluation_rows(self.run_dir)
                if rows:
                    table = wandb.Table(columns=columns, data=rows)
                    y = "normalized_score" if "normalized_score" in columns else "mean_return"
                    curve = wandb.plot.line(table, "timestep", y, title=f"Evaluation: {y.replace('_', ' ')}")
                    self.run.log({"evaluation": table, "evaluation_curve": curve})
            if summary:
                self.run.summary.update({k: v for k, v in summary.items() if v is not None})
        finally:
            self.finished = True
            self.run.finish(exit_code=exit_code)


def run_name(algo: str, dataset: str, seed: int | None) -> str:
    """rl-zoo3's run name, ``ALGO__DATASET__SEED__TIME``, until the run folder names the run."""
    return f"{algo}__{dataset}__{seed}__{int(time.time())}"


@contextmanager
def tracked(
    settings: TrackSettings | None, name: str, job_type: str, config: dict[str, Any] | None = None
) -> Iterator[Tracker | None]:
    """A :class:`Tracker` whose output format :func:`attach` adds (None and nothing without ``settings``).

    The W&B run ends when the block does: with exit code 130 on Ctrl-C, 1 on an error; call
    :meth:`Tracker.finish` inside the block to end it with the summary.
    """
    if settings is None:
        yield None
        return
    tracker = Tracker(settings, name, job_type, config)
    try:
        with reporting(tracker.output_format):
            yield tracker
    except BaseException as exc:
        if not tracker.finished:
            tracker.finish(exit_code=130 if isinstance(exc, KeyboardInterrupt) else 1)
        raise
    if not tracker.finished:
        tracker.finish()
