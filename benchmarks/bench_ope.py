"""OPE validated where the truth is known: does FQE pick better models than the baselines, on pools of existing runs?

    python benchmarks/bench_ope.py --logs logs/suite logs/ablation --out benchmarks/results/ope_validation

Candidates. Every model file (``final_model.zip``, ``best_model.zip``, ``checkpoints/rl_model_*_steps.zip``)
of every finished ``sb3-latent train`` run (a folder with ``args.yml`` and ``summary.json``) under the
``--logs`` roots, pooled per dataset: algorithms, settings (a root's sub-folders, e.g.
``ablation/plas_lat1/plas``), seeds and checkpoints together. Files of the same policy (the final
model and the last checkpoint, the best model and its checkpoint: equal policy weights) count once.
A pool needs ``--min-candidates``.

Truth. Each candidate acts deterministically (``predict(deterministic=True)``, a PLAS latent decoded
by its CVAE, as the evaluation callback acts) for ``--rollouts`` N episodes from env resets seeded
0..N-1, the same start states for every candidate: the normalized score of the undiscounted return
(the dataset's reference scores, ``sb3_latent.data.normalized_score``; the raw return without them)
and the ``--gamma`` discounted return, each a mean with its standard error. N more episodes (seeds
N..2N-1) are the noise floor: the pick an independent second truth makes. A pool counts only where
its true scores spread (max - min) over ``--min-spread`` (10) times the median standard error.

Selectors, each judged on the whole pool:
- FQE: ``sb3_latent.ope.fqe_batched`` of all the pool's candidates in one batched fit at the
  estimator's defaults (gamma ``--gamma``), on all the dataset's transitions (the shared split:
  every candidate trained on all of them, so none is held out), its discounted value at all the
  dataset's episode starts, with its 95% interval; and its lower bound as a selector of its own.
- FQE with 0 steps: the same estimator's shared start alone (the behaviour's Monte-Carlo fit read at
  ``pi(s0)``), ``n_steps=0``.
- the critic's own ``Q(s0, pi(s0))`` (minimum over its critics, env units by the run's reward
  scaling) at the same starts, where the model has a critic; minus the mean action distance to the
  dataset's actions (scaled to [-1, 1]) over all transitions.
- baselines: the final model of the default run (``--default-run``, seed 0), the final model of a
  run taken at random (the mean over the pool's runs), a uniform random pick (exact expectations),
  and the noise floor; and the discounted truth itself (what an exact FQE would return: how well
  any ``--gamma`` estimate can rank by the score).

Metrics per pool, each with a 95% bootstrap interval over the candidates (``--bootstrap``
resamples, the same for every selector): Spearman with the true score (and with the discounted
truth), regret@1 and regret@3 (the best true score minus the best among the 1 or 3 picked, as a
share of the pool's true range), and for value estimates Pearson and mean absolute error against
the discounted truth and the share of candidates whose estimate lies within the truth's 95%
interval. Pooled: means over the pools that count, intervals from the same per-pool resamples,
and the paired difference of regret@1 of each baseline minus FQE's.

Caches (resume; commit them with the tables): ``OUT/candidates/<sha256>.json``, one per model file
by its content hash (its path and mtime inside): truth, cheap signals and FQE results, each
recomputed only when missing or computed with other settings; ``OUT/pools/<dataset slug>.json``:
the pool's members and what its FQE fits cost. Output: ``OUT/ope_validation.md`` (tables, command,
wall time), ``.csv`` (one row per pool and selector), ``_candidates.csv`` and ``.json``.
``--report-only`` rebuilds them from ``OUT/ope_validation.json`` alone (no models needed).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ope_tables  # noqa: E402  (the metrics per pool, pooled, and the tables)

DATASETS = (
    "bench/walker2d/medium-v0", "bench/walker2d/medium-replay-v0", "bench/walker2d/medium-expert-v0",
    "sb3-latent/hopper/mixed-v0", "bench/halfcheetah/mixed-v0",
)  # fmt: skip
#: a run's model files, in the order that names a policy found in several of them
FINAL, BEST, CHECKPOINT = "final", "best", "checkpoint"


@dataclass
class Candidate:
    """One model file of a run, loaded; ``record`` is its cache (``OUT/candidates/<sha256>.json``)."""

    path: Path
    run_dir: Path
    group: str  # the run's folder under its logs root ("td3bc", "plas_lat1/plas"), after the root's name with several
    algo: str
    seed: int
    kind: str  # FINAL, CHECKPOINT or BEST
    sha256: str
    step: int = -1
    aliases: list[str] = field(default_factory=list)
    loaded: Any = None  # sb3_latent.zoo.runs.LoadedRun
    policy: Any = None  # sb3_latent.ope.ModelPolicy
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.group} seed {self.seed} {self.kind} {self.step}"


# --------------------------------------------------------------------------------------- candidates
def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def find_runs(roots: list[Path], dataset: str, unfinished: bool) -> list[tuple[Path, Path, dict[str, Any]]]:
    """``(root, run_dir, args.yml)`` of every run on ``dataset`` under ``roots`` (finished ones unless ``unfinished``)."""
    from sb3_latent.zoo.runs import SUMMARY_FILE, read_yaml

    found = []
    for root in roots:
        for args_file in sorted(root.rglob("args.yml")):
            run = args_file.parent
            if not (run / "config.yml").is_file() or (not unfinished and not (run / SUMMARY_FILE).is_file()):
                continue
            saved = read_yaml(args_file)
            if str(saved.get("dataset")) == dataset:
                found.append((root, run, saved))
    return found


def model_files(run_dir: Path) -> list[tuple[str, Path]]:
    """The run's final model, its checkpoints by step, its best model: the files that exist."""
    from sb3_latent import checkpoints as ckpt
    from sb3_latent.zoo.runs import BEST_MODEL, CHECKPOINT_DIR, FINAL_MODEL

    files = [(FINAL, run_dir / FINAL_MODEL)] if (run_dir / FINAL_MODEL).is_file() else []
    files += [(CHECKPOINT, path) for _, path in ckpt.checkpoints(run_dir / CHECKPOINT_DIR)]
    return files + ([(BEST, run_dir / BEST_MODEL)] if (run_dir / BEST_MODEL).is_file() else [])


