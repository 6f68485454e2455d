"""Smoke tests of the benchmark scripts: benchmarks/bench_export_latency.py run at a tiny budget,
benchmarks/bench_ope.py end to end on three tiny runs (its metrics' maths: tests/test_ope_validation.py),
the d3rlpy adapter, the grid-table merge, the PLAS ablation table.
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
    sys.modules[spec.name] = module  # dataclasses look their module up while it runs
    spec.loader.exec_module(module)
    return module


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
TINY = {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"}


@pytest.fixture(scope="module")
def ope_logs(pendulum_id, tmp_path_factory):
    """Three finished runs on the Pendulum data (checkpoints at steps 10 and 20): bc seed 0, td3bc seeds 0 and 1."""
    from sb3_latent.zoo import training

    logs = tmp_path_factory.mktemp("bench_ope_logs")
    for algo, seed in (("bc", 0), ("td3bc", 0), ("td3bc", 1)):
        training.train(algo=algo, dataset=pendulum_id, log_folder=str(logs), n_timesteps=20, eval_freq=10,
                       eval_episodes=1, seed=seed, device="cpu", hyperparams=dict(TINY), no_progress=True, verbose=0)  # fmt: skip
    return logs


def test_bench_ope_end_to_end_at_a_tiny_scale(ope_logs, pendulum_id, tmp_path):
    from sb3_latent.evaluation import rollouts
    from sb3_latent.zoo.runs import load_run

    bench = _script("bench_ope")
    out = tmp_path / "ope"
    argv = ["--logs", str(ope_logs), "--datasets", pendulum_id, "--out", str(out), "--rollouts", "3", "--min-candidates",
            "4", "--bootstrap", "50", "--fqe-steps", "20", "--fqe-mc-steps", "10"]  # fmt: skip
    content = bench.main(argv)
    # 3 runs x (final = checkpoint 20, checkpoint 10, best = one of them): 2 policies each
    candidates = content["candidates"]
    assert len(candidates) == 6 and len(list((out / "candidates").glob("*.json"))) == 6
    assert {(c["group"], c["seed"], c["step"]) for c in candidates} == {
        (g, s, step) for g, s in (("bc", 0), ("td3bc", 0), ("td3bc", 1)) for step in (10, 20)}  # fmt: skip
    (pool,) = content["pools"]
    assert pool["picks"]["default"] == ["td3bc seed 0 final 20"]
    metrics = content["metrics"][pendulum_id]
    scores = np.array([c["score"] for c in candidates])
    uniform = (scores.max() - scores.mean()) / np.ptp(scores)
    assert metrics["uniform random pick"]["regret_1"] == pytest.approx(uniform)
    for name, m in metrics.items():
        for key in ("regret_1", "regret_3", "within"):
            if key in m:
                assert 0.0 <= m[key] <= 1.0 and m[f"{key}_low"] <= m[f"{key}_high"], (name, key)
        assert -1.0 <= m.get("spearman", 0.0) <= 1.0
    assert metrics["critic's Q(s0)"]["n"] == 4  # BC has no critic
    default = next(c for c in candidates if c["label"] == "td3bc seed 0 final 20")
    assert metrics["final model, default run"]["regret_1"] == pytest.approx((scores.max() - default["score"]) / np.ptp(scores))
    # the truth: the repo's own evaluation rollouts from the same seeds
    loaded = load_run(Path(default["model"]).parent, device="cpu", model_file=default["model"])
    first = [rollouts(loaded.model, loaded.env, 1, score_fn=loaded.score_fn, seed=s).normalized_scores[0] for s in range(3)]
    assert default["score"] == pytest.approx(np.mean(first), rel=1e-4)
    md = (out / "ope_validation.md").read_text()
    assert "python benchmarks/bench_ope.py --logs" in md and "Wall time" in md and f"## {pendulum_id}" in md
    assert (out / "ope_validation.csv").read_text().count(pendulum_id) == len(metrics)
    # a second invocation reuses every cached candidate and gives the same tables
    stamps = {p: p.stat().st_mtime_ns for p in (out / "candidates").glob("*.json")}
    again = bench.main(argv)
    assert {p: p.stat().st_mtime_ns for p in (out / "candidates").glob("*.json")} == stamps
    assert again["metrics"] == content["metrics"]
    # --report-only: the same tables from ope_validation.json alone, with the models gone
    for c in candidates:
        Path(c["model"]).rename(Path(c["model"]).with_suffix(".gone"))
    try:
        rebuilt = bench.main([*argv, "--report-only"])
    finally:
        for c in candidates:
            Path(c["model"]).with_suffix(".gone").rename(c["model"])
    assert rebuilt["metrics"] == content["metrics"] and "--report-only" in (out / "ope_validation.md").read_text()
    # the exact discounted value as a selector: Spearman 1 with the discounted truth it is
    exact = content["metrics"][pendulum_id]["discounted truth (an exact FQE)"]
    assert exact["spearman_disc"] == pytest.approx(1.0) and exact["n"] == 6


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


# --------------------------------------------------------------------------- plas_table.py
def test_plas_table_reads_final_best_and_the_critics_peak_q_from_records(tmp_path, capsys):
    import json

    table = _script("plas_table")
    for seed, (final, best, q) in enumerate([(10.0, 20.0, 300.0), (30.0, 40.0, 900.0)]):
        cell = tmp_path / "plas" / "bench-walker2d-medium-v0" / str(seed)
        cell.mkdir(parents=True)
        (cell / "summary.json").write_text(json.dumps({"final_normalized_score": final, "best_normalized_score": best}))
        (cell / "progress.csv").write_text(f"plas/q_mean,plas/q_bound\n{q / 2},781\n{q},781\n,\n")
    assert table.main([f"default={tmp_path / 'plas'}"]) == 0
    row = capsys.readouterr().out.splitlines()[2]
    assert row == "| default | 20.0 ± 10.0 (30.0) [2]; Q 900 |"  # population std; the largest Q of any seed
    assert table.main([f"default={tmp_path / 'plas'}", "--seeds", "0"]) == 0
    assert capsys.readouterr().out.splitlines()[2] == "| default | 10.0 ± 0.0 (20.0) [1]; Q 300 |"
    with pytest.raises(SystemExit) as exc:
        table.main([f"nolabel{tmp_path}"])
    assert exc.value.code == 2
