"""Aggregates across datasets and seeds (rliable style): IQM, stratified bootstrap CIs, probability of
improvement; the suite table and ``sb3-latent benchmark --report-only``."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sb3_latent.benchmark import AlgoSpec, Cell, CellResult, suite_markdown
from sb3_latent.benchmark.aggregates import (
    aggregate_algos,
    interquartile_mean,
    pooled,
    probability_of_improvement,
    probability_of_improvement_point,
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
    # task b's one run weighs as much as task a's two: the mean of the task means, (1.5 + 3) / 2
    assert rows[0].n_runs == 3 and rows[0].mean[0] == pytest.approx(2.25) and rows[0].median[0] == 2.5


def test_tasks_weigh_the_same_whatever_their_seed_counts():
    # 3 seeds of a task at 0 and 1 seed of one at 100: pooled as runs, the IQM would be 0 (the 100 trimmed)
    uneven = {"many": [0.0, 0.0, 0.0], "one": [100.0]}
    assert list(pooled(uneven)) == [0.0, 0.0, 0.0, 100.0, 100.0, 100.0]
    assert stratified_bootstrap_ci(uneven, interquartile_mean, reps=50)[0] == pytest.approx(50.0)
    even = {"a": [1.0, 2.0], "b": [3.0, 4.0]}
    assert list(pooled(even)) == [1.0, 2.0, 3.0, 4.0]  # equal counts: rliable's pooling, unchanged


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