def policy_sha(model: Any) -> str:
    """A hash of the policy's weights: two files of one policy (saved at the same step) share it."""
    digest = hashlib.sha256()
    state = model.policy.state_dict()
    for key in sorted(state):
        digest.update(key.encode())
        digest.update(state[key].detach().cpu().numpy().tobytes())
    return digest.hexdigest()


def load_pool(dataset: str, roots: list[Path], unfinished: bool, limit: int | None = None) -> list[Candidate]:
    """Every distinct policy of the runs on ``dataset`` (the first ``limit``), loaded on the CPU (see the module docstring)."""
    from sb3_latent.ope import policy_fn_of
    from sb3_latent.zoo.runs import load_run

    pool: list[Candidate] = []
    by_file: dict[str, Candidate] = {}
    by_policy: dict[str, Candidate] = {}
    for root, run, saved in find_runs(roots, dataset, unfinished):
        folder = str(run.relative_to(root).parent)
        group = (f"{root.name}/" if len(roots) > 1 else "") + (folder if folder != "." else str(saved["algo"]))
        for kind, path in model_files(run):
            if limit is not None and len(pool) >= limit:
                return pool
            sha = file_sha256(path)
            if sha in by_file:
                by_file[sha].aliases.append(str(path))
                continue
            with contextlib.redirect_stdout(io.StringIO()):  # SB3's "Wrapping the env..." per load
                loaded = load_run(run, device="cpu", model_file=path)
            same = by_policy.get(policy_sha(loaded.model))
            if same is not None:
                same.aliases.append(str(path))
                by_file[sha] = same
                continue
            c = Candidate(path, run, group, loaded.algo, int(saved.get("seed", 0)), kind, sha,
                          step=int(loaded.model.num_timesteps), loaded=loaded)  # fmt: skip
            c.policy = policy_fn_of(loaded.model, loaded.env)
            by_file[sha] = by_policy[policy_sha(loaded.model)] = c
            pool.append(c)
    return pool


# --------------------------------------------------------------------------------------- the caches
def record_path(out: Path, c: Candidate) -> Path:
    return out / "candidates" / f"{c.sha256[:24]}.json"


def read_record(out: Path, c: Candidate) -> dict[str, Any]:
    path = record_path(out, c)
    return json.loads(path.read_text()) if path.is_file() else {}


def write_record(out: Path, c: Candidate) -> None:
    from sb3_latent.atomic import atomic_write_text

    c.record.update(model=str(c.path), sha256=c.sha256, mtime=c.path.stat().st_mtime, label=c.label)
    path = record_path(out, c)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(c.record, indent=1))


def cached(c: Candidate, key: str, settings: dict[str, Any]) -> bool:
    """Whether the record holds ``key`` computed with ``settings``."""
    entry = c.record.get(key)
    return isinstance(entry, dict) and entry.get("settings") == settings


