"""``sb3-latent export`` and ``sb3_latent.export`` take the format from the file name's suffix, as d3rlpy's ``save_policy``.

``.onnx`` writes ONNX, ``.pt`` and ``.ts`` TorchScript; ``--format`` (``format=``) names the format
only where the suffix says none, and one the suffix contradicts is a one-line error, exit code 2.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import pytest
import torch as th

from sb3_latent.cli import main
from sb3_latent.export import ExportError, export, file_format
from sb3_latent.zoo import runs as zoo_runs
from sb3_latent.zoo import training

# torch >= 2.10 marks torch.jit deprecated; the TorchScript format is still what export writes
pytestmark = pytest.mark.filterwarnings(r"ignore:`torch\.jit\.\w+` is deprecated:DeprecationWarning")


@pytest.fixture(scope="module")
def run_dir(pendulum_id, tmp_path_factory) -> Path:
    """A finished tiny BC run of ``sb3-latent train``."""
    logs = tmp_path_factory.mktemp("logs")
    training.train(algo="bc", dataset=pendulum_id, log_folder=str(logs), n_timesteps=10, eval_freq=0, eval_episodes=1,
                   device="cpu", hyperparams={"batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"},
                   no_progress=True, verbose=0)  # fmt: skip
    return zoo_runs.run_folder(logs, "bc", pendulum_id)


def _written_as(path: Path) -> str:
    """The format of an exported file, read back: TorchScript archives are zips, ONNX files protobufs."""
    if zipfile.is_zipfile(path):
        th.jit.load(str(path))
        return "torchscript"
    onnx = pytest.importorskip("onnx", reason="needs the export extra: pip install 'sb3-latent[export]'")
    onnx.checker.check_model(onnx.load(str(path)))
    return "onnx"


@pytest.mark.parametrize(
    "name, fmt", [("policy.onnx", "onnx"), ("policy.pt", "torchscript"), ("policy.ts", "torchscript")]
)
def test_the_suffix_says_the_format(name, fmt, run_dir, tmp_path, capsys):
    out = tmp_path / name
    assert main(["export", str(run_dir), "-o", str(out)]) == 0
    assert f"wrote {out} ({fmt})" in capsys.readouterr().out and _written_as(out) == fmt
    again = tmp_path / f"again-{name}"
    assert main(["export", str(run_dir), "-o", str(again), "--format", fmt]) == 0  # agreeing: fine
    assert _written_as(again) == fmt


def test_format_names_it_where_the_suffix_says_nothing(run_dir, tmp_path):
    assert main(["export", str(run_dir), "-o", str(tmp_path / "policy.bin"), "--format", "torchscript"]) == 0
    assert _written_as(tmp_path / "policy.bin") == "torchscript"
    assert main(["export", str(run_dir), "-o", str(tmp_path / "policy")]) == 0  # neither: ONNX, as before
    assert _written_as(tmp_path / "policy") == "onnx"
    assert main(["export", str(run_dir), "--format", "torchscript"]) == 0  # no -o: RUN_DIR/final_model.pt
    assert _written_as(run_dir / "final_model.pt") == "torchscript"
    assert file_format("policy.PT") == "torchscript" and file_format("policy.model", "torchscript") == "torchscript"


@pytest.mark.parametrize("name, fmt", [("policy.pt", "onnx"), ("policy.ts", "onnx"), ("policy.onnx", "torchscript")])
def test_a_format_the_suffix_contradicts_is_a_one_line_error(name, fmt, run_dir, tmp_path, capsys):
    out = tmp_path / name
    assert main(["export", str(run_dir), "-o", str(out), "--format", fmt]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sb3-latent export: error: -o {name} names a ") and f"but --format is {fmt}" in err
    assert err.count("\n") == 1 and not list(tmp_path.iterdir())
    model = zoo_runs.load_run(run_dir, device="cpu").model
    with pytest.raises(ExportError, match=rf"{name}: the suffix \.\w+ means \w+, but the format given is {fmt}"):
        export(model, out, format=fmt)
    assert not list(tmp_path.iterdir())
