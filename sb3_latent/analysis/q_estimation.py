"""The critics' Q-estimation error (PLAS, Figure 9): Q(s_t, a_t) against Monte-Carlo returns along rollouts."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.analysis.rollouts import record_rollouts
from sb3_latent.analysis.tables import write_csv
from sb3_latent.benchmark.report import pyplot, save_figure
from sb3_latent.evaluation import discounted_returns, tail_weights
from sb3_latent.ope.critics import NoCriticError, critic_values, require_critic, reward_units
from sb3_latent.zoo.config import ConfigError

Q_ERROR_JSON = "q_error.json"
Q_ERROR_NPZ = "q_error.npz"
Q_ERROR_PNG = "q_error.png"
#: ways to treat an episode cut by a time limit (its G_t misses the rewards after the cut)
TRUNCATIONS = ("drop", "ignore")

# NoCriticError, critic_values and reward_units live in sb3_latent.ope.critics (OPE reads the critic too);
# importable from here as before.
__all__ = [
    "Q_ERROR_JSON", "Q_ERROR_NPZ", "Q_ERROR_PNG", "TRUNCATIONS", "NoCriticError", "QErrorResult", "critic_values",
    "plot_q_error", "q_error", "q_error_markdown", "q_error_rows", "q_error_stats", "q_error_summary",
    "q_error_summary_markdown", "reward_units", "write_q_error_report",
]  # fmt: skip


def q_error_stats(q: np.ndarray, g: np.ndarray) -> dict[str, float]:
    """Mean squared error, mean bias (Q - G), fraction overestimated (Q > G) of Q estimates against returns."""
    q, g = np.asarray(q, dtype=np.float64), np.asarray(g, dtype=np.float64)
    if q.size == 0:
        nan = float("nan")
        return {
            "n": 0,
            "mse": nan,
            "rmse": nan,
            "bias": nan,
            "overestimated_fraction": nan,
            "mean_q": nan,
            "mean_return": nan,
        }
    err = q - g
    mse = float(np.mean(err**2))
    return {
        "n": int(q.size),
        "mse": mse,
        "rmse": float(np.sqrt(mse)),
        "bias": float(err.mean()),
        "overestimated_fraction": float(np.mean(err > 0)),
        "mean_q": float(q.mean()),
        "mean_return": float(g.mean()),
    }


@dataclass
class QErrorResult:
    """The Q-estimation error of one run; ``to_dict()`` is what ``q_error.json`` holds."""

    run_dir: str
    algo: str
    dataset: str
    gamma: float
    reward_scale: float
    reward_shift: float
    critic: str  # "online" or "target"
    truncation: str
    tail_weight: float
    n_episodes: int
    n_steps: int
    n_steps_used: int
    episode_returns: list[float]
    normalized_score: float | None
    stats: dict[str, dict[str, float]]  # "min" (min over the critics), "q1"
    q: np.ndarray = field(repr=False)  # (n_critics, n_steps_used), model units
    g: np.ndarray = field(repr=False)  # (n_steps_used,)
    files: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Every field but the per-step arrays ``q`` and ``g`` (those go to ``q_error.npz``)."""
        return {k: v for k, v in self.__dict__.items() if k not in ("q", "g")}


def q_error(
    run_dir: str | Path,
    n_episodes: int = 10,
    gamma: float | None = None,
    deterministic: bool = True,
    target_critic: bool = False,
    truncation: str = "drop",
    tail_weight: float = 0.01,
    device: str = "auto",
    seed: int | None = None,
    write: bool = True,
    plot: bool = True,
) -> QErrorResult:
    """Critic estimates against Monte-Carlo returns along evaluation rollouts of a trained run.

    Q(s_t, a_t) is evaluated for the actions the agent took (model units: PLAS's latents), by
    every critic; ``"min"`` is min over the twin critics (what TD3-style targets use), ``"q1"`` the
    first. G_t is computed from the rewards in the units the critic learned (``r * scale + shift``,
    :func:`reward_units`) with the model's discount (or ``gamma``).

    A terminated episode's G_t is exact. A time-limit cut misses the rewards after it:
    ``truncation="drop"`` keeps only the steps whose missing tail weighs ``gamma^(T-t) <=
    tail_weight``; ``"ignore"`` keeps every step as if the episode had ended there (biased low near
    the cut).

    :param seed: seed of the first evaluation episode (default: the run's seed + 20000, as enjoy).
    :param write: write ``q_error.json`` and ``q_error.npz`` (per-step Q and G) into the run folder.
    :param plot: write the scatter of min Q against G, ``q_error.png``.
    """
    if truncation not in TRUNCATIONS:
        raise ConfigError(f"truncation must be one of {', '.join(TRUNCATIONS)}, got {truncation!r}.")
    if n_episodes < 1:
        raise ConfigError(f"n_episodes must be >= 1, got {n_episodes}.")
    from sb3_latent.zoo.runs import load_run

    loaded = load_run(run_dir, device=device)
    model = require_critic(loaded.model, loaded.algo)
    gamma = float(model.gamma if gamma is None else gamma)
    scale, shift = reward_units(model, loaded.hyperparams)
    episodes, result = record_rollouts(
        model, loaded.env, n_episodes, deterministic, loaded.seed + 20_000 if seed is None else seed, loaded.score_fn
    )
    obs, actions, g_all = _kept_steps(episodes, scale, shift, gamma, truncation, tail_weight, loaded.run_dir)
    q = critic_values(model, obs, actions, target=target_critic)
    stats = {"min": q_error_stats(q.min(axis=0), g_all), "q1": q_error_stats(q[0], g_all)}
    out = QErrorResult(
        run_dir=str(loaded.run_dir),
        algo=loaded.algo,
        dataset=loaded.dataset,
        gamma=gamma,
        reward_scale=scale,
        reward_shift=shift,
        critic="target" if target_critic else "online",
        truncation=truncation,
        tail_weight=float(tail_weight),
        n_episodes=n_episodes,
        n_steps=sum(len(ep) for ep in episodes),
        n_steps_used=int(g_all.size),
        episode_returns=[float(r) for r in result.returns],
        normalized_score=result.mean_normalized_score,
        stats=stats,
        q=q,
        g=g_all,
    )
    _write_files(out, Path(loaded.run_dir), write, plot)
    return out


