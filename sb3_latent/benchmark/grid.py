"""The grid: its cells (algorithm variant x dataset x seed) and running them, each in its own process, on Ray.

A cell is a ``sb3-latent train`` run; in a fine-tune grid (:class:`FinetunePlan`) it is a train run
followed by ``sb3-latent finetune`` on it, each stage skipped when its ``summary.json`` exists.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_latent.peers import check_algo, folder_name, split_algo, train_command
from sb3_latent.zoo.runs import dataset_slug

#: prefix of a variant's keys that go to ``sb3-latent finetune --hyperparams`` instead of ``train``'s
FINETUNE_PREFIX = "finetune."


def _split_options(options: str) -> list[str]:
    """``key=value,key=value`` split at the commas outside brackets, so ``sizes=[750,750]`` stays whole."""
    items, depth, start = [], 0, 0
    for i, ch in enumerate(options):
        if ch in "[({":
            depth += 1
        elif ch in "])}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(options[start:i])
            start = i + 1
    return [*items, options[start:]]


@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm of the grid: a ``train --algo`` name, optionally a labelled variant of it.

    Written ``ALGO`` or ``LABEL=ALGO:key=value,key=value`` (e.g. ``plas_latent=plas:variant=latent_critic``);
    a variant's runs go to ``LOG_DIR/LABEL/`` so they never mix with the plain algorithm's. Two keys
    are the grid's own: ``n_timesteps=N`` gives the variant its own offline budget (gradient steps;
    0 for an untrained model, e.g. SAC from scratch in a fine-tune grid), and ``finetune.KEY=VALUE``
    is a fine-tuning setting of the variant (``sb3-latent finetune --hyperparams KEY:VALUE``).
    """

    label: str
    algo: str
    hyperparams: tuple[tuple[str, str], ...] = ()
    finetune_hyperparams: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        check_algo(self.algo)  # d3rlpy:NAME must name a peer, with d3rlpy installed (ValueError: a bad --algos)

    @classmethod
    def parse(cls, text: str) -> AlgoSpec:
        """``ALGO`` or ``LABEL=ALGO:key=value,...``, as ``--algos`` takes them."""
        label, sep, rest = text.partition("=")
        if not sep or ":" in label:
            return cls(text, text)
        algo, options = split_algo(rest)  # a peer (d3rlpy:NAME) keeps its prefix
        pairs, online = [], []
        for item in filter(None, _split_options(options)):
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"--algos {text!r}: expected key=value after '{algo}:', got {item!r}")
            if key.startswith(FINETUNE_PREFIX):
                online.append((key[len(FINETUNE_PREFIX) :], value))
            else:
                pairs.append((key, value))
        spec = cls(label, algo, tuple(pairs), tuple(online))
        try:
            steps = spec.n_timesteps(0)
        except (ValueError, OverflowError):
            steps = -1
        if steps < 0:
            raise ValueError(f"--algos {text!r}: n_timesteps must be an integer >= 0 (gradient steps), "
                             f"got {dict(pairs)['n_timesteps']!r}")  # fmt: skip
        return spec

    def log_root(self, log_dir: Path) -> Path:
        """The ``-f`` folder of this algorithm's runs: ``log_dir`` itself, or ``log_dir/LABEL`` for a variant."""
        plain = self.label == self.algo and not self.hyperparams and not self.finetune_hyperparams
        return log_dir if plain else log_dir / self.label

    def n_timesteps(self, default: int) -> int:
        """The offline gradient steps of this algorithm's runs: its ``n_timesteps`` key, else the grid's ``default``."""
        value = dict(self.hyperparams).get("n_timesteps")
        return default if value is None else int(float(value))

    def train_hyperparams(self) -> list[str]:
        """The ``KEY:VALUE`` items this variant adds to ``train --hyperparams`` (``n_timesteps`` goes to ``--n-timesteps``)."""
        return [f"{k}:{v}" for k, v in self.hyperparams if k != "n_timesteps"]


@dataclass(frozen=True)
class Cell:
    """One training run of the grid."""

    spec: AlgoSpec
    dataset: str
    seed: int

    @property
    def algo(self) -> str:
        """The label the tables show (the algorithm, or its variant's label)."""
        return self.spec.label

    @property
    def name(self) -> str:
        """``algo | dataset | seed N``, as failure messages name the cell."""
        return f"{self.algo} | {self.dataset} | seed {self.seed}"


