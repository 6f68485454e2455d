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
import pandas as pd

from sb3_latent.benchmark.report import (
    FINISHED,
    KEYS,
    cells_frame,
    group_counts,
    grouped_stats,
    markdown_table,
    plus_minus,
)

if TYPE_CHECKING:
    from sb3_latent.benchmark.grid import CellResult


def _steps(values: Sequence[Any]) -> str:
    """One step count, or ``low-high`` when the seeds differ (a resumed or partly re-run cell)."""
    ints = sorted({int(v) for v in values if pd.notna(v)})
    if not ints:
        return "-"
    return f"{ints[0]:,}" if len(ints) == 1 else f"{ints[0]:,}-{ints[-1]:,}"


def aggregate_online(results: Sequence[CellResult]) -> list[dict[str, Any]]:
    """One row per (dataset, algo) of a fine-tune grid: scores as mean and std over seeds (population std)."""
    if not results:
        return []
    frame = cells_frame(results)
    finished = frame["status"].isin(FINISHED)
    ok = frame[finished].reindex(columns=[*KEYS, "offline_gradient_steps", "n_timesteps", "gradient_steps", "peak_memory_mb"])
    index = pd.MultiIndex.from_frame(frame[KEYS].drop_duplicates())

    def steps(key: str) -> pd.Series:
        return ok.groupby(KEYS, sort=False)[key].agg(lambda v: _steps(list(v))).reindex(index, fill_value="-")

    offline_steps = frame.reindex(columns=["offline_gradient_steps"])["offline_gradient_steps"]
    pretrained = finished & offline_steps.astype(np.float64).fillna(0).astype(bool)
    scores = grouped_stats(frame, {"offline_score": "offline_normalized_score"})
    scores = scores.join(grouped_stats(frame, {"dip": "dip_normalized_score"}, among=pretrained))
    scores = scores.join(grouped_stats(frame, {"final_score": "final_normalized_score", "best_score": "best_normalized_score",
                                               "final_return": "final_return"}))  # fmt: skip
    wall = grouped_stats(frame, {"offline_wall_s": "offline_wall_s", "online_wall_s": "wall_s"})
    memory = ok.set_index(KEYS)["peak_memory_mb"].astype(np.float64).fillna(0.0).groupby(level=KEYS, sort=False).max()
    seeds = group_counts(frame, finished)
    table = pd.DataFrame(
        {
            "seeds": seeds,
            "failed": group_counts(frame, frame["status"].notna()) - seeds,
            "offline_gradient_steps": steps("offline_gradient_steps"),
            "env_steps": steps("n_timesteps"),
            "online_gradient_steps": steps("gradient_steps"),
            **scores,
            "offline_wall_s": wall["offline_wall_s_mean"],
            "online_wall_s": wall["online_wall_s_mean"],
            "peak_memory_mb": memory.reindex(index),
        },
        index=index,
    )
    return table.reset_index().to_dict("records")


def online_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows of :func:`aggregate_online` as a Markdown table, scores as mean ± std over seeds."""
    frame = pd.DataFrame(list(rows)).reindex(columns=_ONLINE_COLUMNS)

    def pm(name: str, digits: int = 1) -> list[str]:  # NaN: no seed has a value
        return [text if np.isfinite(m) else "-" for text, m in zip(plus_minus(frame, name, digits), frame[f"{name}_mean"], strict=True)]

    table = pd.DataFrame({
        "dataset": frame["dataset"],
        "algorithm": frame["algo"],
        "offline grad steps": frame["offline_gradient_steps"],
        "online env steps (grad steps)": [f"{e} ({g})" for e, g in zip(frame["env_steps"], frame["online_gradient_steps"], strict=True)],
        "offline score": pm("offline_score"),
        "dip, first quarter": pm("dip"),
        "final score": pm("final_score"),
        "best score": pm("best_score"),
        "final return": pm("final_return", 0),
        "wall s (offline + online)": [f"{a:.0f} + {b:.0f}" if n else "-"
                                      for a, b, n in zip(frame["offline_wall_s"], frame["online_wall_s"], frame["seeds"], strict=True)],
        "seeds": [f"{n}" + (f" ({f} failed)" if f else "") for n, f in zip(frame["seeds"], frame["failed"], strict=True)],
    })  # fmt: skip
    return markdown_table(table, ["---", "---", "---:", "---:", "---", "---", "---", "---", "---", "---:", "---"])


#: the columns of :func:`aggregate_online`'s rows
_ONLINE_COLUMNS = ["dataset", "algo", "seeds", "failed", "offline_gradient_steps", "env_steps", "online_gradient_steps",
                   *(f"{n}_{s}" for n in ("offline_score", "dip", "final_score", "best_score", "final_return") for s in ("mean", "std")),
                   "offline_wall_s", "online_wall_s", "peak_memory_mb"]  # fmt: skip
