"""``bench_ope.py``'s metrics per pool and pooled, and its tables (``ope_validation.md`` / ``.csv`` / ``.json``).

Every metric is computed on row 0 (the pool itself) and on each bootstrap resample of the pool's
candidates (rows 1..B, the same resamples for every selector), so a 95% interval is the central
range of rows 1..B and a difference of two selectors is paired. Regrets are shares of the pool's
(or the resample's) range of true scores, in [0, 1].
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.ope.validation import (
    bootstrap_indices,
    interval,
    mean_abs_error,
    pearson,
    regret_at_k,
    spearman,
    uniform_regret_at_k,
)

FQE = "FQE"
DISCOUNTED_TRUTH = "discounted truth (an exact FQE)"
#: name -> (array of higher-is-better values, its sign, the value estimate compared with the discounted truth)
SELECTORS: dict[str, tuple[str, float, str | None]] = {
    FQE: ("fqe", 1.0, "fqe"),
    "FQE, 95% lower bound": ("fqe_low", 1.0, None),
    "FQE, 0 steps (the behaviour's fit)": ("fqe_0", 1.0, "fqe_0"),
    "critic's Q(s0)": ("critic_q0", 1.0, "critic_q0"),
    "- action distance": ("action_distance", -1.0, None),
    "noise floor (second rollouts)": ("score_2", 1.0, "disc_2"),
    # FQE's own target known exactly: how well any gamma-discounted estimate can rank by the score
    DISCOUNTED_TRUTH: ("disc", 1.0, None),
}
#: baselines that pick given candidates: the key of bench_ope's picks
PICKS = {"final model, default run": "default", "final model, a random run": "finals"}
UNIFORM = "uniform random pick"
METRICS = {  # key -> (column, decimals)
    "spearman": ("Spearman", 2), "spearman_disc": ("Spearman, discounted truth", 2),
    "regret_1": ("regret@1", 3), "regret_3": ("regret@3", 3), "pearson_disc": ("Pearson, discounted truth", 2),
    "mae_disc": ("MAE, discounted truth", 1), "within": ("within the truth's 95% interval", 2),
}  # fmt: skip


def _row_mean(x: np.ndarray) -> np.ndarray:
    """Mean of each row over its finite entries (NaN when none)."""
    keep = np.isfinite(x)
    m = keep.sum(axis=1)
    return np.where(m > 0, np.where(keep, x, 0).sum(axis=1) / np.maximum(m, 1), np.nan)


def _pick_regret(t: np.ndarray, truth: np.ndarray, picks: list[int]) -> np.ndarray:
    """Mean regret@1 of picking each of ``picks`` (fixed candidates), against each row's truth and the picks'."""
    if not picks:
        return np.full(len(t), np.nan)
    p = truth[picks][None]
    best = np.maximum(t.max(axis=1, keepdims=True), p.max())
    low = np.minimum(t.min(axis=1, keepdims=True), p.min())
    span = best - low
    return np.where(span[:, 0] > 0, ((best - p) / np.where(span > 0, span, 1.0)).mean(axis=1), np.nan)


def pool_metrics(arrays: dict[str, np.ndarray], picks: dict[str, list[int]], n_boot: int, seed: int) -> dict[str, Any]:
    """Selector -> metric -> (B + 1,) samples (row 0: the pool itself), plus ``n``: candidates it judges."""
    n = len(arrays["score"])
    idx = np.concatenate([np.arange(n)[None], bootstrap_indices(n, n_boot, seed)])
    t, d = arrays["score"][idx], arrays["disc"][idx]
    half = 1.96 * arrays["disc_se"]
    out: dict[str, Any] = {}
    for name, (key, sign, estimate) in SELECTORS.items():
        v = sign * arrays[key]
        m = {"n": int(np.isfinite(v).sum()), "spearman": spearman(v[idx], t), "spearman_disc": spearman(v[idx], d),
             "regret_1": regret_at_k(v[idx], t, 1), "regret_3": regret_at_k(v[idx], t, 3)}  # fmt: skip
        if estimate is not None:
            e = arrays[estimate]
            hit = np.where(np.isfinite(e), (np.abs(e - arrays["disc"]) <= half).astype(float), np.nan)
            m.update(pearson_disc=pearson(e[idx], d), mae_disc=mean_abs_error(e[idx], d), within=_row_mean(hit[idx]))
        out[name] = m
    for name, key in PICKS.items():
        out[name] = {"n": len(picks[key]), "regret_1": _pick_regret(t, arrays["score"], picks[key])}
    out[UNIFORM] = {"n": n, "regret_1": uniform_regret_at_k(t, 1), "regret_3": uniform_regret_at_k(t, 3)}
    return out


def counts(arrays: dict[str, np.ndarray], min_spread: float) -> tuple[bool, float]:
    """Whether the pool's true scores spread over ``min_spread`` median standard errors; the ratio."""
    ratio = float(np.ptp(arrays["score"]) / np.median(arrays["score_se"]))
    return bool(ratio >= min_spread), ratio


