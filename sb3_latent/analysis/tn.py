"""DQS's T x N study (DQS, Figures 2-3): denoising steps T (trained) x action candidates N (at inference).

One grid variant per T; every trained model is evaluated with every N, for normalized score and
per-step inference latency.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.analysis.tables import SweepReport, errorbar, fmt_mean_std, write_sweep_report
from sb3_latent.benchmark.report import pyplot, save_figure
from sb3_latent.zoo.config import ConfigError

TN_EVAL_JSON = "dqs_tn_eval.json"
#: algorithms whose T x N analysis makes sense (a DDPM policy with trained critics to pick candidates)
TN_ALGOS = ("dqs", "diffusion_ql")


def tn_label(algo: str, n_steps: int) -> str:
    """The grid label of ``algo`` with ``n_steps`` denoising steps: ``dqs_T5``."""
    return f"{algo}_T{int(n_steps)}"


def tn_specs(Ts: Sequence[int], algo: str = "dqs") -> list:
    """One labelled ``algo`` variant of the grid per number of denoising steps T (``n_diffusion_steps``)."""
    from sb3_latent.benchmark.grid import AlgoSpec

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

    from sb3_latent.dqs.policies import DETERMINISTIC_NOISE
    from sb3_latent.evaluation import evaluate  # looked up per call: tests replace it
    from sb3_latent.zoo.runs import load_run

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
               "selection": model.policy.candidate_selection, "deterministic_noise": DETERMINISTIC_NOISE}  # fmt: skip
        hit = next((r for r in saved if all(r.get(k) == v for k, v in key.items())), None)
        if hit is not None:
            records.append(hit)
            continue
        model.policy.n_action_candidates = n
        result = evaluate(model, loaded.env, n_episodes, True, loaded.score_fn, seed=seed)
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
                    fmt_mean_std(r["score_mean"], r["score_std"]) if normalized else fmt_mean_std(r["return_mean"], r["return_std"], 0)
                )
                cells.append(f"{value} ({r['latency_ms']:.2f} ms)")
            lines.append(f"| T = {t} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def plot_tn(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Score against N (one line per T) and latency against N, side by side, per dataset."""
    plt = pyplot()
    datasets = sorted({r["dataset"] for r in rows}) or ["(no runs)"]
    fig, axes = plt.subplots(len(datasets), 2, figsize=(10, 4 * len(datasets)), squeeze=False)
    for (ax_score, ax_time), dataset in zip(axes, datasets, strict=True):
        ds = [r for r in rows if r["dataset"] == dataset]
        normalized = all(np.isfinite(r["score_mean"]) for r in ds)
        key = "score" if normalized else "return"
        for t in sorted({r["T"] for r in ds}):
            line = sorted((r for r in ds if r["T"] == t), key=lambda r: r["N"])
            ns = [r["N"] for r in line]
            errorbar(ax_score, ns, line, key, f"T = {t}")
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
    return save_figure(fig, path)


def write_tn_report(results: Sequence[Any], records: Sequence[dict[str, Any]], out_dir: str | Path) -> SweepReport:
    """The benchmark's report of the training runs plus ``dqs_tn.md``/``.csv``/``.png`` and the raw records."""
    report = write_sweep_report(results, tn_table(records), out_dir, "tn", "dqs_tn", tn_markdown, plot_tn)
    report.files["tn_records"] = Path(out_dir) / "dqs_tn_records.json"
    report.files["tn_records"].write_text(json.dumps(list(records), indent=1))
    return report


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
    from sb3_latent.benchmark.grid import run_grid

    specs = tn_specs(Ts, algo)
    results = run_grid(specs, [dataset], seeds, n_timesteps, log_dir, extra_args, **grid_kwargs)
    records: list[dict[str, Any]] = []
    for r in results:
        if r.status in ("done", "skipped") and r.run_dir:
            records += evaluate_candidates(r.run_dir, Ns, n_episodes, latency_repeats, device)
    return write_tn_report(results, records, out_dir)

