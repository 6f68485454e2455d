"""Benchmark suites committed as arrays: a dataset's content hash, export to ``.npz`` parts, restore to Minari.

D4RL and Minari publish the arrays, not the recipe: a SAC run drifts between machines, so the same
recording script gives other data elsewhere. A suite is a folder (``benchmarks/data/<name>/``) of

- one compressed ``.npz`` per *part*, a dataset that is not derived from others, in Minari's
  episode layout: ``observations`` (sum of T_i + 1, obs_dim) float32, ``actions`` (sum of T_i,
  act_dim) float32, ``rewards`` (sum of T_i,) float32, ``terminations`` / ``truncations`` bool,
  ``episode_lengths`` (n_episodes,) int64 and ``seeds`` (n_episodes,) int64 (-1: reset unseeded);
- ``manifest.json``: the SHA-256 of every file and every array, and each dataset id with its
  parts (``medium-expert`` = ``medium`` then ``expert``: rebuilt at restore, never stored twice),
  its Minari metadata, reference scores and :func:`dataset_sha256`.

:func:`restore_suite` checks every hash, then writes the datasets into ``MINARI_DATASETS_PATH``;
:func:`dataset_sha256` is what a run's ``summary.json`` records as ``dataset_sha256``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_latent.data.errors import DatasetError

if TYPE_CHECKING:  # pragma: no cover
    from sb3_latent.data.dataset import OfflineData

MANIFEST = "manifest.json"
#: the arrays of one part, in the order they are hashed
PART_ARRAYS = ("observations", "actions", "rewards", "terminations", "truncations", "episode_lengths", "seeds")
#: the Minari metadata a restored dataset gets from its manifest entry
METADATA_KEYS = ("description", "algorithm_name", "author", "ref_min_score", "ref_max_score",
                 "num_episodes_average_score", "env_spec", "eval_env_spec", "observation_space", "action_space")  # fmt: skip
#: the Minari metadata key of a restored dataset: which suite, which content hash
RESTORED_KEY = "sb3_latent_suite"


class SuiteError(DatasetError):
    """A committed suite cannot be restored: a file is missing or its content differs from the manifest's hash."""