def pooled(pools: list[dict[str, Any]]) -> dict[str, Any]:
    """Per selector and metric, the mean over ``pools`` of the per-pool samples (pools where it is defined)."""
    out: dict[str, Any] = {}
    for name in pools[0]["metrics"]:
        out[name] = {"n": sum(p["metrics"][name]["n"] for p in pools)}
        for key in METRICS:
            rows = [p["metrics"][name][key] for p in pools if key in p["metrics"][name]]
            rows = [r for r in rows if np.isfinite(r[0])]
            if rows:
                out[name][key] = np.mean(rows, axis=0)
                out[name]["pools"] = len(rows)
    return out


def paired_differences(pools: list[dict[str, Any]]) -> dict[str, tuple[float, float, float, int]]:
    """Baseline -> mean over pools of (its regret@1 - FQE's): (point, 95% low, high, pools). Positive: FQE picks better."""
    out = {}
    for name in [*SELECTORS, *PICKS, UNIFORM]:
        if name == FQE:
            continue
        diffs = [p["metrics"][name]["regret_1"] - p["metrics"][FQE]["regret_1"] for p in pools]
        diffs = [x for x in diffs if np.isfinite(x[0])]
        if diffs:
            mean = np.mean(diffs, axis=0)
            out[name] = (float(mean[0]), *interval(mean[1:]), len(diffs))
    return out


def _cell(samples: Any, digits: int) -> str:
    if samples is None or not np.isfinite(samples[0]):
        return "-"
    low, high = interval(samples[1:])
    return f"{samples[0]:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def metrics_table(metrics: dict[str, Any]) -> list[str]:
    """One markdown row per selector: n and every metric with its interval."""
    lines = ["| selector | n | " + " | ".join(c for c, _ in METRICS.values()) + " |", "|---|---:|" + "---:|" * len(METRICS)]
    for name, m in metrics.items():
        cells = [_cell(m.get(key), digits) for key, (_, digits) in METRICS.items()]
        lines.append(f"| {name} | {m.get('pools', m['n'])} | " + " | ".join(cells) + " |")
    return lines


def _summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """Samples -> point and 95% interval, for the CSV and the JSON."""
    out: dict[str, Any] = {}
    for name, m in metrics.items():
        out[name] = {"n": m["n"], **({"pools": m["pools"]} if "pools" in m else {})}
        for key in METRICS:
            if key in m:
                low, high = interval(m[key][1:])
                out[name].update({key: float(m[key][0]), f"{key}_low": low, f"{key}_high": high})
    return out


def pool_section(p: dict[str, Any], min_spread: float) -> list[str]:
    """A pool's header (its candidates, the truth's spread and noise, FQE's convergence) and its table."""
    a = p["arrays"]
    groups: dict[str, int] = {}
    for c in p["candidates"]:
        groups[c["group"]] = groups.get(c["group"], 0) + 1
    what = "normalized score" if p["scored"] else "return"
    verdict = "counts" if p["counts"] else f"does not count (below {min_spread:g})"
    labels = [c["label"] for c in p["candidates"]]
    default = [f"{label} ({what} {a['score'][labels.index(label)]:.1f})" for label in p["picks"]["default"]]
    return [
        f"## {p['dataset']}", "",
        f"{p['n_candidates']} candidates ({', '.join(f'{g} {n}' for g, n in groups.items())}); FQE on "
        f"{p['n_transitions']} transitions, valued at {p['n_episode_starts']} episode starts. True {what} "
        f"{a['score'].min():.1f} to {a['score'].max():.1f}, median standard error {np.median(a['score_se']):.2f}: "
        f"spread / error = {p['spread_ratio']:.1f}, the pool {verdict}. Discounted truth {a['disc'].min():.1f} to "
        f"{a['disc'].max():.1f}; FQE {np.nanmin(a['fqe']):.1f} to {np.nanmax(a['fqe']):.1f}, converged for "
        f"{int(np.nansum(a['fqe_converged']))} of {len(a['fqe'])}. The default run's final model: {', '.join(default) or 'none here'}.", "",
        *metrics_table(p["metrics"]), "",
    ]  # fmt: skip


