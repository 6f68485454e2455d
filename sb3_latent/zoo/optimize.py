"""``sb3-latent train --optimize``: an Optuna study of one algorithm on one dataset, as rl-zoo3's ``-optimize``.

Each trial is one ``sb3-latent train`` run with the settings that :mod:`sb3_latent.zoo.hyperparams_opt`
samples, in ``LOG_DIR/optuna/STUDY/trial_N/``. Its objective is the run's final evaluation: the normalized
score (the return for a dataset without reference scores); with ``--no-env`` (or a dataset that records no
env), OPE's: FQE's estimate of the policy's discounted value (``summary.json``'s ``final_ope_fqe_value``). Every evaluation is reported to the trial, and the
pruner stops trials below the median of the others at the same gradient step.

The study lives in ``--storage``: SQLite by default (``sqlite:///LOG_DIR/optuna.db``), any SQLAlchemy URL
(``postgresql://user:password@host/db``) or a journal file (a path ending in ``.log``) for several machines.
Workers started with the same ``--study-name`` and ``--storage`` share it; a study stopped by Ctrl-C (or
kill) continues from its finished trials when the same command runs again. At the end every worker writes
the study's report into ``LOG_DIR/optuna/STUDY/``: ``report.md`` and ``report.json`` (best trial, parameter
importances, every trial), ``best_ALGO.yml`` (the best settings as a zoo entry for ``zoo_configs/ALGO.yml``)
and Optuna's plots in ``plots/``.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3.common.logger import KVWriter

from sb3_latent.atomic import atomic_write_text
from sb3_latent.zoo.config import ConfigError, to_yaml_value
from sb3_latent.zoo.hyperparams_opt import get_sampler
from sb3_latent.zoo.runs import dataset_slug
from sb3_latent.zoo.tracking import TrackSettings, reporting, tracked

SAMPLERS = ("random", "tpe")
PRUNERS = ("median", "none")
#: the logged key of each evaluation, the ``summary.json`` key of the final one; the first one the run has is used
OBJECTIVES = {
    "rollouts": (("eval/normalized_score", "final_normalized_score"), ("eval/mean_reward", "final_return")),
    "ope": (("ope/fqe_value", "final_ope_fqe_value"),),  # FQE's discounted value at the episode starts
}
REPORT_DIR = "optuna"
#: the study attributes a worker joining a study must agree with
STUDY_KEYS = ("algo", "dataset", "objective", "n_timesteps")


@dataclass
class OptimizeArgs:
    """The study flags of ``sb3-latent train --optimize`` (rl-zoo3's names)."""

    n_trials: int | None = 20
    max_total_trials: int | None = None
    sampler: str = "tpe"
    pruner: str = "median"
    n_startup_trials: int = 5
    n_jobs: int = 1
    n_evaluations: int | None = None
    storage: str | None = None
    study_name: str | None = None


class TrialReporter(KVWriter):
    """An SB3 output format that reports each evaluation of a trial's run to the trial, and prunes.

    Pruning raises ``optuna.TrialPruned`` out of the logger's dump, which ends the run there; the last
    evaluation (at ``n_timesteps``) is reported, never pruned.
    """

    def __init__(self, trial: Any, objective: str, n_timesteps: int):
        self.trial, self.keys, self.n_timesteps = trial, [k for k, _ in OBJECTIVES[objective]], n_timesteps
        self.key: str | None = None

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        import optuna

        if self.key is None:
            self.key = next((k for k in self.keys if _finite(key_values.get(k)) is not None), None)
        value = None if self.key is None else _finite(key_values.get(self.key))
        if value is None:
            return
        self.trial.report(value, int(step))
        if int(step) < self.n_timesteps and self.trial.should_prune():
            raise optuna.TrialPruned(f"{self.key} {value:.4g} at step {step}")

    def close(self) -> None:
        pass


def _finite(value: Any) -> float | None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def objective_value(summary: dict[str, Any], objective: str) -> tuple[float | None, str]:
    """The trial's value from its run's ``summary.json`` and the key it came from."""
    for _, key in OBJECTIVES[objective]:
        if (value := _finite(summary.get(key))) is not None:
            return value, key
    return None, OBJECTIVES[objective][-1][1]


def default_storage(log_folder: str | Path) -> str:
    """The SQLite database of a log folder's studies."""
    return f"sqlite:///{(Path(log_folder) / 'optuna.db').resolve()}"


def make_storage(url: str) -> Any:
    """An Optuna storage: a journal file for a path ending in ``.log``, else an RDB storage (SQLite, PostgreSQL...).

    RDB storages beat a heartbeat: a worker killed mid-trial leaves that trial to be failed (and its settings
    retried once) by the next worker, not RUNNING forever. SQLite waits up to a minute for a lock.
    """
    import optuna

    if url.endswith(".log") and "://" not in url:
        Path(url).parent.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(url))
    engine_kwargs: dict[str, Any] = {}
    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        engine_kwargs = {"connect_args": {"timeout": 60}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # the heartbeat
        if hasattr(optuna.storages, "RetryHeartbeatStaleTrialCallback"):  # Optuna >= 4.9
            retry = {"heartbeat_stale_trial_callback": optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=1)}
        else:
            retry = {"failed_trial_callback": optuna.storages.RetryFailedTrialCallback(max_retry=1)}
        return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs, heartbeat_interval=30, grace_period=120, **retry)


