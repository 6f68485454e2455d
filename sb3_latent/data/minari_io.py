"""Opening Minari datasets by id: the local Minari folder, the bundled datasets, or a download.

:func:`load` reads a dataset as :class:`~sb3_latent.data.OfflineData`; :func:`dataset_env` and
:func:`dataset_score_fn` read only what a dataset records about its env and reference scores,
without its episodes.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from sb3_latent.data.dataset import OfflineData, check_action_space, env_for_data
from sb3_latent.data.errors import DatasetError
from sb3_latent.data.scores import make_score_fn
from sb3_latent.data.spaces import flat_observation_space

if TYPE_CHECKING:  # pragma: no cover
    import minari

#: Datasets shipped inside the package: id -> folder under ``sb3_latent/datasets``.
BUNDLED_DATASETS: dict[str, str] = {
    "sb3-latent/hopper/mixed-v0": "hopper-mixed-v0",
}
BUNDLED_DIR = Path(__file__).resolve().parent.parent / "datasets"
DEFAULT_DATASET = "sb3-latent/hopper/mixed-v0"


def _datasets_root() -> Path:
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path())


def _open_minari(dataset_id: str, download: bool) -> minari.MinariDataset:
    import minari
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except (TypeError, ValueError) as exc:  # minari 0.5.4 raises a bare TypeError without "-vN"
        raise DatasetError(
            f"{dataset_id!r} is not a Minari dataset id: ids look like 'namespace/name-v0' and must end "
            "with a version, e.g. 'mujoco/hopper/medium-v0'."
        ) from exc

    local = _datasets_root() / dataset_id / "data"
    if local.exists():
        return minari.load_dataset(dataset_id)
    if dataset_id in BUNDLED_DATASETS:
        return minari.MinariDataset(BUNDLED_DIR / BUNDLED_DATASETS[dataset_id] / "data")
    if download:
        try:
            minari.download_dataset(dataset_id)
        except ImportError as exc:
            raise ImportError(
                f"Downloading {dataset_id} needs Minari's remote backend: pip install 'minari[hf]' "
                "(or pip install 'sb3-latent[download]')."
            ) from exc
        return minari.load_dataset(dataset_id)
    raise FileNotFoundError(
        f"Dataset {dataset_id!r} is not in the local Minari folder {local.parent.parent} "
        f"(MINARI_DATASETS_PATH={os.environ.get('MINARI_DATASETS_PATH', 'unset, default ~/.minari/datasets')}) "
        f"nor bundled with sb3-latent ({', '.join(BUNDLED_DATASETS)}). Download it with "
        f"sb3_latent.data.load({dataset_id!r}, download=True) or `minari download {dataset_id}` "
        "(needs pip install 'minari[hf]'), or record one with `sb3-latent collect`."
    )


def load(dataset_id: str = DEFAULT_DATASET, download: bool = False) -> OfflineData:
    """Load a Minari dataset by id as :class:`OfflineData`.

    Looks in the local Minari folder (``MINARI_DATASETS_PATH``), then in the datasets bundled
    with sb3-latent; with ``download=True`` fetches a missing one from Minari's remote server.
    """
    return OfflineData.from_minari(_open_minari(dataset_id, download))


def open_minari(dataset_id: str, download: bool = False) -> minari.MinariDataset:
    """The underlying :class:`minari.MinariDataset` (for its metadata or episode iterators)."""
    return _open_minari(dataset_id, download)


def dataset_env(dataset_id: str, env_id: str | None = None, eval_env: bool = True, **env_kwargs: Any) -> gym.Env:
    """The env of a dataset, built without reading its episodes; Dict observations flattened.

    The dataset's evaluation env (``eval_env=True``, falling back to its recording env) or its
    recording env, through Minari's ``recover_environment``; or ``gym.make(env_id, **env_kwargs)``
    when ``env_id`` is given. Its observations are flattened exactly as :func:`load` flattens the
    dataset's, so a policy trained on the data acts in it unchanged.

    :raises DatasetError: when the dataset records no env and no ``env_id`` is given, or when the
        env's spaces do not match the dataset's.
    """
    dataset = _open_minari(dataset_id, download=False)
    check_action_space(dataset.action_space, dataset_id)
    has_env = dataset.env_spec is not None or (eval_env and dataset.storage.metadata.get("eval_env_spec") is not None)
    recorded = functools.partial(dataset.recover_environment, eval_env=eval_env) if has_env else None
    return env_for_data(
        recorded, env_id, flat_observation_space(dataset.observation_space), dataset.action_space, dataset_id, **env_kwargs
    )


def dataset_spaces_env(dataset_id: str) -> gym.Env:
    """A :class:`~sb3_latent.data.SpacesOnlyEnv` with a dataset's (flattened) spaces, without reading its episodes."""
    from sb3_latent.data.no_env import SpacesOnlyEnv

    dataset = _open_minari(dataset_id, download=False)
    return SpacesOnlyEnv(flat_observation_space(dataset.observation_space), dataset.action_space, dataset_id=dataset_id)


def dataset_score_fn(dataset_id: str) -> Callable[[float | np.ndarray], np.ndarray] | None:
    """Raw env returns -> normalized scores with the dataset's reference scores (read from its
    metadata, not its episodes), or None when it records none. See :func:`normalized_score`."""
    meta = _open_minari(dataset_id, download=False).storage.metadata
    return make_score_fn(meta.get("ref_min_score"), meta.get("ref_max_score"))
