"""sb3-latent import: .npz / .csv / .parquet logs -> Minari datasets without an env, usable by id."""

from __future__ import annotations

import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

import sb3_latent.data as sd
from sb3_latent.cli import main
from sb3_latent.data import DatasetError, from_arrays
from sb3_latent.data.importing import import_log, write_dataset
from tests.conftest import log_arrays

FIELDS = ("observations", "actions", "rewards", "terminations", "truncations", "next_observations", "episode_lengths")


def _log(n=30, obs_dim=3, seed=0):
    """Three episodes: terminated at 9, truncated at 19, terminated at 29."""
    return log_arrays(n, obs_dim, seed, ends=(9, 19))


def _same(a, b):
    for key in FIELDS:
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


def _leftovers(root: Path, dataset_id: str) -> list[str]:
    """What a failed import could have left: the dataset's folder, or a staging folder."""
    return [str(p) for p in [root / dataset_id, *root.glob(".sb3-latent-*/*")] if p.exists()]


def test_npz_round_trip_loads_by_id_without_an_env(minari_root, tmp_path, capsys):
    log = _log()
    np.savez(tmp_path / "plant.npz", **log)
    rc = main(["import", str(tmp_path / "plant.npz"), "--dataset", "imp/plant/npz-v0",
               "--ref-min-score", "-10", "--ref-max-score", "10"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "imported" in out.out and "3 episodes, 29 steps" in out.out
    assert "warning: imp/plant/npz-v0: dropped the last step of each of 1" in out.err
    assert "observation_space and action_space inferred" in out.err
    data = sd.load("imp/plant/npz-v0")
    _same(data, _quiet(from_arrays, **log))
    assert not data.has_env and data.env_spec is None
    assert (data.ref_min_score, data.ref_max_score) == (-10.0, 10.0)
    assert sd.dataset_score_fn("imp/plant/npz-v0")(10.0) == 100.0
    for make in (data.make_env, lambda: sd.dataset_env("imp/plant/npz-v0")):
        with pytest.raises(DatasetError, match=r"records no environment; pass env_id=.*--no-env"):
            make()
    assert data.spaces_env().reset()[0].shape == (3,)


def test_write_dataset_keeps_every_step_given_next_observations(minari_root):
    log = _log()
    nxt = np.concatenate([log["observations"][1:], log["observations"][-1:] + 1])
    data = _quiet(from_arrays, **log, next_observations=nxt, dataset_id="imp/plant/full-v0")
    write_dataset(data, "imp/plant/full-v0")
    _same(sd.load("imp/plant/full-v0"), data)
    bad = _quiet(from_arrays, **log, next_observations=log["observations"] + 1)
    with pytest.raises(DatasetError, match=r"next observation of step 0 differs from the observation of step 1"):
        write_dataset(bad, "imp/plant/bad-next-v0")
    assert not (minari_root / "imp/plant/bad-next-v0").exists()


def test_csv_columns_by_prefix_in_numeric_order_ids_and_bounds(minari_root, tmp_path, capsys):
    log = _log(obs_dim=11)
    obs = log["observations"]
    cols = {f"obs_{i}": obs[:, i] for i in reversed(range(11))}  # obs_10 must come after obs_9
    cols |= {f"act_{i}": log["actions"][:, i] for i in range(2)}
    run = np.repeat(["ep-a", "ep-b", "ep-c"], 10)
    lines = [",".join([*cols, "reward", "done", "run"])]
    for t in range(30):
        lines.append(",".join([*(repr(float(c[t])) for c in cols.values()), repr(float(log["rewards"][t])),
                               str(bool(log["terminations"][t])), run[t]]))
    (tmp_path / "plant.csv").write_text("\n".join(lines) + "\n")
    rc = main(["import", str(tmp_path / "plant.csv"), "--dataset", "imp/plant/csv-v0", "--observation-prefix", "obs_",
               "--action-prefix", "act_", "--rewards-key", "reward", "--terminations-key", "done",
               "--truncations-key", "none", "--episode-id-key", "run", "--action-low", "-1", "--action-high", "1"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "action_space inferred" not in err and "observation_space inferred" in err
    data = sd.load("imp/plant/csv-v0")
    box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    expected = _quiet(from_arrays, **{**log, "truncations": np.zeros(30, bool)}, episode_ids=run, action_space=box)
    _same(data, expected)
    np.testing.assert_array_equal(data.action_space.low, [-1, -1])
    np.testing.assert_array_equal(data.observations[0], obs[0].astype(np.float32))  # numeric column order


def test_parquet_with_list_columns(minari_root, tmp_path):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    log = _log()
    frame = pd.DataFrame({"observations": list(log["observations"]), "actions": list(log["actions"]),
                          "rewards": log["rewards"], "terminations": log["terminations"],
                          "truncations": log["truncations"]})
    frame.to_parquet(tmp_path / "plant.parquet")
    _quiet(import_log, tmp_path / "plant.parquet", "imp/plant/parquet-v0")
    _same(sd.load("imp/plant/parquet-v0"), _quiet(from_arrays, **log))


def test_parquet_without_pyarrow_says_what_to_install(minari_root, tmp_path, monkeypatch, capsys):
    (tmp_path / "plant.parquet").write_bytes(b"PAR1")
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow raises ImportError (pandas is a requirement)
    assert main(["import", str(tmp_path / "plant.parquet"), "--dataset", "imp/plant/nopd-v0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "pip install pyarrow" in err


def _npz(tmp_path, **change):
    log = {**_log(), **change}
    np.savez(tmp_path / "log.npz", **{k: v for k, v in log.items() if v is not None})
    return str(tmp_path / "log.npz")


@pytest.mark.parametrize(
    ("change", "flags", "match"),
    [
        (dict(rewards=None), [], r"has no array 'rewards' for rewards \(it has: observations, actions, terminations, "
                                 r"truncations\); name it with --rewards-key KEY\."),
        ({}, ["--actions-key", "act"], r"has no array 'act' for actions .*--action-prefix PREFIX"),
        (dict(actions=np.zeros((29, 2))), [], r"different lengths \(observations 30, actions 29"),
        (dict(observations=np.full((30, 3), np.nan)), [], r"NaN/inf values in observations \(first at row 0"),
        (dict(rewards=np.zeros((30, 2))), [], r"rewards has shape \(30, 2\)"),
        (dict(terminations=np.full(30, 0.5)), [], r"terminations must be True/False or 0/1, found 0.5"),
        (dict(observations=np.full((30, 3), "a")), [], r"'observations' \(observations\) holds 'a', not a number"),
        ({}, ["--ref-min-score", "0"], r"give both ref_min_score and ref_max_score"),
        ({}, ["--action-low", "-1", "-1", "-1"], r"give both the actions' low and high bounds"),
        ({}, ["--action-low", "-1", "-1", "-1", "--action-high", "1"], r"do not fit 2 action dimensions"),
        ({}, ["--action-low", "-0.5", "--action-high", "0.5"], r"actions lie outside the action space"),
        (dict(terminations=np.arange(30) == 9), [], r"the last episode \(rows 20 to 29\) is neither terminated nor "
                                                    r"truncated.*pass .*--truncate-last-episode"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(minari_root, tmp_path, capsys, change, flags, match):
    rc = main(["import", _npz(tmp_path, **change), "--dataset", "imp/plant/bad-v0", *flags])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("sb3-latent import: error: ")
    assert len(err.splitlines()) == 1, err
    assert re.search(match, err), err
    assert _leftovers(minari_root, "imp/plant/bad-v0") == []


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["missing.npz", "--dataset", "imp/plant/x-v0"], r"missing.npz: no such file"),
        (["log.txt", "--dataset", "imp/plant/x-v0"], r"unknown format '.txt'; sb3-latent import reads .npz, .csv"),
        (["LOG", "--dataset", "no-version"], r"is not a Minari dataset id"),
        (["BROKEN", "--dataset", "imp/plant/x-v0"], r"cannot read it as npz"),
    ],
)
def test_bad_files_and_ids(minari_root, tmp_path, capsys, argv, match):
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    subs = {"LOG": _npz(tmp_path), "BROKEN": str(tmp_path / "broken.npz"), "missing.npz": str(tmp_path / "missing.npz")}
    assert main(["import", *(subs.get(a, a) for a in argv)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err


def test_truncate_last_episode_flag_ends_an_unflagged_log(minari_root, tmp_path, capsys):
    path = _npz(tmp_path, terminations=np.arange(30) == 9)
    assert main(["import", path, "--dataset", "imp/plant/open-v0", "--truncate-last-episode"]) == 0
    err = capsys.readouterr().err
    assert "neither terminated nor truncated" not in err
    truncated = {**_log(), "terminations": np.arange(30) == 9, "truncations": np.isin(np.arange(30), (19, 29))}
    data = sd.load("imp/plant/open-v0")
    _same(data, _quiet(from_arrays, **truncated))  # as if the last step were flagged truncated
    assert data.timeouts[-1] and not data.terminations[-1]


def test_existing_id_needs_overwrite_and_overwrite_replaces(minari_root, tmp_path, capsys):
    path = _npz(tmp_path)
    assert main(["import", path, "--dataset", "imp/plant/twice-v0"]) == 0
    capsys.readouterr()
    assert main(["import", path, "--dataset", "imp/plant/twice-v0"]) == 2
    assert re.search(r"imp/plant/twice-v0 already exists at .*; pass --overwrite", capsys.readouterr().err)
    np.savez(path, **{**_log(seed=1)})
    assert main(["import", path, "--dataset", "imp/plant/twice-v0", "--overwrite"]) == 0
    _same(sd.load("imp/plant/twice-v0"), _quiet(from_arrays, **_log(seed=1)))


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_failure_while_writing_leaves_nothing_behind(minari_root, tmp_path, monkeypatch, overwrite):
    from sb3_latent.recording import DatasetWriter

    dataset_id = f"imp/plant/crash-{int(overwrite)}-v0"
    path = _npz(tmp_path)
    if overwrite:
        _quiet(import_log, path, dataset_id)
        old = sd.load(dataset_id)
    real_add, calls = DatasetWriter.add, []

    def add(self, episode):
        calls.append(episode)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real_add(self, episode)

    monkeypatch.setattr(DatasetWriter, "add", add)
    np.savez(path, **_log(seed=2))
    assert main(["import", path, "--dataset", dataset_id, *(["--overwrite"] if overwrite else [])]) == 130
    assert list((minari_root).glob(".sb3-latent-*/*")) == []
    if overwrite:
        _same(sd.load(dataset_id), old)  # the old dataset is untouched
    else:
        assert _leftovers(minari_root, dataset_id) == []


def test_help_names_every_flag(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["import", "--help"])
    text = capsys.readouterr().out
    assert exit_info.value.code == 0
    for flag in ("--dataset", "--observations-key", "--truncations-key", "--episode-id-key", "--observation-prefix",
                 "--action-prefix", "--action-low", "--ref-min-score", "--ref-max-score", "--overwrite", "--no-env",
                 "--truncate-last-episode"):
        assert flag in text, flag
