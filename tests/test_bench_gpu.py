"""benchmarks/bench_gpu.py: its CPU smoke run (checks, end-to-end training, the speed table) and its table."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_gpu.py"
TRAINED = ["bc", "plas", "dqs"]  # one of each kind: offline MLP, two-stage CVAE + TD3, diffusion
TIMED = ["bc", "td3bc", "diffusion_ql", "dqs", "plas"]
PAPER = {"bc": 11, "td3bc": 38, "diffusion_ql": 160, "dqs": 120}


def _bench_module(monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_gpu", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_gpu", module)  # its dataclasses look their module up there
    monkeypatch.setattr(sys, "path", list(sys.path))  # the script puts benchmarks/ on it
    spec.loader.exec_module(module)
    return module


def _cells(table: str, first: str) -> list[list[str]]:
    """The rows of a markdown table whose first cell starts with ``first``, as lists of cells."""
    rows = [
        [c.strip() for c in line.strip().strip("|").split("|")] for line in table.splitlines() if line.startswith("|")
    ]
    return [r for r in rows if r[0].startswith(first)]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench_gpu")
    out = tmp / "gpu.md"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MINARI_DATASETS_PATH": str(tmp / "minari")}
    argv = [sys.executable, str(SCRIPT), "--device", "cpu", "--quick", "--train-algos", *TRAINED, "--out", str(out)]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    return proc, out


def test_the_cpu_smoke_run_passes_every_check(smoke):
    proc, out = smoke
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    table = out.read_text()
    assert proc.stdout == table  # the table goes to stdout and to --out alike
    checks = _cells(table, "fused") + _cells(table, "Offline") + _cells(table, "Latent") + _cells(table, "`sb3-latent")
    names = [c[0] for c in checks]
    assert len(checks) == 5 + len(TRAINED), names
    assert all(c[1] == "pass" for c in checks), checks
    assert "| FAIL |" not in table
    for algo in TRAINED:
        (row,) = _cells(table, f"`sb3-latent train --algo {algo} --device cpu`")
        assert row[2].startswith("20 steps on cpu, "), row  # every run did its 20 steps, on the CPU


def test_the_cpu_smoke_run_times_every_row(smoke):
    _, out = smoke
    table = out.read_text()
    critic = _cells(table, "LayerNorm (DQS)") + _cells(table, "Mish (Diffusion-QL)")
    assert len(critic) == 2
    for _, loop, fused, ratio in critic:
        assert float(loop) > 0 and float(fused) > 0
        assert float(ratio) == pytest.approx(float(fused) / float(loop), abs=0.01)
    rows = {(r[0], r[1], r[2]): r for algo in TIMED for r in _cells(table, algo) if len(r) == 9}
    assert sorted(rows) == sorted(
        [(a, "ours", "eager") for a in TIMED] + [(a, "plain", "eager") for a in ("dqs", "plas")]
    )
    for (algo, impl, _), (_, _, _, rate, vs_eager, compile_s, minutes, paper, _) in rows.items():
        assert float(rate) > 0, algo
        assert vs_eager == compile_s == "—"  # eager rows: no compile, nothing to compare with
        # the table prints the rate to one decimal: the minutes come from the unrounded rate, so they agree
        # within that rounding (0.05 steps/s), which is more than 1 % on a loaded machine's slow rows
        assert float(minutes) == pytest.approx(1e6 / float(rate) / 60, rel=max(0.01, 0.051 / float(rate)), abs=0.5)
        assert paper == (str(PAPER[algo]) if impl == "ours" and algo in PAPER else "—")


def test_the_cpu_smoke_run_times_batched_fqe_against_separate_fits(smoke):
    _, out = smoke
    (line,) = [line for line in out.read_text().splitlines() if line.startswith("FQE of 20 candidates")]
    batched, separate, speedup = re.search(
        r"batched fit ([\d.]+) s, separate fits ([\d.]+) s, \*\*([\d.]+)x", line
    ).groups()
    assert float(batched) > 0 and float(speedup) == pytest.approx(float(separate) / float(batched), rel=0.05, abs=0.01)


def test_a_failed_check_or_row_is_reported_not_hidden(monkeypatch):
    bench = _bench_module(monkeypatch)
    report = bench.Report(["header"])
    report.checks.append(bench.Check("something", False, "why"))
    report.rows.append(bench.Row("dqs", "ours", "compile", note="failed (exit 1): boom"))
    report.rows.append(bench.Row("plas", "ours", "reduce-overhead", 120.0, 30.0, "compiled", eager_per_s=100.0))
    table = report.markdown()
    assert "| something | FAIL | why |" in table
    assert "| dqs | ours | compile | — | — | — | — | 120 | failed (exit 1): boom |" in table
    assert "| plas | ours | reduce-overhead | 120.0 | 1.20 (eager 100.0) | 30.0 | 139 | — | compiled |" in table
