"""Writing a :class:`~sb3_latent.export.graphs.PolicyGraph` as one ONNX or TorchScript file.

ONNX (needs the ``export`` extra: ``onnx``): torch's TorchScript-based exporter, opset 17, the
batch axis dynamic, every other axis fixed; the graph's :meth:`~PolicyGraph.metadata` is stored
as JSON in the model's ``metadata_props`` under ``sb3_latent`` (what ``onnx_runner.py`` reads).

TorchScript: ``torch.jit.trace`` of the graph with input checks in front (a wrong width raises
an error naming the expected shape); the metadata is the archive's extra file ``sb3_latent.json``.
Load it with ``torch.jit.load(path)`` and call it with the graph's inputs.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import torch as th
from torch import nn

from sb3_latent.atomic import atomic_path
from sb3_latent.export.build import policy_graph
from sb3_latent.export.graphs import BATCH, ExportError, PolicyGraph

FORMATS = ("onnx", "torchscript")
#: the format a file name's suffix means (as d3rlpy's ``save_policy`` reads it)
SUFFIX_FORMATS = {".onnx": "onnx", ".pt": "torchscript", ".ts": "torchscript"}
#: the key of the graph's metadata in an ONNX file, and the extra file of a TorchScript one
METADATA_KEY = "sb3_latent"
TORCHSCRIPT_METADATA = "sb3_latent.json"
FORMAT_VERSION = 1
OPSET = 17
#: batch size of the example inputs the graph is traced with (any size works after)
_TRACE_BATCH = 3
EXTRA_HINT = "pip install 'sb3-latent[export]'"


def _check_input(name: str, x: th.Tensor, shape: list[int]) -> th.Tensor:
    """``x`` itself when its shape is ``shape`` (-1: any size, the batch axis), else a ValueError naming both."""
    ok = x.dim() == len(shape)
    if ok:
        for i in range(len(shape)):
            if shape[i] >= 0 and x.size(i) != shape[i]:
                ok = False
    if not ok:
        expected = ", ".join(["batch" if d < 0 else str(d) for d in shape])
        raise ValueError(f"{name}: expected shape ({expected}), got {list(x.shape)}")
    return x


with warnings.catch_warnings():  # scripted, so the TorchScript file keeps the check (torch.jit is deprecated)
    warnings.simplefilter("ignore", DeprecationWarning)
    check_input = th.jit.script(_check_input)


class _Checked(nn.Module):
    """The graph with :func:`check_input` on every input (traced into the TorchScript file)."""

    def __init__(self, graph: PolicyGraph):
        super().__init__()
        self.graph = graph
        self.shapes = [
            (name, [-1 if d == BATCH else int(d) for d in shape]) for name, shape in graph.input_shapes.items()
        ]

    def forward(self, *inputs: th.Tensor) -> th.Tensor:
        if len(inputs) != len(self.shapes):
            raise ValueError(f"expected inputs {[name for name, _ in self.shapes]}")
        return self.graph(*(check_input(name, x, shape) for (name, shape), x in zip(self.shapes, inputs, strict=True)))


def example_inputs(graph: PolicyGraph, batch_size: int = _TRACE_BATCH, seed: int = 0) -> tuple[th.Tensor, ...]:
    """Random inputs of ``graph``'s shapes (observations and noise N(0, 1), Exp(1) noise positive), float32."""
    generator = th.Generator().manual_seed(seed)
    inputs = []
    for name, shape in graph.input_shapes.items():
        size = tuple(batch_size if d == BATCH else int(d) for d in shape)
        x = th.randn(size, generator=generator)
        inputs.append(x.abs() + 0.1 if graph.noise_inputs.get(name) == "exponential" else x)
    return tuple(inputs)


def _metadata(graph: PolicyGraph, fmt: str) -> str:
    return json.dumps({"format_version": FORMAT_VERSION, "format": fmt, **graph.metadata()})


