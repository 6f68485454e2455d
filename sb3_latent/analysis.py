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

    sb3-latent analyze q-error logs/plas/sb3-latent-hopper-mixed-v0_* logs/td3/sb3-latent-hopper-mixed-v0_* \\
        --n-episodes 10 --out benchmarks/results/q_error
    sb3-latent analyze phi-sweep --dataset sb3-latent/hopper/mixed-v0 --phis 0 0.05 0.1 0.2 0.5 \\
        --seeds 0 1 2 --n-timesteps 20000 -f logs/phi_sweep --out benchmarks/results/phi_sweep
    sb3-latent analyze dqs-tn --dataset sb3-latent/hopper/mixed-v0 --T 2 5 10 --N 1 10 50 \\
        --seeds 0 1 2 --n-timesteps 20000 -f logs/dqs_tn --out benchmarks/results/dqs_tn

Every training run is an ordinary ``sb3-latent train`` run folder made by
:func:`sb3_latent.benchmark.run_grid` (Ray, skip-if-done, failure isolation); run folders are
loaded back as ``sb3-latent enjoy`` loads them, and every rollout goes through
:func:`sb3_latent.evaluation.evaluate`.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sb3_latent.benchmark import add_grid_flags, grid_call
from sb3_latent.cli import HelpFormatter, command
from sb3_latent.zoo.config import ConfigError
from sb3_latent.zoo.runner import load_run

Q_ERROR_JSON = "q_error.json"
Q_ERROR_NPZ = "q_error.npz"
Q_ERROR_PNG = "q_error.png"
TN_EVAL_JSON = "dqs_tn_eval.json"
#: ways to treat an episode cut by a time limit (its G_t misses the rewards after the cut)
TRUNCATIONS = ("drop", "ignore")
#: algorithms whose T x N analysis makes sense (a DDPM policy with trained critics to pick candidates)
TN_ALGOS = ("dqs", "diffusion_ql")


class NoCriticError(ConfigError):
    """The run's model has no (trained) critic to compare with Monte-Carlo returns."""
# ----------------------------------------------------------------------------------------------
# Monte-Carlo returns and recorded rollouts
# ----------------------------------------------------------------------------------------------
def discounted_returns(
    rewards: Sequence[float] | np.ndarray, gamma: float, terminated: bool = True, tail_value: float = 0.0
) -> np.ndarray:
    """Monte-Carlo returns ``G_t = sum_{k>=t} gamma^(k-t) r_k`` of one episode of T rewards.

    An episode that ``terminated`` has nothing after its last step (G_T = 0). One cut by a time
    limit (``terminated=False``) would have gone on: ``tail_value`` stands for the value of its
    final state, ``G_T = tail_value`` (0 by default: then G_t is biased low by
    ``gamma^(T-t) V(s_T)``, see :func:`tail_weights`).
    """
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    out = np.empty_like(r)
    g = 0.0 if terminated else float(tail_value)
    for t in range(len(r) - 1, -1, -1):
        g = r[t] + gamma * g
        out[t] = g
    return out


def tail_weights(length: int, gamma: float) -> np.ndarray:
    """``gamma^(T-t)`` for t = 0..T-1: the weight in G_t of what a truncated episode did not see."""
    return gamma ** (length - np.arange(length, dtype=np.float64))


@dataclass
class Episode:
    """One recorded episode: what the agent saw, did (in the model's action units) and got."""

    observations: np.ndarray  # (T, obs_dim)
    actions: np.ndarray  # (T, action_dim), the actions given to env.step (PLAS: latents)
    rewards: np.ndarray  # (T,)
    terminated: bool
    truncated: bool

    def __len__(self) -> int:
        return len(self.rewards)


