"""What every ``sb3-latent`` command module shares: the help formatter, integer flags, ``--num-threads``, the known
errors, the error exit and the Ctrl-C hint's run number.

Command modules (:mod:`sb3_latent.collect_cli`, :mod:`sb3_latent.zoo.cli`, :mod:`sb3_latent.benchmark.cli`,
:mod:`sb3_latent.analysis.cli`) import this module, never :mod:`sb3_latent.cli`, which imports them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: the exit code of a command that stopped on a known error (argparse's code for bad arguments)
ERROR_EXIT_CODE = 2

#: torch threads of ``train``, ``finetune`` and each ``benchmark`` cell (rl-zoo's ``--num-threads``): one thread per
#: run holds up when the cores are shared with other runs; -1 or 0 leave torch's default
DEFAULT_NUM_THREADS = 1

NUM_THREADS_HELP = (
    "torch threads (torch.set_num_threads before the model is built); -1 or 0: torch's default (OMP_NUM_THREADS "
    "if set, else one per core)"
)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows every flag's default in --help and keeps the description's line breaks."""


def int_at_least(minimum: int):
    """An argparse ``type``: an integer >= ``minimum`` (``1e5`` too, as YAML configs write step counts)."""

    def parse(value: str) -> int:
        try:
            number = int(value)
        except ValueError:
            try:  # 1e5, as YAML configs write step counts
                as_float = float(value)
            except ValueError:
                as_float = float("nan")
            if not as_float.is_integer():
                raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value!r}") from None
            number = int(as_float)
        if number < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value!r}")
        return number

    parse.__name__ = f"integer >= {minimum}"
    return parse


def num_threads(value: str) -> int:
    """The argparse ``type`` of ``--num-threads``: an integer >= 1, or -1 / 0 for torch's default."""
    try:
        number = int(value)
    except ValueError:
        number = -2
    if number < -1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, or -1 or 0 for torch's default, got {value!r}")
    return number


def add_num_threads_argument(p: argparse.ArgumentParser, default: int | None = DEFAULT_NUM_THREADS, help_: str = "") -> None:
    """Add ``--num-threads N`` (:data:`DEFAULT_NUM_THREADS`, :func:`set_num_threads`) to ``p``."""
    p.add_argument("--num-threads", type=num_threads, default=default, metavar="N", help=help_ or NUM_THREADS_HELP)


def set_num_threads(n: int) -> int:
    """rl-zoo's ``--num-threads``: ``torch.set_num_threads(n)``; n <= 0 changes nothing (torch's default).

    Returns torch's thread count. ``train`` and ``finetune`` start no child process; the benchmark's cells get
    ``OMP_NUM_THREADS`` (``--cpus-per-run``) from the grid and ``--num-threads`` on their command lines.
    """
    import torch

    if n > 0:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def known_errors() -> tuple[type[BaseException], ...]:
    """The errors a run command (``train``, ``enjoy``, ``plot``, ``finetune``) reports in one line, exit code 2."""
    from sb3_latent.data import DatasetError
    from sb3_latent.errors import ConfigError
    from sb3_latent.registration import EnvIdError

    return ConfigError, DatasetError, EnvIdError, FileNotFoundError


def print_error(command_name: str, exc: BaseException | str) -> int:
    """Print ``sb3-latent COMMAND: error: EXC`` on stderr; returns the exit code, 2."""
    print(f"sb3-latent {command_name}: error: {exc}", file=sys.stderr)
    return ERROR_EXIT_CODE


class RunWatch:
    """Which run ``LOG_DIR/FOLDER/<dataset slug>_<N>`` a command makes (or continues), for the hint after a Ctrl-C.

    The command's function raises ``KeyboardInterrupt`` instead of returning the run folder, and ``--resume`` alone
    takes the latest run, which in a seed grid is another seed's: the hint names ``--exp-id N``. Made before the
    command's function starts, it remembers the runs already there; afterwards the run is the one folder made since
    (where several were, the one whose ``args.yml`` has the command's seed), or the one ``--resume`` continued.
    """

    def __init__(
        self, log_folder: str | Path, folder: str, dataset: str, resume: bool = False, exp_id: int = 0, seed: int | None = None
    ):
        from sb3_latent.zoo.runs import run_ids

        self._where = (str(log_folder), folder, dataset)
        self.seed = seed
        self._before = set(run_ids(*self._where))
        self._resumed = (exp_id or max(self._before)) if resume and self._before else None

    def exp_id(self) -> int | None:
        """The run's N; None when no folder was made yet or it cannot be told apart."""
        from sb3_latent.zoo.runs import dataset_slug, read_yaml, run_ids

        if self._resumed is not None:
            return self._resumed
        made = sorted(set(run_ids(*self._where)) - self._before)
        if len(made) > 1 and self.seed is not None:
            log_folder, folder, dataset = self._where
            base = Path(log_folder) / folder

            def seed_of(n: int) -> object:
                try:
                    return read_yaml(base / f"{dataset_slug(dataset)}_{n}" / "args.yml").get("seed")
                except Exception:  # noqa: BLE001 - a folder without (readable) args.yml is not ours to name
                    return None

            made = [n for n in made if seed_of(n) == self.seed]
        return made[0] if len(made) == 1 else None

    def exp_id_flag(self) -> str:
        """`` --exp-id N`` for the hint, or nothing when :meth:`exp_id` does not know N."""
        n = self.exp_id()
        return "" if n is None else f" --exp-id {n}"
