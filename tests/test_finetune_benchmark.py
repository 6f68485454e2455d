"""The fine-tune grid: variants with their own offline budget and online settings, the dip, the table, a cell run
end to end (train, then finetune, skipped once done), and the command line's checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sb3_latent.benchmark import (
    AlgoSpec,
    Cell,
    CellResult,
    FinetunePlan,
    aggregate_online,
    online_markdown,
    write_report,
)
from sb3_latent.benchmark.cli import finetune_plan
from sb3_latent.benchmark.grid import run_cell
from sb3_latent.cli import build_parser, main
from sb3_latent.finetune import early_dip

SCRATCH = (
    "sac_scratch=sac:n_timesteps=0,normalize_observations=False,finetune.learning_starts=20,finetune.offline_fraction=0"
)


def test_a_variant_takes_its_own_offline_budget_and_finetune_settings(tmp_path):
    spec = AlgoSpec.parse(SCRATCH)
    assert (spec.label, spec.algo) == ("sac_scratch", "sac")
    assert spec.hyperparams == (("n_timesteps", "0"), ("normalize_observations", "False"))
    assert spec.finetune_hyperparams == (("learning_starts", "20"), ("offline_fraction", "0"))
    assert spec.n_timesteps(3000) == 0 and spec.train_hyperparams() == ["normalize_observations:False"]
    assert AlgoSpec.parse("plas").n_timesteps(3000) == 3000 and AlgoSpec.parse("plas").train_hyperparams() == []
    online_only = AlgoSpec.parse("dqs_fast=dqs:finetune.train_freq=2")
    assert online_only.hyperparams == () and online_only.log_root(tmp_path) == tmp_path / "dqs_fast"
    for bad in ("x=sac:n_timesteps=many", "x=sac:n_timesteps=-1"):
        with pytest.raises(ValueError, match="n_timesteps must be an integer >= 0"):
            AlgoSpec.parse(bad)


def test_the_dip_is_the_lowest_evaluation_of_the_first_quarter_minus_the_offline_one():
    steps, scores = [0, 100, 200, 300, 400], [10.0, 4.0, 7.0, 1.0, 12.0]
    assert early_dip(steps, scores, 400) == pytest.approx(-6.0)  # 300 (score 1) is past the first quarter
    assert early_dip(steps, scores, 800) == pytest.approx(-6.0)  # window 200: min(4, 7) - 10
    assert early_dip([0, 100], [5.0, 8.0], 400) == pytest.approx(3.0)  # no dip: the score only rose
    assert early_dip([100, 200], [5.0, 8.0], 400) is None  # no offline evaluation
    assert early_dip([0, 300], [5.0, 8.0], 400) is None  # none in the first quarter


def _online(algo: str, seed: int, offline: float, dip: float, final: float, pretrained: int = 3000) -> CellResult:
    summary = {"offline_normalized_score": offline, "dip_normalized_score": dip, "final_normalized_score": final,
               "best_normalized_score": final + 1.0, "final_return": 100.0 * final, "n_timesteps": 10_000,
               "gradient_steps": 10_000, "offline_gradient_steps": pretrained, "offline_wall_s": 40.0, "wall_s": 200.0,
               "peak_memory_mb": 500.0}  # fmt: skip
    return CellResult(Cell(AlgoSpec(algo, algo), "ds/a-v0", seed), "done", summary=summary, online=True)


def test_the_online_table_has_the_offline_score_the_dip_and_the_final_score_over_seeds():
    results = [_online("plas", 0, 10.0, -4.0, 20.0), _online("plas", 1, 12.0, -2.0, 30.0),
               _online("sac_scratch", 0, 0.5, 0.3, 8.0, pretrained=0), _online("sac_scratch", 1, 0.7, 0.1, 6.0, pretrained=0),
               CellResult(Cell(AlgoSpec("plas", "plas"), "ds/a-v0", 2), "failed", online=True)]  # fmt: skip
    rows = {r["algo"]: r for r in aggregate_online(results)}
    plas = rows["plas"]
    assert (plas["seeds"], plas["failed"]) == (2, 1)
    assert plas["offline_score_mean"] == pytest.approx(11.0) and plas["offline_score_std"] == pytest.approx(1.0)
    assert plas["dip_mean"] == pytest.approx(-3.0) and plas["dip_std"] == pytest.approx(1.0)
    assert plas["final_score_mean"] == pytest.approx(25.0) and plas["final_score_std"] == pytest.approx(5.0)
    assert np.isnan(rows["sac_scratch"]["dip_mean"])  # nothing offline to lose: no dip
    table = online_markdown(list(rows.values()))
    assert "| ds/a-v0 | plas | 3,000 | 10,000 (10,000) | 11.0 ± 1.0 | -3.0 ± 1.0 | 25.0 ± 5.0 | 26.0 ± 5.0 " in table
    assert "| 40 + 200 | 2 (1 failed) |" in table
    assert "| ds/a-v0 | sac_scratch | 0 | 10,000 (10,000) | 0.6 ± 0.1 | - | 7.0 ± 1.0 |" in table


def test_the_report_of_a_finetune_grid_plots_against_env_steps(tmp_path, monkeypatch):
    import sb3_latent.zoo.plotting as plotting

    drawn = {}
    real = plotting.plot_curves

    def spy(groups, path, **kwargs):
        drawn.update(groups=groups, **kwargs)
        return real(groups, path, **kwargs)

    monkeypatch.setattr(plotting, "plot_curves", spy)
    results = []
    for seed in range(2):
        run = tmp_path / "runs" / f"r{seed}"
        run.mkdir(parents=True)
        np.savez(run / "evaluations.npz", timesteps=[0, 50, 100], results=np.ones((3, 2)), ep_lengths=np.ones((3, 2)),
                 normalized_scores=np.array([[1.0, 3.0], [0.0, 0.0], [5.0, 7.0]]) + seed)  # fmt: skip
        result = _online("plas", seed, 2.0 + seed, -2.0, 6.0 + seed)
        result.run_dir = str(run)
        results.append(result)
    files = write_report(results, tmp_path / "out")
    assert "dip, first quarter" in files["table_md"].read_text() and files["curves_ds-a-v0"].stat().st_size > 0
    assert drawn["xlabel"] == "env steps" and "fine-tuning" in drawn["title"]
    steps, scores = drawn["groups"]["plas"][0]
    assert steps.tolist() == [0, 50, 100] and scores.tolist() == [2.0, 0.0, 6.0]  # the offline score first


def test_a_finetune_cell_trains_then_finetunes_and_is_skipped_once_done(pendulum_id, tmp_path):
    tiny = ["--eval-freq", "0", "--eval-episodes", "1", "--device", "cpu", "--hyperparams", "batch_size:16",
            "policy_kwargs:dict(net_arch=[16])"]  # fmt: skip
    plan = FinetunePlan(60, ("--eval-freq", "15", "--eval-episodes", "1", "--device", "cpu"))
    cell = Cell(AlgoSpec.parse(SCRATCH), pendulum_id, 0)
    result = run_cell(cell, str(tmp_path), 50, tiny, finetune=plan)  # n_timesteps=0 overrides the grid's 50
    assert result.status == "done" and result.online, result.error
    summary, run = result.summary, Path(result.run_dir)
    assert run.parent == tmp_path / "sac_scratch" / "finetune-sac"
    assert summary["n_timesteps"] == 60 and summary["offline_gradient_steps"] == 0
    assert summary["settings"]["learning_starts"] == 20 and summary["settings"]["offline_fraction"] == 0
    assert summary["gradient_steps"] == 40  # one per env step after the 20 random ones
    assert summary["eval_timesteps"] == [0, 15, 30, 45, 60]
    with np.load(run / "evaluations.npz") as ev:
        scores = ev["normalized_scores"].mean(axis=1)
    assert summary["dip_normalized_score"] == pytest.approx(scores[1] - scores[0])  # window: 15 of 60 steps
    log = Path(result.log_path).read_text()
    assert " train --algo sac " in log and "--n-timesteps 0 " in log and " finetune --run " in log
    assert "--hyperparams learning_starts:20 offline_fraction:0" in log
    again = run_cell(cell, str(tmp_path), 50, tiny, finetune=plan)
    assert again.status == "skipped" and again.run_dir == result.run_dir
    assert again.summary["offline_run_dir"] == summary["offline_run_dir"]
    broken = Cell(AlgoSpec("sac_scratch", "sac", cell.spec.hyperparams, (("no_such_setting", "1"),)), pendulum_id, 0)
    # the same label, so the same train run; a setting the fine-tune refuses
    failed = run_cell(broken, str(tmp_path), 50, tiny, finetune=FinetunePlan(61, plan.args))
    assert failed.status == "failed" and "no_such_setting" in failed.error
    assert [p.name for p in (tmp_path / "sac_scratch" / "sac").iterdir()] == [Path(summary["offline_run_dir"]).name]


def _args(*flags: str):
    return build_parser().parse_args(["benchmark", "--algos", "plas", "--datasets", "d", "--n-timesteps", "10", *flags])


def test_the_finetune_flags_become_the_finetune_commands_arguments():
    plan = finetune_plan(_args("--finetune", "10000", "--eval-episodes", "3", "--finetune-hyperparams",
                               "offline_fraction:0.5"), [AlgoSpec.parse("plas")])  # fmt: skip
    assert plan.n_timesteps == 10_000
    assert plan.args == ("--eval-freq", "1000", "--device", "auto", "--eval-episodes", "3", "--hyperparams",
                         "offline_fraction:0.5", "--num-threads", "1")  # fmt: skip
    assert finetune_plan(_args(), [AlgoSpec.parse("plas")]) is None


@pytest.mark.parametrize(
    "algos, flags, message",
    [
        ("plas", ["--finetune-hyperparams", "gradient_steps:2"], "add --finetune N"),
        ("x=plas:finetune.gradient_steps=2", [], "the finetune.* keys of x set how cells fine-tune"),
        ("x=plas:finetune.gradient_step=2", ["--finetune", "100"], "unknown fine-tuning setting(s) gradient_step"),
        (
            "plas",
            ["--finetune", "100", "--finetune-hyperparams", "offline_fraction:2"],
            "offline_fraction must be in [0, 1]",
        ),
        (
            "plas",
            ["--finetune", "100", "--finetune-hyperparams", "offline_fraction"],
            "--finetune-hyperparams: 'offline_fraction'",
        ),
        ("x=sac:n_timesteps=lots", [], "n_timesteps must be an integer >= 0"),
    ],
)
def test_bad_finetune_input_is_one_line_and_exit_code_2(algos, flags, message, capsys):
    code = main(["benchmark", "--algos", algos, "--datasets", "d", "--n-timesteps", "10", *flags])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1, err