@dataclass(frozen=True)
class FinetunePlan:
    """The online stage of a fine-tune grid: every cell trains offline, then ``sb3-latent finetune`` runs on it.

    :param n_timesteps: env steps of every fine-tune run.
    :param args: extra ``sb3-latent finetune`` arguments (``--eval-freq``, ``--hyperparams``...); a
        variant's ``finetune.KEY=VALUE`` settings are appended after them, so they win.
    """

    n_timesteps: int
    args: tuple[str, ...] = ()


@dataclass
class CellResult:
    """What became of one cell: its status, run folder, ``summary.json`` and, on failure, its log's tail.

    In a fine-tune grid (``online``) the run folder and summary are the fine-tune run's; the summary
    also holds ``offline_run_dir``, ``offline_gradient_steps`` and ``offline_wall_s`` of the train run.
    """

    cell: Cell
    status: str  # "done", "skipped" (already done), "failed" or "missing" (not run: a report-only grid)
    run_dir: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    log_path: str | None = None
    error: str | None = None
    peak_memory_mb: float | None = None
    online: bool = False


def _summaries(root: Path, dataset: str) -> list[tuple[Path, dict[str, Any]]]:
    """(run folder, summary) of every finished run of ``dataset`` under ``root`` (an algorithm's folder)."""
    found = []
    for summary_path in sorted(root.glob(f"{dataset_slug(dataset)}_*/summary.json")):
        try:
            found.append((summary_path.parent, json.loads(summary_path.read_text())))
        except (OSError, json.JSONDecodeError):
            continue
    return found


def find_done(log_dir: Path, cell: Cell, n_timesteps: int, dataset_sha256: str | None = None) -> Path | None:
    """The run folder of a finished train run of ``cell`` with ``n_timesteps`` (its summary.json exists), and,
    given ``dataset_sha256``, made on that data."""
    for run, summary in _summaries(cell.spec.log_root(log_dir) / folder_name(cell.spec.algo), cell.dataset):
        same = summary.get("seed") == cell.seed and summary.get("n_timesteps") == n_timesteps
        same = same and summary.get("dataset") == cell.dataset
        if same and (dataset_sha256 is None or summary.get("dataset_sha256") == dataset_sha256):
            return run
    return None


def find_finetune_done(log_dir: Path, cell: Cell, source_run: Path, n_timesteps: int) -> Path | None:
    """The run folder of a finished fine-tune of the train run ``source_run`` with ``n_timesteps`` env steps."""
    source = Path(source_run).resolve()
    for run, summary in _summaries(cell.spec.log_root(log_dir) / f"finetune-{cell.spec.algo}", cell.dataset):
        same_source = Path(str(summary.get("source_run", ""))).resolve() == source
        if same_source and summary.get("seed") == cell.seed and summary.get("n_timesteps") == n_timesteps:
            return run
    return None


def _run_logged(cmd: Sequence[str], log_path: Path, env: dict[str, str], append: bool) -> int:
    """Run ``cmd`` with its output (after the command line itself) in ``log_path``; returns the exit code."""
    with open(log_path, "a" if append else "w") as out:
        out.write(" ".join(cmd) + "\n")
        out.flush()
        return subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env).returncode


def _failed(cell: Cell, log_path: Path, returncode: int, online: bool) -> CellResult:
    tail = log_path.read_text()[-2000:]
    return CellResult(cell, "failed", None, log_path=str(log_path), error=f"exit code {returncode}: ...{tail}", online=online)


