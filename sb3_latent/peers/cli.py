"""``python -m sb3_latent.peers``: one d3rlpy run with ``sb3-latent train``'s flags, as the benchmark grid runs it.

    python -m sb3_latent.peers --algo d3rlpy:td3plusbc --dataset mujoco/hopper/medium-v0 --n-timesteps 100000 \\
        --seed 0 -f logs/bench --hyperparams alpha:2.5
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from sb3_latent.cli_utils import ERROR_EXIT_CODE, HelpFormatter, add_num_threads_argument, set_num_threads
from sb3_latent.peers import D3RLPY_ALGOS, D3RLPY_PREFIX

PROG = "python -m sb3_latent.peers"


def _steps(value: str) -> int:
    """An integer >= 0, also written as a float (``1e5``), as configs write step counts."""
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not number.is_integer() or number < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value!r}")
    return int(number)


def _hyperparam(value: str) -> str:
    if ":" not in value or not value.partition(":")[0].strip():
        raise argparse.ArgumentTypeError(f"expected key:value (e.g. batch_size:256), got {value!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The flags of ``sb3-latent train`` that a grid cell uses."""
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--algo", required=True, choices=[D3RLPY_PREFIX + n for n in D3RLPY_ALGOS], help="the d3rlpy algorithm")
    p.add_argument("--dataset", required=True, help="Minari dataset id")
    p.add_argument("--n-timesteps", type=_steps, required=True, help="gradient steps (PLAS: after its VAE warm-up)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-f", "--log-folder", default="logs", help="runs go to LOG_FOLDER/d3rlpy_NAME/<dataset slug>_<N>")
    p.add_argument("--eval-freq", type=_steps, default=5_000, help="evaluate every N gradient steps; 0: only at the end")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    add_num_threads_argument(p)
    p.add_argument(
        "--hyperparams", nargs="+", type=_hyperparam, default=[], metavar="KEY:VALUE",
        help="d3rlpy config fields (conservative_weight:10, actor_encoder_factory:[400,300]), batch_size, "
        "observation_scaler:standard|none, reward_scaler:return_based|none, PLAS's cvae_n_timesteps",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--verbose", type=int, default=1, help="0: no per-evaluation output")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run one peer; exit code 2 with one line on stderr for a bad argument, dataset or missing d3rlpy."""
    args = build_parser().parse_args(argv)
    from sb3_latent.data import DatasetError
    from sb3_latent.registration import EnvIdError
    from sb3_latent.zoo.config import ConfigError, parse_hyperparams_arg
    from sb3_latent.zoo.validation import check_device

    try:
        check_device(args.device)
        set_num_threads(args.num_threads)  # as sb3-latent train: before the model is built
        from sb3_latent.peers.d3rlpy_runner import train_d3rlpy

        train_d3rlpy(
            args.algo,
            args.dataset,
            args.n_timesteps,
            seed=args.seed,
            log_folder=args.log_folder,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            device=args.device,
            hyperparams=parse_hyperparams_arg(args.hyperparams),
            no_progress=args.no_progress,
            verbose=args.verbose,
        )
    except (ConfigError, DatasetError, EnvIdError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return ERROR_EXIT_CODE
    return 0