class TransitionRecorder(gym.Wrapper):
    """Records every (observation, action, reward) and how each episode ended; changes nothing.

    Put it outermost (around PLAS's :class:`~sb3_latent.plas.LatentActionWrapper`) to record the
    actions in the model's own units, the ones its critic judges.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episodes: list[Episode] = []
        self._obs: Any = None
        self._current: tuple[list, list, list] = ([], [], [])

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._obs, self._current = obs, ([], [], [])
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        observations, actions, rewards = self._current
        observations.append(np.asarray(self._obs, dtype=np.float32).reshape(-1))
        actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        rewards.append(float(reward))
        self._obs = obs
        if terminated or truncated:
            self.episodes.append(
                Episode(
                    np.stack(observations), np.stack(actions), np.asarray(rewards), bool(terminated), bool(truncated)
                )
            )
            self._current = ([], [], [])
        return obs, reward, terminated, truncated, info


def record_rollouts(
    model: Any, env: gym.Env, n_episodes: int, deterministic: bool = True, seed: int = 0, score_fn: Any = None
) -> tuple[list[Episode], Any]:
    """Roll ``model`` out for ``n_episodes`` with :func:`sb3_latent.evaluation.evaluate`, recording each step.

    :return: the recorded episodes and the :class:`~sb3_latent.evaluation.EvalResult`.
    """
    from sb3_latent.evaluation import evaluate
    from sb3_latent.zoo.runner import _vec

    recorder = TransitionRecorder(env)
    result = evaluate(model, _vec(recorder, seed), n_episodes, deterministic, score_fn)
    episodes = recorder.episodes[:n_episodes]
    assert len(episodes) == n_episodes, "every evaluated episode is recorded"
    return episodes, result


# ----------------------------------------------------------------------------------------------
# Q-estimation error (PLAS Figure 9)
# ----------------------------------------------------------------------------------------------
def _require_critic(model: Any, algo: str = "") -> Any:
    name = algo or type(model).__name__
    if getattr(model, "critic", None) is None:
        raise NoCriticError(
            f"{name} has no critic (behaviour cloning): the Q-estimation error needs an algorithm with twin "
            "critics (td3, plas, plas_p, dqs, diffusion_ql)."
        )
    if getattr(model, "train_critic", True) is False:
        raise NoCriticError(
            f"{name} trained no critic (q_guidance='none' with n_action_candidates=1: Diffusion-BC), so there "
            "is no Q to compare; the Q-estimation error needs td3, plas, plas_p, dqs or diffusion_ql."
        )
    return model


def critic_values(
    model: Any, observations: np.ndarray, actions: np.ndarray, target: bool = False, batch_size: int = 4096
) -> np.ndarray:
    """Every critic's Q(s, a), shape (n_critics, N), for raw observations and actions in the model's units.

    ``actions`` are what ``model.predict`` returns (env units; PLAS: latents in the wrapper's box);
    they are scaled to [-1, 1] as SB3 stores them. SB3 critics (TD3, PLAS's decoding critic) take
    the raw observations (their features extractor z-scores them); DQS's twin critic takes them
    z-scored by the policy's ``obs_normalizer``. ``target=True`` uses the target critics.
    """
    import torch as th

    _require_critic(model)
    critic = model.critic_target if target else model.critic
    policy = model.policy
    policy.set_training_mode(False)
    obs = np.asarray(observations, dtype=np.float32).reshape(len(observations), -1)
    scaled = np.asarray(policy.scale_action(np.asarray(actions, dtype=np.float32)), dtype=np.float32)
    normalizer = getattr(policy, "obs_normalizer", None)
    out = []
    with th.no_grad():
        for i in range(0, len(obs), batch_size):
            s = th.as_tensor(obs[i : i + batch_size], device=model.device)
            a = th.as_tensor(scaled[i : i + batch_size], device=model.device)
            if normalizer is not None:  # DQS / Diffusion-QL: TwinCritic on z-scored observations, (n, B, 1)
                q = critic(normalizer(s), a)[..., 0]
            else:  # SB3 ContinuousCritic: a tuple of (B, 1)
                q = th.cat(critic(s, a), dim=1).T
            out.append(q.float().cpu().numpy())
    return np.concatenate(out, axis=1) if out else np.zeros((2, 0), dtype=np.float32)


def reward_units(model: Any, hyperparams: dict[str, Any] | None = None) -> tuple[float, float]:
    """(scale, shift) of the rewards the critic learned from: ``r * scale + shift``.

    DQS and its presets keep the scale resolved from the dataset in the model (``reward_scale_``,
    e.g. ``"auto"``: 1000 / return span); the other algorithms take ``reward_scale`` /
    ``reward_shift`` from the run's config (the runner's data keys, 1 and 0 by default).
    """
    if hasattr(model, "reward_scale_"):
        return float(model.reward_scale_), float(getattr(model, "reward_shift", 0.0))
    hp = hyperparams or {}
    return float(hp.get("reward_scale", 1.0)), float(hp.get("reward_shift", 0.0))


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
    loaded = load_run(run_dir, device=device)
    model = _require_critic(loaded.model, loaded.algo)
    gamma = float(model.gamma if gamma is None else gamma)
    scale, shift = reward_units(model, loaded.hyperparams)
    episodes, result = record_rollouts(
        model, loaded.env, n_episodes, deterministic, loaded.seed + 20_000 if seed is None else seed, loaded.score_fn
    )
    obs, actions, returns = [], [], []
    for ep in episodes:
        g = discounted_returns(ep.rewards * scale + shift, gamma, terminated=ep.terminated)
        keep = np.ones(len(ep), dtype=bool)
        if not ep.terminated and truncation == "drop":
            keep = tail_weights(len(ep), gamma) <= tail_weight
        obs.append(ep.observations[keep])
        actions.append(ep.actions[keep])
        returns.append(g[keep])
    n_steps = sum(len(ep) for ep in episodes)
    g_all = np.concatenate(returns)
    if g_all.size == 0:
        longest = max(len(ep) for ep in episodes)
        raise ConfigError(
            f"{loaded.run_dir}: every rollout was cut by the time limit within {longest} steps, too short for "
            f"gamma={gamma} (the missing tail weighs more than tail_weight={tail_weight} at every step). "
            "Use truncation='ignore' (--truncation ignore: G_t cut at the limit, biased low near it), a larger "
            "tail_weight, or a smaller gamma."
        )
    q = critic_values(model, np.concatenate(obs), np.concatenate(actions), target=target_critic)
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
        n_steps=n_steps,
        n_steps_used=int(g_all.size),
        episode_returns=[float(r) for r in result.returns],
        normalized_score=result.mean_normalized_score,
        stats=stats,
        q=q,
        g=g_all,
    )
    if write:
        np.savez(loaded.run_dir / Q_ERROR_NPZ, q=q, g=g_all)
        out.files["npz"] = str(loaded.run_dir / Q_ERROR_NPZ)
    if plot:
        out.files["png"] = str(plot_q_error(out, loaded.run_dir / Q_ERROR_PNG))
    if write:
        out.files["json"] = str(loaded.run_dir / Q_ERROR_JSON)
        (loaded.run_dir / Q_ERROR_JSON).write_text(json.dumps(out.to_dict(), indent=2))
    return out


def plot_q_error(result: QErrorResult, path: str | Path) -> Path:
    """Scatter of min Q against the Monte-Carlo return G, with the diagonal Q = G."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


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
        "q_error_csv": _write_csv(q_error_rows(results), out / "q_error.csv"),
        "q_error_summary_csv": _write_csv(summary, out / "q_error_summary.csv"),
    }