def run_cell(
    cell: Cell,
    log_dir: str,
    n_timesteps: int,
    extra_args: Sequence[str] = (),
    threads: int = 1,
    finetune: FinetunePlan | None = None,
    dataset_sha256: str | None = None,
) -> CellResult:
    """Train one cell with ``sb3-latent train`` in a child process (then, with ``finetune``, fine-tune it); never raises.

    :param n_timesteps: offline gradient steps (a variant's ``n_timesteps`` key overrides it).
    :param finetune: fine-tune the trained run with ``sb3-latent finetune`` in a second child process.
    :param dataset_sha256: reuse only a finished run made on the data of this hash.
    """
    log = Path(log_dir)
    steps = cell.spec.n_timesteps(n_timesteps)
    online = finetune is not None
    trained = find_done(log, cell, steps, dataset_sha256)
    if trained is not None and not online:
        return CellResult(cell, "skipped", str(trained), json.loads((trained / "summary.json").read_text()))
    logs = log / "benchmark_logs"
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / f"{folder_name(cell.algo)}_{dataset_slug(cell.dataset)}_seed{cell.seed}.log"
    env = {
        **os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "OMP_WAIT_POLICY": "PASSIVE",
        # every variant of PLAS on a dataset shares one CVAE (the cache is keyed by data and CVAE settings)
        "SB3_LATENT_CVAE_CACHE": str(log / "cvae_cache"),
    }
    ran = False
    if trained is None:
        cmd = [
            sys.executable, *train_command(cell.spec.algo), "--algo", cell.spec.algo, "--dataset", cell.dataset,
            "--seed", str(cell.seed), "--n-timesteps", str(steps), "-f", str(cell.spec.log_root(log)),
            "--no-progress", *extra_args,
        ]
        cmd += _hyperparams(cmd, cell.spec.train_hyperparams())
        returncode = _run_logged(cmd, log_path, env, append=False)
        trained, ran = find_done(log, cell, steps, dataset_sha256), True
        if returncode != 0 or trained is None:
            return _failed(cell, log_path, returncode, online)
    assert trained is not None
    train_summary = json.loads((trained / "summary.json").read_text())
    if finetune is None:
        return _result(cell, trained, train_summary, log_path)
    tuned = find_finetune_done(log, cell, trained, finetune.n_timesteps)
    if tuned is None:
        cmd = [
            sys.executable, "-m", "sb3_latent", "finetune", "--run", str(trained), "--n-timesteps",
            str(finetune.n_timesteps), "--seed", str(cell.seed), "--no-progress", *finetune.args,
        ]
        cmd += _hyperparams(cmd, [f"{k}:{v}" for k, v in cell.spec.finetune_hyperparams])
        returncode = _run_logged(cmd, log_path, env, append=ran)
        tuned, ran = find_finetune_done(log, cell, trained, finetune.n_timesteps), True
        if returncode != 0 or tuned is None:
            return _failed(cell, log_path, returncode, online)
    summary = json.loads((tuned / "summary.json").read_text())
    summary.update(offline_run_dir=str(trained), offline_gradient_steps=train_summary["n_timesteps"],
                   offline_wall_s=train_summary.get("wall_s"))  # fmt: skip
    if not ran:
        return CellResult(cell, "skipped", str(tuned), summary, online=True)
    return _result(cell, tuned, summary, log_path, online=True)


def _hyperparams(cmd: Sequence[str], items: Sequence[str]) -> list[str]:
    """What to append to ``cmd`` for ``items`` (``KEY:VALUE``): after its ``--hyperparams`` values, so they win."""
    if not items:
        return []
    return list(items) if "--hyperparams" in cmd else ["--hyperparams", *items]


def _result(cell: Cell, run_dir: Path, summary: dict[str, Any], log_path: Path, online: bool = False) -> CellResult:
    """A cell that ran: its summary with the peak memory of the child processes."""
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    summary.setdefault("peak_memory_mb", peak_mb)
    return CellResult(cell, "done", str(run_dir), summary, str(log_path), peak_memory_mb=summary["peak_memory_mb"], online=online)