# ----------------------------------------------------------------------------------------------
# Hashes
# ----------------------------------------------------------------------------------------------
def array_sha256(array: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and C-order bytes."""
    array = np.ascontiguousarray(array)
    digest = hashlib.sha256(f"{array.dtype.str}{array.shape}".encode())
    digest.update(memoryview(array).cast("B"))
    return digest.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


#: the transition arrays :func:`dataset_sha256` hashes, in order
HASHED = ("observations", "actions", "rewards", "next_observations", "terminations", "truncations", "episode_lengths")


def dataset_sha256(data: OfflineData | Mapping[str, np.ndarray]) -> str:
    """The content hash of a dataset: its transitions as an algorithm sees them (float32 observations, actions,
    rewards, next observations; bool ends; int64 episode lengths), so neither the file format nor float64 storage
    changes it. ``data``: an :class:`~sb3_latent.data.OfflineData`, or a mapping of the :data:`HASHED` arrays."""
    get = data.__getitem__ if isinstance(data, Mapping) else lambda name: getattr(data, name)
    dtypes = (np.float32,) * 4 + (bool, bool, np.int64)
    digest = hashlib.sha256()
    for name, dtype in zip(HASHED, dtypes, strict=True):
        digest.update(array_sha256(np.asarray(get(name), dtype=dtype)).encode())
    return digest.hexdigest()


def transitions(parts: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Parts (Minari's episode layout) concatenated as flat transitions, the :data:`HASHED` arrays."""
    obs, next_obs = [], []
    for arrays in parts:
        steps = np.concatenate([[0], np.cumsum(arrays["episode_lengths"])])
        for i in range(len(arrays["episode_lengths"])):
            episode = arrays["observations"][steps[i] + i : steps[i + 1] + i + 1]
            obs.append(episode[:-1])
            next_obs.append(episode[1:])
    cat = lambda key: np.concatenate([a[key] for a in parts])  # noqa: E731
    return {"observations": np.concatenate(obs), "actions": cat("actions"), "rewards": cat("rewards"),
            "next_observations": np.concatenate(next_obs), "terminations": cat("terminations"),
            "truncations": cat("truncations"), "episode_lengths": cat("episode_lengths")}  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Export: a Minari dataset -> one part
# ----------------------------------------------------------------------------------------------
def part_arrays(dataset_id: str, max_transitions: int | None = None) -> dict[str, np.ndarray]:
    """A local (or bundled) Minari dataset's episodes as one part's arrays (:data:`PART_ARRAYS`).

    :param max_transitions: keep the first episodes up to this many transitions (the last one cut and
        marked truncated); None: all.
    """
    import h5py

    from sb3_latent.data.minari_io import open_minari

    dataset = open_minari(dataset_id)
    with h5py.File(Path(dataset.storage.data_path) / "main_data.hdf5", "r") as f:
        seeds = [f[f"episode_{i}"].attrs.get("seed") for i in dataset.episode_indices]
    fields: dict[str, list[np.ndarray]] = {k: [] for k in PART_ARRAYS}
    total = 0
    for episode, seed in zip(dataset.storage.get_episodes(dataset.episode_indices), seeds, strict=True):
        obs = np.asarray(episode["observations"])
        if obs.dtype == object or obs.ndim != 2:
            raise DatasetError(f"{dataset_id}: suites hold Box observations only, got {dataset.observation_space}.")
        t = len(episode["rewards"])
        keep = t if max_transitions is None else min(t, max_transitions - total)
        if keep <= 0:
            break
        trunc = np.asarray(episode["truncations"], dtype=bool)[:keep].copy()
        term = np.asarray(episode["terminations"], dtype=bool)[:keep]
        if keep < t and not term[-1]:
            trunc[-1] = True
        fields["observations"].append(obs[: keep + 1].astype(np.float32))
        fields["actions"].append(np.asarray(episode["actions"], dtype=np.float32)[:keep].reshape(keep, -1))
        fields["rewards"].append(np.asarray(episode["rewards"], dtype=np.float32)[:keep])
        fields["terminations"].append(term)
        fields["truncations"].append(trunc)
        fields["episode_lengths"].append(np.array([keep], dtype=np.int64))
        fields["seeds"].append(np.array([-1 if seed is None else int(seed)], dtype=np.int64))
        total += keep
    return {k: np.concatenate(v) for k, v in fields.items()}


def write_part(arrays: Mapping[str, np.ndarray], path: Path) -> dict[str, Any]:
    """Write one part as a compressed ``.npz``; returns its manifest entry (file and array hashes, sizes)."""
    from sb3_latent.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **{k: arrays[k] for k in PART_ARRAYS})
    return {
        "sha256": file_sha256(path),
        "bytes": path.stat().st_size,
        "transitions": int(arrays["episode_lengths"].sum()),
        "episodes": len(arrays["episode_lengths"]),
        "arrays": {k: array_sha256(arrays[k]) for k in PART_ARRAYS},
    }


def dataset_entry(dataset_id: str, names: Sequence[str], parts: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, Any]:
    """A manifest's entry for ``dataset_id``: its parts (by file name), the Minari metadata of its local copy,
    and the content hash of the parts concatenated (what :func:`restore_suite` will write)."""
    from sb3_latent.data.minari_io import open_minari

    meta = json.loads((Path(open_minari(dataset_id).storage.data_path) / "metadata.json").read_text())
    flat = transitions([parts[name] for name in names])
    return {
        "parts": list(names),
        "transitions": len(flat["rewards"]),
        "episodes": len(flat["episode_lengths"]),
        "metadata": {k: _plain(meta[k]) for k in METADATA_KEYS if meta.get(k) is not None},
        "dataset_sha256": dataset_sha256(flat),
    }


