"""Export: one file per policy, raw observations in, env actions out.

For every algorithm of tests/test_contract.py (and the loaded PLAS agent) the exported graph's
actions equal ``predict(obs, deterministic=True)`` within 1e-5 on a batch, through onnxruntime and
``torch.jit.load``, the diffusion policies given the noise ``predict`` draws (``predict_noise``).
``onnx_runner.py`` serves an ONNX file alone, importing neither torch, SB3 nor sb3-latent.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th

import sb3_latent
import sb3_latent.data as sd
from sb3_latent.cli import main
from sb3_latent.dqs import DQS
from sb3_latent.export import ExportError, export, predict_noise, runner_path
from sb3_latent.export.cli import load_for_export
from sb3_latent.plas import PLASAgent, find_latent_wrapper, load_plas
from sb3_latent.zoo import runs as zoo_runs
from sb3_latent.zoo import training
from tests import test_contract as contract

ATOL = 1e-5
BATCH = 7  # not the batch size the graphs are traced with (3)
SMALL = [32, 32]  # hidden sizes of the small diffusion models built here
EXTRA = "needs the export extra: pip install 'sb3-latent[export]'"
FORMATS = ("onnx", "torchscript")
# torch >= 2.10 marks torch.jit deprecated; the TorchScript format is still one we export
pytestmark = pytest.mark.filterwarnings(r"ignore:`torch\.jit\.\w+` is deprecated:DeprecationWarning")

# the contract's module-scoped fixtures: the dataset, its work folder, the trained runs, the loaded PLAS agent
pendulum, workdir, runs, predictors = contract.pendulum, contract.workdir, contract.runs, contract.predictors


@pytest.fixture(scope="module")
def hopper(hopper_id):
    return sd.load(hopper_id)


@pytest.fixture(scope="module")
def ort():
    pytest.importorskip("onnx", reason=EXTRA)
    return pytest.importorskip("onnxruntime", reason=EXTRA)


def _trained(name: str, data, runs, predictors):
    """The contract's trained model of ``name``, or the loaded PLAS agent."""
    return predictors(name, data).predictor if name == contract.AGENT else runs(name, data).model


def _plas_actions(model, wrapper, obs: np.ndarray) -> np.ndarray:
    """What the env gets from ``model`` acting in ``wrapper`` for each observation (the agent's ``predict``)."""
    return PLASAgent(model, wrapper.decoder, wrapper.env.action_space).predict(obs)[0]


def _inputs(obj, obs: np.ndarray) -> dict[str, np.ndarray]:
    feeds = {"observations": obs.astype(np.float32)}
    if isinstance(obj, DQS):
        feeds.update(predict_noise(obj, obs))
    return feeds


def run_exported(path: Path, fmt: str, feeds: dict[str, np.ndarray]) -> np.ndarray:
    """The exported file's actions for ``feeds``, through onnxruntime or ``torch.jit.load``."""
    if fmt == "onnx":
        import onnxruntime

        return onnxruntime.InferenceSession(str(path)).run(["actions"], feeds)[0]
    with th.inference_mode():
        return th.jit.load(str(path))(*(th.as_tensor(v) for v in feeds.values())).numpy()


def _reference(obj, obs: np.ndarray, env=None) -> np.ndarray:
    """The env actions ``obj`` sends for ``obs``: its ``predict``, decoded by its latent wrapper for a PLAS model."""
    if isinstance(obj, PLASAgent):
        return obj.predict(obs, deterministic=True)[0]
    wrapper = find_latent_wrapper(env if env is not None else obj.get_env())
    return obj.predict(obs, deterministic=True)[0] if wrapper is None else _plas_actions(obj, wrapper, obs)


def _export_and_compare(obj, obs: np.ndarray, tmp_path: Path, fmt: str) -> Path:
    expected = _reference(obj, obs)
    path = export(obj, tmp_path / f"policy.{fmt}", format=fmt)
    actions = run_exported(path, fmt, _inputs(obj, obs))
    assert actions.dtype == np.float32 and actions.shape == expected.shape
    np.testing.assert_allclose(actions, expected, atol=ATOL, rtol=0)
    return path


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("name", contract.PREDICTORS)
def test_exported_actions_equal_predict(name, fmt, runs, predictors, pendulum, tmp_path, request):
    if fmt == "onnx":
        request.getfixturevalue("ort")
    obj = _trained(name, pendulum, runs, predictors)
    _export_and_compare(obj, pendulum.observations[:BATCH], tmp_path, fmt)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"candidate_selection": "argmax", "n_action_candidates": 5},
        {"n_action_candidates": 1, "n_diffusion_steps": 3, "schedule": "vp"},
        {"n_action_candidates": 3, "n_diffusion_steps": 1},
    ],
    ids=["argmax", "one-candidate-vp", "one-step"],
)
@pytest.mark.parametrize("fmt", FORMATS)
def test_diffusion_samplers(kwargs, fmt, pendulum, tmp_path, request):
    """argmax selection, N = 1 (no critic pick), T = 1 (no step noise): each still equals predict."""
    if fmt == "onnx":
        request.getfixturevalue("ort")
    model = DQS("DiffusionPolicy", pendulum.make_env(), dataset=pendulum, device="cpu", seed=0,
                policy_kwargs=dict(net_arch=SMALL, critic_net_arch=SMALL), **kwargs)
    noise = predict_noise(model, pendulum.observations[:BATCH])
    n, t = model.policy.n_action_candidates, model.policy.n_diffusion_steps
    assert noise["noise"].shape == (BATCH, n, t, 1)
    assert ("selection_noise" in noise) == (n > 1 and model.policy.candidate_selection == "softmax")
    with pytest.raises(ExportError, match="takes the observations"):
        predict_noise(model, BATCH)  # the old batch-size call: the noise now depends on the observations
    _export_and_compare(model, pendulum.observations[:BATCH], tmp_path, fmt)


