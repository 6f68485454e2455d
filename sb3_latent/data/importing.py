"""Logs without an env -> a Minari dataset (``sb3-latent import``), usable by id like any other.

:func:`write_dataset` writes an :class:`OfflineData` as a Minari dataset with no env spec (only
its spaces), through the same writer as ``sb3-latent collect``
(:class:`sb3_latent.recording.DatasetWriter`): into a hidden staging folder, moved to its id
with one rename once complete, so a failed or interrupted import leaves nothing behind (and
``overwrite`` replaces the old dataset only then). ``sb3_latent.data.load(id)`` reads it back as
the same transitions. :func:`import_log` reads a log file first (:mod:`sb3_latent.data.log_files`).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces

from sb3_latent.data.arrays import from_arrays
from sb3_latent.data.dataset import OfflineData
from sb3_latent.data.errors import DatasetError
from sb3_latent.data.log_files import read_log

if TYPE_CHECKING:  # pragma: no cover
    import minari


def _check_new_id(dataset_id: str, overwrite: bool) -> None:
    """Raise :class:`DatasetError` for a malformed id, or an existing one without ``overwrite``."""
    from minari.storage.datasets_root_dir import get_dataset_path

    from sb3_latent.recording import CollectError, check_dataset_id

    try:
        check_dataset_id(dataset_id)
    except CollectError as exc:
        raise DatasetError(str(exc)) from None
    target = Path(get_dataset_path()) / dataset_id
    if target.exists() and not overwrite:
        raise DatasetError(
            f"Dataset {dataset_id} already exists at {target}; pass --overwrite (overwrite=True) to replace it."
        )


def _check_one_sequence(data: OfflineData) -> None:
    """Within an episode, step t's next observation must be step t+1's observation (Minari stores one sequence)."""
    inner = np.ones(len(data), dtype=bool)
    inner[np.cumsum(data.episode_lengths) - 1] = False
    idx = np.flatnonzero(inner)
    close = np.isclose(data.next_observations[idx], data.observations[idx + 1], rtol=1e-5, atol=1e-6).all(axis=1)
    if not close.all():
        i = int(idx[~close][0])
        raise DatasetError(
            f"{data.dataset_id or 'the data'}: the next observation of step {i} differs from the observation of step "
            f"{i + 1} in the same episode; a Minari episode stores one observation sequence, so end the episode there "
            "(a flag or an episode id) or drop next_observations."
        )


def _bounds_box(bounds: tuple[Any, Any], actions: np.ndarray) -> spaces.Box:
    """A float32 Box from ``(low, high)`` (numbers or one per dimension) for ``actions`` (N, act_dim) or (N,)."""
    low, high = bounds
    if low is None or high is None:
        raise DatasetError("give both the actions' low and high bounds (--action-low, --action-high) or neither.")
    dims = (int(np.prod(np.shape(actions)[1:])),)
    try:
        low, high = (np.broadcast_to(np.asarray(b, dtype=np.float32).reshape(-1), dims) for b in (low, high))
    except ValueError:
        raise DatasetError(
            f"the action bounds {list(np.ravel(low))}, {list(np.ravel(high))} do not fit {dims[0]} action dimensions; "
            "give one number or one per dimension."
        ) from None
    if not (low < high).all():
        raise DatasetError(f"the action low bounds {low.tolist()} must be below the high ones {high.tolist()}.")
    return spaces.Box(low.copy(), high.copy(), dtype=np.float32)


def write_dataset(
    data: OfflineData,
    dataset_id: str,
    *,
    overwrite: bool = False,
    description: str | None = None,
    author: str | None = None,
    algorithm_name: str = "sb3-latent import",
) -> minari.MinariDataset:
    """Write ``data`` as the Minari dataset ``dataset_id`` in ``MINARI_DATASETS_PATH``, without an env spec.

    Each episode of ``T`` steps is stored with its ``T + 1`` observations (the last one is its
    last step's next observation); ``data.ref_min_score`` / ``ref_max_score``, when set, go to
    the metadata as ``sb3-latent collect`` writes them.

    :raises DatasetError: a malformed or existing id (without ``overwrite``), or next
        observations that are not the following step's observation within an episode.
    """
    from minari.data_collector import EpisodeBuffer

    from sb3_latent.recording import DatasetWriter, dataset_metadata

    _check_new_id(dataset_id, overwrite)
    _check_one_sequence(data)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*env_spec is None.*", category=UserWarning)
        metadata = dataset_metadata(
            dataset_id, None, None, measure_ref_scores=False,
            algorithm_name=algorithm_name, author=author,
            description=description or f"Imported with sb3-latent from logged data, without an env ({len(data)} steps).",
        )
    writer = DatasetWriter(dataset_id, None, data.observation_space, data.action_space, metadata, overwrite=overwrite)
    try:
        for start, length in zip(data.episode_starts, data.episode_lengths, strict=True):
            steps = slice(int(start), int(start + length))
            writer.add(EpisodeBuffer(
                id=writer.n_episodes,
                observations=np.concatenate([data.observations[steps], data.next_observations[steps][-1:]]),
                actions=data.actions[steps],
                rewards=data.rewards[steps],
                terminations=data.terminations[steps],
                truncations=data.truncations[steps],
            ))
        refs = {"ref_min_score": data.ref_min_score, "ref_max_score": data.ref_max_score} if data.has_ref_scores else {}
        return writer.commit(refs)
    except BaseException:
        writer.discard()
        raise


def import_log(
    path: str | Path,
    dataset_id: str,
    *,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Box | tuple[Any, Any] | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    overwrite: bool = False,
    description: str | None = None,
    author: str | None = None,
    truncate_last_episode: bool = False,
    **columns: Any,
) -> minari.MinariDataset:
    """Read a ``.npz`` / ``.csv`` / ``.parquet`` log and write it as the Minari dataset ``dataset_id``.

    ``columns`` are :func:`~sb3_latent.data.log_files.read_log`'s keyword arguments, naming the
    file's keys and columns (``keys``, ``observation_prefix``, ``action_prefix``,
    ``next_observations_key``, ``next_observation_prefix``, ``episode_id_key``); the
    episodes, next observations, spaces and checks as in :func:`~sb3_latent.data.from_arrays`
    (its warnings too); the writing as in :func:`write_dataset`. The id is checked before the
    file is read.

    :param action_space: a Box, or ``(low, high)``: numbers or one per action dimension
        (``--action-low`` / ``--action-high``), broadcast to the data's action dimensions.
    :param truncate_last_episode: treat a last episode with neither flag set as truncated at the
        end of the log (``--truncate-last-episode``) instead of raising.
    :raises DatasetError: bad input, one line saying what to change; nothing is written.
    :raises ImportError: a Parquet file without pandas/pyarrow.
    """
    _check_new_id(dataset_id, overwrite)
    arrays = read_log(path, **columns)
    if isinstance(action_space, tuple):
        action_space = _bounds_box(action_space, arrays["actions"])
    data = from_arrays(
        **arrays, observation_space=observation_space, action_space=action_space,
        dataset_id=dataset_id, ref_min_score=ref_min_score, ref_max_score=ref_max_score,
        truncate_last_episode=truncate_last_episode,
    )
    return write_dataset(
        data, dataset_id, overwrite=overwrite, author=author,
        description=description or f"Imported with sb3-latent from {Path(path).name}, without an env ({len(data)} steps).",
    )
