"""OPE validated where the truth is known: do the off-policy signals rank checkpoints as their true returns do?

    python benchmarks/bench_ope.py --workdir /tmp/ope_bench --out benchmarks/results/ope

For PLAS, DQS and BC on two simulated datasets, 3 seeds each, every checkpoint of every run is
judged without a rollout (``sb3_latent.analysis.ope.ope_run``: FQE, the critic's own TD error and
initial Q, the action distance, on the validation episodes the run held out with ``--ope``) and
compared with its true return: the mean return of the run's own 10 evaluation rollouts at that
checkpoint's step (``evaluations.npz``). Per run and signal: the Spearman rank correlation between
the signal (oriented so that higher is better: minus TD error, minus action distance) and the true
return over the run's checkpoints, and regret@1, the true normalized score of the run's best
checkpoint minus that of the checkpoint the signal picks. Then the mean over seeds per
(algorithm, dataset) and over all runs. FQE is fitted twice per checkpoint: on all transitions
(``--fqe-fit all``) and on the training split only (``--fqe-fit train``). Two baselines that read
no data: the training step itself (its rank correlation with the return; it picks the last
checkpoint) and a uniform random pick (the expected regret of a checkpoint drawn at random).

Stages (each skipped when its output exists, so an interrupted run resumes):
1. ``bench/pendulum/mixed-v0``: SAC on Pendulum-v1 for a few thousand steps, checkpointed, then
   ``sb3_latent.collect``: random + the SAC checkpoints (stochastic early, noisy late).
2. ``sb3-latent train`` runs (``--ope --eval-freq F --eval-episodes 10 --keep-checkpoints 100``;
   the in-training OPE callback cut to the final model, see :func:`train_cli`), two at a time (one per core, one torch thread each), each followed in its own process by
   ``ope_run`` on its checkpoints (both FQE fits).
3. The tables: ``ope_validation.md`` / ``.csv`` (one row per run and signal) / ``.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ALGOS = ("plas", "dqs", "bc")
PENDULUM = "bench/pendulum/mixed-v0"
HOPPER = "sb3-latent/hopper/mixed-v0"
FITS = ("all", "train")
#: signal -> (column in ope_run's rows, orientation): higher oriented value = better checkpoint
SIGNAL_DEFS: dict[str, tuple[str, str, float]] = {
    "FQE value (fit all)": ("all", "fqe_value", 1.0),
    "FQE value (fit train)": ("train", "fqe_value", 1.0),
    "critic Q(s0)": ("all", "q_initial", 1.0),
    "- TD error": ("all", "td_error", -1.0),
    "- action distance": ("all", "action_distance", -1.0),
}
#: selectors that read no data: the training step (the last checkpoint) and a checkpoint drawn at random
BASELINES = ("training step (last checkpoint)", "uniform random pick")


# --------------------------------------------------------------------------------------- dataset
def make_pendulum(workdir: Path, sac_steps: int, per_policy: int) -> dict[str, Any]:
    """Record ``bench/pendulum/mixed-v0`` into ``workdir/minari`` (SAC trained first); returns what was done."""
    from sb3_latent.data import load

    try:
        data = load(PENDULUM)
        return {"made": False, "transitions": len(data), "episodes": data.n_episodes}
    except Exception:  # noqa: BLE001 - not recorded yet
        pass
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CheckpointCallback

    from sb3_latent.collect import BehaviourPolicy, collect

    t0 = time.perf_counter()
    torch.set_num_threads(1)
    ckpt = workdir / "pendulum_sac"
    every = sac_steps // 4
    if not (ckpt / f"sac_pendulum_{sac_steps}_steps.zip").exists():
        model = SAC("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", learning_starts=500)
        model.learn(sac_steps, callback=CheckpointCallback(every, str(ckpt), name_prefix="sac_pendulum"))
    t_sac = time.perf_counter() - t0
    sac = lambda s, **kw: BehaviourPolicy.sb3(ckpt / f"sac_pendulum_{s}_steps.zip", per_policy, algo="sac", **kw)  # noqa: E731
    policies = [
        BehaviourPolicy.random(per_policy),
        sac(every, deterministic=False),
        sac(2 * every, deterministic=False),
        sac(3 * every, noise_std=0.1),
        sac(4 * every, noise_std=0.1),
    ]
    collect("Pendulum-v1", PENDULUM, policies, seed=3, ref_max_score=-150.0, author="sb3-latent", overwrite=True)
    data = load(PENDULUM)
    scores = data.normalized_score(data.episode_returns())
    return {
        "made": True, "sac_steps": sac_steps, "sac_s": round(t_sac, 1), "total_s": round(time.perf_counter() - t0, 1),
        "transitions": len(data), "episodes": data.n_episodes, "ref_min_score": data.ref_min_score,
        "ref_max_score": data.ref_max_score, "data_score_mean": float(scores.mean()), "data_score_max": float(scores.max()),
        "returns_min_max": [float(data.episode_returns().min()), float(data.episode_returns().max())],
    }  # fmt: skip


# --------------------------------------------------------------------------------------- one run
def slug(dataset: str) -> str:
    return dataset.replace("/", "-")


def run_hyperparams(algo: str, dataset: str, args: argparse.Namespace) -> list[str]:
    """``--hyperparams`` of a run: DQS's candidates; PLAS's CVAE on the Pendulum data (no config entry)."""
    hp = []
    if algo == "dqs":
        hp += [f"n_action_candidates:{args.dqs_candidates}", f"batch_size:{args.dqs_batch_size}"]
    if algo == "plas" and dataset == PENDULUM:
        hp += [f"cvae_n_timesteps:{args.pendulum_cvae_steps}", "cvae_hidden_sizes:[256,256]"]
    elif algo == "plas" and args.cvae_steps is not None:
        hp += [f"cvae_n_timesteps:{args.cvae_steps}"]
    return hp


def job_dir(workdir: Path, algo: str, dataset: str, seed: int) -> Path:
    return workdir / "logs" / f"{algo}_{slug(dataset)}_s{seed}"


def run_folder(logs: Path, algo: str, dataset: str) -> Path | None:
    found = sorted((logs / algo).glob(f"{slug(dataset)}_*"))
    return found[-1] if found else None


def train_cli(max_transitions: int, argv: list[str]) -> int:
    """``sb3-latent train ARGV`` with the ``--ope`` callback cut down to what this benchmark needs: the split.

    The run holds out its validation episodes, trains on the rest and records ``ope_split.json`` as
    usual; its in-training OPE callback evaluates only the final model (not every ``--eval-freq``
    steps) with FQE on a ``max_transitions`` subset. Unpatched, each of its evaluations passes the
    policy over every transition of the dataset: ~70 s for DQS on the 60k Hopper transitions on this
    CPU, which alone would take this benchmark's budget. The checkpoints are judged afterwards by
    ``ope_run`` in any case.
    """
    from sb3_latent.cli import main as cli_main
    from sb3_latent.ope.callback import OffPolicyEvalCallback

    init = OffPolicyEvalCallback.__init__

    def patched_init(self: Any, *a: Any, **kw: Any) -> None:
        kw["fqe_kwargs"] = {**dict(kw.get("fqe_kwargs") or {}), "max_transitions": max_transitions}
        init(self, *a, **kw)

    OffPolicyEvalCallback.__init__ = patched_init  # type: ignore[method-assign]
    OffPolicyEvalCallback._on_step = lambda self: True  # type: ignore[method-assign]
    return cli_main(argv)


def one_job(spec: dict[str, Any]) -> None:
    """Train one run with ``sb3-latent train``, then ``ope_run`` on its checkpoints (both FQE fits, or
    ``spec["fits"]``); a JSON of rows."""
    algo, dataset, seed, steps = spec["algo"], spec["dataset"], spec["seed"], spec["steps"]
    logs = Path(spec["logs"])
    result = logs / "ope_rows.json"
    if result.is_file():
        return
    timings: dict[str, float] = {}
    run = run_folder(logs, algo, dataset)
    if run is None or not (run / "summary.json").is_file():
        cmd = [
            sys.executable, __file__, "--train", json.dumps(spec["fqe_max_transitions"]), "train", "--algo", algo, "--dataset", dataset, "-f", str(logs),
            "--seed", str(seed), "--n-timesteps", str(steps), "--eval-freq", str(spec["eval_freq"]),
            "--eval-episodes", str(spec["eval_episodes"]), "--keep-checkpoints", "100", "--ope",
            "--ope-fraction", str(spec["fraction"]), "--ope-fqe-steps", str(spec["callback_fqe_steps"]),
            "--device", "cpu", "--no-progress",
        ]  # fmt: skip
        if spec["hyperparams"]:
            cmd += ["--hyperparams", *spec["hyperparams"]]
        if run is not None:
            cmd += ["--resume"]
        t0 = time.perf_counter()
        with open(logs / "train.log", "a") as log:
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
        timings["train_s"] = time.perf_counter() - t0
        run = run_folder(logs, algo, dataset)
    assert run is not None
    import torch

    from sb3_latent.analysis.ope import ope_run

    torch.set_num_threads(1)
    fqe_kwargs = {"net_arch": tuple(spec["fqe_net_arch"]), "monte_carlo_steps": spec["fqe_mc_steps"],
                  "max_transitions": spec["fqe_max_transitions"]}  # fmt: skip
    rows = []
    for fit in spec.get("fits", FITS):  # bench_ope_d3rlpy.py fits on all transitions only
        t0 = time.perf_counter()
        rows += ope_run(
            run, checkpoints=True, fqe_steps=spec["fqe_steps"], fqe_fit=fit, device="cpu", fqe_kwargs=fqe_kwargs
        )
        timings[f"ope_{fit}_s"] = time.perf_counter() - t0
    summary = json.loads((run / "summary.json").read_text())
    timings["run_wall_s"] = float(summary.get("wall_s", float("nan")))
    out = {"spec": spec, "run_dir": str(run), "rows": rows, "timings": timings}
    tmp = result.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, default=float))
    os.replace(tmp, result)


# --------------------------------------------------------------------------------------- metrics
def ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share the mean of their positions), as scipy.stats.rankdata."""
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x))
    r[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        tie = x == v
        if tie.sum() > 1:
            r[tie] = r[tie].mean()
    return r


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rho (Pearson correlation of average ranks); NaN when either side is constant or n < 3."""
    try:
        from scipy.stats import spearmanr
    except ImportError:
        spearmanr = None
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    if spearmanr is not None:
        return float(spearmanr(x, y).statistic)
    rx, ry = ranks(np.asarray(x, float)), ranks(np.asarray(y, float))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    return float((rx * ry).sum() / math.sqrt((rx**2).sum() * (ry**2).sum()))


def truth(run_dir: Path) -> dict[int, tuple[float, float, float]]:
    """Step -> (mean return, mean normalized score, its standard error) of the run's evaluation rollouts.

    The last evaluation counts at a step evaluated twice.
    """
    with np.load(run_dir / "evaluations.npz") as ev:
        return {int(t): (float(np.mean(r)), float(np.mean(s)), float(np.std(s, ddof=1) / np.sqrt(len(s))) if len(s) > 1 else 0.0)
                for t, r, s in zip(ev["timesteps"], ev["results"], ev["normalized_scores"], strict=True)}  # fmt: skip


def run_metrics(job: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per signal (and baseline) of one run: rho, regret@1, the step picked, the checkpoints."""
    run = Path(job["run_dir"])
    true = truth(run)
    by_fit = {
        fit: {r["step"]: r for r in job["rows"] if r["model"] == "checkpoint" and r["fqe_fit"] == fit} for fit in FITS
    }
    steps = sorted(s for s in by_fit["all"] if s in true)
    returns = np.array([true[s][0] for s in steps])
    scores = np.array([true[s][1] for s in steps])
    best = float(scores.max())
    base = {"algo": job["spec"]["algo"], "dataset": job["spec"]["dataset"], "seed": job["spec"]["seed"],
            "run_dir": str(run), "n_checkpoints": len(steps), "best_score": best,
            "best_step": steps[int(np.argmax(scores))], "truth_se": float(np.mean([true[s][2] for s in steps])),
            "score_range": float(np.ptp(scores))}  # fmt: skip
    out = []
    for name, (fit, key, sign) in SIGNAL_DEFS.items():
        values = np.array([float(by_fit[fit][s][key]) if s in by_fit[fit] else float("nan") for s in steps])
        x = sign * values
        ok = np.isfinite(x)
        if ok.sum() < len(steps):  # BC has no critic; a signal missing at some checkpoint is not judged
            out.append({**base, "signal": name, "spearman": float("nan"), "regret": float("nan"), "picked_step": None})
            continue
        pick = int(np.argmax(x))  # the earliest of tied maxima
        out.append({**base, "signal": name, "spearman": spearman(x, returns), "regret": best - float(scores[pick]),
                    "picked_step": steps[pick]})  # fmt: skip
    out.append({**base, "signal": BASELINES[0], "spearman": spearman(np.array(steps, float), returns),
                "regret": best - float(scores[-1]), "picked_step": steps[-1]})  # fmt: skip
    out.append({**base, "signal": BASELINES[1], "spearman": float("nan"),
                "regret": best - float(scores.mean()), "picked_step": None})  # fmt: skip
    return out


def mean_std(v: list[float]) -> tuple[float, float, int]:
    a = np.array([x for x in v if np.isfinite(x)])
    if a.size == 0:
        return float("nan"), float("nan"), 0
    return float(a.mean()), float(a.std()), int(a.size)


def aggregate(metrics: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean ± std over runs: per (algo, dataset), over all runs, and over the runs with a critic (PLAS, DQS)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for m in metrics:
        groups.setdefault((m["algo"], m["dataset"]), []).append(m)
        groups.setdefault(("all", "all"), []).append(m)
        if m["algo"] != "bc":
            groups.setdefault(("plas+dqs", "all"), []).append(m)
    out = []
    signals = list(SIGNAL_DEFS) + list(BASELINES)
    for (algo, dataset), ms in groups.items():
        for signal in signals:
            mine = [m for m in ms if m["signal"] == signal]
            rho, rho_sd, n_rho = mean_std([m["spearman"] for m in mine])
            reg, reg_sd, n_reg = mean_std([m["regret"] for m in mine])
            out.append({"algo": algo, "dataset": dataset, "signal": signal, "spearman": rho, "spearman_std": rho_sd,
                        "n_spearman": n_rho, "regret": reg, "regret_std": reg_sd, "n_runs": n_reg,
                        "best_score": mean_std([m["best_score"] for m in mine])[0],
                        "truth_se": mean_std([m["truth_se"] for m in mine])[0],
                        "score_range": mean_std([m["score_range"] for m in mine])[0]})  # fmt: skip
    return out


def markdown(agg: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    signals = list(SIGNAL_DEFS) + list(BASELINES)
    keys = list(dict.fromkeys((a["algo"], a["dataset"]) for a in agg))
    keys = [k for k in keys if k[0] not in ("all", "plas+dqs")] + [("plas+dqs", "all"), ("all", "all")]
    cell = {(a["algo"], a["dataset"], a["signal"]): a for a in agg}
    lines = [
        settings["title"],
        "",
        settings["description"],
        "",
        "Command:",
        "",
        "```bash",
        settings["command"],
        "```",
        "",
    ]
    overall = ["### Overall: each signal over all runs, and over the runs with a critic (PLAS, DQS)", "",
               "| signal | Spearman, all runs | regret@1, all runs | Spearman, PLAS + DQS | regret@1, PLAS + DQS |",
               "|---|---:|---:|---:|---:|"]  # fmt: skip
    for sig in signals:
        cells = []
        for group in ("all", "plas+dqs"):
            a = cell.get((group, "all", sig))
            for key, n in (("spearman", "n_spearman"), ("regret", "n_runs")):
                ok = a is not None and a[n] > 0
                cells.append(f"{a[key]:.2f} ± {a[f'{key}_std']:.2f} ({a[n]})" if ok else "-")
        overall.append(f"| {sig} | " + " | ".join(cells) + " |")
    lines += overall + [""]
    for what, key, digits in (("Spearman rank correlation with the true return (mean ± std over runs; n = runs where defined)",
                               "spearman", 2),
                              ("regret@1: true normalized score of the run's best checkpoint minus that of the one picked "
                               "(mean ± std over runs; lower is better)", "regret", 2)):  # fmt: skip
        shown = [s for s in signals if key == "regret" or s != BASELINES[1]]  # a random pick has no rank correlation
        lines += [f"### {what}", "", "| algo | dataset | " + " | ".join(shown) + " |",
                  "|---|---|" + "---:|" * len(shown)]  # fmt: skip
        for algo, dataset in keys:
            cells = []
            for s in shown:
                a = cell.get((algo, dataset, s))
                if a is None:
                    cells.append("-")
                    continue
                n = a["n_spearman"] if key == "spearman" else a["n_runs"]
                sd = a[f"{key}_std"]
                cells.append("-" if n == 0 else f"{a[key]:.{digits}f} ± {sd:.{digits}f} ({n})")
            label = {"plas+dqs": "**PLAS + DQS**", "all": "**all runs**"}.get(algo, algo)
            lines.append(f"| {label} | {'' if dataset == 'all' else dataset} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["### The truth itself: true normalized scores of the checkpoints (mean over seeds)", "",
              "| algo | dataset | best checkpoint | best - worst checkpoint | standard error of one checkpoint's score |",
              "|---|---|---:|---:|---:|"]  # fmt: skip
    for a, d in keys:
        if a not in ("all", "plas+dqs"):
            c = cell[(a, d, BASELINES[0])]
            lines.append(f"| {a} | {d} | {c['best_score']:.1f} | {c['score_range']:.1f} | {c['truth_se']:.1f} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------- main
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", type=Path, default=Path("/tmp/ope_bench"))
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "ope")
    p.add_argument("--algos", nargs="+", default=list(ALGOS))
    p.add_argument("--datasets", nargs="+", default=[HOPPER, PENDULUM])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=3000, help="gradient steps per run (PLAS: of the TD3 stage)")
    p.add_argument("--dqs-steps", type=int, default=None, help="gradient steps of the DQS runs (default --steps)")
    p.add_argument("--eval-freq", type=int, default=500, help="a checkpoint and 10 evaluation rollouts every N steps")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--fraction", nargs="+", default=[f"{HOPPER}=0.05", f"{PENDULUM}=0.2"],
                   help="DATASET=F: validation fraction of whole episodes per dataset (--ope-fraction)")  # fmt: skip
    p.add_argument("--callback-fqe-steps", type=int, default=1, help="--ope-fqe-steps of the runs (final model only)")
    p.add_argument("--fqe-steps", type=int, default=1500, help="FQE steps per checkpoint (after the Monte-Carlo start)")
    p.add_argument("--fqe-mc-steps", type=int, default=500)
    p.add_argument("--fqe-net-arch", type=int, nargs="+", default=[64, 64])
    p.add_argument("--fqe-max-transitions", type=int, default=5_000, help="FQE fits on a random subset this large")
    p.add_argument("--dqs-candidates", type=int, default=10)
    p.add_argument("--dqs-batch-size", type=int, default=64)
    p.add_argument("--pendulum-sac-steps", type=int, default=8000)
    p.add_argument("--pendulum-per-policy", type=int, default=2000, help="env steps per behaviour policy (5 policies)")
    p.add_argument("--pendulum-cvae-steps", type=int, default=5000)
    p.add_argument(
        "--cvae-steps", type=int, default=10_000, help="PLAS CVAE steps on the other datasets (default: config)"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--job", default=None, help=argparse.SUPPRESS)
    if len(sys.argv) > 2 and sys.argv[1] == "--train":  # a job's training process (train_cli)
        import torch

        torch.set_num_threads(1)
        sys.exit(train_cli(int(sys.argv[2]), sys.argv[3:]))
    args = p.parse_args()

    if args.job is not None:
        one_job(json.loads(args.job))
        return

    t_start = time.perf_counter()
    args.workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, MINARI_DATASETS_PATH=str(args.workdir / "minari"),
               SB3_LATENT_CVAE_CACHE=str(args.workdir / "cvae_cache"), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               OMP_WAIT_POLICY="PASSIVE")  # fmt: skip
    os.environ.update(env)
    timings: dict[str, Any] = {}
    if PENDULUM in args.datasets:
        t0 = time.perf_counter()
        timings["pendulum_dataset"] = make_pendulum(args.workdir, args.pendulum_sac_steps, args.pendulum_per_policy)
        timings["pendulum_dataset_s"] = time.perf_counter() - t0
        print("pendulum dataset:", timings["pendulum_dataset"], flush=True)
    fractions = {d: float(f) for d, f in (x.rsplit("=", 1) for x in args.fraction)}

    specs = []
    for dataset in args.datasets:
        for algo in args.algos:
            for seed in args.seeds:
                logs = job_dir(args.workdir, algo, dataset, seed)
                logs.mkdir(parents=True, exist_ok=True)
                steps = args.dqs_steps or args.steps if algo == "dqs" else args.steps
                specs.append({"algo": algo, "dataset": dataset, "seed": seed, "steps": steps, "logs": str(logs),
                              "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes,
                              "fraction": float(fractions.get(dataset, 0.1)),
                              "callback_fqe_steps": args.callback_fqe_steps, "fqe_steps": args.fqe_steps,
                              "fqe_mc_steps": args.fqe_mc_steps, "fqe_net_arch": args.fqe_net_arch,
                              "fqe_max_transitions": args.fqe_max_transitions,
                              "hyperparams": run_hyperparams(algo, dataset, args)})  # fmt: skip
    # longest first (DQS), and a PLAS seed > first only after the first one made the dataset's CVAE
    cost = {"dqs": 0, "plas": 1, "bc": 2}
    pending = sorted(specs, key=lambda s: (cost.get(s["algo"], 3), s["dataset"], s["seed"]))
    first_plas = {
        d: next((s for s in pending if s["algo"] == "plas" and s["dataset"] == d), None) for d in args.datasets
    }
    done: set[str] = set()
    running: dict[str, tuple[subprocess.Popen, float]] = {}
    job_s: dict[str, float] = {}

    def ready(s: dict[str, Any]) -> bool:
        first = first_plas.get(s["dataset"])
        return s["algo"] != "plas" or first is None or s is first or first["logs"] in done

    while pending or running:
        while len(running) < args.workers:
            nxt = next((s for s in pending if ready(s)), None)
            if nxt is None:
                break
            pending.remove(nxt)
            if (Path(nxt["logs"]) / "ope_rows.json").is_file():  # trained and judged in an earlier session
                done.add(nxt["logs"])
                continue
            print(
                f"[{time.perf_counter() - t_start:6.0f} s] start {nxt['algo']} {nxt['dataset']} seed {nxt['seed']}",
                flush=True,
            )
            proc = subprocess.Popen([sys.executable, __file__, "--job", json.dumps(nxt)], env=env)
            running[nxt["logs"]] = (proc, time.perf_counter())
        time.sleep(1.0)
        for logs, (proc, t0) in list(running.items()):
            if proc.poll() is not None:
                del running[logs]
                if proc.returncode != 0:
                    raise SystemExit(f"job {logs} failed (exit {proc.returncode}); see {logs}/train.log")
                done.add(logs)
                job_s[logs] = time.perf_counter() - t0
                print(f"[{time.perf_counter() - t_start:6.0f} s] done {logs} in {job_s[logs]:.0f} s", flush=True)
    wall = time.perf_counter() - t_start
    timing_file = args.workdir / "sessions.json"
    sessions = json.loads(timing_file.read_text()) if timing_file.is_file() else []
    if job_s or not sessions:  # a session that trained or judged something (a rerun only rebuilds the tables)
        sessions.append(
            {"wall_s": wall, "jobs_run": len(job_s), "ended": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
        )
        timing_file.write_text(json.dumps(sessions, indent=1))
    wall = float(sum(x["wall_s"] for x in sessions))

    jobs = [json.loads((Path(s["logs"]) / "ope_rows.json").read_text()) for s in specs]
    metrics = [m for job in jobs for m in run_metrics(job)]
    agg = aggregate(metrics)
    command = "python benchmarks/bench_ope.py " + " ".join(sys.argv[1:])
    settings = {
        "title": "# OPE validated where the truth is known: checkpoint ranking and selection",
        "description": (
            f"Runs: {', '.join(args.algos)} on {', '.join(args.datasets)}, seeds {args.seeds}; {args.steps} gradient steps "
            f"(DQS {args.dqs_steps or args.steps}, N = {args.dqs_candidates} candidates, batch {args.dqs_batch_size}; "
            f"PLAS's CVAE {args.cvae_steps} steps, on {PENDULUM} {args.pendulum_cvae_steps} steps of a 256-256 one), "
            f"a checkpoint and {args.eval_episodes} evaluation rollouts every {args.eval_freq} steps, `--ope` "
            f"(validation fractions {fractions}; its in-training OPE callback cut to the final model, see `train_cli`). "
            f"Per checkpoint: `ope_run` with FQE {args.fqe_net_arch} x 2 critics, {args.fqe_mc_steps} Monte-Carlo start "
            f"steps + {args.fqe_steps} FQE steps on a random {args.fqe_max_transitions}-transition subset of all "
            "transitions (fit all) or of the training split (fit train); value read at the validation episodes' "
            "initial states. True return: mean of the checkpoint step's evaluation rollouts. "
            f"Wall time {wall:.0f} s ({wall / 60:.1f} min, dataset recording included; {len(sessions)} session(s)) on "
            f"{args.workers} worker processes, one torch thread each, on a 2-core CPU shared with other work."
        ),
        "command": command,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ope_validation.md").write_text(markdown(agg, settings))
    from sb3_latent.analysis.tables import write_csv

    write_csv(metrics, args.out / "ope_validation.csv")
    write_csv(agg, args.out / "ope_validation_summary.csv")
    per_job = [{"algo": j["spec"]["algo"], "dataset": j["spec"]["dataset"], "seed": j["spec"]["seed"],
                "run_dir": j["run_dir"], **j["timings"], "job_s": job_s.get(j["spec"]["logs"])} for j in jobs]  # fmt: skip
    checkpoints = [{k: r.get(k) for k in ("run_dir", "algo", "dataset", "model", "step", "fqe_fit", "fqe_value",
                                          "fqe_value_low", "fqe_value_high", "fqe_converged", "td_error", "q_initial", "action_distance", "eval_score")}
                   for j in jobs for r in j["rows"]]  # fmt: skip
    (args.out / "ope_validation.json").write_text(json.dumps(
        {"settings": {**vars(args), "workdir": str(args.workdir), "out": str(args.out), "command": command},
         "wall_s": wall, "sessions": sessions, "timings": timings, "jobs": per_job, "summary": agg, "per_run": metrics,
         "checkpoints": checkpoints}, indent=1, default=str))  # fmt: skip
    print((args.out / "ope_validation.md").read_text())
    print(f"wall time {wall:.0f} s")


if __name__ == "__main__":
    main()