def masked(url: str) -> str:
    """A storage URL without its password."""
    head, sep, rest = url.partition("://")
    if not sep or "@" not in rest:
        return url
    auth, _, host = rest.rpartition("@")
    user = auth.split(":", 1)[0]
    return f"{head}://{user}:***@{host}"


def _sampler(name: str, n_startup_trials: int) -> Any:
    import optuna

    # Unseeded: workers sharing a study would otherwise draw the same settings in the same order.
    if name == "random":
        return optuna.samplers.RandomSampler()
    if name == "tpe":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # multivariate, constant_liar
            # constant_liar: running trials count as bad ones, so parallel workers do not sample the same point
            return optuna.samplers.TPESampler(n_startup_trials=n_startup_trials, multivariate=True, constant_liar=True)
    raise ConfigError(f"--sampler must be one of {', '.join(SAMPLERS)}, got {name!r}.")


def _pruner(name: str, n_startup_trials: int, n_timesteps: int) -> Any:
    import optuna

    if name == "median":  # rl-zoo3's: no pruning in the first third of a run
        return optuna.pruners.MedianPruner(n_startup_trials=n_startup_trials, n_warmup_steps=n_timesteps // 3)
    if name == "none":
        return optuna.pruners.NopPruner()
    raise ConfigError(f"--pruner must be one of {', '.join(PRUNERS)}, got {name!r}.")


@contextmanager
def _cvae_cache(log_folder: str) -> Iterator[None]:
    """One CVAE cache for all trials (each trial has its own log folder): same data and CVAE settings, one CVAE."""
    key = "SB3_LATENT_CVAE_CACHE"
    old = os.environ.get(key)
    os.environ[key] = old or str(Path(log_folder) / "cvae_cache")
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(key, None)


def _records_env(train_args: Any) -> bool:
    from sb3_latent.data import load

    return bool(load(train_args.dataset).has_env)


@dataclass
class _Plan:
    """What every trial of the study shares: its base settings and budget, and where the study lives."""

    config: dict[str, Any]
    n_timesteps: int
    eval_freq: int
    objective_kind: str
    study_name: str
    storage_url: str
    study_dir: Path
    #: the study's user attributes (:data:`STUDY_KEYS` among them)
    attrs: dict[str, Any]


def optimize(train_args: Any, args: OptimizeArgs, track: TrackSettings | None = None) -> dict[str, Any]:
    """Run (or join, or continue) the study and write its report; returns ``report.json``'s content.

    :param train_args: the :class:`~sb3_latent.zoo.training.TrainArgs` every trial starts from.
    :param track: each trial as its own W&B run, grouped by study (``--track``).
    """
    try:
        import optuna
    except ImportError:
        raise ConfigError("--optimize needs Optuna: pip install 'sb3-latent[optimize]' (or pip install optuna)") from None

    from sb3_latent.zoo.registry import get_algo

    algo = get_algo(train_args.algo)
    sample = get_sampler(algo.name)
    _check_flags(train_args, args)
    plan = _plan(train_args, args, algo)
    optuna.logging.set_verbosity(optuna.logging.INFO if train_args.verbose else optuna.logging.WARNING)
    study = _open_study(plan, args)
    print(f"Study {plan.study_name} on {masked(plan.storage_url)}: {len(study.trials)} trials so far; this worker runs "
          f"{args.n_trials if args.max_total_trials is None else f'up to {args.max_total_trials} in all'}.")  # fmt: skip
    objective = _objective(train_args, plan, sample, track)
    n_trials, callbacks = _trial_budget(study, args)
    try:
        with _cvae_cache(train_args.log_folder):
            if n_trials != 0:
                study.optimize(objective, n_trials=n_trials, n_jobs=args.n_jobs, callbacks=callbacks, gc_after_trial=True)
    finally:
        report = write_report(study, plan.study_dir, plan.storage_url)
        print(_report_message(report, plan.study_dir))
    return report


def _check_flags(train_args: Any, args: OptimizeArgs) -> None:
    if train_args.resume:
        raise ConfigError("--optimize continues a study by --study-name on the same --storage, not --resume.")
    for flag, value, low in (("--n-trials", args.n_trials, 0), ("--max-total-trials", args.max_total_trials, 1),
                             ("--n-jobs", args.n_jobs, 1), ("--n-evaluations", args.n_evaluations, 1)):  # fmt: skip
        if value is not None and value < low:
            raise ConfigError(f"{flag} must be >= {low}, got {value}.")


def _plan(train_args: Any, args: OptimizeArgs, algo: Any) -> _Plan:
    """The checked base config, the budget and evaluations, and the study's name, storage and folder (made here)."""
    from sb3_latent.zoo.training import merged_hyperparams

    config, _, entry = merged_hyperparams(train_args, algo)
    algo.check(config)
    n_timesteps = int(float(config.get("n_timesteps", 0)))
    if n_timesteps < 1:
        raise ConfigError("--optimize needs gradient steps to tune: --n-timesteps N (N >= 1).")
    eval_freq = max(1, n_timesteps // args.n_evaluations) if args.n_evaluations else train_args.eval_freq
    objective_kind = "ope" if train_args.no_env or not _records_env(train_args) else "rollouts"
    study_name = args.study_name or f"{algo.name}-{dataset_slug(train_args.dataset)}" + ("-ope" if objective_kind == "ope" else "")  # fmt: skip
    storage_url = args.storage or default_storage(train_args.log_folder)
    study_dir = Path(train_args.log_folder) / REPORT_DIR / study_name
    study_dir.mkdir(parents=True, exist_ok=True)
    attrs = {"algo": algo.name, "dataset": train_args.dataset, "objective": objective_kind, "n_timesteps": n_timesteps,
             "config_entry": entry, "eval_freq": eval_freq, "eval_episodes": train_args.eval_episodes,
             "seed": train_args.seed, "base_config": {k: to_yaml_value(v) for k, v in config.items()},
             "command": " ".join(["sb3-latent", *sys.argv[1:]])}  # fmt: skip
    return _Plan(config, n_timesteps, eval_freq, objective_kind, study_name, storage_url, study_dir, attrs)


def _open_study(plan: _Plan, args: OptimizeArgs) -> Any:
    """Create or load the study, and check that it tunes what this worker would."""
    import optuna
    from filelock import FileLock

    # Two workers starting together would both create the tables of a new SQLite file
    with FileLock(str(plan.study_dir / ".create.lock")):
        storage = make_storage(plan.storage_url)
        study = optuna.create_study(
            study_name=plan.study_name, storage=storage, direction="maximize", load_if_exists=True,
            sampler=_sampler(args.sampler, args.n_startup_trials),
            pruner=_pruner(args.pruner, args.n_startup_trials, plan.n_timesteps),
        )  # fmt: skip
        _check_study(study, plan.attrs, plan.storage_url)
    return study


def _objective(train_args: Any, plan: _Plan, sample: Any, track: TrackSettings | None) -> Any:
    """The study's objective: one training run per trial, in its own log folder, reporting its evaluations."""
    import optuna

    def objective(trial: optuna.Trial) -> float:
        params = sample(trial, plan.config)
        trial.set_user_attr("hyperparams", {k: to_yaml_value(v) for k, v in params.items()})
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        trial_args = replace(
            train_args, hyperparams={**train_args.hyperparams, **params}, n_timesteps=plan.n_timesteps,
            log_folder=str(plan.study_dir / f"trial_{trial.number}"), eval_freq=plan.eval_freq, resume=False,
            exp_id=0, no_progress=True, verbose=0, tensorboard_log=None,
        )  # fmt: skip
        trial.set_user_attr("log_folder", trial_args.log_folder)
        reporter = TrialReporter(trial, plan.objective_kind, plan.n_timesteps)
        run_config = {"study": plan.study_name, "trial": trial.number, "params": dict(trial.params)}
        with tracked(track and replace(track, group=track.group or plan.study_name), f"{plan.study_name}/trial_{trial.number}",
                     "optimize", run_config) as tracker, reporting(lambda _: reporter):  # fmt: skip
            summary = _train_trial(trial_args)
            if tracker is not None:
                tracker.finish(summary)
        value, key = objective_value(summary, plan.objective_kind)
        trial.set_user_attr("run_dir", summary.get("run_dir"))
        trial.set_user_attr("objective_key", key)
        if value is None:
            raise optuna.TrialPruned(f"the run has no {key}")
        print(f"Trial {trial.number}: {key} {value:.4g} ({summary['run_dir']})")
        return value

    return objective


def _trial_budget(study: Any, args: OptimizeArgs) -> tuple[int | None, list[Any]]:
    """This worker's trials and callbacks: ``--n-trials``, or up to ``--max-total-trials`` over all workers."""
    if args.max_total_trials is None:
        return args.n_trials, []
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    counted = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)  # rl-zoo3's count: running ones too
    n_trials = 0 if len(study.get_trials(deepcopy=False, states=counted)) >= args.max_total_trials else args.n_trials
    return n_trials, [MaxTrialsCallback(args.max_total_trials, states=counted)]


def _train_trial(trial_args: Any) -> dict[str, Any]:
    """Train the trial's run; a run whose critic diverged is pruned, as rl-zoo3 prunes settings that make NaNs."""
    import optuna

    from sb3_latent.zoo.training import train

    try:
        return train(trial_args)
    except RuntimeError as exc:
        if type(exc).__name__ == "CriticDivergenceError":
            raise optuna.TrialPruned(str(exc)) from exc
        raise


def _check_study(study: Any, attrs: dict[str, Any], storage_url: str) -> None:
    """Record what the study tunes; a worker that would tune something else (another algorithm, dataset,
    objective or budget) under the same name is an error."""
    have = study.user_attrs
    clash = [k for k in STUDY_KEYS if k in have and have[k] != attrs[k]]
    if clash:
        theirs = ", ".join(f"{k} {have[k]}" for k in clash)
        raise ConfigError(f"Study {study.study_name} on {masked(storage_url)} has {theirs}, not "
                          f"{', '.join(str(attrs[k]) for k in clash)}: pick another --study-name.")  # fmt: skip
    for key, value in attrs.items():
        if key not in have:
            study.set_user_attr(key, value)


# ----------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------
def zoo_entry(study: Any, trial: Any) -> dict[str, Any]:
    """The best trial's full config, the study's base entry with the trial's values, as a zoo YAML entry."""
    entry = dict(study.user_attrs.get("base_config", {}))
    entry.update(trial.user_attrs.get("hyperparams", {}))
    if isinstance(entry.get("policy_kwargs"), dict):  # zoo_configs write it as Python, as rl-zoo does
        from sb3_latent.zoo.config import _python_repr

        entry["policy_kwargs"] = _python_repr(entry["policy_kwargs"])
    return entry


class _ZooDumper(yaml.SafeDumper):
    """zoo_configs' style: one key a line, lists inline (``cvae_hidden_sizes: [256, 256]``), floats to 4 digits."""


_ZooDumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))
_ZooDumper.add_representer(float, lambda d, v: yaml.SafeDumper.represent_float(d, float(f"{v:.4g}")))