# --------------------------------------------------------------------------------------- the stages
def truth_stage(pool: list[Candidate], n: int, gamma: float, out: Path) -> None:
    """2n seeded episodes (0..2n-1) of every candidate lacking them, all in parallel envs of the pool's env."""
    from sb3_latent.ope.validation import seeded_rollouts
    from sb3_latent.zoo.runs import run_env

    settings = {"gamma": gamma, "seeds": [0, 2 * n]}
    todo = [c for c in pool if not cached(c, "truth", settings)]
    if not todo:
        return
    envs_of = {(str(c.loaded.saved_args.get("env")), repr(c.loaded.hyperparams.get("env_kwargs"))): c for c in todo}
    if len(envs_of) > 1:
        raise SystemExit(f"The runs of one pool act in different envs ({', '.join(c.label for c in envs_of.values())}): "
                         "shared start states need one env; pass --logs roots whose runs share it.")  # fmt: skip
    env_kwargs = dict(todo[0].loaded.hyperparams.get("env_kwargs") or {})
    envs = [run_env(todo[0].loaded.saved_args, **env_kwargs) for _ in range(2 * n)]
    for i, c in enumerate(todo):
        began = time.perf_counter()
        result = seeded_rollouts(c.policy, envs, list(range(2 * n)), gamma)
        c.record["truth"] = {"settings": settings, **{k: v.tolist() for k, v in result.items()},
                             "seconds": time.perf_counter() - began}  # fmt: skip
        write_record(out, c)
        print(f"  truth {i + 1}/{len(todo)} {c.label}: {2 * n} episodes in {time.perf_counter() - began:.1f} s", flush=True)
    for env in envs:
        env.close()


def critic_q0(c: Candidate, data: Any, obs0: np.ndarray) -> tuple[float, float]:
    """The model critic's mean ``min_j Q_j(s0, pi(s0))`` at ``obs0`` in its own units and in env units (NaN without one)."""
    from sb3_latent.ope import NoCriticError, critic_reward_units, critic_values, require_critic
    from sb3_latent.zoo.registry import get_algo

    try:
        require_critic(c.loaded.model)
    except NoCriticError:
        return float("nan"), float("nan")
    spec = get_algo(c.algo)
    prepared = spec.prepare_data(data, spec.split(c.loaded.hyperparams)[1])  # the rewards the critic learned
    q0 = float(critic_values(c.loaded.model, obs0, c.policy.model_actions(obs0)).min(axis=0).mean())
    scale, shift = critic_reward_units(c.loaded.model, prepared)
    gamma = float(c.loaded.model.gamma)
    return q0, (q0 - shift / (1.0 - gamma)) / scale


def signals_stage(pool: list[Candidate], data: Any, out: Path) -> None:
    """The action distance over all transitions and the critic's Q(s0) at all episode starts, where missing."""
    from sb3_latent.ope import action_distance, initial_observations

    settings = {"dataset": data.dataset_id, "n_transitions": len(data)}
    obs0 = initial_observations(data)
    for c in pool:
        if cached(c, "signals", settings):
            continue
        began = time.perf_counter()
        q0, q0_env = critic_q0(c, data, obs0)
        c.record["signals"] = {"settings": settings, "action_distance": action_distance(c.policy, data),
                               "critic_q0": q0, "critic_q0_env": q0_env, "seconds": time.perf_counter() - began}  # fmt: skip
        write_record(out, c)


def fqe_stage(pool: list[Candidate], data: Any, key: str, settings: dict[str, Any], out: Path) -> dict[str, Any]:
    """One batched FQE fit of the candidates lacking ``key`` (``settings``: ``fqe_batched``'s arguments); its cost."""
    from sb3_latent.ope import fqe_batched

    todo = [c for c in pool if not cached(c, key, settings)]
    if not todo:
        return {"n_fitted": 0, "seconds": 0.0}
    began = time.perf_counter()
    kwargs = {k: v for k, v in settings.items() if k not in ("gamma", "n_steps", "dataset") and v is not None}
    results = fqe_batched([c.policy for c in todo], data, settings["n_steps"], settings["gamma"], device="cpu", **kwargs)
    seconds = time.perf_counter() - began
    for c, result in zip(todo, results, strict=True):
        c.record[key] = {"settings": settings, **result.to_dict(), "fit_seconds": seconds, "fit_size": len(todo)}
        write_record(out, c)
    print(f"  {key}: {len(todo)} candidates in one batched fit, {seconds:.0f} s", flush=True)
    return {"n_fitted": len(todo), "seconds": seconds}


