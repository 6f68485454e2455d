"""Print pyproject.toml's [project.dependencies] pinned to their lowest allowed versions, one a line.

``pkg[extra]>=X,<Y`` becomes ``pkg[extra]==X``: what ``make test-min`` installs, so the lower bounds we
declare are the versions a test ran on. torch is the exception: it is pinned to ``--torch`` (the
version the Makefile installs first, a CPU build), never to its lower bound, as a low or unpinned
torch would pull a multi-GB CUDA build from PyPI. uv's ``--resolution lowest-direct`` computes the
same pins but fetches torch from PyPI too, hence this script and plain pip.

    python .ci/lowest_pins.py --torch 2.13.0 > lowest.txt
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

REQUIREMENT = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(\[[^\]]*\])?\s*(.*)$")


def lowest_pins(pyproject: Path, torch_version: str) -> list[str]:
    """Each direct dependency as ``name[extras]==lowest``; an error for one without a ``>=`` bound."""
    deps = tomllib.loads(pyproject.read_text())["project"]["dependencies"]
    pins = []
    for dep in deps:
        name, extras, spec = REQUIREMENT.match(dep).groups()
        if name.lower() == "torch":
            pins.append(f"torch=={torch_version}")
            continue
        low = re.search(r">=\s*([^,;\s]+)", spec)
        if low is None:
            raise SystemExit(f"{dep!r} has no lower bound (>=): declare the lowest version it needs")
        pins.append(f"{name}{extras or ''}=={low.group(1)}")
    return pins


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pyproject", type=Path, default=Path(__file__).resolve().parents[1] / "pyproject.toml")
    parser.add_argument("--torch", required=True, help="the torch version installed before these pins")
    args = parser.parse_args()
    sys.stdout.write("\n".join(lowest_pins(args.pyproject, args.torch)) + "\n")


if __name__ == "__main__":
    main()
