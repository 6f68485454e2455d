"""Kill-anywhere benchmark: SIGKILL `sb3-latent train` runs at random moments, resume each, count what was lost.

For every algorithm, one run of N gradient steps on the bundled dataset is SIGKILLed KILLS times
and resumed with `--resume` after each kill, then resumed to the end. A quarter of the kills land
*during* a checkpoint save: the child holds its checkpoint's temporary file open (the write done,
the rename not yet) until it is killed. The others land after a random delay (startup, training,
evaluation or saving alike). Per algorithm the table reports:

- recovered: the run finished (summary.json, n_timesteps == N);
- steps lost: per kill, the gradient steps the last progress.csv row had reached minus the
  checkpoint the resume started from (at most one checkpoint interval, FREQ);
- duplicated evaluations: evaluations.npz timesteps seen twice (must be 0); missing ones too;
- corrupted files met: checkpoints that did not open as whole SB3 zips when resuming.

    python benchmarks/bench_kill_anywhere.py --kills 20 --out benchmarks/results/kill_anywhere.md
    python benchmarks/bench_kill_anywhere.py --algos td3bc iql --merge   # add rows to the table
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sb3_latent.checkpoints import checkpoints, is_valid_checkpoint

#: label -> (--algo, extra --hyperparams): small networks, so a run is a few minutes of CPU
ALGOS: dict[str, tuple[str, list[str]]] = {
    "bc": ("bc", []),
    "td3": ("td3", []),
    "td3bc": ("td3bc", []),
    "iql": ("iql", []),
    "sac": ("sac", []),
    "ddpg": ("ddpg", []),
    "plas": ("plas", ["cvae_n_timesteps:500", "cvae_hidden_sizes:[64,64]"]),
    "plas_reference": ("plas", ["variant:reference", "cvae_n_timesteps:500", "cvae_hidden_sizes:[64,64]"]),
    "plas_p": ("plas_p", ["cvae_n_timesteps:500", "cvae_hidden_sizes:[64,64]"]),
    "dqs": ("dqs", ["n_action_candidates:4"]),
    "diffusion_ql": ("diffusion_ql", ["n_action_candidates:4"]),
    "diffusion_bc": ("diffusion_bc", ["n_action_candidates:4"]),
}
#: label -> (gradient steps, checkpoint/eval interval): a run outlasts its kills (about 20 s of training per 1,000 steps of DQS)
BUDGETS: dict[str, tuple[int, int]] = {
    "bc": (30_000, 1_000), "td3": (30_000, 1_000), "sac": (8_000, 400), "ddpg": (25_000, 1_000),
    "td3bc": (30_000, 1_000), "iql": (20_000, 1_000),
    "plas": (10_000, 500), "plas_reference": (10_000, 500), "plas_p": (10_000, 500),
    "dqs": (4_000, 200), "diffusion_ql": (4_000, 200), "diffusion_bc": (6_000, 300),
}  # fmt: skip
#: the child's os.fsync: before a checkpoint's temporary file is renamed, mark it and wait to be killed
HOLD_SAVE = """
import os, sys, time
real_fsync = os.fsync
def fsync(fd):
    name = os.readlink(f"/proc/self/fd/{fd}")
    if "rl_model_" in name and name.endswith(".tmp"):
        open(os.environ["SAVE_MARKER"], "w").write(name)
        time.sleep(600)
    real_fsync(fd)
