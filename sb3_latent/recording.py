"""Writing a Minari dataset episode by episode, so a long recording holds only a few episodes in memory.

:class:`DatasetWriter` writes into a hidden staging folder of the Minari datasets folder
(``MINARI_DATASETS_PATH/.sb3-latent-collecting/<dataset slug>/``), flushing the finished episodes
to its HDF5 file every ``flush_steps`` steps, and :meth:`DatasetWriter.commit` moves the finished
dataset to its id with one rename. The dataset id therefore only ever holds a whole dataset: the
complete recording, or (:meth:`DatasetWriter.commit` with ``interrupted=...``) the episodes
finished before a crash, marked as such in its metadata; a staging folder is invisible to Minari
(hidden folders are skipped).

The files are those :func:`minari.create_dataset_from_buffers` writes from the same episodes
(same storage calls, same metadata through Minari's own metadata function), written in chunks.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from collections.abc import Iterator

    import minari
    from gymnasium import spaces
    from gymnasium.envs.registration import EnvSpec
    from minari.data_collector import EpisodeBuffer

#: the hidden folder of the Minari datasets folder that holds recordings in progress
STAGING_DIR = ".sb3-latent-collecting"
#: metadata key of a dataset cut short by a crash or Ctrl-C: why and where
INTERRUPTED_KEY = "sb3_latent_interrupted"
#: reference-score keys Minari's metadata function adds (measured at the end of a recording)
REF_SCORE_KEYS = ("ref_min_score", "ref_max_score", "num_episodes_average_score")


class CollectError(ValueError):
    """Bad input to a recording (dataset id, behaviour policies, env), found before any step is recorded."""


def check_dataset_id(dataset_id: str) -> None:
    """Raise :class:`CollectError` unless ``dataset_id`` is a valid id for a new Minari dataset."""
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import validate_namespace

    try:
        namespace = parse_dataset_id(dataset_id)[0]
        if namespace is not None:
            validate_namespace(namespace)
    except (TypeError, ValueError):  # minari 0.5.4 raises a bare TypeError without "-vN"
        raise CollectError(
            f"{dataset_id!r} is not a Minari dataset id: ids look like 'namespace/name-v0' (a namespace of "
            "two or more characters, a version at the end), e.g. 'me/pendulum/mixed-v0'."
        ) from None


@contextmanager
def _quiet_minari_metadata() -> Iterator[None]:
    with warnings.catch_warnings():
        # Minari nags about unset author/email/permalink metadata; they are optional here.
        warnings.filterwarnings("ignore", message=".*(author|code_permalink|eval_env).*", category=UserWarning)
        yield


def dataset_metadata(
    dataset_id: str,
    env_spec: EnvSpec | None,
    eval_env: Any,
    measure_ref_scores: bool = True,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    expert_policy: Callable[[Any], Any] | None = None,
    num_episodes_average_score: int = 100,
    **kwargs: Any,
) -> dict[str, Any]:
    """The metadata :func:`minari.create_dataset_from_buffers` writes (its own metadata function).

    With ``measure_ref_scores=False`` the reference-score keys are left out (no episode is run).
    ``kwargs``: ``algorithm_name``, ``author``, ``description``.
    """
    from minari.utils import _generate_dataset_metadata  # minari>=0.5.1,<0.6: what create_dataset_from_buffers calls

    if not measure_ref_scores:
        ref_max_score = expert_policy = None
    with _quiet_minari_metadata():
        return _generate_dataset_metadata(
            dataset_id,
            env_spec,
            eval_env,
            kwargs.get("algorithm_name"),
            kwargs.get("author"),
            None,  # author_email
            None,  # code_permalink
            ref_min_score,
            ref_max_score,
            expert_policy,
            num_episodes_average_score,
            kwargs.get("description"),
            None,  # requirements
        )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


class DatasetWriter:
    """A new Minari dataset written as it is recorded; :meth:`commit` makes it appear under its id.

    :param dataset_id: the id; checked with :func:`check_dataset_id`.
    :param env_spec: the recording env's spec (saved as the dataset's ``env_spec``), or None.
    :param metadata: the dataset's metadata without reference scores (:func:`dataset_metadata`
        with ``measure_ref_scores=False``), written at once, so the staging folder is a readable
        Minari dataset after every flush.
    :param overwrite: replace an existing dataset of that id at :meth:`commit` (not before), and
        remove a staging folder left by a killed recording of the same id.
    :param flush_steps: write the buffered episodes once they hold this many steps.
    :raises FileExistsError: the id exists (without ``overwrite``), or a recording of the same id
        is in progress or was killed (without ``overwrite``).
    """

    def __init__(
        self,
        dataset_id: str,
        env_spec: EnvSpec | None,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        metadata: dict[str, Any],
        overwrite: bool = False,
        flush_steps: int = 20_000,
    ):
        from minari.dataset.minari_storage import MinariStorage
        from minari.storage.datasets_root_dir import get_dataset_path

        check_dataset_id(dataset_id)
        if flush_steps < 1:
            raise CollectError(f"flush_steps must be >= 1, got {flush_steps}.")
        self.dataset_id = dataset_id
        root = Path(get_dataset_path())
        self.target = root / dataset_id
        if self.target.exists() and not overwrite:
            raise FileExistsError(
                f"Dataset {dataset_id} already exists at {self.target}; pass overwrite=True (--overwrite) to replace it."
            )
        self.staging = root / STAGING_DIR / dataset_id.strip("/").replace("/", "-")
        self._claim_staging(overwrite)
        self.flush_steps = int(flush_steps)
        self._buffer: list[EpisodeBuffer] = []
        self._buffered_steps = 0
        self.n_episodes = 0  #: episodes added (flushed or buffered)
        self.n_steps = 0  #: steps of those episodes
        self.storage = MinariStorage.new(
            self.staging / "dataset" / "data", observation_space, action_space, env_spec=env_spec
        )
        self.storage.update_metadata(metadata)

    def _claim_staging(self, overwrite: bool) -> None:
        pid_file = self.staging / "owner.pid"
        if self.staging.exists():
            pid = int(pid_file.read_text()) if pid_file.is_file() and pid_file.read_text().strip().isdigit() else None
            if pid is not None and pid != os.getpid() and _pid_alive(pid):
                raise FileExistsError(
                    f"Another recording of {self.dataset_id} (process {pid}) is writing {self.staging}; "
                    "wait for it or record another id."
                )
            if not overwrite:
                raise FileExistsError(
                    f"{self.staging} holds a recording of {self.dataset_id} that was killed before it finished "
                    f"({_staged_episodes(self.staging)}); pass overwrite=True (--overwrite) to start over, or "
                    "delete that folder."
                )
            shutil.rmtree(self.staging)
        (self.staging / "dataset").mkdir(parents=True)
        pid_file.write_text(str(os.getpid()))

    def add(self, episode: EpisodeBuffer) -> None:
        """Add one finished episode (its ``id`` must be the next one); writes once ``flush_steps`` are buffered."""
        self._buffer.append(episode)
        steps = len(episode.rewards)
        self._buffered_steps += steps
        self.n_episodes += 1
        self.n_steps += steps
        if self._buffered_steps >= self.flush_steps:
            self.flush()

    def flush(self) -> None:
        """Write the buffered episodes to the staging dataset's file."""
        if self._buffer:
            self.storage.update_episodes(self._buffer)
        self._buffer, self._buffered_steps = [], 0

    def commit(self, metadata: dict[str, Any] | None = None, interrupted: str | None = None) -> minari.MinariDataset:
        """Write what is buffered, add ``metadata`` (the reference scores), and move the dataset to its id.

        :param interrupted: why the recording stopped early; saved in the metadata
            (:data:`INTERRUPTED_KEY`) and appended to the description.
        """
        import minari
        from minari.dataset.minari_dataset import parse_dataset_id
        from minari.namespace import create_namespace, list_local_namespaces

        self.flush()
        extra = dict(metadata or {})
        if interrupted is not None:
            extra[INTERRUPTED_KEY] = interrupted
            extra["description"] = f"{self.storage.metadata.get('description', '')} INCOMPLETE: {interrupted}".strip()
        if extra:
            self.storage.update_metadata(extra)
        self.storage.update_metadata({"dataset_size": self.storage.get_size()})
        namespace = parse_dataset_id(self.dataset_id)[0]
        if namespace is not None and namespace not in list_local_namespaces():
            create_namespace(namespace)
        self.target.parent.mkdir(parents=True, exist_ok=True)
        replaced = None
        if self.target.exists():  # overwrite: the old dataset goes only now, replaced in two renames
            replaced = self.staging / "replaced"
            os.replace(self.target, replaced)
        try:
            os.replace(self.staging / "dataset", self.target)
        except OSError:
            if replaced is not None:
                os.replace(replaced, self.target)
            raise
        self.discard()
        return minari.load_dataset(self.dataset_id)

    def discard(self) -> None:
        """Remove the staging folder (and the hidden parent folder once empty)."""
        shutil.rmtree(self.staging, ignore_errors=True)
        try:
            self.staging.parent.rmdir()
        except OSError:  # other recordings in progress
            pass


def _staged_episodes(staging: Path) -> str:
    try:
        meta = json.loads((staging / "dataset" / "data" / "metadata.json").read_text())
        return f"{meta.get('total_episodes', 0)} episodes, {meta.get('total_steps', 0)} steps written"
    except (OSError, ValueError):
        return "nothing readable written"
