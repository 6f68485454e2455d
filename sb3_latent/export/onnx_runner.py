"""Serve a policy exported by ``sb3-latent export --format onnx``: numpy and onnxruntime only.

This file stands alone (it imports neither sb3-latent, Stable-Baselines3 nor torch): copy it next
to the ``.onnx`` file and run it wherever ``pip install numpy onnxruntime`` works.

    python onnx_runner.py policy.onnx --obs observations.npy -o actions.npy   # (B, obs_dim) -> (B, action_dim)
    echo '[[0.1, -0.2, 0.3]]' | python onnx_runner.py policy.onnx             # JSON in, JSON out

    from onnx_runner import OnnxPolicy
    policy = OnnxPolicy("policy.onnx")
    actions = policy.predict(observations)    # raw flat observations -> env actions

A diffusion policy's noise inputs are drawn here (N(0, 1) and Exp(1), from ``seed``) unless given.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import onnxruntime as ort

METADATA_KEY = "sb3_latent"
_DRAW = {
    "normal": lambda rng, shape: rng.standard_normal(shape, dtype=np.float32),
    "exponential": lambda rng, shape: rng.standard_exponential(shape, dtype=np.float32),
}


class OnnxPolicy:
    """An exported policy: ``predict(observations) -> actions`` in the env's units.

    :param path: The ``.onnx`` file.
    :param seed: Seed of the noise drawn for a diffusion policy when ``predict`` is not given it.
    :param providers: onnxruntime execution providers (default: CPU).
    """

    def __init__(self, path: str, seed: int | None = None, providers: Sequence[str] | None = None):
        options = ort.SessionOptions()
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(path, options, providers=list(providers or ["CPUExecutionProvider"]))
        except Exception as exc:  # onnxruntime's own errors (NoSuchFile, InvalidProtobuf, ...) derive from Exception
            raise ValueError(f"{path} does not open as an ONNX model: {exc}") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in meta:
            raise ValueError(f"{path} was not written by sb3-latent export (no {METADATA_KEY!r} metadata)")
        self.metadata: dict[str, Any] = json.loads(meta[METADATA_KEY])
        self.obs_dim: int = int(self.metadata["obs_dim"])
        self.action_dim: int = int(self.metadata["action_dim"])
        #: input name -> shape without the batch axis
        self.input_shapes: dict[str, tuple[int, ...]] = {
            name: tuple(int(d) for d in shape[1:]) for name, shape in self.metadata["inputs"].items()
        }
        #: noise input name -> "normal" or "exponential"
        self.noise: dict[str, str] = dict(self.metadata.get("noise", {}))
        self.rng = np.random.default_rng(seed)

    def draw_noise(self, batch_size: int, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """Fresh noise inputs for ``batch_size`` observations (empty for a policy without noise)."""
        rng = rng if rng is not None else self.rng
        return {name: _DRAW[kind](rng, (batch_size, *self.input_shapes[name])) for name, kind in self.noise.items()}

    def _observations(self, observations: Any) -> tuple[np.ndarray, bool]:
        obs = np.asarray(observations, dtype=np.float32)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(
                f"this policy takes observations of width {self.obs_dim}: shape (batch, {self.obs_dim}) "
                f"or ({self.obs_dim},), got shape {tuple(np.shape(observations))}"
            )
        return obs, single

    def predict(self, observations: Any, noise: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Env actions (B, action_dim) for raw flat observations (B, obs_dim); one observation (obs_dim,) -> (action_dim,).

        :param noise: The noise inputs by name (shapes ``input_shapes`` after the batch axis);
            those not given are drawn (:meth:`draw_noise`).
        """
        obs, single = self._observations(observations)
        feeds = {"observations": obs, **self.draw_noise(obs.shape[0])}
        for name, value in (noise or {}).items():
            if name not in self.noise:
                raise ValueError(f"unknown noise input {name!r}; this policy takes {sorted(self.noise) or 'none'}")
            value = np.asarray(value, dtype=np.float32)
            if value.shape != (obs.shape[0], *self.input_shapes[name]):
                raise ValueError(f"{name}: expected shape {(obs.shape[0], *self.input_shapes[name])}, got {value.shape}")
            feeds[name] = value
        actions = self.session.run(["actions"], feeds)[0]
        return actions[0] if single else actions


def _read(path: str | None) -> np.ndarray:
    if path is None or path == "-":
        return np.asarray(json.load(sys.stdin), dtype=np.float32)
    if path.endswith(".npy"):
        return np.load(path)
    with open(path) as f:
        return np.asarray(json.load(f), dtype=np.float32)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (see the module docstring); bad input: one line on stderr, exit code 2."""
    parser = argparse.ArgumentParser(description="Run a policy exported by sb3-latent export (ONNX).")
    parser.add_argument("model", help="the .onnx file")
    parser.add_argument("--obs", default=None, help="observations, (B, obs_dim) or (obs_dim,): .npy or JSON (default: JSON on stdin)")
    parser.add_argument("-o", "--output", default=None, help="write the actions to this .npy (default: JSON on stdout)")
    parser.add_argument("--seed", type=int, default=0, help="seed of a diffusion policy's noise")
    args = parser.parse_args(argv)
    try:
        actions = OnnxPolicy(args.model, seed=args.seed).predict(_read(args.obs))
    except (ValueError, OSError) as exc:
        print(f"onnx_runner: error: {exc}", file=sys.stderr)
        return 2
    if args.output:
        np.save(args.output, actions)
    else:
        json.dump(actions.tolist(), sys.stdout)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