os.fsync = fsync
from sb3_latent.cli import main
sys.exit(main(sys.argv[1:]))
"""


def train_args(label: str, n: int, freq: int, log_dir: Path) -> list[str]:
    algo, extra = ALGOS[label]
    diffusion = algo in ("dqs", "diffusion_ql", "diffusion_bc")
    nets = "dict(net_arch=[64,64], critic_net_arch=[64,64])" if diffusion else "dict(net_arch=[64,64])"
    return ["train", "--algo", algo, "--dataset", "sb3-latent/hopper/mixed-v0", "--n-timesteps", str(n),
            "--eval-freq", str(freq), "--eval-episodes", "1", "--no-progress", "-f", str(log_dir),
            "--hyperparams", "batch_size:64", f"policy_kwargs:{nets}", *extra]  # fmt: skip


def last_logged_step(run: Path) -> int:
    path = run / "progress.csv"
    if not path.is_file():
        return 0
    with open(path, newline="") as f:
        steps = [int(float(r["time/total_timesteps"])) for r in csv.DictReader(f) if r.get("time/total_timesteps")]
    return max(steps, default=0)


def run_one(label: str, n: int, freq: int, kills: int, rng: random.Random, work: Path) -> dict:
    log_dir = work / label
    args = train_args(label, n, freq, log_dir)
    algo = ALGOS[label][0]
    run = log_dir / algo / "sb3-latent-hopper-mixed-v0_1"
    lost, corrupted, during_save, t0 = [], 0, 0, time.perf_counter()
    failures: list[list[str]] = []
    for i in range(kills):
        hold = i % 4 == 3
        marker = work / f"{label}_{i}.saving"
        env = {**os.environ, "OMP_NUM_THREADS": "1", "SAVE_MARKER": str(marker)}
        head = [sys.executable, "-c", HOLD_SAVE] if hold else [sys.executable, "-m", "sb3_latent"]
        resume = ["--resume"] if run.exists() else []
        corrupted += sum(not is_valid_checkpoint(p) for _, p in checkpoints(run / "checkpoints")) if run.exists() else 0
        proc = subprocess.Popen([*head, *args, *resume], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)  # fmt: skip
        deadline = time.monotonic() + (120 if hold else rng.uniform(2.0, 10.0))
        while time.monotonic() < deadline and proc.poll() is None and not (hold and marker.exists()):
            time.sleep(0.05)
        if proc.poll() is not None:  # ended before the kill: done, or failed (then say why)
            out = proc.communicate()[0]
            if proc.returncode != 0:
                failures.append(out.strip().splitlines()[-1:])
            break
        during_save += int(hold and marker.exists())
        reached = last_logged_step(run)
        proc.send_signal(signal.SIGKILL)
        out = proc.communicate(timeout=60)[0]
        start = re.search(r"from rl_model_(\d+)_steps\.zip", out)
        started_at = int(start.group(1)) if start else 0
        # what the next resume starts from: the newest valid checkpoint now on disk
        valid = [s for s, p in checkpoints(run / "checkpoints") if is_valid_checkpoint(p)] if run.exists() else []
        resume_from = max(valid, default=0)
        lost.append(max(0, max(reached, started_at) - resume_from))
    if run.exists():
        corrupted += sum(not is_valid_checkpoint(p) for _, p in checkpoints(run / "checkpoints"))
    final = subprocess.run([sys.executable, "-m", "sb3_latent", *args, *(["--resume"] if run.exists() else [])],
                           env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True)  # fmt: skip
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
    steps: list[int] = []
    if (run / "evaluations.npz").is_file():
        with np.load(run / "evaluations.npz") as ev:
            steps = [int(t) for t in ev["timesteps"]]
    expected = list(range(freq, n + 1, freq))
    return {
        "algo": label,
        "kills": len(lost),
        "during_save": during_save,
        "recovered": not failures and final.returncode == 0 and summary.get("n_timesteps") == n,
        "max_steps_lost": max(lost, default=0),
        "mean_steps_lost": float(np.mean(lost)) if lost else 0.0,
        "duplicated_evaluations": len(steps) - len(set(steps)),
        "missing_evaluations": len(set(expected) - set(steps)),
        "corrupted_files": corrupted,
        "wall_s": time.perf_counter() - t0,
        "error": failures or ("" if final.returncode == 0 else final.stderr.strip().splitlines()[-1:]),
    }


def to_markdown(rows: list[dict], kills: int) -> str:
    lines = [
        f"Each run: N gradient steps, a checkpoint and an evaluation every F; up to {kills} SIGKILLs 2-10 s into "
        "each attempt, every fourth one while a checkpoint is being written; resumed with `--resume` after each.",
        "",
        "| algorithm | N / F | kills | during a save | recovered | steps lost (max / mean) | duplicated evals | missing evals | corrupted files | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['algo']} | {r['n']} / {r['freq']} | {r['kills']} | {r['during_save']} | {'yes' if r['recovered'] else 'NO'} | "
            f"{r['max_steps_lost']} / {r['mean_steps_lost']:.0f} | {r['duplicated_evaluations']} | "
            f"{r['missing_evaluations']} | {r['corrupted_files']} | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--n-timesteps", type=int, default=None, help="default: BUDGETS per algorithm")
    p.add_argument("--freq", type=int, default=None, help="default: BUDGETS per algorithm")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/kill_anywhere.md")
    p.add_argument("--merge", action="store_true", help="keep the other algorithms' rows of OUT's .json, replace these")
    args = p.parse_args()
    rng = random.Random(args.seed)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label in args.algos:
            n, freq = args.n_timesteps or BUDGETS[label][0], args.freq or BUDGETS[label][1]
            rows.append({**run_one(label, n, freq, args.kills, rng, Path(tmp)), "n": n, "freq": freq})
            print(json.dumps(rows[-1]), flush=True)
    json_path = Path(args.out).with_suffix(".json")
    if args.merge and json_path.exists():  # one table from runs made at different times, each row whole
        fresh = {r["algo"] for r in rows}
        rows = [r for r in json.loads(json_path.read_text()) if r["algo"] not in fresh] + rows
        rows.sort(key=lambda r: list(ALGOS).index(r["algo"]) if r["algo"] in ALGOS else len(ALGOS))
    table = to_markdown(rows, args.kills)
    print(table)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(table)
    json_path.write_text(json.dumps(rows, indent=1))
    return 0 if all(r["recovered"] and r["duplicated_evaluations"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