# ----------------------------------------------------------------------------------------------
# Sweeps on the benchmark grid
# ----------------------------------------------------------------------------------------------
@dataclass
class SweepReport:
    results: list  # CellResult per training run
    rows: list[dict[str, Any]]
    files: dict[str, Path]


def _fmt(mean: float, std: float, digits: int = 1) -> str:
    return "-" if not np.isfinite(mean) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _write_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["dataset"])
        writer.writeheader()
        writer.writerows(rows)
    return path


def phi_label(phi: float) -> str:
    """The grid label of PLAS+P with perturbation range ``phi``: ``plas_p_phi0.05``."""
    return f"plas_p_phi{float(phi):g}"


def phi_specs(phis: Sequence[float]) -> list:
    """One labelled ``plas_p`` variant per phi (``phi=0``: no residual, i.e. PLAS on plas_p's settings)."""
    from sb3_latent.benchmark import AlgoSpec

    bad = [p for p in phis if not (np.isfinite(p) and p >= 0)]
    if bad:
        raise ConfigError(f"phi must be >= 0 (the residual bound in [-1, 1] action units), got {bad}.")
    if len({phi_label(p) for p in phis}) != len(phis):
        raise ConfigError(f"phi values repeat: {list(phis)}.")
    return [AlgoSpec(phi_label(p), "plas_p", (("phi", f"{float(p):g}"),)) for p in phis]


