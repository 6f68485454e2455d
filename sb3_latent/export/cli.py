"""``sb3-latent export``: a run's policy as one ONNX or TorchScript file (:mod:`sb3_latent.export`)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

from sb3_latent.cli_utils import print_error
from sb3_latent.zoo.cli import ZooHelpFormatter

SUFFIXES = {"onnx": ".onnx", "torchscript": ".pt"}
MODELS = {"final": "final_model", "best": "best_model"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``export`` sub-command to ``sub``."""
    p = sub.add_parser(
        "export",
        help="export a trained run's policy as one ONNX or TorchScript file (raw observations -> env actions)",
        formatter_class=ZooHelpFormatter,
        description=(
            "Export the policy of a `sb3-latent train` run folder (or of a PLAS agent/ folder) as ONE file\n"
            "mapping raw flat observations (batch, obs_dim) float32 to env actions (batch, action_dim),\n"
            "observation normalisation and action rescaling inside.\n\n"
            "  sb3-latent export logs/plas/sb3-latent-hopper-mixed-v0_1 -o plas.onnx --runner\n"
            "  sb3-latent export logs/dqs/sb3-latent-hopper-mixed-v0_1 -o dqs.pt --model best     # TorchScript\n"
            "  sb3-latent export logs/dqs/sb3-latent-hopper-mixed-v0_1 --format torchscript       # RUN_DIR/final_model.pt\n\n"
            "The format is the output's suffix's (.onnx: ONNX; .pt or .ts: TorchScript); --format only names it\n"
            "for a file name whose suffix says neither (or without -o), and must agree with the suffix.\n\n"
            "Diffusion policies (dqs, diffusion_ql, diffusion_bc) also take their sampling noise as inputs:\n"
            "noise (batch, N, T, action_dim) ~ N(0, 1) and, with softmax selection, selection_noise (batch, N) ~ Exp(1);\n"
            "onnx_runner.py draws them when not given. Serve an ONNX file without torch: python onnx_runner.py FILE."
        ),
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder of `sb3-latent train` (or a PLAS agent/ folder)")
    p.add_argument(
        "--format",
        choices=sorted(SUFFIXES),
        default=None,
        help="the file format where -o's suffix says none (default: the suffix's, else onnx)",
    )
    p.add_argument(
        "-o",
        "--output",
        default=None,
        help="the file to write, .onnx or .pt/.ts (TorchScript) (default: RUN_DIR/<model>.onnx, or .pt with --format torchscript)",
    )
    p.add_argument(
        "--model",
        choices=sorted(MODELS),
        default="final",
        help="the run's final model (else its latest checkpoint) or the best evaluated one (best_model.zip)",
    )
    p.add_argument("--runner", action="store_true", help="also copy onnx_runner.py next to the ONNX file")
    p.set_defaults(func=run_export)


def load_for_export(run_dir: Path, which: str = "final") -> tuple[Any, Any]:
    """(model or agent, env holding its latent wrapper or None) of a run folder or a PLAS ``agent/`` folder."""
    from sb3_latent.plas.agent import AGENT_FILE, load_plas_agent
    from sb3_latent.zoo.config import ConfigError
    from sb3_latent.zoo.registry import get_algo
    from sb3_latent.zoo.runs import BEST_MODEL, load_run, run_env

    if (run_dir / AGENT_FILE).is_file():
        if which != "final":
            raise ConfigError(f"{run_dir} is a PLAS agent folder: it holds one model (drop --model {which}).")
        return load_plas_agent(run_dir), None
    run = load_run(run_dir, device="cpu")
    if which == "final":
        return run.model, run.env
    best = run_dir / BEST_MODEL
    if not best.is_file():
        raise ConfigError(f"{run_dir} has no {BEST_MODEL} (no evaluation yet): export the final model instead.")
    env = run_env(run.saved_args, **dict(run.hyperparams.get("env_kwargs") or {}))
    return get_algo(run.algo).load(best, env, run_dir, run.hyperparams, device="cpu")


def run_export(args: argparse.Namespace) -> int:
    """Run ``sb3-latent export`` with the parsed ``args``; bad input: one line on stderr, exit code 2."""
    from sb3_latent.data.errors import DatasetError
    from sb3_latent.export import SUFFIX_FORMATS, ExportError, export, file_format, runner_path
    from sb3_latent.zoo.config import ConfigError

    run_dir = Path(args.run_dir)
    try:
        if args.output:
            output = Path(args.output)
            by_suffix = SUFFIX_FORMATS.get(output.suffix.lower())
            if by_suffix is not None and args.format not in (None, by_suffix):
                raise ExportError(
                    f"-o {output.name} names a {by_suffix} file but --format is {args.format}: "
                    "drop --format (the suffix says the format) or change the suffix"
                )
            fmt = file_format(output, args.format)
        else:
            fmt = args.format or "onnx"
            output = run_dir / (MODELS[args.model] + SUFFIXES[fmt])
        if not run_dir.is_dir():
            raise ConfigError(f"{run_dir} is not a folder")
        model, env = load_for_export(run_dir, args.model)
        export(model, output, format=fmt, env=env)
    except (ConfigError, DatasetError, ExportError, FileNotFoundError) as exc:
        return print_error("export", exc)
    print(f"wrote {output} ({fmt})")
    if fmt == "onnx":
        runner = runner_path()
        if args.runner:
            runner = Path(shutil.copy(runner, output.with_name(runner.name)))
        print(f"serve it without torch (numpy + onnxruntime): python {runner} {output} --obs OBS.npy")
    return 0
