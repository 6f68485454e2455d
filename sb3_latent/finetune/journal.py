"""Every online transition on disk as it is collected, in whole files, and as a Minari dataset.

- :class:`TransitionJournal`: ``online/steps_<A>-<B>.npz`` holds env steps ``A + 1 .. B``, each
  file written to a temporary name and renamed, so a run killed at any moment (even SIGKILL)
  leaves whole files. It is what a resumed run rebuilds the online part of its replay buffer from.
- :class:`OnlineDataset`: the same transitions as a Minari dataset in the run folder
  (``online_dataset/data``), appended one finished episode at a time; actions in the env's units
  (PLAS: the decoded actions), rewards raw, so any algorithm trains on it. It is derived from the
  journal: a resumed run writes it again from the journal.
- :class:`OnlineRecorder`: the SB3 callback that collects each env step from ``collect_rollouts``'
  locals, writes each finished episode to the dataset and the steps to the journal every
  ``flush_freq`` steps (the checkpoint frequency, before the checkpoint of that step is saved).
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

from sb3_latent.atomic import atomic_write

#: the journal's arrays, one row per env step; ``actions`` as the replay buffer holds them (SB3's
#: [-1, 1] units, PLAS: latents), ``env_actions`` in the env's units, ``rewards`` raw
FIELDS = ("observations", "actions", "env_actions", "rewards", "next_observations", "terminations", "truncations")
_CHUNK = re.compile(r"steps_(\d+)-(\d+)\.npz$")
Rows = dict[str, np.ndarray]


def _concat(parts: list[Rows]) -> Rows:
    parts = [p for p in parts if len(p.get("rewards", ()))]
    return {k: np.concatenate([p[k] for p in parts]) for k in FIELDS} if parts else {}


class TransitionJournal:
    """The online transitions of one fine-tune run, in atomically written chunk files under ``folder``."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    def chunks(self) -> list[tuple[int, int, Path]]:
        """``(first step - 1, last step, path)`` of every chunk, in step order."""
        found = [(int(m.group(1)), int(m.group(2)), p) for p in self.folder.glob("steps_*.npz") if (m := _CHUNK.search(p.name))]
        return sorted(found)

    def write(self, start: int, rows: Rows) -> Path:
        """Write ``rows`` (env steps ``start + 1 ..``) as one chunk."""
        end = start + len(rows["rewards"])
        return atomic_write(self.folder / f"steps_{start}-{end}.npz", lambda f: np.savez(f, **rows))

    def read(self) -> Rows:
        """Every transition from step 1 on, up to the first gap (empty when there is none).

        Where chunks overlap (a :meth:`cut` killed before it deleted the old ones) the longest wins.
        """
        longest: dict[int, tuple[int, Path]] = {}
        for start, end, path in self.chunks():
            if end > longest.get(start, (-1, path))[0]:
                longest[start] = (end, path)
        parts, step = [], 0
        while step in longest:
            end, path = longest[step]
            with np.load(path) as chunk:
                parts.append({k: chunk[k] for k in FIELDS})
            step = end
        return _concat(parts)

    def cut(self, step: int) -> Rows:
        """Keep steps ``1 .. step`` only (a resume from the checkpoint of ``step``) and return them.

        They are written again as one chunk, then the old chunks are deleted. The last kept step is
        marked truncated unless it ended its episode, since the env is reset after it.
        """
        rows = {k: v[:step] for k, v in self.read().items()}
        keep = None
        if len(rows.get("rewards", ())):
            if not (rows["terminations"][-1] or rows["truncations"][-1]):
                rows["truncations"][-1] = True
            keep = self.write(0, rows)
        for _, _, path in self.chunks():
            if path != keep:
                path.unlink()
        return rows