def export_suite(
    out_dir: Path,
    parts: Mapping[str, str],
    datasets: Mapping[str, Sequence[str]],
    extra_files: Mapping[str, Path] = {},  # noqa: B006 - read only
    info: Mapping[str, Any] = {},  # noqa: B006 - read only
    max_transitions: int | None = None,
) -> dict[str, Any]:
    """Write a suite folder: each part (file name -> the local dataset it holds) as a ``.npz``, the extra files
    (file name -> source, e.g. the behaviour policies' SB3 zips) copied, and ``manifest.json``.

    :param datasets: dataset id -> the parts it is made of, in order (a dataset of one part is that part).
    :param info: more manifest keys (how the data was made, reference scores...).
    :param max_transitions: cut every part to its first episodes up to this many transitions.
    :return: the manifest.
    """
    import shutil

    from sb3_latent.atomic import atomic_write_text

    out_dir.mkdir(parents=True, exist_ok=True)
    arrays = {name: part_arrays(source, max_transitions) for name, source in parts.items()}
    files = {name: write_part(arrays[name], out_dir / name) for name in parts}
    for name, source in extra_files.items():
        shutil.copyfile(source, out_dir / name)
        files[name] = {"sha256": file_sha256(out_dir / name), "bytes": (out_dir / name).stat().st_size}
    entries = {dataset_id: dataset_entry(dataset_id, names, arrays) for dataset_id, names in datasets.items()}
    manifest = {**info, "files": files, "datasets": entries}
    atomic_write_text(out_dir / MANIFEST, json.dumps(manifest, indent=2))
    return manifest


def _plain(value: Any) -> Any:
    if isinstance(value, set | tuple):
        return sorted(value) if isinstance(value, set) else list(value)
    return value.item() if isinstance(value, np.generic) else value


# ----------------------------------------------------------------------------------------------
# The committed suites
# ----------------------------------------------------------------------------------------------
def suites_root() -> Path:
    """Where the committed suites lie: ``SB3_LATENT_SUITES``, else ``benchmarks/data`` of the working directory,
    else that of the checkout this package was installed from (an editable install)."""
    if os.environ.get("SB3_LATENT_SUITES"):
        return Path(os.environ["SB3_LATENT_SUITES"])
    here = Path.cwd() / "benchmarks" / "data"
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[2] / "benchmarks" / "data"


def committed_suites(root: Path | None = None) -> dict[str, dict[str, Any]]:
    """Suite name -> its manifest, for every ``<root>/<name>/manifest.json`` (none when the folder is absent)."""
    root = suites_root() if root is None else Path(root)
    if not root.is_dir():
        return {}
    return {p.parent.name: json.loads(p.read_text()) for p in sorted(root.glob(f"*/{MANIFEST}"))}


@dataclass(frozen=True)
class Restored:
    """One dataset :func:`restore_suite` wrote (or found already restored: ``skipped``)."""

    dataset_id: str
    transitions: int
    episodes: int
    dataset_sha256: str
    skipped: bool = False


def _checked_part(suite_dir: Path, name: str, entry: Mapping[str, Any]) -> dict[str, np.ndarray]:
    path = suite_dir / name
    if not path.is_file():
        raise SuiteError(f"{path} is missing: check out the repository's benchmarks/data again (git checkout -- {path}).")
    digest = file_sha256(path)
    if digest != entry["sha256"]:
        raise SuiteError(f"{path}: sha256 {digest} differs from the manifest's {entry['sha256']}; "
                         f"restore the file from git (git checkout -- {path}).")  # fmt: skip
    with np.load(path) as f:
        arrays = {k: f[k] for k in PART_ARRAYS}
    for key, expected in entry["arrays"].items():
        if array_sha256(arrays[key]) != expected:
            raise SuiteError(f"{path}: array {key!r} differs from the manifest's hash; restore the file from git.")
    return arrays


def _episodes(arrays: Mapping[str, np.ndarray], max_episodes: int | None) -> Iterator[Any]:
    from minari.data_collector import EpisodeBuffer

    lengths = arrays["episode_lengths"]
    n = len(lengths) if max_episodes is None else min(len(lengths), max_episodes)
    steps = np.concatenate([[0], np.cumsum(lengths)])
    for i in range(n):
        a, b = int(steps[i]), int(steps[i + 1])
        seed = int(arrays["seeds"][i])
        yield EpisodeBuffer(
            seed=None if seed < 0 else seed,
            observations=arrays["observations"][a + i : b + i + 1].astype(np.float64),
            actions=arrays["actions"][a:b],
            rewards=arrays["rewards"][a:b].astype(np.float64),
            terminations=arrays["terminations"][a:b],
            truncations=arrays["truncations"][a:b],
        )


