"""The ``sb3-latent`` command line: the top-level parser over every command module's sub-commands.

Each command module owns its flags and exposes ``add_parser(sub)`` (``add_parsers`` for the zoo's
train / enjoy / plot); they import :mod:`sb3_latent.cli_utils`, never this module, and import
torch and the rest only inside their run functions, so ``sb3-latent --help`` stays quick.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from sb3_latent import __version__
from sb3_latent.analysis.cli import add_parser as add_analyze_parser
from sb3_latent.benchmark.cli import add_parser as add_benchmark_parser
from sb3_latent.cli_utils import HelpFormatter
from sb3_latent.collect_cli import add_parser as add_collect_parser
from sb3_latent.datasets_cli import add_parser as add_datasets_parser
from sb3_latent.export.cli import add_parser as add_export_parser
from sb3_latent.finetune.cli import add_parser as add_finetune_parser
from sb3_latent.import_cli import add_parser as add_import_parser
from sb3_latent.zoo.cli import add_parsers as add_zoo_parsers

#: the functions adding the sub-commands, in the order --help lists them
COMMAND_PARSERS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    add_collect_parser,  # collect
    add_import_parser,  # import
    add_datasets_parser,  # datasets
    add_zoo_parsers,  # train, enjoy, plot
    add_finetune_parser,  # finetune
    add_benchmark_parser,  # benchmark
    add_analyze_parser,  # analyze
    add_export_parser,  # export
)


def build_parser() -> argparse.ArgumentParser:
    """The ``sb3-latent`` parser with every sub-command."""
    parser = argparse.ArgumentParser(
        prog="sb3-latent", description="Offline RL for Stable-Baselines3 and Minari.", formatter_class=HelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"sb3-latent {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMAND_PARSERS:
        add(sub)
    sub.metavar = "{" + ",".join(sub.choices) + "}"
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default: ``sys.argv[1:]``) and run the chosen command; returns its exit code."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
