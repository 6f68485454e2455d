"""Our FQE beside d3rlpy's, on the same checkpoints, against their true returns.

    python benchmarks/bench_ope_d3rlpy.py --workdir /tmp/ope_d3rlpy --out benchmarks/results/ope/d3rlpy_fqe.md

The runs, their checkpoints, our FQE and the true returns are ``ope_train_runs.py``'s (the
protocol of the first ``bench_ope.py``): ``sb3-latent train --ope`` runs of BC and PLAS on the bundled
``sb3-latent/hopper/mixed-v0`` with a checkpoint and ``--eval-episodes`` evaluation rollouts every
``--eval-freq`` steps (:func:`ope_train_runs.one_job`, FQE fitted on all transitions only), the truth
from the run's ``evaluations.npz`` (:func:`ope_train_runs.truth`), Spearman's rho
(:func:`sb3_latent.ope.validation.spearman`).

Then, per checkpoint, d3rlpy's own FQE (``d3rlpy.ope.FQE``, d3rlpy 2.x) of the same policy: d3rlpy
evaluates a d3rlpy algorithm, so the checkpoint goes in through :class:`D3rlpyPolicy`, which gives
FQE what it reads (``predict`` on raw observations for the evaluator, ``impl.predict_best_action``
on the next observations of every batch; the policy is :func:`sb3_latent.ope.policy_fn_of`, as our
FQE uses, so both evaluate the same env actions). d3rlpy fits on every transition of the dataset
(:func:`sb3_latent.peers.d3rlpy_data.to_mdp_dataset`, our transitions one for one) with its default
FQE settings (256-256 critic, Adam 1e-4, batch 100, one critic, hard target update every 100 steps,
no scalers, so rewards and values in env units) except ``gamma`` (the model's, as ours) and the
number of gradient steps (``--d3rlpy-steps``, default our Monte-Carlo start + FQE steps). Its value
is ``d3rlpy.metrics.InitialStateValueEstimationEvaluator`` on the run's validation episodes: the
mean of ``Q(s0, pi(s0))`` at their initial states, where our FQE value is read too.

Per checkpoint: the true return, our FQE value (discounted, at the episode starts), d3rlpy's FQE
value. Per run: Spearman of each estimate with the true return, Pearson between the
two discounted values, regret@1 (true normalized score of the run's best checkpoint minus that of
the one the estimate picks). Each run is one process (training, then both FQEs), ``--workers`` at a
time; a finished run is skipped when the script is run again (its rows are kept in ``--workdir``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ope_train_runs  # noqa: E402  (the runs, their checkpoints and their truth)

from sb3_latent.ope.validation import spearman  # noqa: E402

HOPPER = ope_train_runs.HOPPER
D3RLPY_ROWS = "d3rlpy_fqe_rows.json"


# --------------------------------------------------------------------------------------- the adapter
class _PolicyImpl:
    """The part of a d3rlpy algorithm's ``impl`` that FQE's update calls: the action at a batch of next observations."""

    def __init__(self, policy_fn: Callable[[np.ndarray], np.ndarray]):
        self.policy_fn = policy_fn

    def predict_best_action(self, x: Any) -> Any:
        import torch as th

        actions = np.asarray(self.policy_fn(x.detach().cpu().numpy()), dtype=np.float32)
        return th.as_tensor(actions, device=x.device)


class D3rlpyPolicy:
    """An SB3 / sb3-latent policy as the algorithm d3rlpy's ``FQE(algo=...)`` evaluates.

    FQE reads ``algo.impl`` (built, so truthy; its ``predict_best_action`` on the torch batch of
    next observations, which FQE gives unscaled when it has no observation scaler) and
    ``algo.predict`` (numpy observations -> numpy env actions, for the initial-state evaluator).
    No scalers: observations, actions and rewards in the dataset's (env) units.

    :param policy_fn: observations (B, obs_dim) -> env actions (B, act_dim), e.g. ``policy_fn_of(model, env)``.
    """

    observation_scaler = None
    action_scaler = None
    reward_scaler = None

    def __init__(self, policy_fn: Callable[[np.ndarray], np.ndarray]):
        self.policy_fn = policy_fn
        self.impl = _PolicyImpl(policy_fn)

    def predict(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.policy_fn(np.asarray(x, dtype=np.float32)), dtype=np.float32)

    def sample_action(self, x: np.ndarray) -> np.ndarray:
        return self.predict(x)


def _quiet_d3rlpy() -> Any:
    import logging

    import d3rlpy
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    return d3rlpy


def d3rlpy_fqe_run(run_dir: str | Path, n_steps: int, seed: int = 0) -> list[dict[str, Any]]:
    """d3rlpy's FQE value of every checkpoint of ``run_dir`` at its validation episodes' initial states."""
    import torch as th

    from sb3_latent import checkpoints as ckpt
    from sb3_latent.data import load
    from sb3_latent.ope import policy_fn_of, read_split, split_episodes
    from sb3_latent.peers.d3rlpy_data import to_mdp_dataset
    from sb3_latent.zoo.registry import get_algo
    from sb3_latent.zoo.runs import CHECKPOINT_DIR, load_run, run_env

    d3rlpy = _quiet_d3rlpy()
    from d3rlpy.logging import NoopAdapterFactory
    from d3rlpy.metrics import InitialStateValueEstimationEvaluator
    from d3rlpy.ope import FQE, FQEConfig

    th.set_num_threads(1)
    loaded = load_run(run_dir, device="cpu")
    spec = get_algo(loaded.algo)
    data = load(loaded.dataset)  # env reward units
    _, validation, _ = split_episodes(data, validation_episodes=read_split(loaded.run_dir)["validation_episodes"])
    dataset = to_mdp_dataset(data)
    initial_states = InitialStateValueEstimationEvaluator(to_mdp_dataset(validation).episodes)
    env_kwargs = dict(loaded.hyperparams.get("env_kwargs") or {})
    rows = []
    for step, path in ckpt.checkpoints(loaded.run_dir / CHECKPOINT_DIR):
        t0 = time.perf_counter()
        model, env = spec.load(path, run_env(loaded.saved_args, **env_kwargs), loaded.run_dir, loaded.hyperparams,
                               device="cpu")  # fmt: skip
        d3rlpy.seed(seed)
        fqe = FQE(algo=D3rlpyPolicy(policy_fn_of(model, env)), config=FQEConfig(gamma=float(model.gamma)), device=False)
        fqe.fit(dataset, n_steps=n_steps, n_steps_per_epoch=n_steps, logger_adapter=NoopAdapterFactory(),
                show_progress=False)  # fmt: skip
        rows.append({"step": int(step), "d3rlpy_fqe_value": float(initial_states(fqe, dataset)),
                     "d3rlpy_s": time.perf_counter() - t0})  # fmt: skip
    return rows


def one_run(spec: dict[str, Any]) -> None:
    """One run in this process: ope_train_runs' job (train, our FQE on all transitions), then d3rlpy's FQE."""
    logs = Path(spec["logs"])
    out = logs / D3RLPY_ROWS
    if out.is_file():
        return
    t0 = time.perf_counter()
    ope_train_runs.one_job(spec)
    ours_s = time.perf_counter() - t0
    job = json.loads((logs / "ope_rows.json").read_text())
    t0 = time.perf_counter()
    rows = d3rlpy_fqe_run(job["run_dir"], spec["d3rlpy_steps"], seed=spec["seed"])
    result = {"rows": rows, "d3rlpy_total_s": time.perf_counter() - t0, "job_s": ours_s}
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, out)


# --------------------------------------------------------------------------------------- metrics
def pearson(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def regret(estimate: np.ndarray, scores: np.ndarray) -> float:
    """True normalized score of the best checkpoint minus that of the one ``estimate`` ranks first."""
    return float(scores.max() - scores[int(np.argmax(estimate))])


ESTIMATES = {"ours_value": "our FQE value", "d3rlpy_value": "d3rlpy FQE value"}


def run_table(spec: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per checkpoint rows and the run's summary (Spearman, Pearson, regret@1) of one finished run."""
    logs = Path(spec["logs"])
    job = json.loads((logs / "ope_rows.json").read_text())
    theirs = json.loads((logs / D3RLPY_ROWS).read_text())
    true = ope_train_runs.truth(Path(job["run_dir"]))
    ours = {r["step"]: r for r in job["rows"] if r["model"] == "checkpoint" and r["fqe_fit"] == "all"}
    d3 = {r["step"]: r for r in theirs["rows"]}
    steps = sorted(s for s in ours if s in d3 and s in true)
    rows = [{"algo": spec["algo"], "seed": spec["seed"], "step": s, "true_return": true[s][0], "true_score": true[s][1],
             "true_score_se": true[s][2], "ours_value": float(ours[s]["fqe_value"]),
             "d3rlpy_value": d3[s]["d3rlpy_fqe_value"],
             "d3rlpy_s": d3[s]["d3rlpy_s"]} for s in steps]  # fmt: skip
    col = lambda k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    returns, scores = col("true_return"), col("true_score")
    summary: dict[str, Any] = {"algo": spec["algo"], "seed": spec["seed"], "n_checkpoints": len(steps),
                               "best_step": steps[int(np.argmax(scores))], "best_score": float(scores.max()),
                               "pearson_ours_d3rlpy": pearson(col("ours_value"), col("d3rlpy_value")),
                               "job_s": theirs["job_s"], "d3rlpy_total_s": theirs["d3rlpy_total_s"],
                               "ended": (logs / D3RLPY_ROWS).stat().st_mtime}  # fmt: skip
    for key in ESTIMATES:
        summary[f"spearman_{key}"] = spearman(col(key), returns)
        summary[f"regret_{key}"] = regret(col(key), scores)
        summary[f"pick_{key}"] = steps[int(np.argmax(col(key)))]
    summary["spearman_step"] = spearman(np.array(steps, float), returns)
    summary["regret_step"] = float(scores.max() - scores[-1])  # the last checkpoint
    return rows, summary


