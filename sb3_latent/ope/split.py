"""Training / validation splits of a dataset by whole episodes, recorded as JSON in a run folder.

Off-policy evaluation judges a policy on episodes it was not trained on: the validation split's
initial states are where its value is estimated, its transitions where the critic's TD error is
measured. Splitting by whole episodes (never by transitions) keeps every validation transition's
successor in the validation split and every held-out initial state a true ``reset()`` state.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.atomic import atomic_write_text
from sb3_latent.data import DatasetError, OfflineData

#: the split of a run, in its folder: ``{"validation_episodes": [...], "fraction": ..., "seed": ...}``
SPLIT_FILE = "ope_split.json"


def episode_subset(data: OfflineData, episodes: Sequence[int] | np.ndarray) -> OfflineData:
    """The transitions of ``episodes`` (indices into ``data``'s episodes, kept in dataset order).

    Metadata (dataset id, reference scores, env specs, reward scale) is kept; the observation
    statistics are those of the subset (recomputed on first use).
    """
    idx = np.unique(np.asarray(episodes, dtype=np.int64))
    if idx.size == 0:
        raise DatasetError("An episode subset needs at least one episode.")
    if idx[0] < 0 or idx[-1] >= data.n_episodes:
        raise DatasetError(
            f"Episode indices {idx.min()}..{idx.max()} are outside {data.dataset_id or 'the dataset'}'s "
            f"{data.n_episodes} episodes: the split was recorded for another dataset (or another version of it)."
        )
    starts, lengths = data.episode_starts[idx], data.episode_lengths[idx]
    rows = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths, strict=True)])
    fields = ("observations", "actions", "rewards", "next_observations", "terminations", "truncations")
    subset = dataclasses.replace(
        data, **{k: getattr(data, k)[rows] for k in fields}, episode_lengths=lengths.copy(), _stats={}
    )
    subset.validate()
    return subset


def split_episodes(
    data: OfflineData,
    fraction: float = 0.1,
    seed: int = 0,
    validation_episodes: Sequence[int] | None = None,
) -> tuple[OfflineData, OfflineData, dict[str, Any]]:
    """Hold out ``round(fraction * n_episodes)`` whole episodes, drawn with ``seed``.

    :param validation_episodes: the held-out episode indices to use instead of drawing them (a
        split recorded in a run folder, :func:`read_split`).
    :return: ``(train, validation, info)``; ``info`` is JSON-serialisable (``validation_episodes``
        sorted, ``fraction``, ``seed``, ``n_episodes``, ``n_validation_transitions``, ``dataset_id``),
        what :func:`write_split` records.
    :raises DatasetError: with fewer than 2 episodes, or a split leaving either side empty.
    """
    n = data.n_episodes
    name = data.dataset_id or "The dataset"
    if validation_episodes is None:
        if not 0.0 < fraction < 1.0:
            raise DatasetError(f"The validation fraction must be in (0, 1), got {fraction}.")
        if n < 2:
            raise DatasetError(
                f"{name} holds {n} episode: a validation split needs at least 2 whole episodes. "
                "Record more episodes (sb3-latent collect) or evaluate with rollouts instead."
            )
        n_val = int(round(fraction * n))
        if n_val == 0:
            raise DatasetError(
                f"{name} holds {n} episodes: fraction={fraction} holds out 0 of them. Use a fraction of at "
                f"least {0.5 / n:.3g} (one episode) or a dataset with at least {int(np.ceil(0.5 / fraction))} episodes."
            )
        held_out = np.sort(np.random.default_rng(seed).permutation(n)[:n_val])
    else:
        held_out = np.unique(np.asarray(validation_episodes, dtype=np.int64))
    if held_out.size >= n:
        raise DatasetError(
            f"{name} holds {n} episodes and the split holds out {held_out.size}: no training episode is "
            "left. Use a smaller validation fraction."
        )
    train = episode_subset(data, np.setdiff1d(np.arange(n), held_out))
    validation = episode_subset(data, held_out)
    info = {
        "validation_episodes": [int(i) for i in held_out],
        "fraction": float(fraction) if validation_episodes is None else float(held_out.size / n),
        "seed": int(seed),
        "n_episodes": int(n),
        "n_validation_transitions": len(validation),
        "dataset_id": data.dataset_id,
    }
    return train, validation, info


def write_split(run_dir: str | Path, info: dict[str, Any]) -> Path:
    """Record a split's ``info`` (from :func:`split_episodes`) as ``RUN_DIR/ope_split.json``, atomically."""
    return atomic_write_text(Path(run_dir) / SPLIT_FILE, json.dumps(info, indent=2))


def read_split(run_dir: str | Path) -> dict[str, Any] | None:
    """The split recorded in ``run_dir`` (:data:`SPLIT_FILE`), or None when the run recorded none."""
    path = Path(run_dir) / SPLIT_FILE
    if not path.is_file():
        return None
    info = json.loads(path.read_text())
    if not isinstance(info, dict) or not isinstance(info.get("validation_episodes"), list):
        raise DatasetError(f"{path} holds no list 'validation_episodes': rewrite it or delete it to split anew.")
    return info
