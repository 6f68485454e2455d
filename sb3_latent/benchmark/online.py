"""The fine-tune grid's table: per (dataset, algorithm) the offline score, the early dip and the final score.

Scores are normalized scores (``summary.json`` of each ``sb3-latent finetune`` run): the
*offline score* is the evaluation at env step 0, before any online step; the *dip* is the lowest
evaluation in the first quarter of the online budget minus the offline score
(:func:`sb3_latent.finetune.run.early_dip`); *final* is the evaluation after the last env step.
Cells trained for 0 offline gradient steps (from scratch) have no offline policy to lose, so their
dip is left out of the table (their step-0 score is an untrained policy's).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_latent.benchmark.report import group_cells, mean_std

if TYPE_CHECKING:
    from sb3_latent.benchmark.grid import CellResult


def _steps(values: Sequence[Any]) -> str:
    """One step count, or ``low-high`` when the seeds differ (a resumed or partly re-run cell)."""
    ints = sorted({int(v) for v in values if v is not None})
    if not ints:
        return "-"
    return f"{ints[0]:,}" if len(ints) == 1 else f"{ints[0]:,}-{ints[-1]:,}"


def aggregate_online(results: Sequence[CellResult]) -> list[dict[str, Any]]:
    """One row per (dataset, algo) of a fine-tune grid: scores as mean and std over seeds (population std)."""
    rows = []
    for (dataset, algo), (group, ok) in group_cells(results).items():
        pretrained = [s for s in ok if s.get("offline_gradient_steps")]
        row: dict[str, Any] = {"dataset": dataset, "algo": algo, "seeds": len(ok), "failed": len(group) - len(ok)}
        row["offline_gradient_steps"] = _steps([s.get("offline_gradient_steps") for s in ok])
        row["env_steps"] = _steps([s.get("n_timesteps") for s in ok])
        row["online_gradient_steps"] = _steps([s.get("gradient_steps") for s in ok])
        for name, key, among in [
            ("offline_score", "offline_normalized_score", ok),
            ("dip", "dip_normalized_score", pretrained),
            ("final_score", "final_normalized_score", ok),
            ("best_score", "best_normalized_score", ok),
            ("final_return", "final_return", ok),
        ]:
            row[f"{name}_mean"], row[f"{name}_std"] = mean_std([s.get(key) for s in among])
        row["offline_wall_s"] = mean_std([s.get("offline_wall_s") for s in ok])[0]
        row["online_wall_s"] = mean_std([s.get("wall_s") for s in ok])[0]
        row["peak_memory_mb"] = max([s.get("peak_memory_mb") or 0.0 for s in ok], default=float("nan"))
        rows.append(row)
    return rows


def _pm(row: dict[str, Any], name: str, digits: int = 1) -> str:
    mean, std = row[f"{name}_mean"], row[f"{name}_std"]
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if np.isfinite(mean) else "-"  # NaN: no seed has a value


def online_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows of :func:`aggregate_online` as a Markdown table, scores as mean ± std over seeds."""
    head = ("| dataset | algorithm | offline grad steps | online env steps (grad steps) | offline score "
            "| dip, first quarter | final score | best score | final return | wall s (offline + online) | seeds |")  # fmt: skip
    lines = [head, "|---|---|---:|---:|---|---|---|---|---|---:|---|"]
    for r in rows:
        seeds = f"{r['seeds']}" + (f" ({r['failed']} failed)" if r["failed"] else "")
        wall = f"{r['offline_wall_s']:.0f} + {r['online_wall_s']:.0f}" if r["seeds"] else "-"
        lines.append(
            f"| {r['dataset']} | {r['algo']} | {r['offline_gradient_steps']} | {r['env_steps']} ({r['online_gradient_steps']}) "
            f"| {_pm(r, 'offline_score')} | {_pm(r, 'dip')} | {_pm(r, 'final_score')} | {_pm(r, 'best_score')} "
            f"| {_pm(r, 'final_return', 0)} | {wall} | {seeds} |"
        )
    return "\n".join(lines)
