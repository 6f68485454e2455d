"""``sb3-latent analyze ope``: off-policy evaluation of finished runs (final model, optionally each checkpoint).

For each run folder: the dataset split the run recorded (``ope_split.json``), else a fresh seeded
split; every model of the run judged by :class:`sb3_latent.ope.OffPolicyEvaluator` (FQE of all of
them in one batched fit, each from the same start with the same budget: its discounted value with
a 95% interval at the held-out episodes' starts; the critic's TD error and initial Q, the action
distance); one table of all of them (``ope.md`` / ``ope.csv``, FQE's convergence curves in
``ope_curves.json``), next to the normalized score the run's own evaluations measured at the same
step (``evaluations.npz``), and which step each signal would have selected.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.analysis.tables import write_csv
from sb3_latent.cli_utils import ERROR_EXIT_CODE, HelpFormatter, print_error
from sb3_latent.zoo.config import ConfigError
from sb3_latent.zoo.selection import OPE_MAX_TRANSITIONS

#: what FQE fits on: the whole dataset, the training split, or the validation split itself
FQE_FITS = ("all", "train", "validation")
OPE_MD, OPE_CSV, OPE_CURVES = "ope.md", "ope.csv", "ope_curves.json"
#: the signals the selection table compares (see sb3_latent.ope.signals.SIGNALS)
SELECTING = ("fqe_value", "fqe_value_low", "td_error", "q_initial", "action_distance")


def evaluated_scores(run_dir: Path) -> dict[int, float]:
    """Step -> mean normalized score (else mean return) of the run's evaluations (``evaluations.npz``)."""
    path = run_dir / "evaluations.npz"
    if not path.is_file():
        return {}
    with np.load(path) as ev:
        values = ev["normalized_scores"] if "normalized_scores" in ev else ev["results"]
        return {int(t): float(np.mean(v)) for t, v in zip(ev["timesteps"], values, strict=True)}


