"""Files that are whole or absent: written to a temporary name beside the target, then ``os.replace``d.

A process killed mid-write (SIGKILL, power loss) leaves the previous version of the file, never a
truncated one; only a stray ``.<name>.<pid>.tmp`` may remain, which nothing reads and
:func:`remove_stale_temp_files` deletes (the checkpoint callback does so in its folder when a run
starts or resumes, and after each checkpoint).
"""

from __future__ import annotations

import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

#: ``.<name>.<pid>.tmp``: the temporary name :func:`atomic_path` writes ``<name>`` under
_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")
#: a temporary file older than this is stale even when its pid is alive (a recycled pid)
STALE_AFTER_S = 3600.0


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary name :func:`atomic_path` writes ``path`` under: ``.<name>.<pid>.tmp`` beside it."""
    target = Path(path)
    return target.with_name(f".{target.name}.{os.getpid()}.tmp")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temp_files(folder: str | os.PathLike, name_pattern: str = "*") -> list[Path]:
    """Delete the temporary files of writes that never finished in ``folder``; returns the deleted paths.

    A temporary file (``.<name>.<pid>.tmp``, ``<name>`` matching the glob ``name_pattern``) is stale
    when it is this process's (call this between writes, not during one), when its process is gone,
    or when it is older than :data:`STALE_AFTER_S`. Another live process's fresh one is left alone.
    """
    removed = []
    directory = Path(folder)
    if not directory.is_dir():
        return removed
    now = time.time()
    for path in directory.glob(".*.tmp"):
        m = _TEMP.match(path.name)
        if m is None or not Path(m.group("name")).match(name_pattern) or not path.is_file():
            continue
        pid = int(m.group("pid"))
        try:
            old = now - path.stat().st_mtime > STALE_AFTER_S
        except FileNotFoundError:  # its writer renamed or removed it meanwhile
            continue
        if pid == os.getpid() or not _alive(pid) or old:
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path to write ``path``'s content to; renamed onto ``path`` when the block succeeds."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(target)
    try:
        yield tmp
        with open(tmp, "rb+") as f:  # the bytes are on disk before the rename makes them visible
            os.fsync(f.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """``write(file)`` into a temporary file, then rename it onto ``path``."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda f: f.write(text.encode()))


def atomic_copy(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    with open(src, "rb") as source:
        return atomic_write(dst, lambda f: shutil.copyfileobj(source, f))


def save_model(model: Any, path: str | os.PathLike) -> Path:
    """``model.save`` (SB3) to ``path`` (``.zip`` added when missing), atomically."""
    target = Path(path)
    if target.suffix != ".zip":
        target = target.with_name(target.name + ".zip")
    return atomic_write(target, model.save)
