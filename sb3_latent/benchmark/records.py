"""A grid's finished cells as small committed records, so a grid goes on where the last machine stopped.

A record is ``<out>/cells/<algo>/<dataset slug>/<seed>/``: the run's ``summary.json`` (with
``dataset_sha256`` and ``config_sha256``), ``evaluations.npz``, ``progress.csv``, ``config.yml`` and
``args.yml``; no models. A cell is done when its record's two hashes match the cell's now: the
dataset's content (:func:`sb3_latent.data.suites.dataset_sha256`) and the cell's definition
(:func:`cell_config`: algorithm, settings, budget, evaluation protocol and the zoo entry it resolves
to, so a changed default reruns it). A record made on other data is an error, never a table row.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_latent.peers import folder_name, is_peer
from sb3_latent.zoo.runs import dataset_slug

if TYPE_CHECKING:  # pragma: no cover
    from sb3_latent.benchmark.grid import Cell

CELLS_DIR = "cells"
#: what a record keeps of a run folder (the files a run lacks are left out)
RECORD_FILES = ("summary.json", "evaluations.npz", "progress.csv", "config.yml", "args.yml")
#: train flags that change where or how fast a cell runs or where it reports, not what it computes: flag -> how
#: many values follow it (None: all up to the next flag)
_NOT_CONFIG = {"--device": 1, "--num-threads": 1, "--track": 0, "--wandb-project-name": 1, "--wandb-entity": 1,
               "--wandb-group": 1, "--wandb-tags": None, "-tags": None}  # fmt: skip


class RecordMismatch(ValueError):
    """A committed record was made on other data than the grid's dataset now."""


def record_dir(out_dir: str | Path, cell: Cell) -> Path:
    """``<out>/cells/<algo>/<dataset slug>/<seed>``."""
    return Path(out_dir) / CELLS_DIR / folder_name(cell.algo) / dataset_slug(cell.dataset) / str(cell.seed)


def _zoo_entry(algo: str, dataset: str) -> dict[str, Any]:
    """The zoo config entry ``train`` resolves for ``algo`` on ``dataset`` (a peer: its counterpart's), raw."""
    from sb3_latent.zoo.config import ConfigError, default_config_path, load_config_file, select_entry

    if is_peer(algo):
        from sb3_latent.peers.d3rlpy_settings import PEERS, peer_name

        algo = PEERS[peer_name(algo)].ours or ""
    path = default_config_path(algo) if algo else None
    if path is None:
        return {}
    try:
        key, raw = select_entry(load_config_file(path), dataset, str(path))
    except ConfigError:
        return {}
    return {"entry": f"{path.name} [{key}]", "values": raw}


def cell_config(cell: Cell, n_timesteps: int, extra_args: Sequence[str] = ()) -> dict[str, Any]:
    """What a cell computes: its algorithm and variant settings, budget, train flags (not device or threads)
    and the zoo entry they resolve to. :func:`config_sha256` of this is the record's ``config_sha256``."""
    flags, skip = [], 0
    for arg in map(str, extra_args):
        if arg in _NOT_CONFIG:
            skip = _NOT_CONFIG[arg]
            skip = -1 if skip is None else skip  # -1: every value up to the next flag
        elif skip > 0 or (skip == -1 and not arg.startswith("-")):
            skip -= skip > 0
        else:
            skip = 0
            flags.append(arg)
    return {
        "algo": cell.spec.algo,
        "hyperparams": [list(kv) for kv in cell.spec.hyperparams],
        "finetune_hyperparams": [list(kv) for kv in cell.spec.finetune_hyperparams],
        "n_timesteps": cell.spec.n_timesteps(n_timesteps),
        "train_flags": flags,
        "zoo": _zoo_entry(cell.spec.algo, cell.dataset),
    }


def config_sha256(config: dict[str, Any]) -> str:
    """SHA-256 of a :func:`cell_config` as canonical JSON."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def read_record(out_dir: str | Path, cell: Cell, dataset_sha256: str, config_sha: str) -> dict[str, Any] | None:
    """The record's summary when it matches both hashes; None when there is none or its config differs.

    :raises RecordMismatch: a record of this cell made on other data (its ``dataset_sha256`` differs).
    """
    path = record_dir(out_dir, cell) / "summary.json"
    if not path.is_file():
        return None
    summary = json.loads(path.read_text())
    if summary.get("dataset_sha256") != dataset_sha256:
        raise RecordMismatch(
            f"{path} was made on other data: its dataset_sha256 is {summary.get('dataset_sha256')}, "
            f"{cell.dataset} here hashes to {dataset_sha256}. Restore the committed data (sb3-latent datasets "
            "restore) or move the record away; records of two builds never mix in one table."
        )
    return summary if summary.get("config_sha256") == config_sha else None


def write_record(out_dir: str | Path, cell: Cell, run_dir: str | Path, summary: dict[str, Any],
                 config: dict[str, Any]) -> Path:  # fmt: skip
    """Copy a finished run's small files into its record, its summary with the cell's config and hashes."""
    from sb3_latent.atomic import atomic_write_text

    target = record_dir(out_dir, cell)
    target.mkdir(parents=True, exist_ok=True)
    for name in RECORD_FILES[1:]:
        if (Path(run_dir) / name).is_file():
            shutil.copyfile(Path(run_dir) / name, target / name)
    record = {**summary, "cell_config": config, "config_sha256": config_sha256(config)}
    atomic_write_text(target / "summary.json", json.dumps(record, indent=2))  # last: a record without it is none
    return target