def run_grid(
    algos: Sequence[str | AlgoSpec],
    datasets: Sequence[str],
    seeds: Sequence[int],
    n_timesteps: int,
    log_dir: str | Path,
    extra_args: Sequence[str] = (),
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_run: int = 1,
    gpus_per_run: float = 0.0,
    finetune: FinetunePlan | None = None,
    records: str | Path | None = None,
) -> list[CellResult]:
    """Run every (algo, dataset, seed) cell as a Ray task; returns one :class:`CellResult` per cell.

    :param n_timesteps: offline gradient steps of every cell (a variant's ``n_timesteps`` key overrides it).
    :param address: a Ray cluster address (``ray://...`` or ``auto``); default ``RAY_ADDRESS``,
        else a local Ray with ``num_cpus`` cores (default: all of this machine's).
    :param cpus_per_run: CPUs each run asks Ray for (and torch threads it uses).
    :param gpus_per_run: GPUs each run asks Ray for (e.g. 1, or 0.5 to share a GPU between two runs).
    :param finetune: make it a fine-tune grid: each cell trains offline, then fine-tunes online.
    :param records: an offline grid's record folder (:mod:`sb3_latent.benchmark.records`): a cell with a
        matching record is not run, each finished cell's record is written as it finishes.
    :raises RecordMismatch: a record made on other data (before any cell runs).
    """
    import ray

    specs = [a if isinstance(a, AlgoSpec) else AlgoSpec.parse(a) for a in algos]
    cells = [Cell(a, d, s) for d in datasets for a in specs for s in seeds]
    book = None if records is None or finetune is not None else RecordBook(records, datasets, n_timesteps, extra_args)
    results: dict[Cell, CellResult] = {} if book is None else book.finished(cells)
    todo = [c for c in cells if c not in results]
    address = address or os.environ.get("RAY_ADDRESS")
    started_here = not ray.is_initialized() and bool(todo)
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False)
    try:
        if todo:
            remote = ray.remote(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=0)(run_cell)
            refs = {remote.remote(c, str(log_dir), n_timesteps, tuple(extra_args), cpus_per_run, finetune,
                                  None if book is None else book.hashes[c.dataset]): c for c in todo}  # fmt: skip
            pending = list(refs)
            while pending:  # each cell as it finishes, so its record is written before the grid ends
                ready, pending = ray.wait(pending, num_returns=1)
                cell = refs[ready[0]]
                try:
                    result = ray.get(ready[0])
                except Exception as exc:  # noqa: BLE001 - a task lost by Ray is one failed cell
                    result = CellResult(cell, "failed", error=f"ray task failed: {exc}", online=finetune is not None)
                if book is not None and result.status in ("done", "skipped") and result.run_dir:
                    book.write(result)
                results[cell] = result
    finally:
        if started_here:
            ray.shutdown()
    return [results[c] for c in cells]


class RecordBook:
    """An offline grid's committed records (:mod:`sb3_latent.benchmark.records`) against its datasets now."""

    def __init__(self, out_dir: str | Path, datasets: Sequence[str], n_timesteps: int, extra_args: Sequence[str] = ()):
        from sb3_latent.data import load
        from sb3_latent.data.suites import dataset_sha256

        self.out_dir, self.n_timesteps, self.extra_args = Path(out_dir), n_timesteps, tuple(extra_args)
        self.hashes = {d: dataset_sha256(load(d)) for d in dict.fromkeys(datasets)}

    def config(self, cell: Cell) -> dict[str, Any]:
        from sb3_latent.benchmark.records import cell_config

        return cell_config(cell, self.n_timesteps, self.extra_args)

    def finished(self, cells: Sequence[Cell]) -> dict[Cell, CellResult]:
        """The cells whose record matches both hashes, as ``skipped`` results read from their records.

        :raises RecordMismatch: a record made on other data.
        """
        from sb3_latent.benchmark.records import config_sha256, read_record, record_dir

        found = {}
        for cell in cells:
            summary = read_record(self.out_dir, cell, self.hashes[cell.dataset], config_sha256(self.config(cell)))
            if summary is not None:
                found[cell] = CellResult(cell, "skipped", str(record_dir(self.out_dir, cell)), summary)
        return found

    def write(self, result: CellResult) -> None:
        """Write a finished cell's record (its run folder's summary must carry the grid's dataset hash)."""
        from sb3_latent.benchmark.records import write_record

        if result.summary.get("dataset_sha256") == self.hashes[result.cell.dataset]:
            write_record(self.out_dir, result.cell, str(result.run_dir), result.summary, self.config(result.cell))


def collect_results(
    algos: Sequence[str | AlgoSpec],
    datasets: Sequence[str],
    seeds: Sequence[int],
    n_timesteps: int,
    records: str | Path,
    extra_args: Sequence[str] = (),
) -> list[CellResult]:
    """The grid's cells from its committed records alone (``sb3-latent benchmark --report-only``): cells with a
    matching record ``"skipped"`` with its summary, the rest ``"missing"``.

    :raises RecordMismatch: a record made on other data.
    """
    specs = [a if isinstance(a, AlgoSpec) else AlgoSpec.parse(a) for a in algos]
    cells = [Cell(a, d, s) for d in datasets for a in specs for s in seeds]
    found = RecordBook(records, datasets, n_timesteps, extra_args).finished(cells)
    return [found.get(c, CellResult(c, "missing")) for c in cells]
