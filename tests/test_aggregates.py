"""Aggregates across datasets and seeds (rliable's): IQM, stratified bootstrap CIs, probability of
improvement, the figures; the suite table and ``sb3-latent benchmark --report-only``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import stats

rliable = pytest.importorskip("rliable", reason="the aggregates need the stats extra: pip install 'sb3-latent[stats]'")
from rliable import library, metrics  # noqa: E402

from sb3_latent.benchmark import AlgoSpec, Cell, CellResult, suite_markdown  # noqa: E402
from sb3_latent.benchmark.aggregates import (  # noqa: E402
    OPTIMAL_SCORE,
    aggregate_algos,
    interquartile_mean,
    performance_profiles,
    probability_of_improvement,
    probability_of_improvement_point,
    score_matrix,
    stratified_bootstrap_ci,
)


def test_iqm_is_the_mean_of_the_middle_half_as_scipy_trim_mean():
    assert interquartile_mean([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3..6
    assert interquartile_mean([0, 0, 1, 1, 1, 1, 1000, -1000]) == pytest.approx(0.75)  # outliers dropped
    x = np.random.default_rng(0).normal(size=15)
    assert interquartile_mean(x) == pytest.approx(stats.trim_mean(x, 0.25))
    assert interquartile_mean([3.0]) == 3.0
    with pytest.raises(ValueError):
        interquartile_mean([])


def test_probability_of_improvement_counts_pairs_ties_half_averaged_over_tasks():
    assert probability_of_improvement_point({"a": [2, 3]}, {"a": [0, 1]}) == 1.0
    assert probability_of_improvement_point({"a": [1, 1]}, {"a": [1, 1]}) == 0.5
    assert probability_of_improvement_point({"a": [1, 3]}, {"a": [2]}) == 0.5
    # task a: X always better (1.0); task b: 1 tie and 3 losses of 4 pairs (0.125) -> mean 0.5625
    assert probability_of_improvement_point({"a": [5], "b": [1, 2]}, {"a": [0], "b": [2, 3]}) == pytest.approx(0.5625)
    x, y = [3.0, 1.0, 4.0, 1.5], [2.0, 0.5, 2.5]
    u = stats.mannwhitneyu(x, y).statistic  # U of x: the same pair count
    assert probability_of_improvement_point({"t": x}, {"t": y}) == pytest.approx(u / (len(x) * len(y)))
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement_point({"a": [1]}, {"b": [1]})


def test_bootstrap_is_stratified_by_task_and_seeded():
    # every replicate keeps one 0-run and one 100-run per task: an unstratified draw could give 0 or 100
    scores = {"low": [0.0, 0.0], "high": [100.0, 100.0]}
    assert stratified_bootstrap_ci(scores, np.mean, reps=200) == (50.0, 50.0, 50.0)
    noisy = {"a": [1.0, 2.0, 5.0], "b": [10.0, 11.0, 30.0]}
    point, low, high = stratified_bootstrap_ci(noisy, np.mean, reps=500, seed=3)
    assert point == pytest.approx(np.mean([1, 2, 5, 10, 11, 30])) and low < point < high
    assert stratified_bootstrap_ci(noisy, np.mean, reps=500, seed=3) == (point, low, high)
    p, lo, hi = probability_of_improvement({"a": [5.0, 6.0, 7.0]}, {"a": [1.0, 2.0, 6.0]}, reps=500)
    assert p == pytest.approx(7.5 / 9) and lo <= p <= hi and hi <= 1.0 and lo < hi


def test_an_algorithm_missing_a_task_is_left_out_of_the_aggregates():
    rows, left_out = aggregate_algos({"x": {"a": [1.0, 2.0], "b": [3.0]}, "y": {"a": [1.0], "b": []}}, reps=50)
    assert [r.algo for r in rows] == ["x"] and left_out == ["y"]
    # task b's one run weighs as much as task a's two: the mean of the task means, (1.5 + 3) / 2; rliable's
    # median is the median of the task means too
    assert rows[0].n_runs == 3 and rows[0].mean[0] == pytest.approx(2.25) and rows[0].median[0] == pytest.approx(2.25)


def test_tasks_weigh_the_same_whatever_their_seed_counts():
    # 3 seeds of a task at 0 and 1 seed of one at 100: pooled as runs, the IQM would be 0 (the 100 trimmed)
    uneven = {"many": [0.0, 0.0, 0.0], "one": [100.0]}
    assert score_matrix(uneven).tolist() == [[0.0, 100.0]] * 3  # (runs x tasks), the one run repeated
    assert stratified_bootstrap_ci(uneven, interquartile_mean, reps=50)[0] == pytest.approx(50.0)
    even = {"b": [3.0, 4.0], "a": [1.0, 2.0]}
    assert score_matrix(even).tolist() == [[1.0, 3.0], [2.0, 4.0]]  # equal counts: the runs as they are


def test_a_repeated_task_is_resampled_from_its_own_runs():
    # a: 2 seeds, b: 3 -> 6 rows. Drawing 2 of a's runs gives a mean of 0, 50 or 100 (the suite mean 5, 30
    # or 55; 0 and 100 a quarter of the time each); 6 draws from its 6 repeated rows would rarely reach 0 or 100
    scores = {"a": [0.0, 100.0], "b": [10.0, 10.0, 10.0]}
    point, low, high = stratified_bootstrap_ci(scores, metrics.aggregate_mean, reps=2000)
    assert (point, low, high) == (30.0, 5.0, 55.0)
    p, lo, hi = probability_of_improvement(scores, {"a": [50.0], "b": [10.0, 10.0, 10.0]}, reps=2000)
    assert (p, lo, hi) == (0.5, 0.25, 0.75)  # b ties (1/2); a: 0, 1/2 or 1 as 0 and 100 are drawn


def test_the_aggregates_are_rliables_own_on_a_fixed_grid():
    # a small grid with equal seed counts: the same matrix and seed through rliable directly
    scores = {
        "td3bc": {"ds/a": [10.0, 12.0, 9.0], "ds/b": [40.0, 35.0, 52.0], "ds/c": [101.0, 95.0, 99.0]},
        "plas": {"ds/a": [8.0, 15.0, 11.0], "ds/b": [30.0, 61.0, 44.0], "ds/c": [88.0, 110.0, 97.0]},
    }
    rows, _ = aggregate_algos(scores, reps=300, seed=7)

    def four(m):
        return np.array([metrics.aggregate_iqm(m), metrics.aggregate_mean(m), metrics.aggregate_median(m),
                         metrics.aggregate_optimality_gap(m, OPTIMAL_SCORE)])  # fmt: skip

    for row in rows:
        matrix = np.array([scores[row.algo][t] for t in sorted(scores[row.algo])]).T  # (runs x tasks)
        np.random.seed(7)
        points, cis = library.get_interval_estimates({row.algo: matrix}, four, reps=300)
        got = np.array([row.iqm, row.mean, row.median, row.optimality_gap])
        np.testing.assert_array_equal(got[:, 0], points[row.algo])
        np.testing.assert_array_equal(got[:, 1:].T, cis[row.algo])
    x, y = (np.array([scores[a][t] for t in sorted(scores[a])]).T for a in ("plas", "td3bc"))
    np.random.seed(0)
    point, ci = library.get_interval_estimates({"p": [x, y]}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=300)
    assert probability_of_improvement(scores["plas"], scores["td3bc"], reps=300) == (point["p"][0], *ci["p"][:, 0])
    taus = np.linspace(0, 120, 13)
    profiles, bands = performance_profiles(scores, taus, reps=300)
    np.testing.assert_array_equal(profiles["plas"], library.score_distributions(x, taus))
    assert bands["plas"].shape == (2, taus.size)
    # rliable's own functions draw from numpy's global generator; ours leave it where it was
    np.random.seed(3)
    expected = np.random.rand()
    np.random.seed(3)
    aggregate_algos(scores, reps=20)
    assert np.random.rand() == expected


def test_the_suite_report_has_rliables_figures_and_without_rliable_the_tables_only(tmp_path, monkeypatch, capsys):
    import sys

    from sb3_latent.benchmark import write_report

    results = [_cell(a, d, s, v + s) for d in ("ds/a-v0", "ds/b-v0") for a, v in (("td3bc", 10), ("plas", 20)) for s in range(2)]
    files = write_report(results, tmp_path / "with")
    assert files["aggregates"].stat().st_size > 0 and files["profiles"].stat().st_size > 0
    text = files["suite_md"].read_text()
    assert "| algorithm | runs | IQM final | mean final | median final | optimality gap final | IQM best |" in text
    assert "| td3bc | 4 | 10.5 [" in text and "| 89.5 [" in text  # IQM of 10, 11, 10, 11; gap: 100 - 10.5
    monkeypatch.setitem(sys.modules, "rliable", None)  # not installed
    files = write_report(results, tmp_path / "without")
    assert "suite_md" not in files and (tmp_path / "without" / "table.md").is_file()
    assert "pip install 'sb3-latent[stats]'" in capsys.readouterr().err


def _cell(algo, dataset, seed, final, best=None, status="done"):
    summary = {"final_normalized_score": final, "best_normalized_score": final if best is None else best}
    return CellResult(Cell(AlgoSpec(algo, algo), dataset, seed), status, None, summary if status == "done" else {})


def test_suite_table_has_per_dataset_scores_aggregates_and_improvement_over_the_baseline():
    results = [
        _cell(a, d, s, v + s)
        for d, off in (("ds/a-v0", 0), ("ds/b-v0", 10))
        for a, v in (("td3bc", off), ("plas", off + 5))
        for s in range(3)
    ]
    results += [
        _cell("dqs", "ds/a-v0", 0, 50.0),
        _cell("dqs", "ds/a-v0", 1, 0.0, status="missing"),
        _cell("dqs", "ds/b-v0", 0, 0.0, status="missing"),
    ]
    results += [_cell(a, "ds/c-v0", 0, 0.0, status="missing") for a in ("td3bc", "plas")]  # not started yet
    text = suite_markdown(results, baseline="td3bc", reps=200)
    assert "| plas | 6.0 ± 0.8 | 16.0 ± 0.8 | - |" in text  # seeds 5, 6, 7 and 15, 16, 17
    assert "| dqs | 50.0 ± 0.0 (1 of 2 seeds) | - | - |" in text
    assert "Not aggregated (a dataset without a finished run): dqs." in text
    # plas beats td3bc in every pair of both datasets (5 > 2 at the least)
    assert "| plas | 100.0 [100.0, 100.0] % |" in text
    iqm_row = next(line for line in text.splitlines() if line.startswith("| td3bc | 6 |"))
    assert iqm_row.startswith("| td3bc | 6 | 6.0 [")  # IQM of 0,1,2,10,11,12: the middle 1,2,10,11


def _record(out, pendulum_id, seed=0, score=12.5, **changes):
    """A committed record of a bc cell on the Pendulum test dataset, as the grid writes one."""
    from sb3_latent.benchmark.grid import AlgoSpec, Cell
    from sb3_latent.benchmark.records import cell_config, write_record
    from sb3_latent.data import load
    from sb3_latent.data.suites import dataset_sha256

    cell = Cell(AlgoSpec("bc", "bc"), pendulum_id, seed)
    summary = {"seed": seed, "n_timesteps": 100, "dataset": pendulum_id, "final_normalized_score": score,
               "best_normalized_score": 20.0, "final_return": 1.0, "wall_s": 1.0,
               "dataset_sha256": dataset_sha256(load(pendulum_id)), **changes}  # fmt: skip
    return write_record(out, cell, out / "no-run-folder", summary, cell_config(cell, 100))


def test_report_only_tables_the_committed_records_and_counts_the_rest(pendulum_id, tmp_path, capsys):
    from sb3_latent.cli import main

    out = tmp_path / "out"
    _record(out, pendulum_id)
    grid = ["benchmark", "--algos", "bc", "--datasets", pendulum_id, "--seeds", "0", "1", "--n-timesteps", "100",
            "-f", str(tmp_path / "logs"), "--out", str(out), "--report-only"]  # fmt: skip
    assert main(grid) == 0
    table = (out / "table.md").read_text()
    assert f"| {pendulum_id} | bc | 12.5 ± 0.0 | 20.0 ± 0.0 |" in table and "1 (1 not run yet)" in table
    assert "| bc | 12.5 ± 0.0 (1 of 2 seeds) |" in (out / "suite.md").read_text()
    assert (out / "aggregates.png").stat().st_size > 0
    assert not (tmp_path / "logs").exists()  # nothing ran
    # another budget is another cell: its config hash differs, so the record does not count
    assert main([*grid[:-6], "200", *grid[-5:]]) == 0 and "0 (2 not run yet)" in (out / "table.md").read_text()
    code = main([*grid, "--finetune", "10"])
    assert code == 2 and "--report-only reads offline grids" in capsys.readouterr().err


def test_a_record_made_on_other_data_is_an_error_naming_both_hashes(pendulum_id, tmp_path, capsys):
    from sb3_latent.cli import main
    from sb3_latent.data import load
    from sb3_latent.data.suites import dataset_sha256

    out = tmp_path / "out"
    _record(out, pendulum_id, seed=1, dataset_sha256="0" * 64)
    code = main(["benchmark", "--algos", "bc", "--datasets", pendulum_id, "--seeds", "0", "1", "--n-timesteps", "100",
                 "--out", str(out), "--report-only"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "0" * 64 in err and dataset_sha256(load(pendulum_id)) in err and len(err.splitlines()) == 1
    assert not (out / "table.md").exists()  # never mixed into a table


REBUILT = Path(__file__).resolve().parents[1] / "benchmarks/results/grid_suite/rebuilt_2026-12-23"


def rebuilt_grid_results():
    """The committed rebuilt-data grid's cells, from its cells.json and table.csv: one seed per cell, so the
    table's means are the runs' scores and the suite table can be made again without the run folders."""
    import csv
    import json

    rows = {(r["dataset"], r["algo"]): r for r in csv.DictReader((REBUILT / "table.csv").open())}
    results = []
    for c in json.loads((REBUILT / "cells.json").read_text()):
        row = rows[(c["dataset"], c["algo"])]
        assert int(row["seeds"]) in (0, 1)
        summary = {"final_normalized_score": float(row["final_score_mean"]),
                   "best_normalized_score": float(row["best_score_mean"])} if int(row["seeds"]) else {}  # fmt: skip
        results.append(CellResult(Cell(AlgoSpec(c["spec"]["label"], c["spec"]["algo"]), c["dataset"], c["seed"]),
                                  c["status"], None, summary))  # fmt: skip
    return results


def test_the_committed_rebuilt_suite_table_reproduces():
    assert suite_markdown(rebuilt_grid_results(), baseline="td3bc") == (REBUILT / "suite.md").read_text()
