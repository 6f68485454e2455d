"""DQS candidate selection: softmax (both reference codes) against argmax over min(Q1, Q2), per N.

    python benchmarks/bench_dqs_selection.py logs/dqs_tn/dqs_T5/dqs/sb3-latent-hopper-mixed-v0_* --N 10 50

Every trained DQS run folder given is evaluated with each N and each selection rule through
:func:`sb3_latent.analysis.evaluate_candidates` (deterministic episodes, the run's own eval seed),
and the normalized scores are gathered as mean ± std over the runs into
``results/dqs_selection.md``. A second table says how peaked the softmax draw is: on 200 states
of the run's dataset, the spread (max - min) of the N candidates' min-Q, the softmax weight of the
best candidate, and the softmax-expected min-Q over the candidates' mean, in the critic's scaled
units (per run: min-max over the runs). Nothing is trained here.
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

import numpy as np
import torch as th
import torch.nn.functional as F

from sb3_latent.analysis import evaluate_candidates
from sb3_latent.data import load
from sb3_latent.zoo.runs import load_run

SELECTIONS = ("softmax", "argmax")


@th.no_grad()
def softmax_peakedness(run_dir: str, n: int, n_states: int = 200) -> dict[str, float]:
    """Candidates' min-Q spread, best-candidate softmax weight, softmax-expected Q over the mean (medians/means)."""
    loaded = load_run(run_dir, device="cpu")
    policy = loaded.model.policy
    data = load(loaded.dataset)
    idx = np.random.default_rng(0).choice(len(data), min(n_states, len(data)), replace=False)
    obs = th.as_tensor(data.observations[idx], dtype=th.float32)
    actions = policy.sample_candidates(obs, n)  # (B, N, action_dim), as predict draws them
    s = policy.obs_normalizer(obs).repeat_interleave(n, 0)
    q = policy.critic_target.q_min(s, actions.reshape(len(idx) * n, -1)).view(len(idx), n)
    p = F.softmax(q / policy.selection_temperature, dim=1)
    return {
        "spread": float((q.max(1).values - q.min(1).values).median()),
        "best_weight": float(p.max(1).values.median()),
        "gain": float(((p * q).sum(1) - q.mean(1)).mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", help="trained DQS run folders (the seeds of one config)")
    parser.add_argument("--N", nargs="+", type=int, default=[10, 50], help="action candidates")
    parser.add_argument("--n-episodes", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=None, help="first episode's seed (default: the run's seed + 20,000)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "dqs_selection.md")
    args = parser.parse_args()

    scores: dict[tuple[str, int], list[float]] = {}
    latency: dict[tuple[str, int], list[float]] = {}
    for run in args.run_dirs:
        for selection in SELECTIONS:
            for rec in evaluate_candidates(
                run, args.N, args.n_episodes, latency_repeats=50, device="cpu", seed=args.eval_seed,
                candidate_selection=selection,
            ):
                scores.setdefault((selection, rec["N"]), []).append(rec["normalized_score"])
                latency.setdefault((selection, rec["N"]), []).append(rec["latency_ms"])

    lines = [
        f"DQS candidate selection, {len(args.run_dirs)} runs ({', '.join(args.run_dirs)}), "
        f"{args.n_episodes} deterministic episodes per run, N and rule"
        + ("" if args.eval_seed is None else f" (eval seed {args.eval_seed})")
        + f"; CPU, {datetime.date.today()}.",
        "",
        "| N | " + " | ".join(f"{s}: score" for s in SELECTIONS) + " | " + " | ".join(f"{s}: ms" for s in SELECTIONS) + " |",
        "|---|" + "---|" * (2 * len(SELECTIONS)),
    ]
    for n in args.N:  # ± : std over the runs, as in the grid's tables
        cells = [f"{np.mean(scores[s, n]):.1f} ± {np.std(scores[s, n]):.1f}" for s in SELECTIONS]
        cells += [f"{np.median(latency[s, n]):.2f}" for s in SELECTIONS]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Softmax draw on 200 dataset states (critic's scaled units; min-max over the runs):",
        "",
        "| N | min-Q spread of the candidates (median) | softmax weight of the best (median; uniform 1/N) "
        "| softmax-expected Q - candidates' mean Q |",
        "|---|---|---|---|",
    ]
    for n in args.N:
        peak = [softmax_peakedness(run, n) for run in args.run_dirs]

        def rng(key: str, fmt: str, peak: list = peak) -> str:
            return f"{fmt.format(min(p[key] for p in peak))}-{fmt.format(max(p[key] for p in peak))}"

        lines.append(
            f"| {n} | {rng('spread', '{:.1f}')} | {rng('best_weight', '{:.2f}')} ({1 / n:.2f}) | +{rng('gain', '{:.1f}')} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