def _importances(study: Any) -> tuple[dict[str, float] | None, str | None]:
    import optuna

    try:
        return {k: float(v) for k, v in optuna.importance.get_param_importances(study).items()}, None
    except (RuntimeError, ValueError, ZeroDivisionError) as exc:  # fewer than two finished trials, or no spread
        return None, str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _plots(study: Any, out: Path) -> dict[str, str]:
    """Optuna's matplotlib plots of the study as PNGs; a plot the study cannot draw yet is left out."""
    import matplotlib

    matplotlib.use("Agg")
    import optuna

    out.mkdir(parents=True, exist_ok=True)
    drawn: dict[str, str] = {}
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # "no complete trials yet": the plot is left out, said once
    try:
        _draw(study, out, drawn)
    finally:
        optuna.logging.set_verbosity(verbosity)
    return drawn


def _draw(study: Any, out: Path, drawn: dict[str, str]) -> None:
    """Draw each plot into ``out``, adding name -> path to ``drawn``."""
    import optuna
    from matplotlib import pyplot as plt
    from optuna.visualization import matplotlib as ovm

    for name, plot in (("optimization_history", ovm.plot_optimization_history),
                       ("intermediate_values", ovm.plot_intermediate_values),
                       ("param_importances", ovm.plot_param_importances),
                       ("slice", ovm.plot_slice), ("parallel_coordinate", ovm.plot_parallel_coordinate)):  # fmt: skip
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # ExperimentalWarning, and "no trials" ones
                axes = plot(study)
        except (RuntimeError, ValueError, ZeroDivisionError, IndexError, KeyError, optuna.exceptions.OptunaError):
            continue
        first = axes.flat[0] if hasattr(axes, "flat") else axes
        fig = first.figure
        if not fig.axes or not any(ax.has_data() for ax in fig.axes):
            plt.close(fig)
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # axes tight_layout cannot fit (the importance bars' labels)
            fig.tight_layout()
        path = out / f"{name}.png"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.png")
        fig.savefig(tmp, dpi=100)
        os.replace(tmp, path)
        plt.close(fig)
        drawn[name] = str(path)