def _header(report: dict[str, Any], judged: list[dict[str, Any]]) -> list[str]:
    s = report["settings"]
    computed = {k: sum(p["computed_s"][k] for p in judged) for k in ("rollouts_s", "signals_s", "fqe_s", "fqe_0_s")}
    per = [p["computed_s"]["rollouts_per_candidate_s"] for p in judged]
    return [
        "# OPE validation: does FQE pick better models than the baselines?", "", "```bash", report["command"],
        *([report["rebuilt_by"] + "   # the tables again, from ope_validation.json"] if "rebuilt_by" in report else []), "```", "",
        f"Wall time of this invocation {report['wall_s']:.0f} s ({report['wall_s'] / 60:.1f} min; it reuses what "
        f"`{s['out']}/candidates/` caches). The cached work took, when computed: rollouts {computed['rollouts_s']:.0f} s "
        f"({np.mean(per) if per else float('nan'):.1f} s per candidate for {2 * s['rollouts']} episodes), action distance "
        f"and critic {computed['signals_s']:.0f} s, FQE {computed['fqe_s']:.0f} s, FQE with 0 steps "
        f"{computed['fqe_0_s']:.0f} s; {s['threads']} torch thread(s).", "",
        f"Candidates: every model file of the finished runs under {', '.join(s['logs'])}, one pool per dataset. "
        f"Truth: {s['rollouts']} deterministic episodes per candidate from env resets seeded 0..{s['rollouts'] - 1} "
        f"(the same for every candidate); the noise floor picks by {s['rollouts']} more (seeds {s['rollouts']}.."
        f"{2 * s['rollouts'] - 1}). FQE: `fqe_batched` of the whole pool at the estimator's defaults (gamma "
        f"{s['gamma']}, cap {s['fqe_steps'] or 'none'}, Monte-Carlo start {s['fqe_mc_steps'] or 'default'}, transitions "
        f"{s['fqe_max_transitions'] or 'all'}), valued at all the dataset's episode starts. Metrics with 95% bootstrap "
        f"intervals ({s['bootstrap']} resamples of the candidates); regret as a share of the pool's true range; "
        "the critic's Q(s0) is judged among the candidates with a critic; the default run is the seed-0 "
        f"`{s['default_run']}` run's final model; a random run's final model is the mean over the pool's runs.", "",
    ]  # fmt: skip


def _pooled_section(counted: list[dict[str, Any]]) -> list[str]:
    names = ", ".join(p["dataset"] for p in counted)
    lines = [f"## Pooled: the mean over the {len(counted)} pools that count ({names})", "",
             *metrics_table(pooled(counted)), "", "Column n: pools. Paired difference of regret@1, the baseline's "
             "minus FQE's (positive: FQE picks better), mean over pools:", "",
             "| baseline | regret@1 difference [95%] | pools |", "|---|---:|---:|"]  # fmt: skip
    for name, (point, low, high, n) in paired_differences(counted).items():
        lines.append(f"| {name} | {point:.3f} [{low:.3f}, {high:.3f}] | {n} |")
    return lines + [""]


#: per-candidate arrays a pool's rows carry (and :func:`pool_metrics` reads)
CANDIDATE_KEYS = ("score", "score_se", "disc", "disc_se", "score_2", "disc_2", "fqe", "fqe_low", "fqe_high",
                  "fqe_converged", "fqe_0", "critic_q0", "action_distance")  # fmt: skip


def candidate_rows(p: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"dataset": p["dataset"], **{k: c[k] for k in ("label", "group", "algo", "seed", "kind", "step", "model")},
             **{k: float(p["arrays"][k][i]) for k in CANDIDATE_KEYS}} for i, c in enumerate(p["candidates"])]  # fmt: skip


def write_report(pools: list[dict[str, Any]], report: dict[str, Any], out: Path, min_spread: float) -> dict[str, Any]:
    """``out/ope_validation.md``, ``.csv`` (pool x selector), ``_candidates.csv`` and ``.json``; returns the JSON's content."""
    from sb3_latent.analysis.tables import write_csv

    judged = [p for p in pools if "metrics" in p]
    for p in judged:
        p["counts"], p["spread_ratio"] = counts(p["arrays"], min_spread)
    counted = [p for p in judged if p["counts"]]
    lines = _header(report, judged)
    lines += _pooled_section(counted) if counted else ["No pool counts: nothing is pooled.", ""]
    for p in judged:
        lines += pool_section(p, min_spread)
    lines += [f"- {p['dataset']}: {p['skipped']} ({p['n_candidates']})" for p in pools if "skipped" in p]
    (out / "ope_validation.md").write_text("\n".join(lines).rstrip() + "\n")
    summaries = [(p["dataset"], p["counts"], _summary(p["metrics"])) for p in judged]
    if counted:
        summaries.append(("pooled", True, _summary(pooled(counted))))
    write_csv([{"pool": pool, "counts": c, "selector": name, **m} for pool, c, s in summaries for name, m in s.items()],
              out / "ope_validation.csv")  # fmt: skip
    write_csv([r for p in judged for r in candidate_rows(p)], out / "ope_validation_candidates.csv")
    content = {
        **report, "pools": [{k: v for k, v in p.items() if k not in ("arrays", "metrics")} for p in pools],
        "metrics": {pool: s for pool, _, s in summaries},
        "paired_regret_1_minus_fqe": paired_differences(counted) if counted else {},
        "candidates": [r for p in judged for r in candidate_rows(p)],
    }  # fmt: skip
    (out / "ope_validation.json").write_text(json.dumps(content, indent=1, default=float))
    return content