def _kept_steps(
    episodes: Sequence[Any], scale: float, shift: float, gamma: float, truncation: str, tail_weight: float,
    run_dir: str | Path,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The observations, actions and returns G_t (from ``r * scale + shift``, the critic's units) of the steps
    kept: all of a terminated episode's; of a cut one, all with ``"ignore"``, else those whose missing tail
    weighs at most ``tail_weight``."""
    obs, actions, returns = [], [], []
    for ep in episodes:
        g = discounted_returns(ep.rewards * scale + shift, gamma, terminated=ep.terminated)
        keep = np.ones(len(ep), dtype=bool)
        if not ep.terminated and truncation == "drop":
            keep = tail_weights(len(ep), gamma) <= tail_weight
        obs.append(ep.observations[keep])
        actions.append(ep.actions[keep])
        returns.append(g[keep])
    g_all = np.concatenate(returns)
    if g_all.size == 0:
        longest = max(len(ep) for ep in episodes)
        raise ConfigError(
            f"{run_dir}: every rollout was cut by the time limit within {longest} steps, too short for "
            f"gamma={gamma} (the missing tail weighs more than tail_weight={tail_weight} at every step). "
            "Use truncation='ignore' (--truncation ignore: G_t cut at the limit, biased low near it), a larger "
            "tail_weight, or a smaller gamma."
        )
    return np.concatenate(obs), np.concatenate(actions), g_all


def _write_files(out: QErrorResult, run_dir: Path, write: bool, plot: bool) -> None:
    """``q_error.npz`` (per-step Q and G), the scatter and ``q_error.json`` (which lists both) in the run folder."""
    if write:
        np.savez(run_dir / Q_ERROR_NPZ, q=out.q, g=out.g)
        out.files["npz"] = str(run_dir / Q_ERROR_NPZ)
    if plot:
        out.files["png"] = str(plot_q_error(out, run_dir / Q_ERROR_PNG))
    if write:
        out.files["json"] = str(run_dir / Q_ERROR_JSON)
        (run_dir / Q_ERROR_JSON).write_text(json.dumps(out.to_dict(), indent=2))


def plot_q_error(result: QErrorResult, path: str | Path) -> Path:
    """Scatter of min Q against the Monte-Carlo return G, with the diagonal Q = G."""
    plt = pyplot()
    q_min = result.q.min(axis=0)
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.scatter(result.g, q_min, s=4, alpha=0.4)
    both = np.concatenate([result.g, q_min])
    lo, hi = float(both.min()), float(both.max())
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="Q = G")
    s = result.stats["min"]
    ax.set(
        xlabel=f"Monte-Carlo return G (gamma {result.gamma:g}, reward x {result.reward_scale:.3g})",
        ylabel=f"min Q ({result.critic} critics)",
        title=f"{result.algo} on {result.dataset}\nMSE {s['mse']:.3g}, bias {s['bias']:+.3g}, "
        f"{100 * s['overestimated_fraction']:.0f}% overestimated",
    )
    ax.legend()
    return save_figure(fig, path)


def q_error_markdown(results: Sequence[QErrorResult]) -> str:
    """One row per run; Q, G, MSE and bias are in the units the critic learned: rewards x ``reward scale``."""
    head = (
        "| run | algo | episodes | steps used | score | reward scale "
        "| min Q: MSE | bias | overestimated | Q1: MSE | bias | overestimated |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        m, q1 = r.stats["min"], r.stats["q1"]
        score = "-" if r.normalized_score is None else f"{r.normalized_score:.1f}"
        lines.append(
            f"| {r.run_dir} | {r.algo} | {r.n_episodes} | {r.n_steps_used}/{r.n_steps} | {score} | {r.reward_scale:.4g} "
            f"| {m['mse']:.4g} | {m['bias']:+.4g} | {100 * m['overestimated_fraction']:.0f}% "
            f"| {q1['mse']:.4g} | {q1['bias']:+.4g} | {100 * q1['overestimated_fraction']:.0f}% |"
        )
    return "\n".join(lines)


def q_error_rows(results: Sequence[QErrorResult]) -> list[dict[str, Any]]:
    """One flat row per run (the CSV form of :func:`q_error_markdown`)."""
    rows = []
    for r in results:
        row: dict[str, Any] = {
            "run_dir": r.run_dir, "algo": r.algo, "dataset": r.dataset, "critic": r.critic,
            "gamma": r.gamma, "reward_scale": r.reward_scale, "reward_shift": r.reward_shift,
            "n_episodes": r.n_episodes, "n_steps": r.n_steps, "n_steps_used": r.n_steps_used,
            "normalized_score": r.normalized_score,
        }  # fmt: skip
        for which in ("min", "q1"):
            row.update({f"{which}_{k}": v for k, v in r.stats[which].items()})
        rows.append(row)
    return rows


def q_error_summary(results: Sequence[QErrorResult]) -> list[dict[str, Any]]:
    """The runs grouped by experiment folder (the seeds of one config), min-Q statistics in env reward units.

    Bias and RMSE are divided by the critic's reward scale, so algorithms that rescale rewards
    (DQS) compare with the rest; mean Q and mean G are converted only when there is no reward
    shift (with one they carry a shift / (1 - gamma)-like offset and are left NaN).
    """
    groups: dict[tuple[str, str], list[QErrorResult]] = {}
    for r in results:
        groups.setdefault((str(Path(r.run_dir).parent), r.dataset), []).append(r)
    rows = []
    for (group, dataset), rs in groups.items():
        # per run, in env reward units: mean Q, mean G, bias, RMSE
        env_units = np.array([[r.stats["min"][k] / r.reward_scale for k in ("mean_q", "mean_return", "bias", "rmse")] for r in rs])
        over = [100 * r.stats["min"]["overestimated_fraction"] for r in rs]
        shifted = any(r.reward_shift != 0 for r in rs)
        scores = [r.normalized_score for r in rs if r.normalized_score is not None]
        rows.append({
            "group": group, "algo": rs[0].algo, "dataset": dataset, "runs": len(rs),
            "normalized_score": float(np.mean(scores)) if scores else float("nan"),
            "mean_q": float("nan") if shifted else float(env_units[:, 0].mean()),
            "mean_return": float("nan") if shifted else float(env_units[:, 1].mean()),
            "bias": float(env_units[:, 2].mean()), "bias_std": float(env_units[:, 2].std()),
            "rmse": float(env_units[:, 3].mean()),
            "overestimated_pct": float(np.mean(over)), "overestimated_pct_min": min(over), "overestimated_pct_max": max(over),
        })  # fmt: skip
    return rows


def q_error_summary_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """Mean over each group's runs, env reward units; ± is the std over the runs (seeds), as in the grid's tables."""
    lines = [
        "| runs in | algo | runs | score | mean Q | mean G | bias Q - G | RMSE | steps overestimated (range) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    f = lambda x, fmt="{:.0f}": "-" if not np.isfinite(x) else fmt.format(x + 0.0)  # noqa: E731
    for r in rows:
        lines.append(
            f"| {r['group']} | {r['algo']} | {r['runs']} | {f(r['normalized_score'], '{:.1f}')} | {f(r['mean_q'])} "
            f"| {f(r['mean_return'])} | {r['bias']:+.0f} ± {r['bias_std']:.0f} | {f(r['rmse'])} "
            f"| {r['overestimated_pct']:.0f}% ({r['overestimated_pct_min']:.0f}-{r['overestimated_pct_max']:.0f}) |"
        )
    return "\n".join(lines)


def write_q_error_report(results: Sequence[QErrorResult], out_dir: str | Path) -> dict[str, Path]:
    """Write ``out_dir/q_error.md`` (per-run table, then the per-group summary) and the two CSVs."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = q_error_summary(results)
    md = out / "q_error.md"
    md.write_text(
        q_error_markdown(results)
        + "\n\nMean over the runs of each folder (min over the critics, env reward units; ± std over runs):\n\n"
        + q_error_summary_markdown(summary)
        + "\n"
    )
    return {
        "q_error_md": md,
        "q_error_csv": write_csv(q_error_rows(results), out / "q_error.csv"),
        "q_error_summary_csv": write_csv(summary, out / "q_error_summary.csv"),
    }
