"""The benchmark grid: aggregation, skip-if-done, failure isolation on a local Ray, report files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sb3_latent.benchmark import AlgoSpec, Cell, CellResult, aggregate, find_done, to_markdown, write_report
from sb3_latent.data import load


def _result(algo, seed, final, best, run_dir=None, status="done"):
    summary = {"final_normalized_score": final, "best_normalized_score": best, "final_return": 10.0 * final,
               "gradient_steps_per_s": 50.0, "wall_s": 3.0, "peak_memory_mb": 100.0 + seed}
    return CellResult(Cell(AlgoSpec(algo, algo), "ds/a-v0", seed), status, run_dir, summary if status != "failed" else {})


def test_aggregation_is_mean_and_std_over_seeds_final_and_best_apart():
    rows = aggregate([_result("plas", 0, 10.0, 20.0), _result("plas", 1, 30.0, 40.0), _result("plas", 2, 20.0, 60.0),
                      _result("bc", 0, 5.0, 5.0), _result("bc", 1, 0.0, 0.0, status="failed")])
    plas = next(r for r in rows if r["algo"] == "plas")
    assert plas["seeds"] == 3 and plas["failed"] == 0
    assert plas["final_score_mean"] == pytest.approx(20.0) and plas["final_score_std"] == pytest.approx(np.std([10, 30, 20]))
    assert plas["best_score_mean"] == pytest.approx(40.0) and plas["best_score_std"] == pytest.approx(np.std([20, 40, 60]))
    assert plas["peak_memory_mb"] == 102.0
    bc = next(r for r in rows if r["algo"] == "bc")
    assert bc["seeds"] == 1 and bc["failed"] == 1 and bc["final_score_mean"] == 5.0
    table = to_markdown(rows)
    assert "| ds/a-v0 | plas | 20.0 ± 8.2 | 40.0 ± 16.3 |" in table and "1 (1 failed)" in table


def test_a_finished_cell_is_found_by_its_summary(tmp_path):
    run = tmp_path / "bc" / "ds-a-v0_3"
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"seed": 1, "n_timesteps": 100, "dataset": "ds/a-v0"}))
    assert find_done(tmp_path, Cell(AlgoSpec("bc", "bc"), "ds/a-v0", 1), 100) == run
    assert find_done(tmp_path, Cell(AlgoSpec("bc", "bc"), "ds/a-v0", 2), 100) is None
    assert find_done(tmp_path, Cell(AlgoSpec("bc", "bc"), "ds/a-v0", 1), 200) is None


def test_report_writes_tables_and_non_empty_plots(tmp_path):
    results = []
    for seed in range(2):
        run = tmp_path / "runs" / f"r{seed}"
        run.mkdir(parents=True)
        np.savez(run / "evaluations.npz", timesteps=[10, 20, 30], results=np.ones((3, 2)),
                 ep_lengths=np.ones((3, 2)), normalized_scores=np.arange(6.0).reshape(3, 2) + seed)
        results.append(_result("plas", seed, 1.0, 2.0, run_dir=str(run)))
    results.append(CellResult(Cell(AlgoSpec("bc", "bc"), "ds/a-v0", 0), "failed", log_path="x.log", error="boom"))
    files = write_report(results, tmp_path / "out")
    for key in ("table_md", "table_csv", "bars", "curves_ds-a-v0", "failures"):
        assert files[key].exists() and files[key].stat().st_size > 0, key
    assert "x.log" in files["failures"].read_text()


def test_a_labelled_variant_parses_and_lives_in_its_own_folder(tmp_path):
    spec = AlgoSpec.parse("plas_latent=plas:variant=latent_critic,max_latent_action=1.5")
    assert (spec.label, spec.algo, spec.hyperparams) == ("plas_latent", "plas", (("variant", "latent_critic"), ("max_latent_action", "1.5")))
    assert spec.log_root(tmp_path) == tmp_path / "plas_latent"
    assert AlgoSpec.parse("bc") == AlgoSpec("bc", "bc") and AlgoSpec("bc", "bc").log_root(tmp_path) == tmp_path
    with pytest.raises(ValueError, match="expected key=value"):
        AlgoSpec.parse("x=plas:variant")


def test_a_variants_list_value_keeps_its_commas():
    spec = AlgoSpec.parse("plas_vae=plas:cvae_hidden_sizes=[750,750],max_latent_action=1.0,finetune.noise_std=0.2")
    assert spec.hyperparams == (("cvae_hidden_sizes", "[750,750]"), ("max_latent_action", "1.0"))
    assert spec.finetune_hyperparams == (("noise_std", "0.2"),)


def test_grid_on_local_ray_isolates_a_failing_cell_and_skips_finished_ones(pendulum_id, tmp_path):
    pytest.importorskip("ray", reason="needs the distributed extra: pip install 'sb3-latent[distributed]'")
    import shutil

    from sb3_latent.benchmark import run_grid
    from sb3_latent.benchmark.records import RECORD_FILES, record_dir
    from sb3_latent.data.suites import dataset_sha256

    algos = ["bc", "broken=bc:no_such_hyperparameter=1"]
    common = dict(n_timesteps=20, log_dir=tmp_path / "logs", extra_args=["--eval-freq", "10", "--eval-episodes", "1"],
                  num_cpus=2, records=tmp_path / "out")
    results = run_grid(algos, [pendulum_id], [0, 1], **common)
    status = {(r.cell.algo, r.cell.seed): r.status for r in results}
    assert status == {("bc", 0): "done", ("bc", 1): "done", ("broken", 0): "failed", ("broken", 1): "failed"}
    failed = next(r for r in results if r.status == "failed")
    assert "no_such_hyperparameter" in open(failed.log_path).read()
    done = next(r for r in results if r.status == "done")
    assert done.summary["n_timesteps"] == 20 and done.summary["peak_memory_mb"] > 0
    record = record_dir(tmp_path / "out", done.cell)
    assert sorted(p.name for p in record.iterdir()) == sorted(RECORD_FILES)  # small files only, no model
    kept = json.loads((record / "summary.json").read_text())
    assert kept["dataset_sha256"] == dataset_sha256(load(pendulum_id)) and len(kept["config_sha256"]) == 64
    assert not (record_dir(tmp_path / "out", failed.cell)).exists()
    shutil.rmtree(tmp_path / "logs")  # another machine: only the committed records are left
    rerun = run_grid(["bc"], [pendulum_id], [0, 1], **common)
    assert [r.status for r in rerun] == ["skipped", "skipped"] and not (tmp_path / "logs").exists()
    assert rerun[done.cell.seed].summary["final_return"] == done.summary["final_return"]
    files = write_report(results, tmp_path / "out")
    assert "| bc | " in files["table_md"].read_text() and files["failures"].exists()


def test_success_rates_get_columns_only_when_a_cell_reports_one(tmp_path):
    def goal(algo, seed, final_rate, best_rate, dataset="ds/maze-v0"):
        r = _result(algo, seed, 1.0, 2.0)
        r.summary.update(final_success_rate=final_rate, best_success_rate=best_rate)
        return CellResult(Cell(AlgoSpec(algo, algo), dataset, seed), r.status, None, r.summary)

    plain = [_result("plas", 0, 10.0, 20.0), _result("plas", 1, 30.0, 40.0)]
    before = to_markdown(aggregate(plain))
    assert "success" not in before and not any("success" in k for k in aggregate(plain)[0])
    # a maze grid: three seeds with success rates, next to a dataset whose env reports none
    results = [goal("plas", 0, 0.5, 0.7), goal("plas", 1, 1.0, 1.0), goal("plas", 2, 0.0, 0.4), *plain]
    rows = aggregate(results)
    maze = next(r for r in rows if r["dataset"] == "ds/maze-v0")
    assert maze["final_success_mean"] == pytest.approx(0.5) and maze["final_success_std"] == pytest.approx(np.std([0.5, 1, 0]))
    assert maze["best_success_mean"] == pytest.approx(0.7) and maze["best_success_std"] == pytest.approx(np.std([0.7, 1, 0.4]))
    other = next(r for r in rows if r["dataset"] == "ds/a-v0")
    assert np.isnan(other["final_success_mean"]) and np.isnan(other["best_success_std"])
    table = to_markdown(rows).splitlines()
    assert table[0] == ("| dataset | algorithm | final score | best score | final return | final success % | best success % "
                        "| grad steps/s | wall s | peak MB | seeds |")  # fmt: skip
    assert table[1].count("|") == table[0].count("|")
    assert table[2] == "| ds/maze-v0 | plas | 1.0 ± 0.0 | 2.0 ± 0.0 | 10 ± 0 | 50 ± 41 | 70 ± 24 | 50.0 | 3 | 102 | 3 |"
    assert table[3].startswith("| ds/a-v0 | plas | 20.0 ± 10.0 | 30.0 ± 10.0 | 200 ± 100 | - | - | 50.0 |")
    # the plain rows keep their old cells
    assert table[3].replace(" - | - |", "") == before.splitlines()[2]
    # table.csv: the same columns; the suite table is unchanged by success rates
    files = write_report(results, tmp_path / "out")
    with open(files["table_csv"]) as f:
        header = f.readline().strip().split(",")
    assert header[header.index("final_return_std") + 1 : header.index("gradient_steps_per_s")] == [
        "final_success_mean", "final_success_std", "best_success_mean", "best_success_std"]  # fmt: skip
    assert "success" not in files["suite_md"].read_text()
    plain_files = write_report(plain, tmp_path / "plain")
    assert "success" not in plain_files["table_csv"].read_text() and "success" not in plain_files["table_md"].read_text()


def test_a_cells_config_hash_ignores_where_it_runs_and_reports_but_not_what_it_computes():
    from sb3_latent.benchmark.records import cell_config, config_sha256

    cell = Cell(AlgoSpec("bc", "bc"), "sb3-latent/hopper/mixed-v0", 0)
    plain = config_sha256(cell_config(cell, 100, ["--eval-freq", "10"]))
    elsewhere = ["--device", "cuda", "--num-threads", "4", "--track", "--wandb-tags", "a", "b", "--eval-freq", "10",
                 "--wandb-project-name", "p"]  # fmt: skip
    assert config_sha256(cell_config(cell, 100, elsewhere)) == plain
    assert config_sha256(cell_config(cell, 100, ["--eval-freq", "20"])) != plain
    assert config_sha256(cell_config(cell, 200, ["--eval-freq", "10"])) != plain
    variant = Cell(AlgoSpec.parse("bc_lr=bc:learning_rate=0.001"), "sb3-latent/hopper/mixed-v0", 0)
    assert config_sha256(cell_config(variant, 100, ["--eval-freq", "10"])) != plain
    zoo = cell_config(cell, 100)["zoo"]
    assert zoo["entry"] == "bc.yml [sb3-latent/hopper/mixed-v0]" and zoo["values"]["n_timesteps"]
