"""The training runs of ``benchmarks/bench_ope_d3rlpy.py``: ``sb3-latent train --ope`` runs, their checkpoints judged.

Each job trains one run (its in-training OPE callback cut to the final model, see :func:`train_cli`)
in a child process, then judges every checkpoint with ``sb3_latent.analysis.ope.ope_run`` in its own
process, and writes the rows as ``ope_rows.json`` in the job's folder; :func:`truth` reads the true
returns back from the run's ``evaluations.npz``. (``benchmarks/bench_ope.py`` judges existing run
folders instead and measures its truth with shared seeded rollouts.)

    python benchmarks/ope_train_runs.py --train MAX_TRANSITIONS train --algo bc --dataset ...   # one run
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

PENDULUM = "bench/pendulum/mixed-v0"
HOPPER = "sb3-latent/hopper/mixed-v0"
FITS = ("all", "train")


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


def truth(run_dir: Path) -> dict[int, tuple[float, float, float]]:
    """Step -> (mean return, mean normalized score, its standard error) of the run's evaluation rollouts.

    The last evaluation counts at a step evaluated twice.
    """
    with np.load(run_dir / "evaluations.npz") as ev:
        return {int(t): (float(np.mean(r)), float(np.mean(s)), float(np.std(s, ddof=1) / np.sqrt(len(s))) if len(s) > 1 else 0.0)
                for t, r, s in zip(ev["timesteps"], ev["results"], ev["normalized_scores"], strict=True)}  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--train":  # a job's training process (train_cli)
        import torch

        torch.set_num_threads(1)
        sys.exit(train_cli(int(sys.argv[2]), sys.argv[3:]))
    raise SystemExit("usage: ope_train_runs.py --train MAX_TRANSITIONS train ARGS... (run by one_job)")
