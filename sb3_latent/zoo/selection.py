"""Off-policy evaluation in a run folder: the held-out split, the OPE callback, its summary keys.

With ``--ope`` (always with ``--no-env``), ``sb3-latent train`` holds out whole episodes
(``--ope-fraction``, seeded by ``--seed``, recorded as ``ope_split.json``), trains on the rest, and
evaluates the model every ``--eval-freq`` gradient steps with
:class:`~sb3_latent.ope.OffPolicyEvalCallback` (FQE fitted on the whole dataset, its value with a
95% interval at the held-out episodes' starts, the critic's TD error and initial Q and the action
distance on the held-out episodes). ``--select-by ope`` makes the OPE-best model (by FQE's value)
the run's ``best_model.zip``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.data import OfflineData

SELECT_BY = ("eval", "ope")
#: FQE fits on at most this many transitions (a seeded subset): the evaluated policy's actions at
#: every next observation are computed once per evaluation, which for DQS over 60k transitions
#: costs over a minute on a CPU (benchmarks/README.md, OPE section)
OPE_MAX_TRANSITIONS = 20_000


def split_for_ope(
    data: OfflineData, run_dir: Path | None, fraction: float, seed: int
) -> tuple[OfflineData, OfflineData, dict[str, Any]]:
    """``(train, validation, info)``: the split recorded in ``run_dir`` (a resumed run), else a new seeded one."""
    from sb3_latent.ope import read_split, split_episodes

    recorded = None if run_dir is None else read_split(run_dir)
    if recorded is not None:
        return split_episodes(data, validation_episodes=recorded["validation_episodes"])
    return split_episodes(data, fraction, seed)


def ope_callback(
    algo: Any, hyperparams: dict[str, Any], data: OfflineData, validation: OfflineData, run_dir: Path,
    model_env: Any, eval_freq: int, fqe_steps: int, verbose: int,
) -> Any:  # fmt: skip
    """The run's :class:`~sb3_latent.ope.OffPolicyEvalCallback`, its data in the units the model trains on.

    ``fqe_steps`` caps FQE's budget; the value ``--ope-fqe-steps`` defaults to (``TrainArgs``'s)
    stands for FQE's own default budget, the one ``sb3-latent analyze ope`` uses.
    """
    from sb3_latent.ope import OffPolicyEvalCallback
    from sb3_latent.zoo.training import TrainArgs

    own = algo.split(hyperparams)[1]
    return OffPolicyEvalCallback(
        algo.prepare_data(validation, own),
        eval_freq=eval_freq,
        fqe_data=algo.prepare_data(data, own),
        fqe_steps=None if fqe_steps == TrainArgs.ope_fqe_steps else fqe_steps,
        log_path=run_dir,
        best_model_save_path=run_dir,
        env=model_env,
        verbose=verbose,
        fqe_kwargs={"max_transitions": OPE_MAX_TRANSITIONS},
    )


def ope_summary(callback: Any, run_dir: Path) -> dict[str, Any]:
    """``summary.json``'s ``ope_*`` keys: the last evaluation's signals (FQE's value with its 95% interval),
    the OPE-best step, its FQE interval and its true score."""
    from sb3_latent.ope import LOGGED, SPLIT_FILE

    def finite(x: Any) -> float | None:
        return float(x) if x is not None and np.isfinite(x) else None

    last = callback.evaluations[-1] if callback.evaluations else {}
    summary: dict[str, Any] = {f"final_ope_{k}": finite(last.get(k)) for k in LOGGED}
    summary.update(
        ope_select_by=callback.select_by,
        ope_best_timestep=callback.best_timestep,
        ope_best_value=finite(callback.best_value),
        ope_split=SPLIT_FILE,
        ope_selected_normalized_score=None,
    )
    if callback.best_timestep in callback.timesteps:
        best = callback.evaluations[callback.timesteps.index(callback.best_timestep)]
        summary["ope_best_fqe_value_interval"] = [finite(best.get("fqe_value_low")), finite(best.get("fqe_value_high"))]
    evaluations = run_dir / "evaluations.npz"
    if callback.best_timestep is not None and evaluations.is_file():
        with np.load(evaluations) as ev:
            hits = np.flatnonzero(ev["timesteps"] == callback.best_timestep)
            if hits.size and "normalized_scores" in ev:  # what rollouts say of the model OPE picked
                summary["ope_selected_normalized_score"] = float(np.mean(ev["normalized_scores"][hits[-1]]))
    return summary