class OnlineDataset:
    """The online transitions as a Minari dataset at ``path`` (``path / "data"`` opens with ``minari.MinariDataset``).

    :param metadata: Minari metadata (``sb3_latent.recording.dataset_metadata`` with
        ``measure_ref_scores=False``), written at once; the reference scores of the source dataset
        can be added to it, so the normalized score of the online data is the dataset's.
    """

    def __init__(self, path: str | Path, observation_space: spaces.Box, action_space: spaces.Box, env_spec: Any,
                 metadata: dict[str, Any]):  # fmt: skip
        from minari.dataset.minari_storage import MinariStorage

        # absolute: Minari's storage joins the paths it globs onto its own data path (relative: doubled)
        self.path = Path(path).resolve()
        shutil.rmtree(self.path, ignore_errors=True)
        self.path.mkdir(parents=True)
        self.storage = MinariStorage.new(self.path / "data", observation_space, action_space, env_spec=env_spec)
        self.storage.update_metadata(metadata)
        self.observation_space, self.action_space = observation_space, action_space
        self.n_episodes = 0
        self._open: list[Rows] = []  # rows of the episode not finished yet

    def add(self, rows: Rows) -> None:
        """Add consecutive transitions; every episode they finish is written, the rest waits for its end."""
        from minari.data_collector import EpisodeBuffer

        rows = _concat([*self._open, rows])
        if not rows:
            return
        ends = np.flatnonzero(rows["terminations"] | rows["truncations"])
        episodes, first = [], 0
        for end in ends:
            obs = np.concatenate([rows["observations"][first : end + 1], rows["next_observations"][end : end + 1]])
            episodes.append(EpisodeBuffer(
                id=self.n_episodes + len(episodes),
                observations=obs.astype(self.observation_space.dtype),
                actions=rows["env_actions"][first : end + 1].astype(self.action_space.dtype),
                rewards=rows["rewards"][first : end + 1].astype(np.float64),
                terminations=rows["terminations"][first : end + 1],
                truncations=rows["truncations"][first : end + 1],
            ))  # fmt: skip
            first = end + 1
        if episodes:
            self.storage.update_episodes(episodes)
            self.n_episodes += len(episodes)
        self._open = [{k: v[first:] for k, v in rows.items()}] if first < len(rows["rewards"]) else []

    def close_episode(self) -> None:
        """Write the unfinished episode, its last step marked truncated (the run ends there)."""
        if self._open:
            rows = _concat(self._open)
            self._open = []
            rows["truncations"][-1] = True
            self.add(rows)


class OnlineRecorder(BaseCallback):
    """Records each env step of ``collect_rollouts``: the dataset gets each episode as it ends, the journal
    the steps every ``flush_freq`` steps.

    SB3 calls the callbacks before it stores the step in the replay buffer, so the step's
    observation is still the model's ``_last_obs``; the rest comes from the rollout's locals
    (``buffer_actions``, ``actions``, ``rewards``, ``dones``, ``infos`` with the terminal
    observation and ``TimeLimit.truncated``). One env (``n_envs=1``).

    :param to_env_action: ``(obs, buffer actions) -> env actions`` (PLAS: decoding); None: the actions sent.
    """

    def __init__(self, journal: TransitionJournal, flush_freq: int, dataset: OnlineDataset | None = None,
                 to_env_action: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None):  # fmt: skip
        super().__init__()
        self.journal, self.flush_freq, self.dataset, self.to_env_action = journal, int(flush_freq), dataset, to_env_action
        self._rows: dict[str, list] = {k: [] for k in FIELDS}
        self._start = 0  # the env step before the first recorded one
        self._given = 0  # recorded steps already handed to the dataset

    def _on_training_start(self) -> None:
        self._start = self.model.num_timesteps

    def _on_step(self) -> bool:
        loc = self.locals
        obs = np.asarray(self.model._last_obs)
        info, done = loc["infos"][0], bool(loc["dones"][0])
        timeout = bool(info.get("TimeLimit.truncated", False))
        next_obs = info["terminal_observation"] if done and info.get("terminal_observation") is not None else loc["new_obs"][0]
        buffer_actions = np.asarray(loc["buffer_actions"])
        env_actions = loc["actions"] if self.to_env_action is None else self.to_env_action(obs, buffer_actions)
        values = (obs[0], buffer_actions[0], np.asarray(env_actions)[0], loc["rewards"][0], next_obs, done and not timeout,
                  done and timeout)  # fmt: skip
        for name, value in zip(FIELDS, values, strict=True):
            self._rows[name].append(value)
        if self.model.num_timesteps % self.flush_freq == 0:
            self.flush()
        elif done:
            self._to_dataset()
        return True

    def pending(self, start: int = 0) -> Rows:
        """The steps recorded since the last flush (from the ``start``-th on), as arrays."""
        dtypes = {"terminations": bool, "truncations": bool}
        return {k: np.asarray(v[start:], dtype=dtypes.get(k, np.float32)) for k, v in self._rows.items()}

    def _to_dataset(self) -> None:
        """Hand the steps the dataset has not seen to it (it writes the episodes they finish)."""
        if self.dataset is not None:
            self.dataset.add(self.pending(self._given))
        self._given = len(self._rows["rewards"])

    def flush(self) -> None:
        """Write the steps recorded since the last flush to the journal, as one chunk."""
        if not self._rows["rewards"]:
            return
        self._to_dataset()
        rows = self.pending()
        self.journal.write(self._start, rows)
        self._start += len(rows["rewards"])
        self._rows, self._given = {k: [] for k in FIELDS}, 0

    def finish(self) -> None:
        """At the end of the run: flush, and close the last episode (marked truncated) in journal and dataset."""
        self.flush()
        self.journal.cut(self._start)
        if self.dataset is not None:
            self.dataset.close_episode()
