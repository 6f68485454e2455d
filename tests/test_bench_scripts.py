"""Smoke tests of the benchmark scripts: benchmarks/bench_export_latency.py run at a tiny budget, and
benchmarks/bench_ope.py's metrics (Spearman, regret@1, the tables) against hand-computed values.

bench_ope.py end to end (two nested processes per run, rollouts, FQE) takes about a minute even at
its smallest settings on a loaded 2-core machine, so its pure functions are tested instead.
"""

from __future__ import annotations

import importlib.util
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench_ope():
    return _script("bench_ope")


# --------------------------------------------------------------------------- bench_export_latency.py
def test_export_latency_tiny_budget_writes_a_row_per_algorithm(tmp_path):
    pytest.importorskip("onnxruntime", reason="needs the export extra: pip install 'sb3-latent[export]'")
    algos = ["bc", "iql", "td3bc", "plas_p", "dqs"]
    out = tmp_path / "latency.md"
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / "bench_export_latency.py"), "--algos", *algos, "--budget", "0",
         "--repeats", "5", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = out.read_text()
    assert "`python benchmarks/bench_export_latency.py --budget 0 --repeats 5`" in table
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| algorithm")]
    assert [r.split(" | ")[0][2:] for r in rows] == algos
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        ms = [float(c) for c in cells[2:5]]  # predict, TorchScript, onnxruntime
        assert all(math.isfinite(x) and x > 0 for x in ms), row
        # the ratio of the unrounded times: the table's 3 decimals of a ~0.02 ms call are good to a few %
        assert re.fullmatch(r"\d+\.\dx", cells[5]) and float(cells[5][:-1]) == pytest.approx(ms[0] / ms[2], rel=0.1, abs=0.06)


# --------------------------------------------------------------------------- bench_ope.py
def test_ranks_average_ties(bench_ope):
    np.testing.assert_array_equal(bench_ope.ranks(np.array([3.0, 1.0, 2.0, 2.0])), [4.0, 1.0, 2.5, 2.5])