def export_onnx(graph: PolicyGraph, path: str | os.PathLike) -> Path:
    """Write ``graph`` to the ONNX file ``path`` (batch axis dynamic); returns the path."""
    try:
        import onnx
    except ImportError as exc:
        raise ExportError(f"ONNX export needs the onnx package: {EXTRA_HINT}") from exc
    path = Path(path)
    names = list(graph.input_shapes)
    with warnings.catch_warnings():
        # torch's TorchScript-based exporter is deprecated in favour of the dynamo one (onnxscript)
        warnings.simplefilter("ignore")
        th.onnx.export(
            graph,
            example_inputs(graph),
            str(path),
            dynamo=False,
            input_names=names,
            output_names=["actions"],
            dynamic_axes={name: {0: BATCH} for name in [*names, "actions"]},
            opset_version=OPSET,
        )
    model = onnx.load(str(path))
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, _metadata(graph, "onnx")
    model.doc_string = f"sb3-latent {graph.algorithm} policy: raw observations -> env actions"
    onnx.save(model, str(path))
    return path


def export_torchscript(graph: PolicyGraph, path: str | os.PathLike) -> Path:
    """Write ``graph`` (with input checks) to the TorchScript file ``path``; returns the path."""
    path = Path(path)
    with warnings.catch_warnings():
        # torch >= 2.10 marks TorchScript deprecated (in favour of torch.export); it still loads everywhere
        warnings.simplefilter("ignore", th.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = th.jit.trace(_Checked(graph), example_inputs(graph), check_trace=False)
        th.jit.save(traced, str(path), _extra_files={TORCHSCRIPT_METADATA: _metadata(graph, "torchscript")})
    return path


def file_format(path: str | os.PathLike, format: str | None = None) -> str:
    """The format to write ``path`` in: its suffix's (:data:`SUFFIX_FORMATS`), else ``format``, else ONNX.

    :raises ExportError: ``format`` is none of :data:`FORMATS`, or the suffix means another one.
    """
    if format is not None and format not in FORMATS:
        raise ExportError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    suffix = Path(path).suffix.lower()
    by_suffix = SUFFIX_FORMATS.get(suffix)
    if by_suffix is not None and format is not None and format != by_suffix:
        raise ExportError(
            f"{Path(path).name}: the suffix {suffix} means {by_suffix}, but the format given is {format}; "
            f"drop the format or name the file {Path(path).with_suffix('.onnx' if format == 'onnx' else '.pt').name}"
        )
    return by_suffix or format or "onnx"


def export(
    model_or_agent: Any,
    path: str | os.PathLike,
    format: str | None = None,
    env: Any = None,
) -> Path:
    """Export a trained model or agent as ONE file: raw flat observations in, env actions out.

    ``observations`` (B, obs_dim) float32 raw (z-scored inside) -> ``actions`` (B, action_dim)
    float32 in the env's units; a diffusion policy also takes ``noise`` (B, N, T, action_dim) and,
    with softmax selection, ``selection_noise`` (B, N) (:class:`~sb3_latent.export.graphs.DiffusionGraph`,
    :func:`~sb3_latent.export.build.predict_noise`).

    :param model_or_agent: An SB3 model (BC, TD3, DDPG, SAC, DQS, Diffusion-QL / -BC, PLAS in its
        latent wrapper) or policy, or a :class:`~sb3_latent.plas.PLASAgent`.
    :param path: The file to write; its suffix says the format (``.onnx``; ``.pt`` or ``.ts``: TorchScript).
    :param format: ``"onnx"`` (serve with ``onnxruntime`` or ``onnx_runner.py``) or ``"torchscript"``
        (``torch.jit.load``), for a file name whose suffix says neither (default: ONNX); one the suffix
        contradicts raises :class:`ExportError` (:func:`file_format`).
    :param env: For a PLAS model whose own env does not hold its ``LatentActionWrapper``: the wrapper.
    :return: ``path``.
    """
    format = file_format(path, format)
    graph = policy_graph(model_or_agent, env=env)
    with atomic_path(path) as tmp:  # whole or absent, as every file the package writes
        (export_onnx if format == "onnx" else export_torchscript)(graph, tmp)
    return Path(path)
