"""Where a fine-tune run keeps its online transitions, and the Minari dataset they make."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent.data import OfflineData
from sb3_latent.finetune.adapt import env_action_space
from sb3_latent.finetune.journal import OnlineDataset
from sb3_latent.recording import CollectError, check_dataset_id, dataset_metadata

#: the run folder's journal of online transitions (:class:`~sb3_latent.finetune.journal.TransitionJournal`)
JOURNAL_DIR = "online"
#: the run folder's Minari dataset of them (``minari.MinariDataset(run / ONLINE_DATASET_DIR / "data")``)
ONLINE_DATASET_DIR = "online_dataset"


def online_dataset_id(save_dir: str | Path) -> str:
    """The Minari id the online data carries: ``<ALGO folder>/<run folder>-v0`` (``finetune-plas/<slug>_1-v0``)."""
    path = Path(save_dir).resolve()
    parent, name = (re.sub(r"[^A-Za-z0-9_.-]+", "-", p) for p in (path.parent.name, path.name))
    dataset_id = f"{parent}/{name}-v0"
    try:
        check_dataset_id(dataset_id)
    except CollectError:  # e.g. a one-letter parent folder
        dataset_id = f"finetune/{name or 'run'}-v0"
    return dataset_id


def _raw_spec(env: gym.Env | VecEnv) -> Any:
    if isinstance(env, VecEnv):
        env = env.envs[0] if getattr(env, "envs", None) else None  # type: ignore[attr-defined]
    return None if env is None else env.unwrapped.spec


def open_online_dataset(
    path: str | Path, model: OffPolicyAlgorithm, env: gym.Env | VecEnv, data: OfflineData | Any
) -> OnlineDataset:
    """A new (empty) :class:`OnlineDataset` at ``path`` for ``model`` acting in ``env``, seeded from ``data``.

    The env spec and reference scores are the source dataset's, so the online data opens, makes
    its env and scores its episodes as the dataset does; actions are the env's (under PLAS's wrapper).
    """
    is_data = isinstance(data, OfflineData)
    env_spec = (data.env_spec if is_data else None) or _raw_spec(env)
    eval_spec = (data.eval_env_spec if is_data else None) or env_spec
    dataset_id = online_dataset_id(Path(path).parent)
    source = (data.dataset_id if is_data else None) or "the offline data"
    metadata = dataset_metadata(
        dataset_id, env_spec, eval_spec, measure_ref_scores=False, algorithm_name=f"sb3-latent finetune ({type(model).__name__})",
        description=f"Online transitions of {type(model).__name__} fine-tuned after training on {source}.",
    )  # fmt: skip
    if is_data and data.has_ref_scores:
        metadata.update(ref_min_score=data.ref_min_score, ref_max_score=data.ref_max_score)
    return OnlineDataset(path, model.observation_space, env_action_space(env), env_spec, metadata)  # type: ignore[arg-type]


def load_online_data(run_dir: str | Path) -> OfflineData:
    """The online transitions of a fine-tune run folder as :class:`OfflineData` (train on them like any dataset)."""
    import minari

    return OfflineData.from_minari(minari.MinariDataset(Path(run_dir) / ONLINE_DATASET_DIR / "data"))