@pytest.mark.parametrize("name", ["sac", "dqs", "plas_p", contract.AGENT])
def test_several_action_dimensions(name, runs, predictors, hopper, tmp_path, ort):
    """Hopper (11-d observations, 3-d actions): per-dimension bounds, the candidates' pick of whole action rows."""
    obj = _trained(name, hopper, runs, predictors)
    _export_and_compare(obj, hopper.observations[:BATCH], tmp_path, "onnx")


def test_plas_model_loaded_without_its_wrapper(runs, pendulum, tmp_path, ort):
    """A PLAS model whose env holds no LatentActionWrapper: an error saying what to pass; env= works."""
    run = runs("plas_stock", pendulum)
    run.model.save(tmp_path / "model.zip")
    model, wrapper = load_plas(tmp_path / "model.zip", pendulum.make_env(), run.built.env.cvae_path, device="cpu")
    bare = type(model).load(tmp_path / "model.zip", device="cpu", custom_objects={"policy_kwargs": model.policy_kwargs})
    with pytest.raises(ExportError, match="LatentActionWrapper"):
        export(bare, tmp_path / "bare.onnx")
    obs = pendulum.observations[:BATCH]
    exported = run_exported(export(bare, tmp_path / "p.onnx", env=wrapper), "onnx", {"observations": obs})
    np.testing.assert_allclose(exported, _plas_actions(model, wrapper, obs), atol=ATOL)


def test_package_is_callable_and_bad_arguments(runs, pendulum, tmp_path):
    model = runs("td3", pendulum).model
    path = sb3_latent.export(model, tmp_path / "td3.pt", format="torchscript")
    assert path == tmp_path / "td3.pt" and path.is_file()
    with pytest.raises(ExportError, match="format must be one of"):
        export(model, tmp_path / "td3.bin", format="tflite")
    with pytest.raises(ExportError, match="draws no noise"):
        predict_noise(model, 2)
    with pytest.raises(ExportError, match="cannot export"):
        export(object(), tmp_path / "x.onnx")
    assert not (tmp_path / "td3.bin").exists() and not list(tmp_path.glob(".*.tmp"))


def test_wrong_observation_width_is_a_clear_error(runs, pendulum, tmp_path, ort):
    model = runs("td3", pendulum).model
    wide = np.zeros((2, 5), dtype=np.float32)
    ts = th.jit.load(str(export(model, tmp_path / "p.pt", format="torchscript")))
    with pytest.raises(Exception, match=r"observations: expected shape \(batch, 3\), got \[2, 5\]"):
        ts(th.as_tensor(wide))
    onnx_path = export(model, tmp_path / "p.onnx")
    with pytest.raises(Exception, match="observations"):
        ort.InferenceSession(str(onnx_path)).run(None, {"observations": wide})
    policy = _load_runner().OnnxPolicy(str(onnx_path))
    with pytest.raises(ValueError, match=r"observations of width 3: shape \(batch, 3\)"):
        policy.predict(wide)


def _load_runner():
    import importlib.util

    spec = importlib.util.spec_from_file_location("onnx_runner", runner_path())
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_runner_api_takes_or_draws_the_noise(runs, pendulum, tmp_path, ort):
    model = runs("dqs", pendulum).model
    obs = pendulum.observations[:BATCH]
    policy = _load_runner().OnnxPolicy(str(export(model, tmp_path / "dqs.onnx")), seed=1)
    assert policy.obs_dim == 3 and set(policy.noise) == {"noise", "selection_noise"}
    np.testing.assert_allclose(policy.predict(obs, noise=predict_noise(model, obs)), model.predict(obs, deterministic=True)[0], atol=ATOL)
    drawn = policy.predict(obs)  # noise drawn inside the runner: a sample of the same policy
    assert drawn.shape == (BATCH, 1) and np.all(np.abs(drawn) <= 2.0)
    assert policy.predict(obs[0]).shape == (1,)
    with pytest.raises(ValueError, match="noise: expected shape"):
        policy.predict(obs, noise={"noise": np.zeros((BATCH, 1), np.float32)})