def phi_table(results: Sequence[Any], phis: Sequence[float]) -> list[dict[str, Any]]:
    """One row per (dataset, phi), in the order of ``phis``: final and best score, mean ± std over seeds."""
    from sb3_latent.benchmark import aggregate

    by_label = {phi_label(p): float(p) for p in phis}
    rows = []
    for row in aggregate(results):
        if row["algo"] in by_label:
            rows.append({"phi": by_label[row["algo"]], **row})
    order = {label: i for i, label in enumerate(by_label)}
    return sorted(rows, key=lambda r: (r["dataset"], order[r["algo"]]))


def phi_markdown(rows: Sequence[dict[str, Any]]) -> str:
    lines = ["| dataset | phi | final score | best score | final return | seeds |", "|---|---|---|---|---|---|"]
    for r in rows:
        seeds = f"{r['seeds']}" + (f" ({r['failed']} failed)" if r["failed"] else "")
        note = " (PLAS)" if r["phi"] == 0 else ""
        lines.append(
            f"| {r['dataset']} | {r['phi']:g}{note} | {_fmt(r['final_score_mean'], r['final_score_std'])} "
            f"| {_fmt(r['best_score_mean'], r['best_score_std'])} | {_fmt(r['final_return_mean'], r['final_return_std'], 0)} "
            f"| {seeds} |"
        )
    return "\n".join(lines)