# --------------------------------------------------------------------------------------- one pool
def pool_arrays(pool: list[Candidate], n: int, score_fn: Any) -> dict[str, np.ndarray]:
    """Per candidate (arrays of len(pool)): the truth and its noise floor, and every selector's value."""
    nan = float("nan")
    scores = [np.asarray(score_fn(np.asarray(c.record["truth"]["returns"]))) for c in pool]
    disc = [np.asarray(c.record["truth"]["discounted"]) for c in pool]
    se = lambda x: float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else nan  # noqa: E731
    col = lambda f: np.array([f(c) for c in pool], dtype=np.float64)  # noqa: E731
    arrays = {
        "score": np.array([s[:n].mean() for s in scores]), "score_se": np.array([se(s[:n]) for s in scores]),
        "disc": np.array([d[:n].mean() for d in disc]), "disc_se": np.array([se(d[:n]) for d in disc]),
        "score_2": np.array([s[n : 2 * n].mean() for s in scores]), "disc_2": np.array([d[n : 2 * n].mean() for d in disc]),
        "fqe": col(lambda c: c.record["fqe"]["value"]), "fqe_low": col(lambda c: c.record["fqe"]["value_low"]),
        "fqe_high": col(lambda c: c.record["fqe"]["value_high"]),
        "fqe_converged": col(lambda c: c.record["fqe"]["converged"]),
        "fqe_0": col(lambda c: c.record["fqe_0"]["value"]),
        "critic_q0": col(lambda c: c.record["signals"]["critic_q0_env"]),
        "action_distance": col(lambda c: c.record["signals"]["action_distance"]),
        "step": col(lambda c: c.step), "seed": col(lambda c: c.seed),
    }  # fmt: skip
    return arrays


def default_pick(pool: list[Candidate], default_run: str) -> list[int]:
    """The final model of seed 0 of the first ``default_run`` group (``td3bc`` or ``suite/td3bc``), if any."""
    picks = [i for i, c in enumerate(pool) if c.seed == 0 and c.kind == FINAL
             and (c.group == default_run or c.group.endswith(f"/{default_run}"))]  # fmt: skip
    return picks[:1]


def run_pool(dataset: str, args: argparse.Namespace) -> dict[str, Any]:
    """Load, measure and judge one dataset's pool: its arrays, metrics, candidates and costs (``skipped`` when too small)."""
    from sb3_latent.data import load

    began = time.perf_counter()
    pool = load_pool(dataset, args.logs, args.unfinished, args.max_candidates)
    print(f"{dataset}: {len(pool)} candidates ({time.perf_counter() - began:.0f} s to load)", flush=True)
    if len(pool) < args.min_candidates:
        return {"dataset": dataset, "n_candidates": len(pool), "skipped": f"fewer than {args.min_candidates} candidates"}
    for c in pool:
        c.record = read_record(args.out, c)
    n = args.rollouts
    truth_stage(pool, n, args.gamma, args.out)
    data = load(dataset)
    signals_stage(pool, data, args.out)
    fqe_settings = {"dataset": dataset, "gamma": args.gamma, "n_steps": args.fqe_steps,
                    "monte_carlo_steps": args.fqe_mc_steps, "max_transitions": args.fqe_max_transitions}  # fmt: skip
    costs = {"fqe": fqe_stage(pool, data, "fqe", fqe_settings, args.out),
             "fqe_0": fqe_stage(pool, data, "fqe_0", {**fqe_settings, "n_steps": 0}, args.out)}  # fmt: skip
    score_fn = pool[0].loaded.score_fn or (lambda r: r)
    arrays = pool_arrays(pool, n, score_fn)
    finals = [i for i, c in enumerate(pool) if c.kind == FINAL]
    picks = {"default": default_pick(pool, args.default_run), "finals": finals}
    metrics = ope_tables.pool_metrics(arrays, picks, args.bootstrap, args.seed)
    members = [{"label": c.label, "model": str(c.path), "sha256": c.sha256, "aliases": c.aliases} for c in pool]
    pool_file = args.out / "pools" / f"{dataset.replace('/', '-')}.json"
    pool_file.parent.mkdir(parents=True, exist_ok=True)
    pool_file.write_text(json.dumps({"dataset": dataset, "members": members, "costs": costs}, indent=1))
    return {
        "dataset": dataset, "n_candidates": len(pool), "scored": pool[0].loaded.score_fn is not None,
        "n_transitions": len(data), "n_episode_starts": data.n_episodes, "arrays": arrays, "metrics": metrics,
        "candidates": [{**m, "group": c.group, "algo": c.algo, "seed": c.seed, "kind": c.kind, "step": c.step}
                       for m, c in zip(members, pool, strict=True)],
        "picks": {k: [pool[i].label for i in v] for k, v in picks.items()}, "costs": costs,
        "computed_s": computed_seconds(pool), "session_s": time.perf_counter() - began,
    }  # fmt: skip