def _f(x: float, digits: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


def markdown(rows: list[dict[str, Any]], summaries: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    lines = ["# Our FQE beside d3rlpy's FQE: the same checkpoints, the same policies' actions", "",
             "```bash", settings["command"], "```", "", settings["description"], "",
             "### Per run: rank correlation with the true return, and regret@1", "",
             "| run | checkpoints | best (step: score) | Spearman, our FQE value | "
             "Spearman, d3rlpy FQE value | Spearman, training step | Pearson, our vs d3rlpy value | "
             "regret@1, our FQE value | regret@1, d3rlpy FQE value | regret@1, last checkpoint |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for s in summaries:
        lines.append(
            f"| {s['algo']} seed {s['seed']} | {s['n_checkpoints']} | {s['best_step']}: {s['best_score']:.1f} | "
            f"{_f(s['spearman_ours_value'])} | {_f(s['spearman_d3rlpy_value'])} | "
            f"{_f(s['spearman_step'])} | {_f(s['pearson_ours_d3rlpy'])} | {_f(s['regret_ours_value'])} | "
            f"{_f(s['regret_d3rlpy_value'])} | {_f(s['regret_step'])} |"
        )
    mean = lambda k: float(np.nanmean([s[k] for s in summaries]))  # noqa: E731
    lines.append(
        f"| **mean over runs** | | | {_f(mean('spearman_ours_value'))} | "
        f"{_f(mean('spearman_d3rlpy_value'))} | {_f(mean('spearman_step'))} | {_f(mean('pearson_ours_d3rlpy'))} | "
        f"{_f(mean('regret_ours_value'))} | {_f(mean('regret_d3rlpy_value'))} | {_f(mean('regret_step'))} |"
    )
    col = lambda k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    lines += ["", f"Pooled over all {len(rows)} checkpoints (runs mixed): Spearman with the true return: our FQE value "
              f"{_f(spearman(col('ours_value'), col('true_return')))}, d3rlpy FQE value "
              f"{_f(spearman(col('d3rlpy_value'), col('true_return')))}; Pearson between the two values "
              f"{_f(pearson(col('ours_value'), col('d3rlpy_value')))}.", "",
              "### Per checkpoint (env reward units; values discounted at gamma 0.99, true returns undiscounted)", "",
              "| run | step | true return | true score (± SE) | our FQE value | d3rlpy FQE value | "
              "d3rlpy FQE s |", "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['algo']} seed {r['seed']} | {r['step']} | {r['true_return']:.1f} | {r['true_score']:.1f} ± "
            f"{r['true_score_se']:.1f} | {r['ours_value']:.1f} | {r['d3rlpy_value']:.2f} | "
            f"{r['d3rlpy_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------- main
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", type=Path, default=Path("/tmp/ope_d3rlpy"))
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "ope" / "d3rlpy_fqe.md")
    p.add_argument("--algos", nargs="+", default=["bc", "plas"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="about 12 min per run (two at a time) on a loaded 2-core CPU, half of it d3rlpy's FQE")
    p.add_argument("--steps", type=int, default=2000, help="gradient steps per run (PLAS: of the TD3 stage)")
    p.add_argument("--eval-freq", type=int, default=400, help="a checkpoint and the evaluation rollouts every N steps")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--fraction", type=float, default=0.05, help="validation fraction of whole episodes (--ope-fraction)")
    p.add_argument("--fqe-steps", type=int, default=1500, help="our FQE steps per checkpoint (after the Monte-Carlo start)")
    p.add_argument("--fqe-mc-steps", type=int, default=500)
    p.add_argument("--fqe-net-arch", type=int, nargs="+", default=[64, 64])
    p.add_argument("--fqe-max-transitions", type=int, default=5_000, help="our FQE fits on a random subset this large")
    p.add_argument("--d3rlpy-steps", type=int, default=None, help="d3rlpy FQE steps (default: --fqe-mc-steps + --fqe-steps)")
    p.add_argument("--cvae-steps", type=int, default=5_000, help="PLAS's CVAE steps")
    p.add_argument("--dqs-candidates", type=int, default=10)
    p.add_argument("--dqs-batch-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--job", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.job is not None:
        one_run(json.loads(args.job))
        return
    d3rlpy_steps = args.d3rlpy_steps or args.fqe_mc_steps + args.fqe_steps
    args.pendulum_cvae_steps = None  # ope_train_runs.run_hyperparams reads it (Pendulum only)

    t_start = time.perf_counter()
    args.workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, MINARI_DATASETS_PATH=str(args.workdir / "minari"),
               SB3_LATENT_CVAE_CACHE=str(args.workdir / "cvae_cache"), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               OMP_WAIT_POLICY="PASSIVE")  # fmt: skip
    specs = []
    for algo in args.algos:
        for seed in args.seeds:
            logs = ope_train_runs.job_dir(args.workdir, algo, HOPPER, seed)
            logs.mkdir(parents=True, exist_ok=True)
            specs.append({"algo": algo, "dataset": HOPPER, "seed": seed, "steps": args.steps, "logs": str(logs),
                          "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes, "fraction": args.fraction,
                          "callback_fqe_steps": 1, "fqe_steps": args.fqe_steps, "fqe_mc_steps": args.fqe_mc_steps,
                          "fqe_net_arch": args.fqe_net_arch, "fqe_max_transitions": args.fqe_max_transitions,
                          "hyperparams": ope_train_runs.run_hyperparams(algo, HOPPER, args), "fits": ["all"],
                          "d3rlpy_steps": d3rlpy_steps})  # fmt: skip
    # the first PLAS run trains the CVAE the other PLAS seeds reuse (SB3_LATENT_CVAE_CACHE): no other starts before it ends
    first = {a: next(s for s in specs if s["algo"] == a) for a in args.algos}
    pending = sorted(specs, key=lambda s: (s["seed"], s["algo"] != "plas"))
    running: dict[str, subprocess.Popen] = {}
    done: set[str] = set()
    while pending or running:
        while len(running) < args.workers:
            nxt = next((s for s in pending if s["algo"] != "plas" or s is first["plas"] or first["plas"]["logs"] in done),
                       None)  # fmt: skip
            if nxt is None:
                break
            pending.remove(nxt)
            print(f"[{time.perf_counter() - t_start:5.0f} s] start {nxt['algo']} seed {nxt['seed']}", flush=True)
            running[nxt["logs"]] = subprocess.Popen([sys.executable, __file__, "--job", json.dumps(nxt)], env=env)
        time.sleep(1.0)
        for logs, proc in list(running.items()):
            if proc.poll() is not None:
                del running[logs]
                if proc.returncode != 0:
                    raise SystemExit(f"run {logs} failed (exit {proc.returncode}); see {logs}/train.log")
                done.add(logs)
                print(f"[{time.perf_counter() - t_start:5.0f} s] done {logs}", flush=True)
    session = time.perf_counter() - t_start

    tables = [run_table(s) for s in specs]
    rows = [r for t in tables for r in t[0]]
    summaries = [t[1] for t in tables]
    # end to end, from the runs' own records (whatever the sessions): first start to last end
    wall = max(s["ended"] for s in summaries) - min(s["ended"] - s["job_s"] - s["d3rlpy_total_s"] for s in summaries)
    per_run = ", ".join(f"{s['algo']} seed {s['seed']} {s['job_s']:.0f} + {s['d3rlpy_total_s']:.0f} s" for s in summaries)
    command = "python benchmarks/bench_ope_d3rlpy.py " + " ".join(sys.argv[1:])
    description = (
        f"Runs: {', '.join(args.algos)} on {HOPPER}, seeds {args.seeds}, {args.steps} gradient steps (PLAS: TD3 stage, "
        f"its CVAE {args.cvae_steps} steps), a checkpoint and {args.eval_episodes} evaluation rollouts (the true return) "
        f"every {args.eval_freq} steps, `--ope --ope-fraction {args.fraction}` (the validation episodes whose initial "
        f"states both FQEs are read at). Our FQE (`sb3_latent.ope`, via `ope_train_runs.one_job`): {args.fqe_net_arch} x 2 "
        f"critics, {args.fqe_mc_steps} Monte-Carlo start steps + {args.fqe_steps} FQE steps, batch 256, on a random "
        f"{args.fqe_max_transitions}-transition subset of all transitions. d3rlpy's (`d3rlpy.ope.FQE`, d3rlpy "
        f"{_quiet_d3rlpy().__version__}): its defaults (256-256 critic, Adam 1e-4, batch 100, 1 critic, hard target "
        f"update every 100 steps, no scalers) with gamma 0.99 and {d3rlpy_steps} steps from scratch, on all "
        f"transitions; its value: `InitialStateValueEstimationEvaluator` on the validation episodes. regret@1 in "
        f"normalized score points. Wall time {wall:.0f} s ({wall / 60:.1f} min) end to end, the first run's start to "
        f"the last one's end, with {args.workers} worker processes, one torch thread each, on a 2-core CPU shared "
        f"with other jobs; per run, training + our FQE, then d3rlpy's FQE: {per_run}."
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(markdown(rows, summaries, {"command": command, "description": description}))
    args.out.with_suffix(".json").write_text(json.dumps(
        {"command": command, "wall_s": wall, "session_s": session, "settings": {k: str(v) for k, v in vars(args).items()},
         "summaries": summaries, "checkpoints": rows}, indent=1))  # fmt: skip
    print(args.out.read_text())
    print(f"wall time {wall:.0f} s")


if __name__ == "__main__":
    main()
