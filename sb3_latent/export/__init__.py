"""Export a trained policy as ONE file: raw flat observations (B, obs_dim) in, env actions (B, action_dim) out.

    sb3_latent.export(model, "policy.onnx")                        # "policy.pt": TorchScript
    sb3-latent export logs/plas/sb3-latent-hopper-mixed-v0_1 -o policy.onnx

Observation normalisation and action rescaling are inside the graph; PLAS exports actor, latent
box, CVAE decoder (and PLAS+P's residual) in one graph; the diffusion policies their whole T-step
sampler with N candidates and the critics' pick, the noise as explicit inputs
(:func:`predict_noise` gives the noise of ``predict(obs, deterministic=True)``).
``onnx_runner.py`` (:func:`runner_path`) serves an ONNX file with numpy and onnxruntime only.

The package itself is callable: ``sb3_latent.export(...)`` is :func:`~sb3_latent.export.writers.export`.
Public names load on first use, so ``sb3-latent --help`` imports no torch.
"""

from __future__ import annotations

from pathlib import Path

from sb3_latent._lazy import callable_package, lazy_getattr

#: public name -> module holding it
_LAZY = {
    "ExportError": "graphs",
    "PolicyGraph": "graphs",
    "policy_graph": "build",
    "predict_noise": "build",
    "export": "writers",
    "export_onnx": "writers",
    "export_torchscript": "writers",
    "FORMATS": "writers",
    "SUFFIX_FORMATS": "writers",
    "file_format": "writers",
}

__all__ = sorted([*_LAZY, "runner_path"])

__getattr__ = lazy_getattr(__name__, _LAZY)


def runner_path() -> Path:
    """The standalone ONNX runner script (numpy + onnxruntime only), to copy next to an exported file."""
    return Path(__file__).with_name("onnx_runner.py")


callable_package(__name__, "export")
