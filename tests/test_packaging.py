"""The wheel ships every subpackage, the bundled dataset and the zoo configs."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

tomllib = pytest.importorskip("tomllib") if sys.version_info >= (3, 11) else pytest.importorskip("tomli")


def test_every_subpackage_is_listed_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    on_disk = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "sb3_latent").rglob("__init__.py")
    }
    assert on_disk <= listed, f"add {sorted(on_disk - listed)} to [tool.setuptools] packages"
    assert config["package-dir"]["sb3_latent.zoo_configs"] == "zoo_configs"
    assert sorted(p.name for p in (ROOT / "zoo_configs").glob("*.yml")), "zoo_configs/ has no YAML"


def loaded_after_import(modules: list[str], prefixes: tuple[str, ...]) -> list[str]:
    """The ``sb3_latent`` modules starting with one of ``prefixes`` that a fresh interpreter has loaded
    after importing ``modules``."""
    code = f"import sys, {', '.join(modules)}\nprint(sorted(m for m in sys.modules if m.startswith({prefixes!r})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return ast.literal_eval(out.stdout.strip().splitlines()[-1])


OPE_MODULES = ["sb3_latent.ope", "sb3_latent.ope.signals", "sb3_latent.ope.callback", "sb3_latent.ope.fitted_q"]


def test_no_import_runs_back_up_to_the_analysis_or_benchmark_packages():
    """The training, fine-tuning and OPE rooms stand on their own: importing them loads no ``sb3_latent.analysis``
    or ``sb3_latent.benchmark`` module (those sit at the top and import them, never the other way)."""
    modules = ["sb3_latent.zoo.training", "sb3_latent.finetune", "sb3_latent.finetune.run", *OPE_MODULES,
               "sb3_latent.offline", "sb3_latent.evaluation"]  # fmt: skip
    assert loaded_after_import(modules, ("sb3_latent.analysis", "sb3_latent.benchmark")) == []


def test_the_ope_room_stands_below_the_zoo():
    """``zoo`` builds runs with OPE in them (``zoo.selection``), so OPE itself must not import ``zoo``."""
    modules = [*OPE_MODULES, "sb3_latent.ope.critics", "sb3_latent.ope.split"]
    assert loaded_after_import(modules, ("sb3_latent.zoo",)) == []


def test_models_are_plain_torch():
    """``sb3_latent.models`` holds torch modules only: importing it loads no Stable-Baselines3 and no algorithm."""
    assert loaded_after_import(["sb3_latent.models"], ("stable_baselines3", "sb3_latent.plas", "sb3_latent.dqs")) == []


def test_the_committed_suites_stay_out_of_the_wheel_and_the_sdist():
    """benchmarks/data is the repository's, not the package's: no package path reaches it, MANIFEST.in prunes it."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert not any(p.startswith("benchmarks") for p in config["packages"])
    assert "prune benchmarks" in (ROOT / "MANIFEST.in").read_text().splitlines()
