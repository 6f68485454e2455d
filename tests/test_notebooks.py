"""The tutorials in notebooks/ run top to bottom with the quick budgets (SB3_LATENT_QUICK=1).

Each notebook is executed by nbclient in a python3 kernel started with this interpreter (so this
venv), with notebooks/ as its working directory. A cell that raises fails the test; outputs are
not compared with the saved ones. The notebooks write only into temporary folders they make.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NOTEBOOKS_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = [
    "01_plas_quickstart.ipynb",
    "02_dqs_diffusion_policy.ipynb",
    "03_bring_your_own_env.ipynb",
    "04_no_simulator.ipynb",
]
#: seconds one cell may take with the quick budgets (the slowest takes well under a minute)
CELL_TIMEOUT = 600
#: notebook -> modules of an optional extra it needs (skipped with the reason when missing)
EXTRAS = {"04_no_simulator.ipynb": (("onnx", "onnxruntime"), "pip install 'sb3-latent[export]'")}


def test_every_notebook_is_tested():
    assert sorted(p.name for p in NOTEBOOKS_DIR.glob("*.ipynb")) == sorted(NOTEBOOKS)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_quick(name, monkeypatch):
    modules, install = EXTRAS.get(name, ((), ""))
    for module in modules:
        pytest.importorskip(module, reason=f"{name} needs {module}: {install}")
    monkeypatch.setenv("SB3_LATENT_QUICK", "1")
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    nb = nbformat.read(NOTEBOOKS_DIR / name, as_version=4)
    client = NotebookClient(
        nb,
        timeout=CELL_TIMEOUT,
        kernel_name="python3",  # jupyter_client starts "python -m ipykernel_launcher" with sys.executable
        resources={"metadata": {"path": str(NOTEBOOKS_DIR)}},
    )
    try:
        client.execute()
    except CellExecutionError as exc:
        pytest.fail(f"{name} failed with SB3_LATENT_QUICK=1 ({sys.executable}):\n{exc}", pytrace=False)