def _trial_row(trial: Any) -> dict[str, Any]:
    duration = trial.duration.total_seconds() if trial.duration is not None else None
    return {
        "number": trial.number, "state": trial.state.name, "value": trial.value, "params": trial.params,
        "hyperparams": trial.user_attrs.get("hyperparams", {}), "run_dir": trial.user_attrs.get("run_dir"),
        "last_step": trial.last_step, "duration_s": duration, "worker": trial.user_attrs.get("worker"),
    }  # fmt: skip


def write_report(study: Any, study_dir: Path, storage_url: str) -> dict[str, Any]:
    """``report.json``, ``report.md``, ``best_ALGO.yml`` and ``plots/*.png`` of the study, from its storage.

    Workers finishing together take turns (a file lock around reading the storage and writing), so the
    report written last is read last: it sees every worker's finished trials, never an older snapshot.
    """
    from filelock import FileLock

    with FileLock(str(study_dir / ".report.lock")):
        return _write_report(study, study_dir, storage_url)


def _write_report(study: Any, study_dir: Path, storage_url: str) -> dict[str, Any]:
    trials = study.get_trials(deepcopy=False)
    states: dict[str, int] = {}
    for t in trials:
        states[t.state.name] = states.get(t.state.name, 0) + 1
    attrs = study.user_attrs
    algo, dataset = attrs.get("algo", "algo"), attrs.get("dataset", "dataset")
    complete = [t for t in trials if t.state.name == "COMPLETE"]
    best = max(complete, key=lambda t: t.value) if complete else None
    importances, no_importances = _importances(study) if len(complete) > 1 else (None, "fewer than two finished trials")
    report: dict[str, Any] = {
        "study_name": study.study_name, "storage": masked(storage_url), "direction": "maximize",
        **{k: attrs.get(k) for k in ("algo", "dataset", "objective", "n_timesteps", "eval_freq", "eval_episodes",
                                     "config_entry", "command")},
        "n_trials": len(trials), "states": states, "best_trial": None if best is None else _trial_row(best),
        "importances": importances, "importances_unavailable": no_importances,
        "trials": [_trial_row(t) for t in trials],
    }  # fmt: skip
    if best is not None:
        entry = zoo_entry(study, best)
        key = best.user_attrs.get("objective_key", "value")
        header = (f"# {dataset}: the best trial ({best.number}, {key} {best.value:.4g}) of the Optuna study "
                  f"{study.study_name}\n# ({len(complete)} finished trials, {attrs.get('n_timesteps')} gradient steps "
                  f"each; n_timesteps is that budget; floats to 4 digits). Paste into zoo_configs/{algo}.yml.\n")  # fmt: skip
        body = yaml.dump({dataset: entry}, Dumper=_ZooDumper, sort_keys=True, width=120)
        yml = study_dir / f"best_{algo}.yml"
        atomic_write_text(yml, header + body)
        report["zoo_entry"] = str(yml)
    report["plots"] = _plots(study, study_dir / "plots")
    atomic_write_text(study_dir / "report.json", json.dumps(report, indent=2, default=str))
    atomic_write_text(study_dir / "report.md", _markdown(report))
    return report