def ope_run(
    run_dir: str | Path,
    checkpoints: bool = False,
    fqe_steps: int | None = None,
    fqe_fit: str = "all",
    fraction: float = 0.1,
    seed: int = 0,
    device: str = "auto",
    fqe_kwargs: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """One row of signals per model of the run: its final model (or latest checkpoint), then each checkpoint.

    All of the run's models are judged by one batched FQE fit (the same start and budget for each).

    :param fqe_steps: FQE's budget in gradient steps (a cap); None: FQE's default from gamma, with the early stop.
    :param fqe_fit: FQE's transitions (:data:`FQE_FITS`); the value is always read at the validation split's initial states.
    :param fraction: / ``seed``: the split when the run recorded none.
    """
    from sb3_latent import checkpoints as ckpt
    from sb3_latent.data import load
    from sb3_latent.ope import OffPolicyEvaluator, read_split, split_episodes
    from sb3_latent.zoo.registry import get_algo
    from sb3_latent.zoo.runs import CHECKPOINT_DIR, FINAL_MODEL, load_run, run_env

    if fqe_fit not in FQE_FITS:
        raise ConfigError(f"fqe_fit must be one of {', '.join(FQE_FITS)}, got {fqe_fit!r}.")
    if fqe_steps is not None and fqe_steps < 0:
        raise ConfigError(f"--fqe-steps must be >= 0, got {fqe_steps}.")
    loaded = load_run(run_dir, device=device)
    spec = get_algo(loaded.algo)
    data = spec.prepare_data(load(loaded.dataset), spec.split(loaded.hyperparams)[1])  # the critic's reward units
    recorded = read_split(loaded.run_dir)
    if recorded is not None:
        train, validation, info = split_episodes(data, validation_episodes=recorded["validation_episodes"])
    else:
        train, validation, info = split_episodes(data, fraction, seed)
    fit = {"all": data, "train": train, "validation": validation}[fqe_fit]
    final = "final" if (loaded.run_dir / FINAL_MODEL).is_file() else "latest checkpoint"
    models = [(final, loaded.model, loaded.env)]
    if checkpoints:
        env_kwargs = dict(loaded.hyperparams.get("env_kwargs") or {})
        for _, path in ckpt.checkpoints(loaded.run_dir / CHECKPOINT_DIR):
            raw_env = run_env(loaded.saved_args, **env_kwargs)  # the spaces alone for a --no-env run
            models.append(("checkpoint", *spec.load(path, raw_env, loaded.run_dir, loaded.hyperparams, device=device)))
    scores = evaluated_scores(loaded.run_dir)
    evaluator = OffPolicyEvaluator(validation, fit, fqe_steps, fqe_kwargs=fqe_kwargs, device=device)
    records = evaluator.evaluate_many([(model, env) for _, model, env in models])
    rows = []
    for (label, model, _), record, result in zip(models, records, evaluator.last_fqe, strict=True):
        step = int(model.num_timesteps)
        rows.append({
            "run_dir": str(loaded.run_dir), "algo": loaded.algo, "dataset": loaded.dataset, "model": label,
            "step": step, **record, "eval_score": scores.get(step, float("nan")),
            "split": "recorded" if recorded is not None else f"seed {seed}",
            "n_validation_episodes": len(info["validation_episodes"]), "fqe_fit": fqe_fit, "fqe_curve": result.curve,
        })  # fmt: skip
    return rows


def selection_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per run with several checkpoints and each signal: the step it picks and the evaluated score there."""
    from sb3_latent.ope import SIGNALS

    out = []
    for run in dict.fromkeys(r["run_dir"] for r in rows):
        mine = [r for r in rows if r["run_dir"] == run and r["model"] == "checkpoint"]
        if len(mine) < 2:
            continue
        scores = [r["eval_score"] for r in mine if np.isfinite(r["eval_score"])]
        for signal in SELECTING:
            finite = [r for r in mine if np.isfinite(r[signal])]
            if finite:
                pick = (max if SIGNALS[signal] else min)(finite, key=lambda r, s=signal: r[s])
                out.append({"run_dir": run, "signal": signal, "step": pick["step"], "eval_score": pick["eval_score"],
                            "best_eval_score": max(scores) if scores else float("nan")})  # fmt: skip
    return out


def _cell(x: float, digits: int = 4) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


def ope_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The signals table (env reward units for FQE, critic units for TD error and Q(s0)), then the selections."""
    lines = [
        "| run | algo | model | step | FQE value | FQE 95% interval | FQE converged | TD error | Q(s0) | action dist | eval score |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        interval = f"[{_cell(r['fqe_value_low'])}, {_cell(r['fqe_value_high'])}]"
        converged = "yes" if r["fqe_converged"] else f"no ({int(r['fqe_steps'])} steps)"
        cells = [_cell(r[k]) for k in ("td_error", "q_initial", "action_distance", "eval_score")]
        lines.append(f"| {r['run_dir']} | {r['algo']} | {r['model']} | {r['step']} | {_cell(r['fqe_value'])} | {interval} | "
                     f"{converged} | " + " | ".join(cells) + " |")  # fmt: skip
    picks = selection_rows(rows)
    if picks:
        lines += ["", "Checkpoint each signal selects (eval score there; best evaluated score of the run):", "",
                  "| run | signal | step | eval score | best eval score |", "|---|---|---|---|---|"]  # fmt: skip
        lines += [f"| {p['run_dir']} | {p['signal']} | {p['step']} | {_cell(p['eval_score'])} | {_cell(p['best_eval_score'])} |"
                  for p in picks]  # fmt: skip
    return "\n".join(lines)


def write_ope_report(rows: Sequence[dict[str, Any]], out_dir: str | Path) -> dict[str, Path]:
    """``out_dir/ope.md`` (:func:`ope_markdown`), ``out_dir/ope.csv`` (every row, every signal) and
    ``out_dir/ope_curves.json`` (each row's FQE value after every target update)."""
    import json

    from sb3_latent.atomic import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    curves = [{k: r[k] for k in ("run_dir", "model", "step", "fqe_curve") if k in r} for r in rows]
    return {
        "ope_md": atomic_write_text(out / OPE_MD, ope_markdown(rows) + "\n"),
        "ope_csv": write_csv([{k: v for k, v in r.items() if k != "fqe_curve"} for r in rows], out / OPE_CSV),
        "ope_curves": atomic_write_text(out / OPE_CURVES, json.dumps(curves, indent=1)),
    }


def add_ope_parser(analyses: argparse._SubParsersAction) -> None:
    """Add ``ope`` to the ``analyze`` sub-commands."""
    p = analyses.add_parser(
        "ope",
        help="off-policy evaluation of finished runs without rollouts: FQE, TD error, Q(s0), action distance",
        formatter_class=HelpFormatter,
        description=__doc__ + "\n  sb3-latent analyze ope logs/plas/sb3-latent-hopper-mixed-v0_1 --checkpoints --out results/ope",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders (LOG_DIR/ALGO/<dataset slug>_<N>)")
    p.add_argument("--checkpoints", action="store_true", help="also every checkpoint in RUN_DIR/checkpoints/")
    p.add_argument("--fqe-steps", type=int, default=None, metavar="N",
                   help="FQE's budget in gradient steps per model (a cap; 0: the behaviour's fit alone); "
                   "default: 10 x ceil(5 / (1 - gamma)), stopping early once the value has settled")  # fmt: skip
    p.add_argument("--fqe-fit", choices=FQE_FITS, default="all", help="transitions FQE fits on")
    p.add_argument("--fqe-mc-steps", type=int, default=None, metavar="N",
                   help="FQE's shared start: regression steps on the behaviour's Monte-Carlo returns (default 1000)")  # fmt: skip
    p.add_argument("--fqe-net-arch", type=int, nargs="+", default=None, metavar="N",
                   help="FQE critics' hidden sizes (default 64 64)")  # fmt: skip
    p.add_argument("--fqe-critics", type=int, default=None, metavar="N",
                   help="FQE's bootstrap ensemble per model, for the 95%% interval (default 5)")  # fmt: skip
    p.add_argument("--fqe-max-transitions", type=int, default=OPE_MAX_TRANSITIONS, metavar="N",
                   help="FQE fits on a seeded random subset of at most N transitions, as training's OPE "
                   "does (0: all of them)")  # fmt: skip
    p.add_argument("--fraction", type=float, default=0.1, help="validation fraction when the run recorded no split")
    p.add_argument("--seed", type=int, default=0, help="split seed when the run recorded no split")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--out", default=None, metavar="DIR", help=f"write DIR/{OPE_MD} and DIR/{OPE_CSV}")
    p.set_defaults(func=_run_ope)


def _run_ope(args: argparse.Namespace) -> int:
    """Run ``analyze ope`` on every run folder; exit code 2 when one of them failed."""
    from sb3_latent.data import DatasetError

    rows, failed = [], 0
    for run_dir in args.run_dirs:
        try:
            given = {"monte_carlo_steps": args.fqe_mc_steps, "n_critics": args.fqe_critics,
                     "net_arch": None if args.fqe_net_arch is None else tuple(args.fqe_net_arch),
                     "max_transitions": args.fqe_max_transitions or None}  # fmt: skip
            fqe_kwargs = {k: v for k, v in given.items() if v is not None}  # else FQE's defaults, as in training
            rows += ope_run(run_dir, args.checkpoints, args.fqe_steps, args.fqe_fit, args.fraction, args.seed, args.device,
                            fqe_kwargs)  # fmt: skip
        except (ConfigError, DatasetError, FileNotFoundError) as exc:
            print_error("analyze ope", exc)
            failed += 1
    if rows:
        print(ope_markdown(rows))
        if args.out:
            for path in write_ope_report(rows, args.out).values():
                print(f"wrote {path}")
    return ERROR_EXIT_CODE if failed else 0
