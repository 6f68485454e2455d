"""What every ``sb3-latent`` command module shares: the help formatter and the error exit.

Command modules (:mod:`sb3_latent.collect_cli`, :mod:`sb3_latent.zoo.cli`, :mod:`sb3_latent.benchmark.cli`,
:mod:`sb3_latent.analysis.cli`) import this module, never :mod:`sb3_latent.cli`, which imports them.
"""

from __future__ import annotations

import argparse
import sys

#: the exit code of a command that stopped on a known error (argparse's code for bad arguments)
ERROR_EXIT_CODE = 2


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows every flag's default in --help and keeps the description's line breaks."""


def print_error(command_name: str, exc: BaseException | str) -> int:
    """Print ``sb3-latent COMMAND: error: EXC`` on stderr; returns the exit code, 2."""
    print(f"sb3-latent {command_name}: error: {exc}", file=sys.stderr)
    return ERROR_EXIT_CODE
