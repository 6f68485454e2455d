"""Reading logged steps from ``.npz``, ``.csv`` and ``.parquet`` files into :func:`from_arrays`'s arguments.

A file is read as a table of named arrays: the arrays of an ``.npz``, the columns of a CSV (a
header row, then one row per step; read by pandas) or a Parquet file (needs pyarrow too). Each field of
:func:`~sb3_latent.data.from_arrays` is taken from the array of its key (default: the field's
name), or, for observations and actions, from the columns ``PREFIX0, PREFIX1, ...`` in numeric
order. The key ``none`` for terminations or truncations means the log has no such flags.
"""

from __future__ import annotations

import re
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from sb3_latent.data.errors import DatasetError

#: the fields read from a log, with their default keys
FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")
#: the formats :func:`read_log` reads, by file suffix
FORMATS = (".npz", ".csv", ".parquet")
#: a flag key meaning "not in the log": all False
NO_KEY = "none"
PARQUET_HINT = "reading Parquet needs pyarrow: pip install pyarrow (or 'sb3-latent[parquet]')"


def read_table(path: str | Path) -> dict[str, np.ndarray]:
    """The named arrays of a log file (npz arrays, or CSV/Parquet columns as (N,) or (N, k) arrays).

    :raises DatasetError: a missing or unreadable file, or an unknown suffix.
    :raises ImportError: a Parquet file without pyarrow installed (:data:`PARQUET_HINT`).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise DatasetError(f"{path}: unknown format {suffix or '(no suffix)'!r}; sb3-latent import reads {', '.join(FORMATS)}.")
    if not path.is_file():
        raise DatasetError(f"{path}: no such file.")
    if suffix == ".parquet":
        try:
            import pyarrow  # noqa: F401 - pandas' Parquet engine
        except ImportError:
            raise ImportError(PARQUET_HINT) from None
    try:
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as npz:
                return {k: npz[k] for k in npz.files}
        if suffix == ".csv":
            return _read_csv(path)
        import pandas as pd

        frame = pd.read_parquet(path)
        return {str(c): _column(frame[c].to_numpy()) for c in frame.columns}
    except (OSError, ValueError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"{path}: cannot read it as {suffix[1:]} ({type(exc).__name__}: {exc}).") from None


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    """A CSV's columns read by pandas, every cell as text, then typed by :func:`_parse`."""
    import pandas as pd

    try:
        # keep_default_na=False: an empty cell stays "" (then named as not a number); the python engine
        # pads a row shorter than the header with None (the C engine with "", indistinguishable), so
        # such a row is an error naming its line, as one longer than the header is
        frame = pd.read_csv(path, dtype=str, keep_default_na=False, encoding="utf-8", engine="python")
    except pd.errors.EmptyDataError:
        raise DatasetError(f"{path}: empty CSV; the first row must name the columns.") from None
    except pd.errors.ParserError as exc:
        longer = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(exc))
        if longer is None:
            raise
        expected, line, saw = longer.groups()
        raise DatasetError(f"{path}: line {line} has {saw} fields, the header {expected}.") from None
    short = frame.isna().any(axis=1).to_numpy()
    if short.any():
        i = int(np.argmax(short))
        fields = int(frame.iloc[i].notna().sum())
        raise DatasetError(f"{path}: line {i + 2} has {fields} fields, the header {len(frame.columns)}.")
    return {str(name).strip(): _parse(frame[name].to_numpy(dtype=str)) for name in frame.columns}


def _parse(text: np.ndarray) -> np.ndarray:
    """CSV cells -> floats, else booleans (true/false), else the strings (episode labels)."""
    try:
        return text.astype(np.float64)
    except ValueError:
        lower = np.char.lower(np.char.strip(text))
        if np.isin(lower, ("true", "false")).all():
            return lower == "true"
        return text


def _is_number(value: object) -> bool:
    try:
        float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False
    return True


def _column(values: np.ndarray) -> np.ndarray:
    """A Parquet column: a list/array per row (one vector per step) becomes (N, k)."""
    if values.dtype == object and len(values) and isinstance(values[0], (list, tuple, np.ndarray)):
        try:
            return np.stack([np.asarray(v) for v in values])
        except ValueError:
            return values
    return values