def _fmt(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _markdown(report: dict[str, Any]) -> str:
    lines = [f"# Optuna study {report['study_name']}", "",
             f"{report['algo']} on {report['dataset']}, {report['n_timesteps']} gradient steps per trial, objective: "
             f"the final {'OPE (FQE) estimate' if report['objective'] == 'ope' else 'evaluation'} (maximized). "
             f"Storage: `{report['storage']}`.", "",
             "Trials: " + ", ".join(f"{n} {s.lower()}" for s, n in sorted(report["states"].items())) + ".", ""]  # fmt: skip
    best = report["best_trial"]
    if best is None:
        lines += ["No finished trial yet.", ""]
    else:
        lines += [f"## Best trial: {best['number']} ({_fmt(best['value'])})", "", f"Run folder: `{best['run_dir']}`", "",
                  "| parameter | value |", "|---|---|"]  # fmt: skip
        lines += [f"| {k} | {_fmt(v)} |" for k, v in best["params"].items()]
        lines += ["", f"As a zoo entry: `{report.get('zoo_entry')}`.", ""]
    lines += ["## Parameter importances (fANOVA)", ""]
    if report["importances"]:
        lines += ["| parameter | importance |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in report["importances"].items()]
    else:
        lines.append(f"Not available: {report['importances_unavailable']}.")
    lines += ["", "## Trials", "", "| trial | state | value (pruned: its last evaluation) | last step | seconds | parameters |", "|---|---|---|---|---|---|"]
    for t in report["trials"]:
        params = ", ".join(f"{k}={_fmt(v)}" for k, v in t["params"].items())
        seconds = "" if t["duration_s"] is None else f"{t['duration_s']:.0f}"
        lines.append(f"| {t['number']} | {t['state'].lower()} | {_fmt(t['value'])} | {_fmt(t['last_step'])} | {seconds} | {params} |")
    if report["plots"]:
        lines += ["", "## Plots", ""] + [f"![{name}](plots/{Path(p).name})" for name, p in report["plots"].items()]
    return "\n".join(lines) + "\n"


def _report_message(report: dict[str, Any], study_dir: Path) -> str:
    best = report["best_trial"]
    text = f"Study {report['study_name']}: {report['n_trials']} trials ({', '.join(f'{n} {s.lower()}' for s, n in sorted(report['states'].items()))})"
    if best is not None:
        text += f"; best trial {best['number']}: {_fmt(best['value'])} with " + ", ".join(
            f"{k}={_fmt(v)}" for k, v in best["params"].items()
        )
    return text + f". Report: {study_dir / 'report.md'}" + (f", zoo entry: {report['zoo_entry']}" if "zoo_entry" in report else "") + "."


def add_optimize_arguments(p: Any) -> None:
    """rl-zoo3's hyperparameter-search flags, on ``sb3-latent train``."""
    from sb3_latent.cli_utils import int_at_least

    g = p.add_argument_group("hyperparameter search (Optuna; pip install 'sb3-latent[optimize]')")
    g.add_argument("-optimize", "--optimize-hyperparameters", "--optimize", dest="optimize", action="store_true",
                   help="search the algorithm's hyperparameters (sb3_latent/zoo/hyperparams_opt.py) with Optuna "
                   "instead of training one run; the report goes to LOG_DIR/optuna/STUDY/")  # fmt: skip
    g.add_argument("--n-trials", type=int_at_least(0), default=20, metavar="N",
                   help="trials this worker runs (0: only write the report of the study so far)")  # fmt: skip
    g.add_argument("--max-total-trials", type=int_at_least(1), default=None, metavar="N",
                   help="stop once the study has N finished, pruned or running trials, all workers together "
                   "(default: no limit)")  # fmt: skip
    g.add_argument("--sampler", choices=SAMPLERS, default="tpe", help="Optuna's sampler")
    g.add_argument("--pruner", choices=PRUNERS, default="median",
                   help="median: stop a trial whose evaluation is below the median of earlier trials at that step")  # fmt: skip
    g.add_argument("--n-startup-trials", type=int_at_least(0), default=5, metavar="N",
                   help="trials sampled at random (and never pruned) before the sampler and the pruner act")  # fmt: skip
    g.add_argument("--n-jobs", type=int_at_least(1), default=1, metavar="N", help="trials run in parallel in this worker (threads)")
    g.add_argument("--n-evaluations", type=int_at_least(1), default=None, metavar="N",
                   help="evaluations per trial, every n_timesteps // N gradient steps (default: every --eval-freq)")  # fmt: skip
    g.add_argument("--storage", default=None, metavar="URL",
                   help="the study's storage, shared by its workers: an SQLAlchemy URL (sqlite:///..., "
                   "postgresql://...) or a journal file (a path ending in .log) (default: sqlite:///LOG_DIR/optuna.db)")  # fmt: skip
    g.add_argument("--study-name", default=None, metavar="NAME",
                   help="the study to create, join or continue (default: ALGO-<dataset slug>, -ope with --no-env)")  # fmt: skip


def optimize_args(args: Any) -> OptimizeArgs:
    """:class:`OptimizeArgs` from the parsed flags of :func:`add_optimize_arguments`."""
    return OptimizeArgs(args.n_trials, args.max_total_trials, args.sampler, args.pruner, args.n_startup_trials,
                        args.n_jobs, args.n_evaluations, args.storage, args.study_name)  # fmt: skip
