"""Every dataset a user can train on here, in one table: local Minari datasets, the bundled ones, the committed suites.

``sb3-latent datasets list`` and ``show`` print what :func:`catalog` and :func:`describe` return.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.data.errors import DatasetError


@dataclass
class DatasetInfo:
    """One dataset's row: where it is, its size, spaces (Minari's serialized form, shortened) and reference scores."""

    dataset_id: str
    source: str  # "local", "bundled", or "suite NAME" (restored or not: ``local`` tells)
    steps: int
    episodes: int
    observation_space: str
    action_space: str
    ref_min_score: float | None
    ref_max_score: float | None
    local: bool = True  # readable now by ``sb3_latent.data.load`` (restored, bundled or recorded)
    extra: dict[str, Any] = field(default_factory=dict)


def _space(text: Any) -> str:
    """A Minari-serialized space as ``Box(17,) float64``."""
    try:
        space = json.loads(text) if isinstance(text, str) else dict(text)
    except (TypeError, ValueError):
        return str(text)
    if space.get("type") == "Box":
        return f"Box{tuple(space.get('shape', ()))} {space.get('dtype', '')}".strip()
    return str(space.get("type", text))


def _info(dataset_id: str, meta: dict[str, Any], source: str, local: bool) -> DatasetInfo:
    return DatasetInfo(
        dataset_id, source, int(meta.get("total_steps", meta.get("transitions", 0))),
        int(meta.get("total_episodes", meta.get("episodes", 0))), _space(meta.get("observation_space")),
        _space(meta.get("action_space")), meta.get("ref_min_score"), meta.get("ref_max_score"), local,
    )  # fmt: skip


def catalog() -> list[DatasetInfo]:
    """Every dataset of the local Minari folder, every bundled one, and every dataset of a committed suite
    (a suite's dataset that is also local is listed once, as the suite's, marked restored)."""
    import minari

    from sb3_latent.data.minari_io import BUNDLED_DATASETS, BUNDLED_DIR
    from sb3_latent.data.suites import committed_suites

    local = minari.list_local_datasets()
    rows: dict[str, DatasetInfo] = {}
    for name, manifest in committed_suites().items():
        for dataset_id, entry in manifest["datasets"].items():
            meta = {**entry["metadata"], "transitions": entry["transitions"], "episodes": entry["episodes"]}
            rows[dataset_id] = _info(dataset_id, meta, f"suite {name}", dataset_id in local or dataset_id in BUNDLED_DATASETS)
    for dataset_id, meta in sorted(local.items()):
        rows.setdefault(dataset_id, _info(dataset_id, dict(meta), "local", True))
    for dataset_id, folder in BUNDLED_DATASETS.items():
        meta = json.loads((BUNDLED_DIR / folder / "data" / "metadata.json").read_text())
        rows.setdefault(dataset_id, _info(dataset_id, meta, "bundled", True))
    return list(rows.values())


def _suite_returns(dataset_id: str) -> tuple[np.ndarray, dict[str, Any]] | None:
    """Episode returns of a committed suite's dataset read from its parts (no restore), and its manifest entry."""
    from sb3_latent.data.suites import committed_suites, suites_root

    for name, manifest in committed_suites().items():
        entry = manifest["datasets"].get(dataset_id)
        if entry is None:
            continue
        returns = []
        for part in entry["parts"]:
            path = Path(suites_root()) / name / part
            if not path.is_file():
                raise DatasetError(f"{path} is missing: check out benchmarks/data again, or run `sb3-latent datasets restore`.")
            with np.load(path) as f:
                starts = np.concatenate([[0], np.cumsum(f["episode_lengths"])[:-1]])
                returns.append(np.add.reduceat(f["rewards"].astype(np.float64), starts))
        return np.concatenate(returns), entry
    return None


def describe(dataset_id: str) -> tuple[DatasetInfo, dict[str, Any]]:
    """One dataset's row and its details: description, content hash, and its episodes' returns as normalized
    scores (``min`` / ``mean`` / ``max``; raw returns where it has no reference scores).

    :raises DatasetError: an id that is neither local, bundled nor in a committed suite.
    """
    rows = {row.dataset_id: row for row in catalog()}
    if dataset_id not in rows:
        raise DatasetError(f"no dataset {dataset_id!r} here; `sb3-latent datasets list` shows the local, bundled "
                           "and committed ones.")  # fmt: skip
    row = rows[dataset_id]
    from sb3_latent.data.scores import make_score_fn
    from sb3_latent.data.suites import dataset_sha256

    details: dict[str, Any] = {}
    if row.local:
        from sb3_latent.data.minari_io import load, open_minari

        data = load(dataset_id)
        returns = data.episode_returns()
        details["description"] = open_minari(dataset_id).storage.metadata.get("description")
        details["dataset_sha256"] = dataset_sha256(data)
    else:
        found = _suite_returns(dataset_id)
        assert found is not None
        returns, entry = found
        details["description"] = entry["metadata"].get("description")
        details["dataset_sha256"] = entry["dataset_sha256"]
    score = make_score_fn(row.ref_min_score, row.ref_max_score)
    values = np.asarray(score(returns) if score is not None else returns, dtype=np.float64)
    details["score"] = "normalized score" if score is not None else "return"
    details.update(min=float(values.min()), mean=float(values.mean()), max=float(values.max()))
    return row, details