def _prefixed(table: Mapping[str, np.ndarray], path: Path, prefix: str, field: str) -> np.ndarray:
    """The columns ``prefix<i>`` in numeric order of ``i``, stacked to (N, k)."""
    found = sorted((int(m.group(1)), k) for k in table if (m := re.fullmatch(re.escape(prefix) + r"(\d+)", k)))
    if not found:
        raise DatasetError(
            f"{path} has no column {prefix}0, {prefix}1, ... for {field} (its columns: {', '.join(table)})."
        )
    numbers = [i for i, _ in found]
    missing = sorted(set(range(numbers[0], numbers[-1] + 1)) - set(numbers))
    if missing:
        raise DatasetError(f"{path}: {field} columns {prefix}{numbers[0]}..{prefix}{numbers[-1]} lack {prefix}{missing[0]}.")
    for _, k in found:
        if not (np.issubdtype(table[k].dtype, np.number) or table[k].dtype == bool):
            raise DatasetError(f"{path}: column {k} ({field}) holds {table[k].dtype} values, not numbers.")
    return np.stack([table[k] for _, k in found], axis=1)


def read_log(
    path: str | Path,
    keys: Mapping[str, str] | None = None,
    *,
    observation_prefix: str | None = None,
    action_prefix: str | None = None,
    next_observations_key: str | None = None,
    next_observation_prefix: str | None = None,
    episode_id_key: str | None = None,
) -> dict[str, np.ndarray]:
    """The keyword arguments of :func:`~sb3_latent.data.from_arrays` read from a log file.

    :param keys: field -> key in the file, for the fields of :data:`FIELDS` (default: the field's
        name); ``"none"`` for ``terminations`` or ``truncations``: not logged, all False.
    :param observation_prefix: read observations from the columns ``PREFIX0, PREFIX1, ...``.
    :param next_observations_key: read next observations from this key; by default from
        ``next_observations`` when the file has it (else they are derived, see ``from_arrays``).
    :param episode_id_key: read episode ids from this key (else episodes end at the flags).
    :return: a dict with the five fields, plus ``next_observations`` / ``episode_ids`` when read.
    :raises DatasetError: a key or column not in the file (the message lists those it has).
    """
    path = Path(path)
    table = read_table(path)
    keys = {**{f: f for f in FIELDS}, **dict(keys or {})}
    unknown = set(keys) - set(FIELDS)
    if unknown:
        raise DatasetError(f"unknown fields {sorted(unknown)}; the fields are {', '.join(FIELDS)}.")

    def get(field: str, key: str, flag: str) -> np.ndarray:
        if key not in table:
            hint = f", or --{field[:-1].replace('_', '-')}-prefix PREFIX for columns PREFIX0, PREFIX1, ..." if field in (
                "observations", "actions", "next_observations") else ""
            raise DatasetError(
                f"{path} has no {'array' if path.suffix == '.npz' else 'column'} {key!r} for {field} (it has: "
                f"{', '.join(table) or 'nothing'}); name it with {flag} KEY{hint or '.'}"
            )
        values = table[key]
        if field != "episode_ids" and values.dtype.kind in "USO":
            cell = next((v for v in values.ravel() if not _is_number(v)), values.ravel()[0])
            cell = cell.item() if isinstance(cell, np.generic) else cell
            raise DatasetError(f"{path}: {key!r} ({field}) holds {cell!r}, not a number; every cell must be one.")
        return values

    out: dict[str, np.ndarray] = {}
    prefixes = {"observations": observation_prefix, "actions": action_prefix}
    for field in FIELDS:
        key = keys[field]
        if prefixes.get(field) is not None:
            out[field] = _prefixed(table, path, prefixes[field], field)  # type: ignore[arg-type]
        elif field in ("terminations", "truncations") and key.lower() == NO_KEY:
            out[field] = np.zeros(len(out["rewards"]), dtype=bool)
        else:
            out[field] = get(field, key, f"--{field}-key")
    if next_observation_prefix is not None:
        out["next_observations"] = _prefixed(table, path, next_observation_prefix, "next_observations")
    elif next_observations_key is not None or "next_observations" in table:
        out["next_observations"] = get("next_observations", next_observations_key or "next_observations",
                                       "--next-observations-key")
    if episode_id_key is not None:
        out["episode_ids"] = get("episode_ids", episode_id_key, "--episode-id-key")
    return out