def plot_phi(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Final and best normalized score (mean ± std over seeds) against phi, one panel per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted({r["dataset"] for r in rows}) or ["(no runs)"]
    fig, axes = plt.subplots(1, len(datasets), figsize=(5 * len(datasets), 4), squeeze=False)
    for ax, dataset in zip(axes[0], datasets, strict=True):
        ds_rows = [r for r in rows if r["dataset"] == dataset]
        phis = [r["phi"] for r in ds_rows]
        for key, label in (("final", "final"), ("best", "best")):
            ax.errorbar(
                phis,
                [r[f"{key}_score_mean"] for r in ds_rows],
                yerr=[r[f"{key}_score_std"] for r in ds_rows],
                marker="o",
                capsize=3,
                label=f"{label} score",
            )
        ax.set(title=dataset, xlabel="phi (PLAS+P perturbation range; 0 = PLAS)", ylabel="normalized score")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_phi_report(results: Sequence[Any], phis: Sequence[float], out_dir: str | Path) -> SweepReport:
    """The benchmark's report (table, curves, failures) plus ``phi_sweep.md``/``.csv``/``.png`` in ``out_dir``."""
    from sb3_latent.benchmark import write_report

    out = Path(out_dir)
    files = write_report(results, out)
    rows = phi_table(results, phis)
    files["phi_md"] = out / "phi_sweep.md"
    files["phi_md"].write_text(phi_markdown(rows) + "\n")
    files["phi_csv"] = _write_csv(rows, out / "phi_sweep.csv")
    files["phi_png"] = plot_phi(rows, out / "phi_sweep.png")
    return SweepReport(list(results), rows, files)


def phi_sweep(
    dataset: str,
    phis: Sequence[float],
    seeds: Sequence[int],
    n_timesteps: int,
    log_dir: str | Path,
    out_dir: str | Path,
    extra_args: Sequence[str] = (),
    **grid_kwargs: Any,
) -> SweepReport:
    """PLAS+P for every phi and seed on ``dataset`` (a :func:`~sb3_latent.benchmark.run_grid`), then the report.

    Every variant shares the dataset's CVAE (the grid's CVAE cache); ``grid_kwargs`` go to run_grid
    (``address``, ``num_cpus``, ``cpus_per_run``, ``gpus_per_run``).
    """
    from sb3_latent.benchmark import run_grid

    results = run_grid(phi_specs(phis), [dataset], seeds, n_timesteps, log_dir, extra_args, **grid_kwargs)
    return write_phi_report(results, phis, out_dir)


# -- DQS: T (denoising steps, trained) x N (action candidates, at inference) --------------------
def tn_label(algo: str, n_steps: int) -> str:
    return f"{algo}_T{int(n_steps)}"


def tn_specs(Ts: Sequence[int], algo: str = "dqs") -> list:
    from sb3_latent.benchmark import AlgoSpec

    if algo not in TN_ALGOS:
        raise ConfigError(
            f"the T x N analysis is for {', '.join(TN_ALGOS)} (a diffusion policy whose critics pick candidates), got {algo!r}."
        )
    if any(int(t) < 1 for t in Ts):
        raise ConfigError(f"T (n_diffusion_steps) must be >= 1, got {list(Ts)}.")
    return [AlgoSpec(tn_label(algo, t), algo, (("n_diffusion_steps", str(int(t))),)) for t in Ts]


def inference_latency(
    model: Any, observation: np.ndarray, repeats: int = 100, warmup: int = 5, deterministic: bool = True
) -> float:
    """Median wall time in ms of ``model.predict`` for one observation (``repeats`` calls after ``warmup``)."""
    for _ in range(warmup):
        model.predict(observation, deterministic=deterministic)
    times = []
    for _ in range(max(1, repeats)):
        tick = time.perf_counter()
        model.predict(observation, deterministic=deterministic)
        times.append(time.perf_counter() - tick)
    return 1000.0 * statistics.median(times)


def evaluate_candidates(
    run_dir: str | Path,
    Ns: Sequence[int],
    n_episodes: int = 10,
    latency_repeats: int = 100,
    device: str = "auto",
    seed: int | None = None,
    cache: bool = True,
    candidate_selection: str | None = None,
) -> list[dict[str, Any]]:
    """Evaluate a trained DQS run with each number of action candidates N (set on the loaded policy).

    ``candidate_selection`` (``"softmax"`` / ``"argmax"``) overrides the run's own choice rule.

    One record per N: T (the model's ``n_diffusion_steps``), N, the run's seed, returns, mean
    return and normalized score over ``n_episodes`` deterministic episodes, and the median latency
    of one ``predict`` on one observation. Records are kept in the run folder (``dqs_tn_eval.json``)
    and reused when asked again with the same N, episodes and device.
    """
    import torch as th

    from sb3_latent.evaluation import evaluate
    from sb3_latent.zoo.runner import _vec

    if any(int(n) < 1 for n in Ns):
        raise ConfigError(f"N (n_action_candidates) must be >= 1, got {list(Ns)}.")
    loaded = load_run(run_dir, device=device)
    model = loaded.model
    if not hasattr(model.policy, "n_action_candidates"):
        raise ConfigError(f"{loaded.run_dir} is a {loaded.algo} run: N (n_action_candidates) is a DQS setting.")
    if candidate_selection is not None:
        from sb3_latent.dqs.policies import CANDIDATE_SELECTIONS

        if candidate_selection not in CANDIDATE_SELECTIONS:
            raise ConfigError(f"candidate_selection must be one of {CANDIDATE_SELECTIONS}, got {candidate_selection!r}.")
        model.policy.candidate_selection = candidate_selection
    cache_path = loaded.run_dir / TN_EVAL_JSON
    saved: list[dict[str, Any]] = json.loads(cache_path.read_text()) if cache and cache_path.is_file() else []
    seed = loaded.seed + 20_000 if seed is None else seed
    records = []
    for n in map(int, Ns):
        key = {"N": n, "n_episodes": n_episodes, "device": str(model.device), "eval_seed": seed,
               "selection": model.policy.candidate_selection}  # fmt: skip
        hit = next((r for r in saved if all(r.get(k) == v for k, v in key.items())), None)
        if hit is not None:
            records.append(hit)
            continue
        model.policy.n_action_candidates = n
        result = evaluate(model, _vec(loaded.env, seed), n_episodes, True, loaded.score_fn)
        obs, _ = loaded.env.reset(seed=seed)
        record = {
            **key,
            "T": int(model.policy.n_diffusion_steps),
            "seed": loaded.seed,
            "run_dir": str(loaded.run_dir),
            "algo": loaded.algo,
            "dataset": loaded.dataset,
            "returns": [float(r) for r in result.returns],
            "mean_return": result.mean_return,
            "normalized_score": result.mean_normalized_score,
            "latency_ms": inference_latency(model, obs, repeats=latency_repeats),
            "torch_threads": th.get_num_threads(),
        }
        records.append(record)
        saved = [r for r in saved if not all(r.get(k) == v for k, v in key.items())] + [record]
        if cache:
            cache_path.write_text(json.dumps(saved, indent=1))
    return records


def tn_table(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dataset, T, N): normalized score and return as mean ± std over seeds, latency (median over seeds)."""
    groups: dict[tuple[str, int, int], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["dataset"], int(r["T"]), int(r["N"])), []).append(r)
    rows = []
    for (dataset, t, n), group in sorted(groups.items()):
        scores = [r["normalized_score"] for r in group if r.get("normalized_score") is not None]
        rets = [r["mean_return"] for r in group]
        rows.append(
            {
                "dataset": dataset,
                "T": t,
                "N": n,
                "seeds": len(group),
                "score_mean": float(np.mean(scores)) if scores else float("nan"),
                "score_std": float(np.std(scores)) if scores else float("nan"),
                "return_mean": float(np.mean(rets)),
                "return_std": float(np.std(rets)),
                "latency_ms": float(np.median([r["latency_ms"] for r in group])),
            }
        )
    return rows


def tn_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """A T x N table per dataset; each cell 'score ± std (latency ms)' (the return where there are no ref scores)."""
    parts = []
    for dataset in sorted({r["dataset"] for r in rows}):
        ds = [r for r in rows if r["dataset"] == dataset]
        Ts, Ns = sorted({r["T"] for r in ds}), sorted({r["N"] for r in ds})
        cell = {(r["T"], r["N"]): r for r in ds}
        normalized = all(np.isfinite(r["score_mean"]) for r in ds)
        what = "normalized score" if normalized else "return"
        lines = [
            f"{dataset}: {what}, mean ± std over seeds (median ms per predict on one observation)",
            "",
            "| T \\ N | " + " | ".join(f"N = {n}" for n in Ns) + " |",
            "|---" * (len(Ns) + 1) + "|",
        ]
        for t in Ts:
            cells = []
            for n in Ns:
                r = cell.get((t, n))
                if r is None:
                    cells.append("-")
                    continue
                value = (
                    _fmt(r["score_mean"], r["score_std"]) if normalized else _fmt(r["return_mean"], r["return_std"], 0)
                )
                cells.append(f"{value} ({r['latency_ms']:.2f} ms)")
            lines.append(f"| T = {t} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def plot_tn(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Score against N (one line per T) and latency against N, side by side, per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted({r["dataset"] for r in rows}) or ["(no runs)"]
    fig, axes = plt.subplots(len(datasets), 2, figsize=(10, 4 * len(datasets)), squeeze=False)
    for (ax_score, ax_time), dataset in zip(axes, datasets, strict=True):
        ds = [r for r in rows if r["dataset"] == dataset]
        normalized = all(np.isfinite(r["score_mean"]) for r in ds)
        key = "score" if normalized else "return"
        for t in sorted({r["T"] for r in ds}):
            line = sorted((r for r in ds if r["T"] == t), key=lambda r: r["N"])
            ns = [r["N"] for r in line]
            ax_score.errorbar(
                ns,
                [r[f"{key}_mean"] for r in line],
                yerr=[r[f"{key}_std"] for r in line],
                marker="o",
                capsize=3,
                label=f"T = {t}",
            )
            ax_time.plot(ns, [r["latency_ms"] for r in line], marker="o", label=f"T = {t}")
        ax_score.set(
            title=dataset, xlabel="N (action candidates)", ylabel="normalized score" if normalized else "return"
        )
        ax_time.set(
            title=f"{dataset}: inference latency", xlabel="N (action candidates)", ylabel="ms per predict (median)"
        )
        ns_all = sorted({r["N"] for r in ds})
        for ax in (ax_score, ax_time):
            ax.set_xscale("symlog", linthresh=1)
            ax.set_xticks(ns_all, [str(n) for n in ns_all])
            ax.grid(alpha=0.3)
            ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_tn_report(results: Sequence[Any], records: Sequence[dict[str, Any]], out_dir: str | Path) -> SweepReport:
    """The benchmark's report of the training runs plus ``dqs_tn.md``/``.csv``/``.png`` and the raw records."""
    from sb3_latent.benchmark import write_report

    out = Path(out_dir)
    files = write_report(results, out)
    rows = tn_table(records)
    files["tn_md"] = out / "dqs_tn.md"
    files["tn_md"].write_text(tn_markdown(rows) + "\n")
    files["tn_csv"] = _write_csv(rows, out / "dqs_tn.csv")
    files["tn_png"] = plot_tn(rows, out / "dqs_tn.png")
    files["tn_records"] = out / "dqs_tn_records.json"
    files["tn_records"].write_text(json.dumps(list(records), indent=1))
    return SweepReport(list(results), rows, files)


def dqs_tn(
    dataset: str,
    Ts: Sequence[int],
    Ns: Sequence[int],
    seeds: Sequence[int],
    n_timesteps: int,
    log_dir: str | Path,
    out_dir: str | Path,
    algo: str = "dqs",
    n_episodes: int = 10,
    latency_repeats: int = 100,
    device: str = "auto",
    extra_args: Sequence[str] = (),
    **grid_kwargs: Any,
) -> SweepReport:
    """DQS's T x N study: train one variant per T (a run_grid), evaluate each trained run with every N.

    The evaluations run here, one after the other (so latencies are not measured next to other
    work); ``grid_kwargs`` go to :func:`~sb3_latent.benchmark.run_grid`.
    """
    from sb3_latent.benchmark import run_grid

    specs = tn_specs(Ts, algo)
    results = run_grid(specs, [dataset], seeds, n_timesteps, log_dir, extra_args, **grid_kwargs)
    records: list[dict[str, Any]] = []
    for r in results:
        if r.status in ("done", "skipped") and r.run_dir:
            records += evaluate_candidates(r.run_dir, Ns, n_episodes, latency_repeats, device)
    return write_tn_report(results, records, out_dir)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
def _print_report(report: SweepReport, table_key: str, t0: float) -> int:
    print(report.files[table_key].read_text())
    for r in report.results:
        if r.status == "failed":
            print(f"FAILED {r.cell.name}: see {r.log_path}")
    print(
        f"{len(report.results)} runs in {time.perf_counter() - t0:.0f} s; wrote {', '.join(str(p) for p in report.files.values())}"
    )
    return 1 if any(r.status == "failed" for r in report.results) else 0


@command("analyze")
def _analyze_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze",
        help="the papers' analyses: Q-estimation error, PLAS+P's phi, DQS's T and N",
        formatter_class=HelpFormatter,
        description=__doc__,
    )
    analyses = p.add_subparsers(dest="analysis", required=True, metavar="{q-error,phi-sweep,dqs-tn}")

    q = analyses.add_parser(
        "q-error",
        help="critics' Q(s, a) against Monte-Carlo returns along evaluation rollouts (PLAS Figure 9)",
        formatter_class=HelpFormatter,
        description=(
            "Roll a trained agent out, compare its critics' Q(s_t, a_t) with the discounted returns G_t\n"
            "(in the reward units the critic learned), print MSE, bias and the fraction overestimated;\n"
            f"write {Q_ERROR_JSON}, {Q_ERROR_NPZ} and {Q_ERROR_PNG} into each run folder.\n\n"
            "  sb3-latent analyze q-error logs/plas/sb3-latent-hopper-mixed-v0_1 logs/td3/sb3-latent-hopper-mixed-v0_1"
        ),
    )
    q.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders (LOG_DIR/ALGO/<dataset slug>_<N>)")
    q.add_argument("--n-episodes", type=int, default=10, metavar="K", help="evaluation episodes")
    q.add_argument("--gamma", type=float, default=None, metavar="G", help="discount of G_t (default: the model's)")
    q.add_argument("--target-critic", action="store_true", help="use the target critics instead of the online ones")
    q.add_argument("--stochastic", action="store_true", help="stochastic actions (default: deterministic)")
    q.add_argument(
        "--truncation",
        choices=TRUNCATIONS,
        default="drop",
        help="time-limit cuts: drop the steps whose missing tail weighs more than --tail-weight, or ignore the cut",
    )
    q.add_argument("--tail-weight", type=float, default=0.01, help="largest gamma^(T-t) kept with --truncation drop")
    q.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    q.add_argument("--no-plot", action="store_true", help="no scatter PNG")
    q.add_argument("--out", default=None, metavar="DIR", help="also write the runs' table and per-folder summary: DIR/q_error.md, q_error.csv, q_error_summary.csv")
    q.set_defaults(func=_run_q_error)

    phi = analyses.add_parser(
        "phi-sweep",
        help="PLAS+P's perturbation range phi: a grid of plas_p variants, score against phi (PLAS Figure 10)",
        formatter_class=HelpFormatter,
        description=(
            "Train plas_p with each phi (labelled variants plas_p_phi<phi>=plas_p:phi=<phi>; phi 0 is PLAS)\n"
            "on Ray, then write phi_sweep.md/.csv/.png next to the benchmark's tables.\n\n"
            "  sb3-latent analyze phi-sweep --dataset sb3-latent/hopper/mixed-v0 --phis 0 0.05 0.1 0.2 0.5 --n-timesteps 20000"
        ),
    )
    phi.add_argument("--phis", nargs="+", type=float, default=[0.0, 0.05, 0.1, 0.2, 0.5], help="phi values")
    phi.add_argument("--dataset", required=True, help="Minari dataset id")
    add_grid_flags(phi, "logs/phi_sweep", "benchmarks/results/phi_sweep")
    phi.set_defaults(func=_run_phi_sweep)

    tn = analyses.add_parser(
        "dqs-tn",
        help="DQS's denoising steps T (trained) x action candidates N (inference): score and latency (DQS Figures 2-3)",
        formatter_class=HelpFormatter,
        description=(
            "Train one DQS variant per T (n_diffusion_steps) on Ray, evaluate each trained model with each N\n"
            "(n_action_candidates, set on the loaded policy), write dqs_tn.md/.csv/.png: normalized score and\n"
            "median latency of one predict on one observation.\n\n"
            "  sb3-latent analyze dqs-tn --dataset sb3-latent/hopper/mixed-v0 --T 2 5 10 --N 1 10 50 --n-timesteps 20000"
        ),
    )
    tn.add_argument("--T", nargs="+", type=int, default=[2, 5, 10], help="denoising steps (one training run each)")
    tn.add_argument("--N", nargs="+", type=int, default=[1, 10, 50], help="action candidates (evaluated on each model)")
    tn.add_argument("--algo", default="dqs", choices=TN_ALGOS)
    tn.add_argument("--n-episodes", type=int, default=10, help="evaluation episodes per (model, N)")
    tn.add_argument("--latency-repeats", type=int, default=100, help="predict calls timed per (model, N)")
    tn.add_argument("--dataset", required=True, help="Minari dataset id")
    add_grid_flags(tn, "logs/dqs_tn", "benchmarks/results/dqs_tn")
    tn.set_defaults(func=_run_dqs_tn)


