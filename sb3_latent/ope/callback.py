"""OPE during offline training: an SB3 callback evaluating the model on held-out episodes, without rollouts."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_latent.atomic import atomic_write, atomic_write_text, save_model
from sb3_latent.data import OfflineData
from sb3_latent.ope.policies import PolicyFn
from sb3_latent.ope.signals import SIGNALS, OffPolicyEvaluator

OPE_NPZ = "ope.npz"
OPE_JSON = "ope.json"
OPE_BEST_MODEL = "ope_best_model.zip"
#: the signals logged as ``ope/<name>``
LOGGED = ("fqe_value", "fqe_value_low", "fqe_value_high", "fqe_converged", "td_error", "q_initial", "action_distance")


class OffPolicyEvalCallback(BaseCallback):
    """Every ``eval_freq`` steps (gradient steps under :func:`sb3_latent.train_offline`), the OPE signals.

    Logs ``ope/fqe_value`` (FQE's discounted value, with its 95% interval ``ope/fqe_value_low`` /
    ``ope/fqe_value_high``, and ``ope/fqe_converged``), ``ope/td_error``, ``ope/q_initial`` and
    ``ope/action_distance`` through the SB3 logger (dumped at the evaluation's step, as
    ``EvalCallback`` does), keeps the history (:attr:`timesteps`, :attr:`evaluations`, FQE's
    convergence curves in :attr:`curves`), writes ``ope.npz`` (``timesteps`` and one array per
    signal) and ``ope.json`` (the same, the curves, the selection and the settings) into
    ``log_path`` atomically, and saves the model whose ``select_by`` signal is best so far as
    ``best_model_save_path/ope_best_model.zip``.

    Every evaluation fits FQE with the same budget from the same start (the behaviour's
    Monte-Carlo fit, computed once): no warm start from the previous checkpoint, whose more
    converged estimates would favour later checkpoints. Its cost is FQE's budget (at most
    ``fqe_steps``; default from gamma, with an early stop) plus one pass of the policy over the
    FQE transitions and the validation split.

    :param data_validation: held-out episodes, rewards in the units the model trains on
        (:func:`sb3_latent.ope.split_episodes` of the training data).
    :param fqe_data: what FQE fits on (the training split or the whole dataset); default ``data_validation``.
    :param select_by: signal picking the OPE-best model (a key of :data:`~sb3_latent.ope.signals.SIGNALS`).
    :param env: the env the model acts in (PLAS: its latent wrapper); default the model's own env.
    :param policy_fn: what FQE evaluates, default the model's deterministic policy in env units.
    :param fqe_steps: FQE's budget in gradient steps per evaluation (a cap); None: its default.
    :param evaluator_kwargs: other :class:`~sb3_latent.ope.OffPolicyEvaluator` arguments (``gamma``,
        ``fqe_kwargs``, ``device``).
    """

    def __init__(
        self,
        data_validation: OfflineData,
        eval_freq: int = 10_000,
        fqe_data: OfflineData | None = None,
        fqe_steps: int | None = None,
        log_path: str | os.PathLike | None = None,
        best_model_save_path: str | os.PathLike | None = None,
        select_by: str = "fqe_value",
        env: Any = None,
        policy_fn: PolicyFn | None = None,
        verbose: int = 0,
        **evaluator_kwargs: Any,
    ):
        super().__init__(verbose)
        if select_by not in SIGNALS:
            raise ValueError(f"select_by must be one of {', '.join(SIGNALS)}, got {select_by!r}.")
        self.eval_freq, self.select_by, self.env, self.policy_fn = int(eval_freq), select_by, env, policy_fn
        self.evaluator = OffPolicyEvaluator(data_validation, fqe_data, fqe_steps, **evaluator_kwargs)
        self.log_path = None if log_path is None else Path(log_path)
        self.best_model_path = None if best_model_save_path is None else Path(best_model_save_path) / OPE_BEST_MODEL
        self.timesteps: list[int] = []
        self.evaluations: list[dict[str, float]] = []
        self.curves: list[list[float]] = []
        self.best_value, self.best_timestep = float("nan"), None

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.num_timesteps % self.eval_freq == 0:
            self.evaluate_now()
        return True

    def _is_better(self, value: float) -> bool:
        if not np.isfinite(value):
            return False
        if not np.isfinite(self.best_value):
            return True
        return value > self.best_value if SIGNALS[self.select_by] else value < self.best_value

    def evaluate_now(self) -> dict[str, float]:
        """Evaluate at the current step (unless already done there); log, record, write, save the best."""
        step = int(self.model.num_timesteps)
        if self.timesteps and self.timesteps[-1] == step:
            return self.evaluations[-1]
        record = self.evaluator.evaluate(self.model, self.env, self.policy_fn)
        self.timesteps.append(step)
        self.evaluations.append(record)
        self.curves.append(self.evaluator.last_fqe[0].curve)
        for key in LOGGED:
            self.logger.record(f"ope/{key}", record[key])
        self.logger.record("time/total_timesteps", step, exclude="tensorboard")
        self.logger.dump(step)
        if self._is_better(record[self.select_by]):
            self.best_value, self.best_timestep = float(record[self.select_by]), step
            if self.best_model_path is not None:
                save_model(self.model, self.best_model_path)
        if self.verbose >= 1:
            print(f"OPE at step {step}: " + ", ".join(f"{k} {record[k]:.4g}" for k in LOGGED))
        self.write()
        return record

    def write(self) -> None:
        """``ope.npz`` and ``ope.json`` into ``log_path``, each written to a temporary name and renamed."""
        if self.log_path is None:
            return
        keys = list(self.evaluations[0]) if self.evaluations else list(SIGNALS)
        arrays = {k: np.asarray([e[k] for e in self.evaluations], dtype=np.float64) for k in keys}
        atomic_write(self.log_path / OPE_NPZ, lambda f: np.savez(f, timesteps=np.asarray(self.timesteps), **arrays))
        content = {
            "select_by": self.select_by,
            "best_timestep": self.best_timestep,
            "best_value": self.best_value if np.isfinite(self.best_value) else None,
            "fqe_steps": self.evaluator.fqe_steps,
            "evaluations": [
                {"timestep": t, **{k: (v if np.isfinite(v) else None) for k, v in e.items()},
                 **({"fqe_curve": c} if c is not None else {})}
                for t, e, c in zip(self.timesteps, self.evaluations, self._padded_curves(), strict=True)
            ],
        }
        atomic_write_text(self.log_path / OPE_JSON, json.dumps(content, indent=2))

    def _padded_curves(self) -> list[list[float] | None]:
        """One curve per evaluation, None for those restored from ``ope.npz`` (whose curves were not kept)."""
        return [None] * (len(self.evaluations) - len(self.curves)) + list(self.curves)

    def restore(self, until_step: int) -> None:
        """Reload the history in ``log_path/ope.npz`` up to ``until_step`` (a resumed run's checkpoint) and its best.

        Every evaluation fits FQE from the same start, so a resumed run judges its models as an
        uninterrupted one does; the restored evaluations' curves are not kept.
        """
        path = None if self.log_path is None else self.log_path / OPE_NPZ
        if path is None or not path.is_file():
            return
        with np.load(path) as saved:
            keep = np.asarray(saved["timesteps"]) <= until_step
            keys = [k for k in saved.files if k != "timesteps"]
            self.timesteps = [int(t) for t in np.asarray(saved["timesteps"])[keep]]
            columns = {k: np.asarray(saved[k])[keep] for k in keys}
        self.evaluations = [{k: float(columns[k][i]) for k in keys} for i in range(len(self.timesteps))]
        self.curves = []
        self.best_value, self.best_timestep = float("nan"), None
        for step, record in zip(self.timesteps, self.evaluations, strict=True):
            if self.select_by in record and self._is_better(record[self.select_by]):
                self.best_value, self.best_timestep = record[self.select_by], step
