"""``sb3-latent datasets``: list the datasets at hand, show one, restore the committed benchmark suites."""

from __future__ import annotations

import argparse
import time

from sb3_latent.cli_utils import HelpFormatter, int_at_least, print_error


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``datasets`` sub-command (``list``, ``show``, ``restore``) to ``sub``."""
    p = sub.add_parser(
        "datasets",
        help="list local, bundled and committed datasets; show one; restore the committed benchmark suites",
        formatter_class=HelpFormatter,
        description=(
            "  sb3-latent datasets list\n"
            "  sb3-latent datasets show bench/walker2d/medium-v0\n"
            "  sb3-latent datasets restore                     # every committed suite (make datasets)\n"
            "  sb3-latent datasets restore --suite walker2d\n\n"
            "Committed suites are the arrays under benchmarks/data/ (SB3_LATENT_SUITES overrides the folder);\n"
            "restore checks every file's SHA-256 against its manifest and writes Minari datasets into\n"
            "MINARI_DATASETS_PATH."
        ),
    )
    commands = p.add_subparsers(dest="datasets_command", required=True)
    commands.add_parser("list", help="every local, bundled and committed dataset, with its size, spaces and "
                        "reference scores").set_defaults(func=run_list)  # fmt: skip
    show = commands.add_parser("show", help="one dataset, with its episodes' normalized scores (min / mean / max)")
    show.add_argument("dataset_id")
    show.set_defaults(func=run_show)
    restore = commands.add_parser("restore", help="check the committed suites' hashes and write them as Minari datasets")
    restore.add_argument("--suite", default=None, help="one suite (a folder of benchmarks/data); default: all")
    restore.add_argument("--max-episodes", type=int_at_least(1), default=None, metavar="N",
                         help="only the first N episodes of each part (a slice, e.g. for a quick test)")  # fmt: skip
    restore.add_argument("--force", action="store_true", help="rewrite datasets already restored from the same files")
    restore.set_defaults(func=run_restore)


def _ref(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def run_list(args: argparse.Namespace) -> int:
    """Print the table of :func:`sb3_latent.data.catalog.catalog`."""
    from sb3_latent.data.catalog import catalog

    rows = catalog()
    print("| dataset | source | steps | episodes | observations | actions | ref min | ref max |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        source = r.source if not r.source.startswith("suite") else f"{r.source} ({'restored' if r.local else 'not restored'})"
        print(f"| {r.dataset_id} | {source} | {r.steps} | {r.episodes} | {r.observation_space} | {r.action_space} | "
              f"{_ref(r.ref_min_score)} | {_ref(r.ref_max_score)} |")  # fmt: skip
    if any(not r.local for r in rows):
        print("Not restored: run `sb3-latent datasets restore` (or `make datasets`) to train on them.")
    return 0


def run_show(args: argparse.Namespace) -> int:
    """Print one dataset's row and details (:func:`sb3_latent.data.catalog.describe`)."""
    from sb3_latent.data.catalog import describe
    from sb3_latent.data.errors import DatasetError

    try:
        row, details = describe(args.dataset_id)
    except (DatasetError, FileNotFoundError) as exc:
        return print_error("datasets show", exc)
    print(f"{row.dataset_id} ({row.source}{'' if row.local else ', not restored'})")
    print(f"  steps {row.steps}, episodes {row.episodes}")
    print(f"  observations {row.observation_space}, actions {row.action_space}")
    print(f"  reference scores: min {_ref(row.ref_min_score)}, max {_ref(row.ref_max_score)}")
    print(f"  episodes' {details['score']}: min {details['min']:.1f} / mean {details['mean']:.1f} / max {details['max']:.1f}")
    print(f"  dataset_sha256 {details['dataset_sha256']}")
    if details.get("description"):
        print(f"  {details['description']}")
    return 0


def run_restore(args: argparse.Namespace) -> int:
    """Restore one committed suite (``--suite``) or all of them; bad or missing files: one line, exit code 2."""
    from sb3_latent.data.suites import SuiteError, committed_suites, restore_suite, suites_root

    names = [args.suite] if args.suite else list(committed_suites())
    if not names:
        return print_error("datasets restore", f"no committed suite under {suites_root()} (expected "
                           "benchmarks/data/<suite>/manifest.json): run it from the repository's root.")  # fmt: skip
    t0 = time.perf_counter()
    try:
        for name in names:
            for r in restore_suite(name, max_episodes=args.max_episodes, force=args.force):
                what = "already restored" if r.skipped else "restored"
                print(f"{r.dataset_id}: {what}, {r.transitions} transitions, {r.episodes} episodes, "
                      f"dataset_sha256 {r.dataset_sha256[:12]}")  # fmt: skip
    except (SuiteError, FileNotFoundError, OSError) as exc:
        return print_error("datasets restore", exc)
    from minari.storage.datasets_root_dir import get_dataset_path

    print(f"{len(names)} suite(s) in {time.perf_counter() - t0:.1f} s; MINARI_DATASETS_PATH={get_dataset_path()}")
    return 0