#: run inside ``python -I``: the runner as ``__main__``, then no torch / SB3 / sb3-latent in sys.modules
_ISOLATED = """
import runpy, sys
sys.argv = sys.argv[1:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as exc:
    code = exc.code
else:
    code = 0
leaked = sorted(m for m in ("torch", "stable_baselines3", "sb3_latent") if m in sys.modules)
print("LEAKED", leaked, file=sys.stderr)
sys.exit(3 if leaked else code)
"""


def _run_isolated(runner: Path, *args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-I", "-c", _ISOLATED, str(runner), *args],
        input=stdin, capture_output=True, text=True, cwd=runner.parent, timeout=120,
    )


def test_runner_alone_in_an_isolated_interpreter(runs, pendulum, tmp_path, ort):
    """Copied out alone, the runner serves the file in ``python -I``, never importing torch, SB3 or sb3-latent."""
    runner = Path(shutil.copy(runner_path(), tmp_path / "onnx_runner.py"))
    obs = pendulum.observations[:BATCH]
    np.save(tmp_path / "obs.npy", obs)
    td3 = runs("td3", pendulum).model
    export(td3, tmp_path / "td3.onnx")
    done = _run_isolated(runner, "td3.onnx", "--obs", "obs.npy", "-o", "actions.npy")
    assert done.returncode == 0, done.stderr
    assert "LEAKED []" in done.stderr
    np.testing.assert_allclose(np.load(tmp_path / "actions.npy"), td3.predict(obs, deterministic=True)[0], atol=ATOL)

    export(runs("dqs", pendulum).model, tmp_path / "dqs.onnx")
    done = _run_isolated(runner, "dqs.onnx", stdin=json.dumps(obs[:2].tolist()))
    assert done.returncode == 0, done.stderr
    assert np.asarray(json.loads(done.stdout)).shape == (2, 1)
    done = _run_isolated(runner, "dqs.onnx", stdin="[[1.0, 2.0]]")
    assert done.returncode == 2 and "observations of width 3" in done.stderr
    assert "LEAKED []" in done.stderr


# -- sb3-latent export RUN_DIR ----------------------------------------------------------------------
TINY = {
    "bc": {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"},
    "plas": {"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])", "cvae_n_timesteps": 20, "cvae_hidden_sizes": [16, 16]},
}


@pytest.fixture(scope="module")
def run_dirs(pendulum_id, tmp_path_factory) -> dict[str, Path]:
    """A finished tiny ``sb3-latent train`` run per algorithm of ``TINY`` (with a best model)."""
    logs = tmp_path_factory.mktemp("logs")
    for algo, hyperparams in TINY.items():
        training.train(algo=algo, dataset=pendulum_id, log_folder=str(logs), n_timesteps=20, eval_freq=10,
                       eval_episodes=1, device="cpu", hyperparams=hyperparams, no_progress=True, verbose=0)
    return {algo: zoo_runs.run_folder(logs, algo, pendulum_id) for algo in TINY}


@pytest.mark.parametrize("algo", list(TINY))
def test_cli_exports_a_run(algo, run_dirs, pendulum, tmp_path, capsys, ort):
    run_dir = run_dirs[algo]
    out = tmp_path / "policy.onnx"
    assert main(["export", str(run_dir), "--format", "onnx", "-o", str(out), "--runner"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out and (tmp_path / "onnx_runner.py").is_file()
    loaded = zoo_runs.load_run(run_dir, device="cpu")
    obs = pendulum.observations[:BATCH]
    np.testing.assert_allclose(run_exported(out, "onnx", {"observations": obs}), _reference(loaded.model, obs, loaded.env), atol=ATOL)

    assert main(["export", str(run_dir), "--format", "torchscript", "--model", "best"]) == 0
    best, env = load_for_export(run_dir, "best")
    exported = run_exported(run_dir / "best_model.pt", "torchscript", {"observations": obs})
    np.testing.assert_allclose(exported, _reference(best, obs, env), atol=ATOL)


def test_cli_exports_the_plas_agent_folder(run_dirs, pendulum, tmp_path, ort):
    agent_dir = run_dirs["plas"] / "agent"
    assert main(["export", str(agent_dir), "-o", str(tmp_path / "agent.onnx")]) == 0
    agent, _ = load_for_export(agent_dir)
    obs = pendulum.observations[:BATCH]
    np.testing.assert_allclose(run_exported(tmp_path / "agent.onnx", "onnx", {"observations": obs}), _reference(agent, obs), atol=ATOL)


def test_cli_bad_input_is_one_line_and_exit_code_2(run_dirs, tmp_path, capsys):
    assert main(["export", str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err.startswith("sb3-latent export: error:")
    assert main(["export", str(tmp_path)]) == 2
    assert "is not a run folder" in capsys.readouterr().err
    assert main(["export", str(run_dirs["plas"] / "agent"), "--model", "best"]) == 2
    assert "agent folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["export", str(run_dirs["bc"]), "--format", "tflite"])
    assert exc.value.code == 2
    assert not list(tmp_path.glob("*.onnx"))

