"""Checkpoints that survive a crash: written atomically, validated on resume, pruned, labelled truthfully.

- :class:`AtomicCheckpointCallback` is SB3's ``CheckpointCallback`` (same names,
  ``rl_model_<N>_steps.zip``) writing each file under a temporary name and renaming it, and
  keeping only the last ``keep`` checkpoints plus the one of the best evaluation.
- :func:`latest_checkpoint` returns the newest checkpoint that opens as an SB3 zip, skipping
  (with a warning naming it) any that does not — e.g. a file left by an older version killed
  mid-write.
- The temporary file of a save that was killed (``.rl_model_<N>_steps.zip.<pid>.tmp``) is never
  taken for a checkpoint (only ``rl_model_<N>_steps.zip`` names are); the callback deletes such
  leftovers of its folder when training starts (a new run or a resume) and whenever it prunes
  (:func:`remove_stale_checkpoint_files`).
- :class:`DeferredInterrupt` holds Ctrl-C until the current chunk of gradient steps is done,
  so the Ctrl-C checkpoint's step label equals the updates its weights have had;
  :func:`save_interrupt_checkpoint` writes that checkpoint (offline training and fine-tuning).
"""

from __future__ import annotations

import re
import signal
import sys
import threading
import warnings
import zipfile
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from stable_baselines3.common.callbacks import CheckpointCallback

from sb3_latent.atomic import remove_stale_temp_files, save_model

#: the folder of a run's checkpoints (``train`` and ``finetune`` runs alike)
CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_PREFIX = "rl_model"
_PATTERN = re.compile(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip$")
#: files every SB3 model zip holds
_REQUIRED = ("data", "policy.pth")


def checkpoint_path(checkpoint_dir: str | Path, step: int) -> Path:
    return Path(checkpoint_dir) / f"{CHECKPOINT_PREFIX}_{step}_steps.zip"


def checkpoints(checkpoint_dir: str | Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of every checkpoint in ``checkpoint_dir``, oldest first."""
    found = [(int(m.group(1)), p) for p in Path(checkpoint_dir).glob("*.zip") if (m := _PATTERN.search(p.name))]
    return sorted(found)


def is_valid_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a whole SB3 model zip (every member's CRC checks, ``data`` and ``policy.pth`` present)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return all(name in archive.namelist() for name in _REQUIRED) and archive.testzip() is None
    except (OSError, zipfile.BadZipFile, EOFError, ValueError):
        return False


def remove_stale_checkpoint_files(checkpoint_dir: str | Path) -> list[Path]:
    """Delete the temporary files of checkpoint saves that never finished (a process killed mid-save)."""
    return remove_stale_temp_files(checkpoint_dir, f"{CHECKPOINT_PREFIX}_*_steps.zip")


def latest_checkpoint(checkpoint_dir: str | Path) -> Path | None:
    """The valid checkpoint with the most gradient steps in ``checkpoint_dir``; None when there is none."""
    for _, path in reversed(checkpoints(checkpoint_dir)):
        if is_valid_checkpoint(path):
            return path
        warnings.warn(f"Skipping {path}: not a whole SB3 checkpoint (killed while writing?); using the previous one.",
                      stacklevel=2)  # fmt: skip
    return None


def save_interrupt_checkpoint(model: Any, checkpoint_dir: str | Path, unit: str) -> Path:
    """The Ctrl-C checkpoint: ``model`` saved at its step count in ``checkpoint_dir``, said on stderr.

    :param unit: what a step is, for the message (``"gradient step"``, ``"env step"``).
    """
    path = save_model(model, checkpoint_path(checkpoint_dir, model.num_timesteps))
    print(f"\nInterrupted at {unit} {model.num_timesteps}; checkpoint saved to {path}", file=sys.stderr)
    return path


class AtomicCheckpointCallback(CheckpointCallback):
    """SB3's ``CheckpointCallback``, crash-safe and pruned.

    :param keep: how many of the newest checkpoints to keep (None: all). The checkpoint at the
        step of the best evaluation so far (``best_step()``) is kept as well.
    :param best_step: returns the step of the best evaluation so far, or None.
    """

    def __init__(self, *args: Any, keep: int | None = None, best_step: Any = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be >= 1 (or None to keep every checkpoint), got {keep}")
        self.keep, self.best_step = keep, best_step

    def _init_callback(self) -> None:
        super()._init_callback()
        removed = remove_stale_checkpoint_files(self.save_path)
        if removed and self.verbose >= 1:
            print(f"Removed {len(removed)} unfinished checkpoint file(s) of a killed save from {self.save_path}")

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            path = save_model(self.model, checkpoint_path(self.save_path, self.num_timesteps))
            if self.verbose >= 2:
                print(f"Saving model checkpoint to {path}")
            self.prune()
        return True

    def prune(self) -> list[Path]:
        """Delete checkpoints beyond the newest ``keep`` (and the best one); returns the deleted paths.

        Unfinished temporary files of killed saves are deleted too (whatever ``keep``), not returned.
        """
        remove_stale_checkpoint_files(self.save_path)
        if self.keep is None:
            return []
        found = checkpoints(self.save_path)
        best = None if self.best_step is None else self.best_step()
        doomed = [p for step, p in found[: -self.keep] if step != best]
        for path in doomed:
            path.unlink(missing_ok=True)
        return doomed


class DeferredInterrupt:
    """Within this block a first Ctrl-C only sets :attr:`pending`; a second one interrupts at once.

    Outside the main thread (where no signal handler can be installed) it changes nothing.
    """

    def __init__(self) -> None:
        self.pending = False
        self._previous: Any = None

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.pending:
            raise KeyboardInterrupt
        self.pending = True
        print("\nCtrl-C: stopping after the current chunk of gradient steps (Ctrl-C again: stop now, "
              "without a new checkpoint).", file=sys.stderr)  # fmt: skip

    def __enter__(self) -> DeferredInterrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