def _run_q_error(args: argparse.Namespace) -> int:
    from sb3_latent.data import DatasetError

    results, failed = [], 0
    for run_dir in args.run_dirs:
        try:
            results.append(
                q_error(
                    run_dir,
                    n_episodes=args.n_episodes,
                    gamma=args.gamma,
                    deterministic=not args.stochastic,
                    target_critic=args.target_critic,
                    truncation=args.truncation,
                    tail_weight=args.tail_weight,
                    device=args.device,
                    plot=not args.no_plot,
                )
            )
        except (ConfigError, DatasetError, FileNotFoundError) as exc:
            print(f"sb3-latent analyze q-error: error: {exc}", file=sys.stderr)
            failed += 1
    if results:
        print(q_error_markdown(results))
        print()
        print(q_error_summary_markdown(q_error_summary(results)))
        if args.out:
            for path in write_q_error_report(results, args.out).values():
                print(f"wrote {path}")
        for r in results:
            print(
                f"{r.run_dir}: reward scale {r.reward_scale:.4g}, shift {r.reward_shift:g}, gamma {r.gamma:g}; wrote {', '.join(r.files.values())}"
            )
    return 2 if failed else 0


def _run_phi_sweep(args: argparse.Namespace) -> int:
    extra, grid = grid_call(args)
    t0 = time.perf_counter()
    try:
        report = phi_sweep(
            args.dataset, args.phis, args.seeds, args.n_timesteps, args.log_folder, args.out, extra, **grid
        )
    except ConfigError as exc:
        print(f"sb3-latent analyze phi-sweep: error: {exc}", file=sys.stderr)
        return 2
    return _print_report(report, "phi_md", t0)


def _run_dqs_tn(args: argparse.Namespace) -> int:
    extra, grid = grid_call(args)
    t0 = time.perf_counter()
    try:
        report = dqs_tn(
            args.dataset,
            args.T,
            args.N,
            args.seeds,
            args.n_timesteps,
            args.log_folder,
            args.out,
            algo=args.algo,
            n_episodes=args.n_episodes,
            latency_repeats=args.latency_repeats,
            device=args.device,
            extra_args=extra,
            **grid,
        )
    except ConfigError as exc:
        print(f"sb3-latent analyze dqs-tn: error: {exc}", file=sys.stderr)
        return 2
    return _print_report(report, "tn_md", t0)
