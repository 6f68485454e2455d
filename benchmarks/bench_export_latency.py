"""Batch-1 latency of an exported policy: onnxruntime (and TorchScript) against SB3 ``predict``.

    python benchmarks/bench_export_latency.py --budget 3      # ~40 s here, writes results/export_latency.md

Per algorithm, a model at its reference network sizes (``zoo_configs/*.yml``; SAC, which has no
config, at SB3's default 256-256; TD3+BC and IQL 256-256, IQL acting with its Gaussian actor's mean)
on the bundled Hopper dataset (11-d observations, 3-d actions); DQS and Diffusion-QL at T = 5, N = 50. Weights are untrained: latency does not depend on them.
Each call maps one raw observation to one env action: ``predict(obs, deterministic=True)``
(``PLASAgent.predict`` for PLAS), ``torch.jit.load(file)(obs, *noise)``, and onnxruntime's
``session.run`` with the noise drawn beforehand. One thread each (``torch.set_num_threads(1)``,
``intra_op_num_threads=1``); the median of the timed calls after a warm-up, each method timed for
at most ``--budget`` seconds (and ``--repeats`` calls).
"""

from __future__ import annotations

import argparse
import datetime
import platform
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch as th
from stable_baselines3 import DDPG, SAC, TD3

import sb3_latent
from sb3_latent.bc import BC
from sb3_latent.dqs import DQS, DiffusionBC, DiffusionQL
from sb3_latent.export import export, predict_noise
from sb3_latent.iql import IQL
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas import LatentActionWrapper, LatentTD3Policy, PLASAgent
from sb3_latent.td3bc import TD3BC

DATASET = "sb3-latent/hopper/mixed-v0"
NET = [400, 300]  # bc.yml, td3.yml, plas.yml's TD3 stage


def _sb3(cls: type, net_arch: list[int]) -> Callable[[Any, Path], Any]:
    return lambda data, _: cls("MlpPolicy", data.make_env(), device="cpu", policy_kwargs=data.normalization_policy_kwargs(net_arch=net_arch))


def _bc(data: Any, _: Path) -> Any:
    return BC("MlpPolicy", data.make_env(), dataset=data, device="cpu", policy_kwargs=data.normalization_policy_kwargs(net_arch=NET))


def _td3bc(data: Any, _: Path) -> Any:  # td3bc.yml: 256-256, observations z-scored in the policy
    return TD3BC("MlpPolicy", data.make_env(), dataset=data, device="cpu",
                 policy_kwargs=data.normalization_policy_kwargs(net_arch=[256, 256]))


def _iql(data: Any, _: Path) -> Any:  # iql.yml: 256-256, raw observations
    return IQL("MlpPolicy", data.make_env(), dataset=data, device="cpu", policy_kwargs=dict(net_arch=[256, 256]))


def _diffusion(cls: type) -> Callable[[Any, Path], Any]:
    return lambda data, _: cls("DiffusionPolicy", data.make_env(), dataset=data, device="cpu", n_diffusion_steps=5)


def _plas(phi: float) -> Callable[[Any, Path], Any]:
    def build(data: Any, tmp: Path) -> PLASAgent:
        obs_dim, action_dim = data.observations.shape[1], data.actions.shape[1]
        cvae = ConditionalVAE(obs_dim, action_dim, hidden_sizes=(750, 750), obs_mean=data.obs_mean, obs_std=data.obs_std)
        cvae.save(tmp / f"cvae_{phi}.safetensors")
        env = LatentActionWrapper(data.make_env(), cvae.path, max_latent_action=2.0, phi=phi)
        policy_kwargs = env.policy_kwargs(net_arch=NET, **data.normalization_policy_kwargs())
        model = TD3(LatentTD3Policy, env, device="cpu", policy_kwargs=policy_kwargs)
        return PLASAgent(model, env.decoder, env.env.action_space)

    return build