def computed_seconds(pool: list[Candidate]) -> dict[str, float]:
    """What the pool's cached work took when it was computed: rollouts, signals, FQE fits (once per fit)."""
    fits = {k: {(c.record[k]["fit_seconds"], c.record[k]["fit_size"]) for c in pool} for k in ("fqe", "fqe_0")}
    return {
        "rollouts_s": float(sum(c.record["truth"]["seconds"] for c in pool)),
        "rollouts_per_candidate_s": float(np.mean([c.record["truth"]["seconds"] for c in pool])),
        "signals_s": float(sum(c.record["signals"]["seconds"] for c in pool)),
        "fqe_s": float(sum(s for s, _ in fits["fqe"])), "fqe_0_s": float(sum(s for s, _ in fits["fqe_0"])),
    }  # fmt: skip


# --------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--logs", type=Path, nargs="+", default=[Path("logs/suite"), Path("logs/ablation")],
                   help="logs roots searched for run folders (any depth)")  # fmt: skip
    p.add_argument("--datasets", nargs="+", default=list(DATASETS))
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "ope_validation")
    p.add_argument("--rollouts", type=int, default=50, help="N: the truth's episodes (seeds 0..N-1); N more for the noise floor")
    p.add_argument("--gamma", type=float, default=0.99, help="discount of FQE and of the discounted truth")
    p.add_argument("--min-candidates", type=int, default=20, help="a smaller pool is skipped")
    p.add_argument("--min-spread", type=float, default=10.0,
                   help="a pool counts where its true scores spread over this many median standard errors")  # fmt: skip
    p.add_argument("--default-run", default="td3bc", help="the group whose seed-0 final model is the default run's")
    p.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples of the candidates")
    p.add_argument("--seed", type=int, default=0, help="the bootstrap's seed")
    p.add_argument("--fqe-steps", type=int, default=None, help="cap on FQE's gradient steps (default: its own budget)")
    p.add_argument("--fqe-mc-steps", type=int, default=None, help="FQE's Monte-Carlo start steps (default: its own)")
    p.add_argument("--fqe-max-transitions", type=int, default=None, help="FQE on a subset (default: all transitions)")
    p.add_argument("--max-candidates", type=int, default=None, help="the first N policies of each pool (quick looks)")
    p.add_argument("--unfinished", action="store_true", help="also runs without summary.json")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--report-only", action="store_true",
                   help="rebuild the tables from OUT/ope_validation.json alone (no models, rollouts or fits)")  # fmt: skip
    return p


def rebuild_pools(content: dict[str, Any], n_boot: int, seed: int) -> list[dict[str, Any]]:
    """The pools of a written ``ope_validation.json`` with their arrays and metrics recomputed from its candidate rows."""
    rows = content["candidates"]
    pools = []
    for p in content["pools"]:
        if "skipped" in p:
            pools.append(p)
            continue
        mine = [r for r in rows if r["dataset"] == p["dataset"]]
        arrays = {k: np.array([float(r[k]) for r in mine]) for k in ope_tables.CANDIDATE_KEYS}
        labels = [r["label"] for r in mine]
        picks = {k: [labels.index(label) for label in v] for k, v in p["picks"].items()}
        pools.append({**p, "arrays": arrays, "metrics": ope_tables.pool_metrics(arrays, picks, n_boot, seed)})
    return pools


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the validation (resuming from the caches in ``--out``); returns what ``ope_validation.json`` holds."""
    import torch

    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    began = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        written = args.out / "ope_validation.json"
        if not written.is_file():
            raise SystemExit(f"bench_ope.py: no {written} to rebuild the tables from; run the validation first.")
        content = json.loads(written.read_text())
        report = {k: content[k] for k in ("command", "settings", "wall_s")}
        report["rebuilt_by"] = "python benchmarks/bench_ope.py " + shlex.join(argv)
        return ope_tables.write_report(rebuild_pools(content, args.bootstrap, args.seed), report, args.out, args.min_spread)
    pools = [run_pool(d, args) for d in args.datasets]
    wall = time.perf_counter() - began
    settings = {k: [str(x) for x in v] if k == "logs" else (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    report = {"command": "python benchmarks/bench_ope.py " + shlex.join(argv), "settings": settings, "wall_s": wall}
    return ope_tables.write_report(pools, report, args.out, args.min_spread)


if __name__ == "__main__":
    main()
