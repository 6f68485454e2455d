"""Committed suites: a dataset's content hash, export to .npz parts, restore with every hash checked, and the
``sb3-latent datasets`` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sb3_latent.data import load
from sb3_latent.data.suites import (
    SuiteError,
    dataset_sha256,
    export_suite,
    part_arrays,
    restore_suite,
    transitions,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def fresh_minari(tmp_path, monkeypatch):
    """Switches to an empty MINARI_DATASETS_PATH for the datasets a test restores; returns that folder."""

    def switch() -> Path:
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "restored"))
        return tmp_path / "restored"

    return switch


def _export(hopper_id: str, pendulum_id: str, root: Path) -> dict:
    """A two-part suite: the Hopper and Pendulum test datasets and one made of both (as medium-expert is)."""
    return export_suite(root / "demo", {"hopper.npz": hopper_id, "pendulum.npz": pendulum_id},
                        {hopper_id: ["hopper.npz"], pendulum_id: ["pendulum.npz"]})  # fmt: skip


def test_the_content_hash_ignores_storage_and_sees_one_changed_value(hopper_id):
    data = load(hopper_id)
    flat = {k: getattr(data, k).astype(np.float64) for k in ("observations", "actions", "rewards", "next_observations")}
    flat.update(terminations=data.terminations, truncations=data.truncations, episode_lengths=data.episode_lengths)
    assert dataset_sha256(flat) == dataset_sha256(data)  # float64 copies of the same values
    flat["rewards"] = flat["rewards"].copy()
    flat["rewards"][7] += 1e-3
    assert dataset_sha256(flat) != dataset_sha256(data)


def test_restore_writes_the_same_transitions_under_the_same_id(hopper_id, pendulum_id, tmp_path, fresh_minari):
    originals = {d: load(d) for d in (hopper_id, pendulum_id)}
    manifest = _export(hopper_id, pendulum_id, tmp_path / "suites")
    root = fresh_minari()
    restored = restore_suite("demo", root=tmp_path / "suites")
    assert [r.dataset_id for r in restored] == [hopper_id, pendulum_id] and not any(r.skipped for r in restored)
    for dataset_id, original in originals.items():
        again = load(dataset_id)  # from the fresh MINARI_DATASETS_PATH now
        assert (root / dataset_id).is_dir()
        np.testing.assert_array_equal(again.observations, original.observations)
        np.testing.assert_array_equal(again.next_observations, original.next_observations)
        np.testing.assert_array_equal(again.terminations, original.terminations)
        np.testing.assert_array_equal(again.truncations, original.truncations)
        assert again.ref_min_score == original.ref_min_score and again.env_spec.id == original.env_spec.id
        assert dataset_sha256(again) == dataset_sha256(original) == manifest["datasets"][dataset_id]["dataset_sha256"]
    assert all(r.skipped for r in restore_suite("demo", root=tmp_path / "suites"))  # a second restore: nothing to do


def test_a_dataset_of_two_parts_is_their_episodes_in_order(hopper_id, pendulum_id, tmp_path):
    hopper, pendulum = part_arrays(hopper_id), part_arrays(pendulum_id)
    # Hopper and Pendulum have other widths: a two-part dataset of one env, as medium + expert, is two Hopper cuts
    first, second = part_arrays(hopper_id, max_transitions=120), hopper
    both = transitions([first, second])
    assert len(both["rewards"]) == 120 + len(hopper["rewards"])
    np.testing.assert_array_equal(both["episode_lengths"], np.concatenate([first["episode_lengths"], hopper["episode_lengths"]]))
    assert first["truncations"][-1] or first["terminations"][-1]  # the cut episode ends truncated
    assert len(pendulum["observations"]) == len(pendulum["rewards"]) + len(pendulum["episode_lengths"])


def test_a_changed_or_missing_file_is_a_one_line_error(hopper_id, pendulum_id, tmp_path, fresh_minari):
    _export(hopper_id, pendulum_id, tmp_path / "suites")
    root = fresh_minari()
    part = tmp_path / "suites" / "demo" / "hopper.npz"
    part.write_bytes(part.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(SuiteError, match=r"hopper.npz: sha256 \w+ differs from the manifest's \w+") as err:
        restore_suite("demo", root=tmp_path / "suites")
    assert "\n" not in str(err.value)
    part.unlink()
    with pytest.raises(SuiteError, match="hopper.npz is missing"):
        restore_suite("demo", root=tmp_path / "suites")
    assert not (root / hopper_id).exists()
    with pytest.raises(SuiteError, match="no committed suite 'nope'"):
        restore_suite("nope", root=tmp_path / "suites")


def test_datasets_list_and_show_name_the_bundled_dataset_and_a_suite(hopper_id, pendulum_id, tmp_path, monkeypatch,
                                                                     capsys):  # fmt: skip
    from sb3_latent.cli import main

    _export(hopper_id, pendulum_id, tmp_path / "suites")
    monkeypatch.setenv("SB3_LATENT_SUITES", str(tmp_path / "suites"))
    assert main(["datasets", "list"]) == 0
    out = capsys.readouterr().out
    assert "| sb3-latent/hopper/mixed-v0 | bundled | 60000 | 681 | Box(11,) float64 | Box(3,) float32 | 15.9 | 3234.3 |" in out
    assert f"| {hopper_id} | suite demo (restored) |" in out  # the test's MINARI_DATASETS_PATH holds it
    assert main(["datasets", "show", pendulum_id]) == 0
    data = load(pendulum_id)
    scores = data.normalized_score(data.episode_returns())
    out = capsys.readouterr().out
    assert f"normalized score: min {scores.min():.1f} / mean {scores.mean():.1f} / max {scores.max():.1f}" in out
    assert f"dataset_sha256 {dataset_sha256(data)}" in out
    assert main(["datasets", "show", "no/such/thing-v0"]) == 2
    assert main(["datasets", "restore", "--suite", "nope"]) == 2
    assert "no committed suite 'nope'" in capsys.readouterr().err


def test_the_committed_walker2d_suite_restores_and_trains(tmp_path, fresh_minari):
    """A slice of the real committed data (its hashes checked in full), then one short BC run on it."""
    from sb3_latent.zoo.training import train

    manifest = json.loads((REPO / "benchmarks" / "data" / "walker2d" / "manifest.json").read_text())
    fresh_minari()
    restored = {r.dataset_id: r for r in restore_suite("walker2d", root=REPO / "benchmarks" / "data", max_episodes=3)}
    assert set(restored) == set(manifest["datasets"]) and "bench/walker2d/medium-expert-v0" in restored
    both = restored["bench/walker2d/medium-expert-v0"]
    medium, expert = restored["bench/walker2d/medium-v0"], restored["bench/walker2d/expert-v0"]
    assert both.episodes == medium.episodes + expert.episodes == 6  # rebuilt from its two parts
    summary = train(algo="bc", dataset="bench/walker2d/medium-v0", n_timesteps=50, eval_freq=0, eval_episodes=1,
                    log_folder=str(tmp_path / "logs"), no_progress=True, verbose=0, device="cpu")  # fmt: skip
    assert summary["dataset_sha256"] == medium.dataset_sha256
    assert summary["n_timesteps"] == 50 and np.isfinite(summary["final_return"])
