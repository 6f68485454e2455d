"""The grid: its cells (algorithm variant x dataset x seed) and running them, each in its own process, on Ray."""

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

from sb3_latent.zoo.runs import dataset_slug


@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm of the grid: a ``train --algo`` name, optionally a labelled variant of it.

    Written ``ALGO`` or ``LABEL=ALGO:key=value,key=value`` (e.g. ``plas_latent=plas:variant=latent_critic``);
    a variant's runs go to ``LOG_DIR/LABEL/`` so they never mix with the plain algorithm's.
    """

    label: str
    algo: str
    hyperparams: tuple[tuple[str, str], ...] = ()

    @classmethod
    def parse(cls, text: str) -> AlgoSpec:
        """``ALGO`` or ``LABEL=ALGO:key=value,...``, as ``--algos`` takes them."""
        label, sep, rest = text.partition("=")
        if not sep or ":" in label:
            return cls(text, text)
        algo, _, options = rest.partition(":")
        pairs = []
        for item in filter(None, options.split(",")):
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"--algos {text!r}: expected key=value after '{algo}:', got {item!r}")
            pairs.append((key, value))
        return cls(label, algo, tuple(pairs))

    def log_root(self, log_dir: Path) -> Path:
        """The ``-f`` folder of this algorithm's runs: ``log_dir`` itself, or ``log_dir/LABEL`` for a variant."""
        return log_dir if self.label == self.algo and not self.hyperparams else log_dir / self.label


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


@dataclass
class CellResult:
    """What became of one cell: its status, run folder, ``summary.json`` and, on failure, its log's tail."""

    cell: Cell
    status: str  # "done", "skipped" (already done) or "failed"
    run_dir: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    log_path: str | None = None
    error: str | None = None
    peak_memory_mb: float | None = None


def find_done(log_dir: Path, cell: Cell, n_timesteps: int) -> Path | None:
    """The run folder of a finished run of ``cell`` with ``n_timesteps`` (its summary.json exists)."""
    root = cell.spec.log_root(log_dir) / cell.spec.algo
    for summary_path in sorted(root.glob(f"{dataset_slug(cell.dataset)}_*/summary.json")):
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if summary.get("seed") == cell.seed and summary.get("n_timesteps") == n_timesteps and summary.get("dataset") == cell.dataset:
            return summary_path.parent
    return None


def run_cell(
    cell: Cell,
    log_dir: str,
    n_timesteps: int,
    extra_args: Sequence[str] = (),
    threads: int = 1,
) -> CellResult:
    """Train one cell with the ``sb3-latent train`` command in a child process; never raises."""
    log = Path(log_dir)
    done = find_done(log, cell, n_timesteps)
    if done is not None:
        return CellResult(cell, "skipped", str(done), json.loads((done / "summary.json").read_text()))
    logs = log / "benchmark_logs"
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / f"{cell.algo}_{dataset_slug(cell.dataset)}_seed{cell.seed}.log"
    cmd = [
        sys.executable, "-m", "sb3_latent", "train", "--algo", cell.spec.algo, "--dataset", cell.dataset,
        "--seed", str(cell.seed), "--n-timesteps", str(n_timesteps), "-f", str(cell.spec.log_root(log)),
        "--no-progress", *extra_args,
    ]
    if cell.spec.hyperparams:
        if "--hyperparams" in cmd:  # the grid's own overrides come last, so a variant's win
            cmd += [f"{k}:{v}" for k, v in cell.spec.hyperparams]
        else:
            cmd += ["--hyperparams", *[f"{k}:{v}" for k, v in cell.spec.hyperparams]]
    env = {
        **os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "OMP_WAIT_POLICY": "PASSIVE",
        # every variant of PLAS on a dataset shares one CVAE (the cache is keyed by data and CVAE settings)
        "SB3_LATENT_CVAE_CACHE": str(log / "cvae_cache"),
    }
    with open(log_path, "w") as out:
        out.write(" ".join(cmd) + "\n")
        out.flush()
        proc = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    done = find_done(log, cell, n_timesteps)
    if proc.returncode != 0 or done is None:
        tail = log_path.read_text()[-2000:]
        return CellResult(cell, "failed", None, log_path=str(log_path), error=f"exit code {proc.returncode}: ...{tail}")
    summary = json.loads((done / "summary.json").read_text())
    summary.setdefault("peak_memory_mb", peak_mb)
    return CellResult(cell, "done", str(done), summary, str(log_path), peak_memory_mb=summary["peak_memory_mb"])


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
) -> list[CellResult]:
    """Run every (algo, dataset, seed) cell as a Ray task; returns one :class:`CellResult` per cell.

    :param address: a Ray cluster address (``ray://...`` or ``auto``); default ``RAY_ADDRESS``,
        else a local Ray with ``num_cpus`` cores (default: all of this machine's).
    :param cpus_per_run: CPUs each run asks Ray for (and torch threads it uses).
    :param gpus_per_run: GPUs each run asks Ray for (e.g. 1, or 0.5 to share a GPU between two runs).
    """
    import ray

    specs = [a if isinstance(a, AlgoSpec) else AlgoSpec.parse(a) for a in algos]
    cells = [Cell(a, d, s) for d in datasets for a in specs for s in seeds]
    address = address or os.environ.get("RAY_ADDRESS")
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=0)(run_cell)
    refs = {remote.remote(c, str(log_dir), n_timesteps, tuple(extra_args), cpus_per_run): c for c in cells}
    results = []
    try:
        for ref, cell in refs.items():
            try:
                results.append(ray.get(ref))
            except Exception as exc:  # noqa: BLE001 - a task lost by Ray is one failed cell
                results.append(CellResult(cell, "failed", error=f"ray task failed: {exc}"))
    finally:
        if started_here:
            ray.shutdown()
    return results
