"""The CVAE cache: a CVAE is trained once per (dataset, CVAE settings, its seed) and reused by every run
that asks for the same (the zoo's PLAS trains one per run seed, ``cvae_seed: null``; ``cvae_seed: 0``
shares one across seeds).

``<cache_dir>/<key>/cvae.safetensors`` with ``key`` a hash of the dataset's (observation,
action) pairs and the settings; ``cvae.json`` beside it records how it was trained. A
``filelock.FileLock`` (which works on every OS) makes parallel runs wait for one training
instead of each training the same; the file is written to a temporary name and renamed, so a
reader never sees half a file.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock

from sb3_latent.atomic import atomic_path, atomic_write_text
from sb3_latent.data import OfflineData
from sb3_latent.plas.agent import CVAE_FILE
from sb3_latent.plas.cvae_training import train_cvae

#: where ``make_plas`` keeps CVAEs when no ``cache_dir`` is given
CACHE_ENV_VAR = "SB3_LATENT_CVAE_CACHE"

#: train_cvae's settings with the reference code's values (Zhou et al. 2020), read from its signature;
#: a seed (0) and observation normalisation are on by default here
DEFAULT_CVAE_SETTINGS: dict[str, Any] = {
    **{
        name: inspect.signature(train_cvae).parameters[name].default
        for name in ("n_steps", "batch_size", "learning_rate", "hidden_sizes", "latent_dim", "kl_weight")
    },
    "seed": 0,
    "normalize_observations": True,
}
DEFAULT_CVAE_SETTINGS["hidden_sizes"] = list(DEFAULT_CVAE_SETTINGS["hidden_sizes"])


def default_cache_dir() -> Path:
    """``$SB3_LATENT_CVAE_CACHE``, else ``~/.cache/sb3-latent/cvae``."""
    return Path(os.environ.get(CACHE_ENV_VAR) or Path.home() / ".cache" / "sb3-latent" / "cvae")


def cvae_settings(**overrides: Any) -> dict[str, Any]:
    """The full, typed settings dict (the cache key depends on it): defaults, then ``overrides``."""
    unknown = set(overrides) - set(DEFAULT_CVAE_SETTINGS)
    if unknown:
        raise ValueError(f"unknown CVAE settings {sorted(unknown)}; valid: {sorted(DEFAULT_CVAE_SETTINGS)}")
    s = {**DEFAULT_CVAE_SETTINGS, **overrides}
    return {
        "n_steps": int(s["n_steps"]),
        "batch_size": int(s["batch_size"]),
        "learning_rate": float(s["learning_rate"]),
        "hidden_sizes": [int(h) for h in s["hidden_sizes"]],
        "latent_dim": None if s["latent_dim"] is None else int(s["latent_dim"]),
        "kl_weight": float(s["kl_weight"]),
        "seed": int(s["seed"]),
        "normalize_observations": bool(s["normalize_observations"]),
    }


def dataset_fingerprint(data: OfflineData) -> str:
    """A hash of the dataset's (observation, action) pairs: what the CVAE is fitted to."""
    h = hashlib.blake2b(digest_size=16)
    h.update(str(data.dataset_id).encode())
    h.update(np.asarray(data.observations.shape, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(data.observations).tobytes())
    h.update(np.ascontiguousarray(data.actions).tobytes())
    return h.hexdigest()


def cvae_cache_key(data: OfflineData, settings: dict[str, Any]) -> str:
    payload = json.dumps({"data": dataset_fingerprint(data), "cvae": settings}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def cached_cvae(
    data: OfflineData,
    settings: dict[str, Any],
    cache_dir: str | Path,
    device: Any = "auto",
    progress_bar: bool = False,
    verbose: int = 0,
) -> tuple[Path, dict[str, Any]]:
    """The CVAE file for ``data`` and ``settings`` (see :func:`cvae_settings`): trained once, then reused.

    :return: the file's path and what happened (``cvae_cached``, ``cvae_path``; after a training
        also ``cvae_wall_s`` and ``cvae_gradient_steps_per_s``).
    """
    from stable_baselines3.common.logger import configure

    key = cvae_cache_key(data, settings)
    folder = Path(cache_dir) / key
    path = folder / CVAE_FILE
    folder.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(Path(cache_dir) / f"{key}.lock")):
        if path.is_file():
            if verbose:
                print(f"Reusing the CVAE trained for these data and CVAE settings: {path}")
            return path, {"cvae_cached": True, "cvae_path": str(path)}
        folder.mkdir(parents=True, exist_ok=True)
        logger = configure(str(folder), ["csv"])
        tick = time.perf_counter()
        cvae = train_cvae(data, device=device, progress_bar=progress_bar, logger=logger, **settings)
        seconds = time.perf_counter() - tick
        logger.close()
        with atomic_path(path) as tmp:
            cvae.save(tmp)
        meta = {
            "dataset": data.dataset_id,
            "settings": settings,
            "wall_s": seconds,
            "gradient_steps_per_s": settings["n_steps"] / seconds if seconds > 0 else None,
        }
        atomic_write_text(folder / "cvae.json", json.dumps(meta, indent=2))
    return path, {
        "cvae_cached": False,
        "cvae_path": str(path),
        "cvae_wall_s": seconds,
        "cvae_gradient_steps_per_s": meta["gradient_steps_per_s"],
    }