#: label -> (builder, network sizes as the table states them)
ALGORITHMS: dict[str, tuple[Callable[[Any, Path], Any], str]] = {
    "bc": (_bc, "400-300"),
    "td3": (_sb3(TD3, NET), "400-300"),
    "ddpg": (_sb3(DDPG, NET), "400-300"),
    "sac": (_sb3(SAC, [256, 256]), "256-256 (SB3 default)"),
    "td3bc": (_td3bc, "256-256"),
    "iql": (_iql, "256-256 (Gaussian actor's mean)"),
    "plas": (_plas(0.0), "TD3 400-300 + CVAE decoder 750-750"),
    "plas_p": (_plas(0.05), "as plas, phi 0.05"),
    "dqs": (_diffusion(DQS), "T 5, N 50, 3x256 + LayerNorm critics, softmax"),
    "diffusion_ql": (_diffusion(DiffusionQL), "T 5, N 50, 3x256 + plain critics, vp"),
    "diffusion_bc": (_diffusion(DiffusionBC), "T 5, N 1, 3x256"),
}


def median_ms(call: Callable[[], Any], budget_s: float, repeats: int, warmup: int = 10) -> float:
    """Median wall time of ``call()`` in ms over at most ``repeats`` calls and ``budget_s`` seconds, after a warm-up."""
    for _ in range(warmup):
        call()
    times: list[float] = []
    deadline = time.perf_counter() + budget_s
    while len(times) < repeats and (len(times) < 5 or time.perf_counter() < deadline):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def measure(obj: Any, obs: np.ndarray, tmp: Path, budget_s: float, repeats: int) -> dict[str, float]:
    """ms per call of predict, TorchScript and onnxruntime for one observation (obs_dim,)."""
    feeds = {"observations": obs[None]}
    if isinstance(obj, DQS):
        feeds.update(predict_noise(obj, obs[None]))
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(export(obj, tmp / "policy.onnx")), options, providers=["CPUExecutionProvider"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = th.jit.load(str(export(obj, tmp / "policy.pt", format="torchscript")))
    tensors = [th.as_tensor(v) for v in feeds.values()]

    def run_script() -> Any:
        with th.inference_mode():
            return scripted(*tensors)

    return {
        "predict": median_ms(lambda: obj.predict(obs, deterministic=True), budget_s, repeats),
        "torchscript": median_ms(run_script, budget_s, repeats),
        "onnxruntime": median_ms(lambda: session.run(["actions"], feeds), budget_s, repeats),
    }


def to_markdown(rows: dict[str, dict[str, float]], budget_s: float, repeats: int, seconds: float) -> str:
    lines = [
        "# Exported policies: batch-1 latency",
        "",
        f"`python benchmarks/bench_export_latency.py --budget {budget_s:g} --repeats {repeats}` "
        f"({datetime.date.today()}, {seconds:.0f} s). {platform.processor() or platform.machine()}, "
        f"torch {th.__version__}, onnxruntime {ort.__version__}, one thread each; a shared 2-core machine "
        "with other jobs running, so the absolute figures are noisy and the ratios are the point.",
        "",
        "One raw Hopper observation (11-d) to one env action (3-d), median ms per call; networks at the "
        "`zoo_configs/*.yml` sizes, untrained weights. `predict`: SB3's `predict(obs, deterministic=True)` "
        "(`PLASAgent.predict` for PLAS); TorchScript: `torch.jit.load` of the exported file; onnxruntime: "
        "`session.run` of the exported ONNX file (noise inputs drawn beforehand).",
        "",
        "| algorithm | networks | SB3 predict (ms) | TorchScript (ms) | onnxruntime (ms) | predict / onnxruntime |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {ALGORITHMS[name][1]} | {r['predict']:.3f} | {r['torchscript']:.3f} | "
            f"{r['onnxruntime']:.3f} | {r['predict'] / r['onnxruntime']:.1f}x |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=list(ALGORITHMS), choices=list(ALGORITHMS))
    parser.add_argument("--budget", type=float, default=3.0, help="seconds of timed calls per method and algorithm")
    parser.add_argument("--repeats", type=int, default=500, help="timed calls per method at most")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "export_latency.md")
    args = parser.parse_args()

    th.set_num_threads(1)
    start = time.perf_counter()
    data = sb3_latent.data.load(DATASET)
    obs = data.observations[0].astype(np.float32)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.algos:
            obj = ALGORITHMS[name][0](data, Path(tmp))
            rows[name] = measure(obj, obs, Path(tmp), args.budget, args.repeats)
            print(name, {k: round(v, 3) for k, v in rows[name].items()}, flush=True)
    table = to_markdown(rows, args.budget, args.repeats, time.perf_counter() - start)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(table)
    print(table)


if __name__ == "__main__":
    main()
