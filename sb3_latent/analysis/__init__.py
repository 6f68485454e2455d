"""Analyses the papers make, as commands: ``sb3-latent analyze q-error | phi-sweep | dqs-tn``.

- ``q-error`` (PLAS, Figure 9): the critics' Q(s_t, a_t) for the actions a trained agent takes
  along evaluation rollouts, against the Monte-Carlo discounted returns G_t of those rollouts;
  mean squared error, mean bias (Q - G) and the fraction of steps overestimated.
- ``phi-sweep`` (PLAS, Figure 10): PLAS+P's perturbation range phi, one labelled variant
  ``plas_p_phi<phi>=plas_p:phi=<phi>`` of the benchmark grid per value (phi = 0 is PLAS itself:
  no residual components, the plain latent action space), then score against phi.
- ``dqs-tn`` (DQS, Figures 2-3): the number of denoising steps T (a training setting: one grid
  variant per T) and of action candidates N (an inference setting: every trained model is
  evaluated with every N), as a T x N table of normalized score and per-step inference latency.
- ``ope``: off-policy evaluation of finished runs, no rollouts (:mod:`sb3_latent.ope`): Fitted Q
  Evaluation at held-out initial states, the critic's TD error and Q(s0), the action distance, for
  the final model and each checkpoint, beside the scores the run's evaluations measured.

    sb3-latent analyze q-error logs/plas/sb3-latent-hopper-mixed-v0_* logs/td3/sb3-latent-hopper-mixed-v0_* \\
        --n-episodes 10 --out benchmarks/results/q_error
    sb3-latent analyze phi-sweep --dataset sb3-latent/hopper/mixed-v0 --phis 0 0.05 0.1 0.2 0.5 \\
        --seeds 0 1 2 --n-timesteps 20000 -f logs/phi_sweep --out benchmarks/results/phi_sweep
    sb3-latent analyze dqs-tn --dataset sb3-latent/hopper/mixed-v0 --T 2 5 10 --N 1 10 50 \\
        --seeds 0 1 2 --n-timesteps 20000 -f logs/dqs_tn --out benchmarks/results/dqs_tn
    sb3-latent analyze ope logs/plas/sb3-latent-hopper-mixed-v0_1 --checkpoints --out benchmarks/results/ope

Every training run is an ordinary ``sb3-latent train`` run folder made by
:func:`sb3_latent.benchmark.run_grid` (Ray, skip-if-done, failure isolation); run folders are
loaded back as ``sb3-latent enjoy`` loads them, and every rollout goes through
:func:`sb3_latent.evaluation.evaluate`.
"""

from __future__ import annotations

from sb3_latent._lazy import lazy_getattr

# - :mod:`~sb3_latent.analysis.rollouts`: Monte-Carlo returns and recorded rollouts;
# - :mod:`~sb3_latent.analysis.q_estimation` (q-error), :mod:`~sb3_latent.analysis.phi` (phi-sweep),
#   :mod:`~sb3_latent.analysis.tn` (dqs-tn): one module per analysis;
# - :mod:`~sb3_latent.analysis.tables`: the reports' shared cells, CSV files and sweep report;
# - :mod:`~sb3_latent.analysis.cli`: ``sb3-latent analyze``.

_MODULES = {
    "rollouts": ["Episode", "TransitionRecorder", "discounted_returns", "record_rollouts", "tail_weights"],
    "q_estimation": [
        "NoCriticError", "Q_ERROR_JSON", "Q_ERROR_NPZ", "Q_ERROR_PNG", "QErrorResult", "TRUNCATIONS", "critic_values",
        "plot_q_error", "q_error", "q_error_markdown", "q_error_rows", "q_error_stats", "q_error_summary",
        "q_error_summary_markdown", "reward_units", "write_q_error_report",
    ],
    "phi": ["phi_label", "phi_markdown", "phi_specs", "phi_sweep", "phi_table", "plot_phi", "write_phi_report"],
    "tn": [
        "TN_ALGOS", "TN_EVAL_JSON", "dqs_tn", "evaluate_candidates", "inference_latency", "plot_tn", "tn_label",
        "tn_markdown", "tn_specs", "tn_table", "write_tn_report",
    ],
    "tables": ["SweepReport"],
    "ope": ["FQE_FITS", "ope_markdown", "ope_run", "selection_rows", "write_ope_report"],
    # names the analyses' users need beside them (the error they raise, the run loader)
    "sb3_latent.zoo.config": ["ConfigError"],
    "sb3_latent.zoo.runs": ["load_run"],
}  # fmt: skip

#: public name -> module holding it; loaded on first use, so `sb3-latent --help` stays quick (no torch)
_LAZY = {name: module for module, names in _MODULES.items() for name in names}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)
