"""``sb3-latent import``: logged data without an env (``.npz`` / ``.csv`` / ``.parquet``) -> a Minari dataset.

The Python API is :func:`sb3_latent.data.importing.import_log` (and :func:`sb3_latent.data.from_arrays`
for arrays in memory).
"""

from __future__ import annotations

import argparse
import sys
import warnings

from sb3_latent.cli_utils import HelpFormatter, print_error

FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")
#: flags handed to import_log under their own names
PASSED_ON = (
    "observation_prefix", "action_prefix", "next_observations_key", "next_observation_prefix", "episode_id_key",
    "ref_min_score", "ref_max_score", "overwrite", "description", "author", "truncate_last_episode",
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``import`` sub-command to ``sub``."""
    p = sub.add_parser(
        "import",
        help="turn logged data without an env (.npz, .csv, .parquet) into a Minari dataset",
        formatter_class=HelpFormatter,
        description=(
            "Write a log of a system (one row per step, in time order) as a Minari dataset without an env spec,\n"
            "usable by id by every command (train it with --no-env).\n\n"
            "  sb3-latent import plant.npz --dataset me/plant/logs-v0\n"
            "  sb3-latent import plant.csv --dataset me/plant/logs-v0 --observation-prefix obs_ --action-prefix act_ \\\n"
            "      --terminations-key done --truncations-key none --episode-id-key run --action-low -1 --action-high 1\n\n"
            "Episodes end at the terminated/truncated steps (or where --episode-id-key changes). Without next\n"
            "observations, the last step of a truncated episode is dropped (no next observation is logged), as in\n"
            "d3rlpy and D4RL. A log whose last step is neither terminated nor truncated is an error unless\n"
            "--truncate-last-episode. Spaces not given are inferred from the data's min/max, with a warning."
        ),
    )
    p.add_argument("file", metavar="FILE", help="the log: .npz arrays, or a .csv / .parquet table with a header")
    p.add_argument("--dataset", required=True, help="id of the new dataset, e.g. me/plant/logs-v0")
    for field in FIELDS:
        extra = "; 'none': not logged, all False" if field in ("terminations", "truncations") else ""
        p.add_argument(f"--{field}-key", default=field, metavar="KEY", help=f"array / column of the {field}{extra}")
    p.add_argument("--next-observations-key", default=None, metavar="KEY",
                   help="array / column of the next observations; unset: 'next_observations' when the file has it, else derived")
    p.add_argument("--episode-id-key", default=None, metavar="KEY", help="array / column labelling each step's episode")
    p.add_argument("--observation-prefix", default=None, metavar="PREFIX",
                   help="observations from the columns PREFIX0, PREFIX1, ... (numeric order)")
    p.add_argument("--action-prefix", default=None, metavar="PREFIX", help="actions from the columns PREFIX0, PREFIX1, ...")
    p.add_argument("--next-observation-prefix", default=None, metavar="PREFIX",
                   help="next observations from the columns PREFIX0, PREFIX1, ...")
    p.add_argument("--action-low", type=float, nargs="+", default=None, metavar="LOW",
                   help="the actions' true lower bounds (one number, or one per dimension; default: the data's min)")
    p.add_argument("--action-high", type=float, nargs="+", default=None, metavar="HIGH",
                   help="the actions' true upper bounds (default: the data's max)")
    p.add_argument("--ref-min-score", type=float, default=None, help="episode return of a poor (random) policy")
    p.add_argument("--ref-max-score", type=float, default=None, help="episode return of an expert policy")
    p.add_argument("--description", default=None)
    p.add_argument("--author", default=None)
    p.add_argument("--truncate-last-episode", action="store_true",
                   help="the log's last step has neither flag set: treat its end as a time limit (truncated)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset of that id")
    p.set_defaults(func=run_import)


def run_import(args: argparse.Namespace) -> int:
    """Run ``sb3-latent import`` with the parsed ``args``; bad input: one line on stderr, exit code 2."""
    from sb3_latent.data.errors import DatasetError
    from sb3_latent.data.importing import import_log

    bounds = None
    if args.action_low is not None or args.action_high is not None:
        bounds = (args.action_low, args.action_high)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            dataset = import_log(
                args.file,
                args.dataset,
                keys={f: getattr(args, f"{f}_key") for f in FIELDS},
                action_space=bounds,
                **{k: getattr(args, k) for k in PASSED_ON},
            )
    except KeyboardInterrupt:
        print(f"sb3-latent import: interrupted; nothing was written to {args.dataset}.", file=sys.stderr)
        return 130
    except (DatasetError, FileExistsError, ImportError) as exc:
        return print_error("import", exc)
    for w in caught:
        if issubclass(w.category, UserWarning):
            print(f"sb3-latent import: warning: {w.message}", file=sys.stderr)
    print(
        f"imported {args.file} as {args.dataset}: {dataset.total_episodes} episodes, {dataset.total_steps} steps "
        "(no env: train it with --no-env)"
    )
    return 0