def _already_restored(dataset_id: str, mark: Mapping[str, Any]) -> bool:
    from sb3_latent.data.minari_io import _datasets_root

    path = _datasets_root() / dataset_id / "data" / "metadata.json"
    try:
        return json.loads(path.read_text()).get(RESTORED_KEY) == json.dumps(dict(mark), sort_keys=True)
    except (OSError, ValueError):
        return False


def _write_dataset(dataset_id: str, entry: Mapping[str, Any], episodes: Iterator[Any], mark: dict[str, Any]) -> Any:
    import dataclasses

    from gymnasium.envs.registration import EnvSpec
    from minari.serialization import deserialize_space

    from sb3_latent.recording import DatasetWriter, dataset_metadata

    meta = entry["metadata"]
    env_spec = EnvSpec.from_json(meta["env_spec"]) if meta.get("env_spec") else None
    eval_spec = EnvSpec.from_json(meta["eval_env_spec"]) if meta.get("eval_env_spec") else env_spec
    author = meta.get("author")
    metadata = dataset_metadata(
        dataset_id, env_spec, eval_spec, measure_ref_scores=False, algorithm_name=meta.get("algorithm_name"),
        author=", ".join(author) if isinstance(author, list) else author, description=meta.get("description"),
    )  # fmt: skip
    writer = DatasetWriter(dataset_id, env_spec, deserialize_space(meta["observation_space"]),
                           deserialize_space(meta["action_space"]), metadata, overwrite=True, flush_steps=100_000)  # fmt: skip
    try:
        for episode in episodes:
            writer.add(dataclasses.replace(episode, id=writer.n_episodes))
        refs = {k: meta[k] for k in ("ref_min_score", "ref_max_score", "num_episodes_average_score") if k in meta}
        return writer.commit({**refs, RESTORED_KEY: json.dumps(mark, sort_keys=True)})
    except BaseException:
        writer.discard()
        raise


def restore_suite(
    name: str, root: Path | None = None, max_episodes: int | None = None, force: bool = False
) -> list[Restored]:
    """Check a committed suite's hashes and write its datasets into ``MINARI_DATASETS_PATH``.

    :param max_episodes: restore only the first episodes of each part (a slice, for tests and quick looks;
        its content hash is then its own, recorded in the result).
    :param force: rewrite datasets already restored from the same manifest.
    :raises SuiteError: an unknown suite, a missing file, or a file or array whose hash differs from the manifest.
    """
    from sb3_latent.data.minari_io import load

    suites = committed_suites(root)
    if name not in suites:
        raise SuiteError(f"no committed suite {name!r} under {suites_root() if root is None else root}; "
                         f"the suites there: {', '.join(suites) or 'none'}.")  # fmt: skip
    manifest = suites[name]
    suite_dir = (suites_root() if root is None else Path(root)) / name
    restored, loaded = [], {}
    for dataset_id, entry in manifest["datasets"].items():
        mark = {"suite": name, "dataset_sha256": entry["dataset_sha256"], "max_episodes": max_episodes}
        if not force and _already_restored(dataset_id, mark):
            restored.append(Restored(dataset_id, entry["transitions"], entry["episodes"], entry["dataset_sha256"], True))
            continue
        for part in entry["parts"]:
            if part not in loaded:
                loaded[part] = _checked_part(suite_dir, part, manifest["files"][part])
        episodes = (ep for part in entry["parts"] for ep in _episodes(loaded[part], max_episodes))
        _write_dataset(dataset_id, entry, episodes, mark)
        data = load(dataset_id)
        sha = dataset_sha256(data)
        if max_episodes is None and sha != entry["dataset_sha256"]:
            raise SuiteError(f"{dataset_id} restored from {suite_dir} hashes to {sha}, not the manifest's "
                             f"{entry['dataset_sha256']}: the minari or numpy version changed how it is stored.")  # fmt: skip
        restored.append(Restored(dataset_id, len(data), data.n_episodes, sha))
    return restored