@pytest.mark.parametrize("scipy", [True, False])
def test_spearman_by_hand(bench_ope, monkeypatch, scipy):
    if not scipy:
        monkeypatch.setitem(sys.modules, "scipy.stats", None)  # the fallback: Pearson of average ranks
    # no ties: 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6 * 2 / 60
    assert bench_ope.spearman(np.array([1.0, 2.0, 3.0, 4.0]), np.array([1.0, 3.0, 2.0, 4.0])) == pytest.approx(0.8)
    # a tie: ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4): 4.5 / sqrt(4.5 * 5) = 3 / sqrt(10)
    assert bench_ope.spearman(np.array([1.0, 2.0, 2.0, 3.0]), np.arange(4.0)) == pytest.approx(3 / math.sqrt(10))
    assert bench_ope.spearman(np.array([3.0, 2.0, 1.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(-1.0)
    assert math.isnan(bench_ope.spearman(np.array([1.0, 2.0]), np.array([2.0, 1.0])))  # n < 3
    assert math.isnan(bench_ope.spearman(np.ones(4), np.arange(4.0)))  # a constant side


def _fake_job(tmp_path: Path, algo: str = "plas", seed: int = 0) -> dict:
    """A judged run of three checkpoints (steps 10, 20, 30): true scores 1, 3, 2 (returns 10x)."""
    run = tmp_path / f"{algo}_{seed}"
    run.mkdir()
    # step 20 was evaluated twice: the last evaluation counts
    np.savez(run / "evaluations.npz", timesteps=np.array([10, 20, 20, 30]),
             results=np.array([[9.0, 11.0], [0.0, 0.0], [29.0, 31.0], [20.0, 20.0]]),
             normalized_scores=np.array([[0.5, 1.5], [0.0, 0.0], [2.0, 4.0], [2.0, 2.0]]))  # fmt: skip
    signals = {  # per step
        "fqe_value": [5.0, 6.0, 7.0],  # ranks 1 2 3 against the truth's 1 3 2: rho 0.5, picks step 30
        "fqe_value_low": [4.0, 5.0, 6.0],  # its interval: recorded, not a signal
        "fqe_value_high": [6.0, 7.0, 8.0],
        "td_error": [3.0, 1.0, 2.0],  # oriented -td: the truth's order
        "q_initial": [1.0, float("nan"), 2.0],  # missing at a checkpoint: not judged
        "action_distance": [0.1, 0.2, 0.3],  # oriented: ranks 3 2 1: rho -0.5, picks step 10
    }
    rows = [{"model": "checkpoint", "step": step, "fqe_fit": fit, **{k: v[i] for k, v in signals.items()}}
            for fit in ("all", "train") for i, step in enumerate((10, 20, 30))]  # fmt: skip
    rows.append({"model": "final", "step": 30, "fqe_fit": "all", **{k: 0.0 for k in signals}})  # not a checkpoint
    return {"spec": {"algo": algo, "dataset": "me/ds-v0", "seed": seed}, "run_dir": str(run), "rows": rows}


def test_run_metrics_spearman_and_regret_by_hand(bench_ope, tmp_path):
    metrics = {m["signal"]: m for m in bench_ope.run_metrics(_fake_job(tmp_path))}
    assert set(metrics) == set(bench_ope.SIGNAL_DEFS) | set(bench_ope.BASELINES)
    expected = {  # signal: (rho, regret = best score 3 - the picked one's, picked step)
        "FQE value (fit all)": (0.5, 1.0, 30),
        "FQE value (fit train)": (0.5, 1.0, 30),
        "- TD error": (1.0, 0.0, 20),
        "- action distance": (-0.5, 2.0, 10),
        "training step (last checkpoint)": (0.5, 1.0, 30),
    }
    for signal, (rho, regret, step) in expected.items():
        m = metrics[signal]
        assert (m["spearman"], m["regret"], m["picked_step"]) == (pytest.approx(rho), pytest.approx(regret), step), signal
    random_pick = metrics["uniform random pick"]
    assert math.isnan(random_pick["spearman"]) and random_pick["regret"] == pytest.approx(3.0 - 2.0)  # 3 - mean(1, 3, 2)
    assert math.isnan(metrics["critic Q(s0)"]["spearman"]) and math.isnan(metrics["critic Q(s0)"]["regret"])
    m = metrics["FQE value (fit all)"]
    assert (m["n_checkpoints"], m["best_score"], m["best_step"], m["score_range"]) == (3, 3.0, 20, 2.0)
    assert m["truth_se"] == pytest.approx(np.mean([0.5, 1.0, 0.0]))  # std(ddof=1) / sqrt(2) per step


def test_aggregate_and_markdown_tables(bench_ope, tmp_path):
    metrics = [m for seed in (0, 1) for m in bench_ope.run_metrics(_fake_job(tmp_path, "plas", seed))]
    metrics += bench_ope.run_metrics(_fake_job(tmp_path, "bc", 0))
    agg = bench_ope.aggregate(metrics)
    cell = {(a["algo"], a["dataset"], a["signal"]): a for a in agg}
    a = cell[("plas", "me/ds-v0", "FQE value (fit all)")]
    assert (a["spearman"], a["spearman_std"], a["n_spearman"], a["regret"], a["n_runs"]) == (0.5, 0.0, 2, 1.0, 2)
    assert cell[("all", "all", "- TD error")]["n_runs"] == 3 and cell[("plas+dqs", "all", "- TD error")]["n_runs"] == 2
    assert cell[("plas", "me/ds-v0", "critic Q(s0)")]["n_runs"] == 0
    text = bench_ope.markdown(agg, {"title": "# T", "description": "D", "command": "python benchmarks/bench_ope.py"})
    assert text.startswith("# T\n") and "python benchmarks/bench_ope.py" in text
    assert "| FQE value (fit all) | 0.50 ± 0.00 (3) | 1.00 ± 0.00 (3) | 0.50 ± 0.00 (2) | 1.00 ± 0.00 (2) |" in text
    assert "| critic Q(s0) | - | - | - | - |" in text
    # the Spearman table's plas row: every signal but critic Q(s0) (never defined here), then the training step
    assert ("| plas | me/ds-v0 | 0.50 ± 0.00 (2) | 0.50 ± 0.00 (2) | - | "
            "1.00 ± 0.00 (2) | -0.50 ± 0.00 (2) | 0.50 ± 0.00 (2) |") in text
    # the regret table's: one more column, the random pick
    assert ("| plas | me/ds-v0 | 1.00 ± 0.00 (2) | 1.00 ± 0.00 (2) | - | "
            "0.00 ± 0.00 (2) | 2.00 ± 0.00 (2) | 1.00 ± 0.00 (2) | 1.00 ± 0.00 (2) |") in text
    assert "| plas | me/ds-v0 | 3.0 | 2.0 | 0.5 |" in text  # the truth: best, best - worst, mean SE


# --------------------------------------------------------------------------- bench_ope_d3rlpy.py
def test_d3rlpy_fqe_evaluates_our_policy_through_the_adapter(hopper_id):
    """d3rlpy's FQE fits on our transitions, calling our policy on raw next observations."""
    pytest.importorskip("d3rlpy")
    import sb3_latent.data as sd
    from sb3_latent.peers.d3rlpy_data import to_mdp_dataset

    bench = _script("bench_ope_d3rlpy")
    d3rlpy = bench._quiet_d3rlpy()
    from d3rlpy.logging import NoopAdapterFactory
    from d3rlpy.metrics import InitialStateValueEstimationEvaluator
    from d3rlpy.ope import FQE, FQEConfig

    data = sd.load(hopper_id)
    seen = []

    def policy(obs):
        seen.append(obs)
        return np.zeros((len(obs), data.actions.shape[1]), np.float32) + 0.5

    d3rlpy.seed(0)
    fqe = FQE(algo=bench.D3rlpyPolicy(policy), config=FQEConfig(gamma=0.9, batch_size=16), device=False)
    dataset = to_mdp_dataset(data)
    fqe.fit(dataset, n_steps=20, n_steps_per_epoch=20, logger_adapter=NoopAdapterFactory(), show_progress=False)
    assert len(seen) == 20 and all(o.shape == (16, data.observations.shape[1]) for o in seen)
    observed = {tuple(np.round(o, 4)) for o in np.concatenate([data.observations, data.next_observations])}
    observed.add(tuple(np.zeros(data.observations.shape[1])))  # d3rlpy's next observation of a terminal step
    assert all(tuple(np.round(o, 4)) in observed for o in np.concatenate(seen))  # raw (unscaled) dataset observations
    value = InitialStateValueEstimationEvaluator()(fqe, dataset)
    s0 = data.observations[data.episode_starts[:3]]
    np.testing.assert_allclose(fqe.predict(s0), 0.5)  # FQE.predict is the evaluated policy's
    assert np.isfinite(value)


def test_d3rlpy_bench_metrics_by_hand():
    bench = _script("bench_ope_d3rlpy")
    scores = np.array([1.0, 3.0, 2.0])
    assert bench.regret(np.array([5.0, 6.0, 7.0]), scores) == 1.0  # picks the third: 3 - 2
    assert bench.regret(np.array([0.0, 9.0, 1.0]), scores) == 0.0
    assert bench.pearson(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0])) == pytest.approx(1.0)
    assert math.isnan(bench.pearson(np.array([1.0, 1.0, 1.0]), np.array([1.0, 2.0, 3.0])))


# --------------------------------------------------------------------------- merge_grid_tables.py
def _row(dataset: str, algo: str, seeds: int, final: float) -> dict:
    nan = float("nan")
    return {"dataset": dataset, "algo": algo, "seeds": seeds, "failed": 0, "missing": 3 - seeds,
            "final_score_mean": final, "final_score_std": 0.5, "best_score_mean": final + 1, "best_score_std": 0.0,
            "final_return_mean": 10 * final, "final_return_std": 1.0, "gradient_steps_per_s": 18.0,
            "wall_s": nan if seeds == 0 else 1800.0, "peak_memory_mb": 600.0}  # fmt: skip


def test_merge_grid_tables_replaces_finished_rows_keeps_the_rest_and_appends_new(tmp_path):
    from sb3_latent.benchmark.report import to_csv

    merge = _script("merge_grid_tables")
    base, later = tmp_path / "base", tmp_path / "later"
    base.mkdir(), later.mkdir()
    to_csv([_row("d1", "plas", 3, 8.2), _row("d1", "dqs", 0, float("nan")), _row("d2", "dqs", 1, 26.4)], base / "table.csv")
    # later: d1/dqs finished (replaces), d2/dqs not run (the base's finished row stays), d3/dqs new (appended)
    to_csv([_row("d1", "dqs", 1, 10.8), _row("d2", "dqs", 0, float("nan")), _row("d3", "dqs", 1, 59.5)], later / "table.csv")
    rows = merge.main([str(base), str(later)])
    assert [(r["dataset"], r["algo"], r["seeds"], r["final_score_mean"]) for r in rows] == [
        ("d1", "plas", 3, 8.2), ("d1", "dqs", 1, 10.8), ("d2", "dqs", 1, 26.4), ("d3", "dqs", 1, 59.5)]  # fmt: skip
    assert merge.read_rows(base / "table.csv") == rows  # the CSV round-trips
    md = (base / "table.md").read_text().splitlines()
    assert md[3] == "| d1 | dqs | 10.8 ± 0.5 | 11.8 ± 0.0 | 108 ± 1 | 18.0 | 1800 | 600 | 1 (2 not run yet) |"
    assert len(md) == 2 + 4


def test_merge_grid_tables_without_a_table_exits_2(tmp_path):
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "merge_grid_tables.py"), str(tmp_path), str(tmp_path)],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2
    assert "does not exist: pass a folder written by `sb3-latent benchmark`" in proc.stderr
