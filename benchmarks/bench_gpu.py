"""The GPU check and speed table in one call: the CUDA paths first, then gradient steps/s of PLAS and DQS.

    python benchmarks/bench_gpu.py                         # CUDA when available; writes results/gpu.md
    python benchmarks/bench_gpu.py --device cpu --quick    # the suite's smoke run (tests/test_bench_gpu.py)
    python benchmarks/bench_gpu.py --device cpu --modes compile --skip-train --algos plas dqs \\
        --steps 200 --warmup 30 --rounds 3 --budget-s 2400 \\
        --out benchmarks/results/compile_cpu.md            # torch.compile against eager on the CPU

1. Checks. The fused twin critic (one ``baddbmm`` per layer, the default on CUDA) against the loop
   of ``F.linear``: the same Q values and gradients from the same weights, with and without
   LayerNorm, and ``fused=None`` taking the fused path on CUDA only. The dataset buffers on the
   device: every sampled tensor lives there and holds the dataset's rows. Then ``sb3-latent train
   --device DEVICE`` end to end on the bundled ``sb3-latent/hopper/mixed-v0`` for ``--train-steps``
   gradient steps of every algorithm (one evaluation episode at the end).
2. The fused against the loop critic: forward + backward steps/s at batch 256, 3 x 256, obs 17, act 6.
   Then FQE of 20 candidates as one batched fit against 20 separate fits
   (``sb3_latent.ope.measure_batched_speedup``, the estimator's default sizes; issue 27 asks for 5x).
3. Gradient steps/s, HalfCheetah-shaped synthetic data (obs 17, act 6), each algorithm at its
   ``zoo_configs`` default sizes: ``ours`` is the algorithm through ``train_offline``; ``plain`` the
   bare PyTorch step of ``bench_plas_speed.py`` / ``bench_dqs_speed.py``. Modes: ``eager``;
   ``compile`` (``torch.compile``, inductor's default mode); ``reduce-overhead`` (``torch.compile``
   with CUDA graphs, CUDA only). ``ours`` compiles the networks' forward in place (the denoiser, its
   EMA copy and the twin critics of DQS; every MLP of PLAS and its CVAE's ``decode``) and leaves the
   algorithm's Python step as it is; ``plain`` compiles the whole step function. Each
   row warms up first; ``compile s`` is the warm-up's time beyond its steps at the measured rate,
   from a fresh inductor cache (``--warm-cache``: the user's). A compiled row is timed against an
   eager twin built in the same process, rounds interleaved (``vs eager``).
   Minutes per 1M steps are projected from the rate and set against the DQS paper's RTX 4090
   figures (Li, Zhu, Que 2025, as quoted in issue 16: BC 11, TD3+BC 38, Diffusion-QL 160, DQS 120).

Compiled rows run in child processes (one compile cannot leak into another's timing, a failed or
slow compile costs only its row), ``--jobs`` at a time. Warm-ups (compiles) share a lock that
each timed round holds alone, so nothing else of the script runs while a row is timed. ``--budget-s`` bounds the whole run: a child is killed when it would
overrun it and rows not started by then are reported as skipped.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # sleeping OpenMP workers (see bench_dqs_speed.py)

import argparse
import contextlib
import json
import math
import platform
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]  # the sibling bench modules; the package from a checkout

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from torch import nn  # noqa: E402

DATASET = "sb3-latent/hopper/mixed-v0"
OBS_DIM, ACT_DIM = 17, 6  # HalfCheetah
#: minutes per 1M gradient steps on an RTX 4090, DQS paper (as quoted in issue 16)
PAPER_MINUTES = {"bc": 11.0, "td3bc": 38.0, "diffusion_ql": 160.0, "dqs": 120.0}
TIMED_ALGOS = ("bc", "td3bc", "diffusion_ql", "dqs", "plas")
#: the algorithms whose compiled steps are timed, and the plain steps there are for them
COMPILED_ALGOS = ("plas", "dqs")
MODES = ("eager", "compile", "reduce-overhead")
CHILD_MARK = "BENCH_GPU_ROW "


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------
@dataclass
class Check:
    """One pass/fail check of a CUDA (or CPU) path."""

    name: str
    ok: bool
    detail: str


@dataclass
class Row:
    """Gradient steps/s of one algorithm, implementation (``ours`` / ``plain``) and mode."""

    algo: str
    impl: str
    mode: str
    steps_per_s: float | None = None
    compile_s: float | None = None
    note: str = ""
    #: a compiled row's eager twin, timed in the same process, rounds interleaved
    eager_per_s: float | None = None

    @property
    def minutes_per_1m(self) -> float | None:
        return 1e6 / self.steps_per_s / 60.0 if self.steps_per_s else None


@dataclass
class CriticRow:
    """Forward + backward steps/s of the twin critic, loop against fused."""

    layer_norm: bool
    loop_per_s: float
    fused_per_s: float


@dataclass
class Report:
    header: list[str]
    checks: list[Check] = field(default_factory=list)
    critic: list[CriticRow] = field(default_factory=list)
    rows: list[Row] = field(default_factory=list)
    #: ``sb3_latent.ope.measure_batched_speedup``: one batched FQE fit of K candidates against K fits
    fqe: dict[str, float] | None = None

    def markdown(self) -> str:
        lines = [*self.header, ""]
        if self.checks:
            lines += ["| check | result | detail |", "|---|---|---|"]
            lines += [f"| {c.name} | {'pass' if c.ok else 'FAIL'} | {c.detail} |" for c in self.checks]
            lines.append("")
        if self.critic:
            lines += [
                "Twin critic, forward + backward (batch 256, 3 x 256, obs 17, act 6):",
                "",
                "| critic | loop (`F.linear` per critic) steps/s | fused (`baddbmm`) steps/s | fused / loop |",
                "|---|---:|---:|---:|",
            ]
            for c in self.critic:
                name = "LayerNorm (DQS)" if c.layer_norm else "Mish (Diffusion-QL)"
                lines.append(
                    f"| {name} | {c.loop_per_s:.1f} | {c.fused_per_s:.1f} | {c.fused_per_s / c.loop_per_s:.2f} |"
                )
            lines.append("")
        if self.fqe:
            f = self.fqe
            lines += [
                f"FQE of {f['n_policies']:.0f} candidates, {f['n_steps']:.0f} steps at the estimator's default sizes: "
                f"one batched fit {f['batched_s']:.2f} s, separate fits {f['separate_s']:.2f} s, "
                f"**{f['speedup']:.2f}x** (issue 27 asks for 5x).",
                "",
            ]
        if self.rows:
            lines += [
                "| algorithm | step | mode | grad steps/s | vs eager | compile s | min per 1M steps | paper, RTX 4090 | note |",
                "|---|---|---|---:|---:|---:|---:|---:|---|",
            ]
            for r in self.rows:
                rate = f"{r.steps_per_s:.1f}" if r.steps_per_s else "—"
                comp = f"{r.compile_s:.1f}" if r.compile_s is not None else "—"
                mins = f"{r.minutes_per_1m:.0f}" if r.minutes_per_1m else "—"
                paper = f"{PAPER_MINUTES[r.algo]:.0f}" if r.algo in PAPER_MINUTES and r.impl == "ours" else "—"
                vs = (
                    f"{r.steps_per_s / r.eager_per_s:.2f} (eager {r.eager_per_s:.1f})"
                    if r.steps_per_s and r.eager_per_s
                    else "—"
                )
                lines.append(
                    f"| {r.algo} | {r.impl} | {r.mode} | {rate} | {vs} | {comp} | {mins} | {paper} | {r.note} |"
                )
        return "\n".join(lines) + "\n"


def sync(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


# ----------------------------------------------------------------------------------------------
# 1. Checks
# ----------------------------------------------------------------------------------------------
def compare_critics(device: th.device, layer_norm: bool, batch: int = 256, seed: int = 0) -> tuple[float, float]:
    """Fused against loop twin critic from the same weights on ``device``, forward and backward.

    :return: the largest difference of the Q values and of any gradient (every parameter, both
        inputs), each relative to the largest magnitude of that tensor.
    """
    from sb3_latent.dqs.policies import TwinCritic

    th.manual_seed(seed)
    loop = TwinCritic(OBS_DIM, ACT_DIM, (256, 256, 256), layer_norm=layer_norm, fused=False).to(device)
    if layer_norm:  # LayerNorm weights other than (1, 0), so the affine part is exercised
        with th.no_grad():
            for p in [*loop.ln_weights, *loop.ln_biases]:
                p.uniform_(0.5, 1.5)
    fused = TwinCritic(OBS_DIM, ACT_DIM, (256, 256, 256), layer_norm=layer_norm, fused=True).to(device)
    fused.load_state_dict(loop.state_dict())
    obs = th.randn(batch, OBS_DIM, device=device)
    act = th.rand(batch, ACT_DIM, device=device) * 2 - 1
    weights = th.randn(2, batch, 1, device=device)
    outs = []
    for critic in (loop, fused):
        o, a = obs.clone().requires_grad_(True), act.clone().requires_grad_(True)
        q = critic(o, a)
        (q * weights).sum().backward()
        outs.append([q.detach(), *[p.grad for p in critic.parameters()], o.grad, a.grad])

    def rel(x: th.Tensor, ref: th.Tensor) -> float:
        return ((x - ref).abs().max() / ref.abs().max().clamp_min(1e-12)).item()

    (q_loop, *g_loop), (q_fused, *g_fused) = outs
    return rel(q_fused, q_loop), max(rel(gf, gl) for gf, gl in zip(g_fused, g_loop, strict=True))


def check_fused_critic(device: th.device) -> list[Check]:
    """Fused and loop critics agree (values, gradients); ``fused=None`` picks fused on CUDA only."""
    from sb3_latent.dqs.policies import TwinCritic

    checks = []
    for layer_norm in (True, False):
        dq, dg = compare_critics(device, layer_norm)
        name = f"fused = loop twin critic ({'LayerNorm' if layer_norm else 'Mish'})"
        checks.append(
            Check(name, dq <= 1e-4 and dg <= 1e-4, f"relative max difference: Q {dq:.1e}, gradients {dg:.1e}")
        )
    th.manual_seed(0)
    critic = TwinCritic(OBS_DIM, ACT_DIM).to(device)
    x, a = th.randn(64, OBS_DIM, device=device), th.randn(64, ACT_DIM, device=device)
    outputs = {}
    for fused in (True, False, None):
        critic.fused = fused
        outputs[fused] = critic(x, a)
    expected = device.type == "cuda"
    distinct = not th.equal(outputs[True], outputs[False])  # else the check could not tell the paths apart
    ok = th.equal(outputs[None], outputs[expected])
    checks.append(Check(f"fused=None takes the {'fused' if expected else 'loop'} path on {device.type}", ok,
                        f"bitwise equal to fused={expected}: {ok}; the two paths differ bitwise: {distinct}"))  # fmt: skip
    return checks


def check_device_buffers(device: th.device) -> list[Check]:
    """The offline and latent buffers sample on ``device`` and return the dataset's rows."""
    from bench_dqs_speed import synthetic_data

    from sb3_latent.data import OfflineReplayBuffer
    from sb3_latent.models import ConditionalVAE
    from sb3_latent.plas import LatentActionWrapper

    data, env = synthetic_data(OBS_DIM, ACT_DIM, n=5_000)
    checks = []
    with tempfile.TemporaryDirectory() as tmp:
        ConditionalVAE(OBS_DIM, ACT_DIM, hidden_sizes=(32, 32)).save(Path(tmp) / "cvae.safetensors")
        wrapper = LatentActionWrapper(env, str(Path(tmp) / "cvae.safetensors"), device=device)
        buffers = {
            "OfflineReplayBuffer": OfflineReplayBuffer.from_data(data, device=device),
            "LatentReplayBuffer": wrapper.latent_buffer(data, device=device),
        }
        for name, buffer in buffers.items():
            th.manual_seed(123)
            idx = th.randint(len(data), (512,), device=device).cpu().numpy()
            th.manual_seed(123)
            sample = buffer.sample(512)
            tensors = {k: v for k, v in sample._asdict().items() if isinstance(v, th.Tensor)}
            where = {str(v.device) for v in tensors.values()}
            on_device = all(v.device.type == device.type for v in tensors.values())
            rows_match = np.allclose(tensors["observations"].cpu().numpy(), data.observations[idx]) and np.allclose(
                tensors["rewards"].cpu().numpy()[:, 0], data.rewards[idx]
            )
            if "env_actions" in tensors:
                rows_match &= np.allclose(tensors["env_actions"].cpu().numpy(), data.scaled_actions()[idx])
            checks.append(Check(f"{name} samples on the device", on_device and rows_match,
                                f"{len(tensors)} tensors on {', '.join(sorted(where))}; rows match the dataset: {rows_match}"))  # fmt: skip
    return checks


def check_train(
    device: th.device, algos: list[str], steps: int, jobs: int, deadline: float, threads: int
) -> list[Check]:
    """``sb3-latent train --device DEVICE`` of each algorithm, ``steps`` gradient steps, in child processes."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
    }
    if device.type == "cpu":
        env["OMP_NUM_THREADS"] = str(threads)

    def run(algo: str, logs: Path) -> Check:
        name = f"`sb3-latent train --algo {algo} --device {device.type}`"
        timeout = deadline - time.monotonic()
        if timeout < 5:
            return Check(name, False, "skipped: time budget spent")
        argv = [sys.executable, "-m", "sb3_latent", "train", "--algo", algo, "--dataset", DATASET, "-f", str(logs),
                "--n-timesteps", str(steps), "--eval-freq", "0", "--eval-episodes", "1", "--no-progress",
                "--device", device.type, "--seed", "0"]  # fmt: skip
        if algo.startswith("plas"):
            argv += ["--hyperparams", f"cvae_n_timesteps:{steps}"]
        t0 = time.monotonic()
        proc = run_process(argv, env, timeout)
        if proc is None:
            return Check(name, False, f"killed after {timeout:.0f} s: time budget")
        wall = time.monotonic() - t0
        summaries = list((logs / algo).glob("*/summary.json"))
        if proc.returncode != 0 or len(summaries) != 1:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            return Check(name, False, f"exit {proc.returncode}: {tail[0][:200]}")
        summary = json.loads(summaries[0].read_text())
        ret, rate = summary.get("final_return"), summary.get("gradient_steps_per_s")
        ok = (
            summary["n_timesteps"] == steps
            and summary["device"].split(":")[0] == device.type
            and ret is not None and math.isfinite(ret)
            and rate is not None and rate > 0
        )  # fmt: skip
        rate_text = f"{rate:.1f}" if rate is not None else "no"
        ret_text = f"{ret:.1f}" if ret is not None else "none"
        return Check(name, ok, f"{summary['n_timesteps']} steps on {summary['device']}, "
                               f"{rate_text} steps/s, return {ret_text}, {wall:.1f} s")  # fmt: skip

    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(max(jobs, 1)) as pool:
        futures = [pool.submit(run, algo, Path(tmp) / algo) for algo in algos]
        return [f.result() for f in futures]


# ----------------------------------------------------------------------------------------------
# 2. Fused against loop critic
# ----------------------------------------------------------------------------------------------
def time_critic(device: th.device, layer_norm: bool, steps: int, rounds: int = 3) -> CriticRow:
    """Forward + backward steps/s of the loop and the fused critic, rounds interleaved, best of each."""
    from sb3_latent.dqs.policies import TwinCritic

    th.manual_seed(0)
    critics = {f: TwinCritic(OBS_DIM, ACT_DIM, layer_norm=layer_norm, fused=f).to(device) for f in (False, True)}
    obs, act = th.randn(256, OBS_DIM, device=device), th.rand(256, ACT_DIM, device=device) * 2 - 1
    y = th.randn(256, 1, device=device)

    def one(critic: nn.Module) -> None:
        critic.zero_grad(set_to_none=True)
        (critic(obs, act) - y).pow(2).mean(dim=(1, 2)).sum().backward()

    best = {False: 0.0, True: 0.0}
    for critic in critics.values():
        for _ in range(max(3, steps // 10)):
            one(critic)
    for _ in range(rounds):
        for fused, critic in critics.items():
            sync(device)
            t0 = time.perf_counter()
            for _ in range(steps):
                one(critic)
            sync(device)
            best[fused] = max(best[fused], steps / (time.perf_counter() - t0))
    return CriticRow(layer_norm, best[False], best[True])


# ----------------------------------------------------------------------------------------------
# 3. Gradient steps
# ----------------------------------------------------------------------------------------------
@contextlib.contextmanager
def timing_lock(path: str | None, exclusive: bool) -> Iterator[None]:
    """Lock ``path`` (no-op for None): warm-ups (compiles) share it, a timed section holds it alone.

    So no timed section ever overlaps another row's timing or compile, while compiles overlap.
    """
    if path is None:
        yield
        return
    import fcntl

    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _compile_kwargs(mode: str) -> dict[str, Any]:
    return {} if mode == "compile" else {"mode": mode}


def compile_networks(model: Any, mode: str) -> list[str]:
    """Compile the forward of ``model``'s networks in place: ``net.forward = torch.compile(net.forward)``.

    The same parameters and state-dict keys, so optimizers and target updates are untouched.
    (``nn.Module.compile()`` would do the same for our own modules, but compiles nothing for an
    ``nn.Sequential``: torch 2.13 traced no graph through it.) DQS family: the denoiser, its EMA
    copy, the twin critics and their targets. TD3 family (PLAS): every ``nn.Sequential`` of the
    policy (actor and Q MLPs and their targets) and the CVAE's ``decode``.
    :return: the names of the compiled networks.
    """
    from sb3_latent.dqs.policies import DiffusionPolicy

    policy, kwargs = model.policy, _compile_kwargs(mode)
    if isinstance(policy, DiffusionPolicy):
        modules = {name: getattr(policy, name) for name in ("actor", "ema_actor", "critic", "critic_target")}
    else:
        modules = {name: m for name, m in policy.named_modules() if isinstance(m, nn.Sequential) and "cvae" not in name}
    for module in modules.values():
        module.forward = th.compile(module.forward, **kwargs)
    decoder = getattr(policy, "latent_decoder", None)
    if decoder is not None:
        decoder.cvae.decode = th.compile(decoder.cvae.decode, **kwargs)
        modules["latent_decoder.cvae.decode"] = decoder.cvae
    return list(modules)


def build_ours(algo: str, device: th.device, tmp: Path, n_data: int = 50_000) -> tuple[Any, Any]:
    """``algo`` at its zoo_configs default sizes on HalfCheetah-shaped data, and the buffer it trains on."""
    from bench_dqs_speed import synthetic_data

    from sb3_latent.data import OfflineReplayBuffer

    data, env = synthetic_data(OBS_DIM, ACT_DIM, n=n_data)
    kwargs: dict[str, Any] = {"device": device, "seed": 0}
    if algo == "plas":
        from sb3_latent.models import ConditionalVAE
        from sb3_latent.plas import make_plas

        ConditionalVAE(OBS_DIM, ACT_DIM).save(tmp / "cvae.safetensors")  # 750-750; untrained: speed only
        setup = make_plas(data, variant="stock", cvae=tmp / "cvae.safetensors", env=env, batch_size=100,
                          policy_kwargs={"net_arch": [400, 300]}, **kwargs)  # fmt: skip
        return setup.model, setup.buffer
    if algo == "bc":
        from sb3_latent.bc import BC

        model = BC("MlpPolicy", env, dataset=data, policy_kwargs={"net_arch": [400, 300]}, batch_size=256, **kwargs)
    elif algo == "td3bc":
        from sb3_latent.td3bc import TD3BC

        model = TD3BC("MlpPolicy", env, dataset=data, policy_kwargs={"net_arch": [256, 256]}, batch_size=256, **kwargs)
    elif algo in ("dqs", "diffusion_ql"):
        from sb3_latent.dqs import DQS, DiffusionQL

        model = (DQS if algo == "dqs" else DiffusionQL)("DiffusionPolicy", env, dataset=data, batch_size=256, **kwargs)
    else:
        raise ValueError(f"no timed setup for {algo!r}")
    return model, OfflineReplayBuffer.from_data(data, device=model.device)


def build_plain(algo: str, device: th.device, n_data: int = 50_000) -> Callable[[], None]:
    """The bare PyTorch step of ``bench_plas_speed.py`` (PLAS) or ``bench_dqs_speed.py`` (DQS, "late")."""
    from bench_dqs_speed import PlainDQS, synthetic_data

    data, _ = synthetic_data(OBS_DIM, ACT_DIM, n=n_data)
    if algo == "plas":
        from bench_plas_speed import make_plain_step

        from sb3_latent.models import ConditionalVAE

        return make_plain_step(data, ConditionalVAE(OBS_DIM, ACT_DIM), batch_size=100, device=device)
    if algo == "dqs":
        return PlainDQS(data, "late", device, 256).train_step
    raise ValueError(f"no plain step for {algo!r}")


def _graph_count() -> int:
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


def make_runner(
    algo: str, impl: str, mode: str, device: th.device, tmp: Path, n_data: int = 50_000
) -> tuple[Callable[[int], None], str]:
    """``run(n)``: n gradient steps of ``algo`` (``impl`` ``ours`` or ``plain``) in ``mode``; and a note on what is compiled."""
    mark_step = th.compiler.cudagraph_mark_step_begin if mode == "reduce-overhead" else (lambda: None)
    note = ""
    if impl == "ours":
        from sb3_latent import train_offline

        model, buffer = build_ours(algo, device, tmp, n_data)
        if mode != "eager":
            note = f"compiled: {', '.join(compile_networks(model, mode))}"
        if mode == "reduce-overhead":
            sample = buffer.sample

            def sample_marking_step(*args: Any, **kwargs: Any) -> Any:
                mark_step()  # one buffer sample per gradient step: a new CUDA-graph step
                return sample(*args, **kwargs)

            buffer.sample = sample_marking_step

        def run(n: int) -> None:
            train_offline(model, buffer, n, progress_bar=False, log_interval=0)

        return run, note
    step = build_plain(algo, device, n_data)
    if mode != "eager":
        step = th.compile(step, **_compile_kwargs(mode))
        note = "compiled: the whole step"

    def run_plain(n: int) -> None:
        for _ in range(n):
            mark_step()
            step()

    return run_plain, note


def time_row(algo: str, impl: str, mode: str, device: th.device, steps: int, warmup: int, rounds: int = 2,
             lock: str | None = None, deadline: float | None = None, n_data: int = 50_000) -> Row:  # fmt: skip
    """Steps/s of ``algo`` in ``mode``, best of ``rounds`` timed rounds of ``steps`` steps after ``warmup`` steps.

    A compiled mode is timed against an eager twin built in the same process, rounds interleaved
    (``eager_per_s``), so load from elsewhere hits both alike. Warm-ups (compiles) hold the lock
    shared, timed rounds alone. No round starts after ``deadline`` (``time.monotonic()``, the
    same clock in every process); a row with none timed raises TimeoutError.
    """
    if mode != "eager":
        import torch._dynamo

        torch._dynamo.config.recompile_limit = 64  # the chain's step labels and grad / no-grad calls
    with tempfile.TemporaryDirectory() as tmp:
        run, note = make_runner(algo, impl, mode, device, Path(tmp), n_data)
        runners = {mode: run}
        if mode != "eager":
            (Path(tmp) / "eager").mkdir()
            runners["eager"] = make_runner(algo, impl, "eager", device, Path(tmp) / "eager", n_data)[0]
        warm_s = {}
        for name, fn in runners.items():
            with timing_lock(lock, exclusive=False):
                sync(device)
                t0 = time.perf_counter()
                fn(warmup)
                sync(device)
                warm_s[name] = time.perf_counter() - t0
        best = dict.fromkeys(runners, 0.0)
        for _ in range(rounds):
            for name, fn in runners.items():
                with timing_lock(lock, exclusive=True):
                    if deadline is not None and time.monotonic() > deadline:
                        break
                    sync(device)
                    t0 = time.perf_counter()
                    fn(steps)
                    sync(device)
                    best[name] = max(best[name], steps / (time.perf_counter() - t0))
    if not all(best.values()):
        raise TimeoutError(f"time budget spent before {algo} {impl} {mode} was timed")
    if mode == "eager":
        return Row(algo, impl, mode, best[mode], note=note)
    compile_s = max(warm_s[mode] - warmup / best[mode], 0.0)
    return Row(algo, impl, mode, best[mode], compile_s, f"{note}; {_graph_count()} graphs", best["eager"])


def run_process(argv: list[str], env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str] | None:
    """Run ``argv`` in its own session; None when it outlives ``timeout`` (then its whole group is killed,
    inductor's compile workers too)."""
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return None
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def run_child_rows(specs: list[dict[str, Any]], args: argparse.Namespace, deadline: float, lock: str) -> list[Row]:
    """Each spec's :func:`time_row` in its own process, ``args.jobs`` at a time, killed at ``deadline``.

    Each child compiles into a fresh inductor cache (``compile s`` is a first run's) unless
    ``args.warm_cache``.
    """
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)} if args.device == "cpu" else dict(os.environ)
    caches = Path(lock).parent

    def run(indexed: tuple[int, dict[str, Any]]) -> Row:
        i, spec = indexed
        timeout = deadline - time.monotonic()
        if timeout < 10:
            return Row(spec["algo"], spec["impl"], spec["mode"], note="skipped: time budget spent")
        child = json.dumps({**spec, "lock": lock, "deadline": deadline})
        argv = [sys.executable, __file__, "--child", child, "--device", args.device, "--threads", str(args.threads)]
        child_env = env if args.warm_cache else {**env, "TORCHINDUCTOR_CACHE_DIR": str(caches / f"inductor_{i}")}
        proc = run_process(argv, child_env, timeout)
        if proc is None:
            return Row(spec["algo"], spec["impl"], spec["mode"], note=f"killed after {timeout:.0f} s: time budget")
        for line in proc.stdout.splitlines():
            if line.startswith(CHILD_MARK):
                return Row(**json.loads(line[len(CHILD_MARK) :]))
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()] or ["no output"]
        error = next((ln for ln in reversed(lines) if "Error" in ln), lines[-1])
        return Row(spec["algo"], spec["impl"], spec["mode"], note=f"failed (exit {proc.returncode}): {error[:200]}")

    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:
        return list(pool.map(run, enumerate(specs)))


# ----------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from sb3_latent.zoo.registry import ALGOS

    cuda = th.cuda.is_available()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if cuda else "cpu", help="cuda (default when available) or cpu")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 10 timed steps on 5,000 transitions, 20 training steps, eager only (unless --modes)")  # fmt: skip
    p.add_argument("--steps", type=int, default=None, help="timed gradient steps per round (default 300; --quick 10)")
    p.add_argument(
        "--rounds", type=int, default=None, help="timed rounds per row, the best counts (default 2; --quick 1)"
    )
    p.add_argument(
        "--warmup", type=int, default=None, help="warm-up steps per row, compile included (default 30; --quick 2)"
    )
    p.add_argument(
        "--train-steps", type=int, default=None, help="steps of each `sb3-latent train` check (300; --quick 20)"
    )
    p.add_argument("--train-algos", nargs="+", default=list(ALGOS), choices=list(ALGOS), metavar="ALGO",
                   help=f"algorithms trained end to end (default all: {' '.join(ALGOS)})")  # fmt: skip
    p.add_argument("--skip-train", action="store_true", help="no end-to-end `sb3-latent train` checks")
    p.add_argument("--algos", nargs="+", default=list(TIMED_ALGOS), choices=TIMED_ALGOS, help="algorithms timed")
    p.add_argument("--modes", nargs="+", default=None, choices=MODES,
                   help="modes of PLAS and DQS (default: all the device has; --quick: eager)")  # fmt: skip
    p.add_argument("--no-plain", action="store_true", help="no plain-PyTorch rows")
    p.add_argument(
        "--warm-cache",
        action="store_true",
        help="compile with the user's inductor cache (default: a fresh one per row)",
    )
    p.add_argument("--jobs", type=int, default=None, help="child processes at once (default: 4 on CUDA, 1 on CPU)")
    p.add_argument("--threads", type=int, default=1, help="torch threads on the CPU")
    p.add_argument("--budget-s", type=float, default=450.0, help="hard limit on the whole run, seconds (450)")
    p.add_argument("--out", type=Path, default=None, help="markdown file to write (default results/gpu.md on CUDA)")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.device.startswith("cuda") and not cuda:
        p.error("--device cuda: CUDA is not available on this machine (use --device cpu)")
    args.steps = args.steps or (10 if args.quick else 300)
    args.rounds = args.rounds or (1 if args.quick else 2)
    args.warmup = args.warmup or (2 if args.quick else 30)
    args.train_steps = args.train_steps or (20 if args.quick else 300)
    args.n_data = 5_000 if args.quick else 50_000  # transitions of the synthetic timing data
    if args.modes is None:
        args.modes = (
            ["eager"] if args.quick else [m for m in MODES if m != "reduce-overhead" or args.device.startswith("cuda")]
        )
    if "reduce-overhead" in args.modes and not args.device.startswith("cuda"):
        p.error("--modes reduce-overhead needs CUDA (CUDA graphs)")
    if args.jobs is None:
        args.jobs = 4 if args.device.startswith("cuda") else 1
    if args.out is None and args.device.startswith("cuda") and not args.quick:
        args.out = HERE / "results" / "gpu.md"
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    device = th.device(args.device)
    if args.child is not None:
        spec = json.loads(args.child)
        row = time_row(
            spec["algo"],
            spec["impl"],
            spec["mode"],
            device,
            spec["steps"],
            spec["warmup"],
            spec["rounds"],
            spec["lock"],
            spec["deadline"],
            spec["n_data"],
        )
        print(CHILD_MARK + json.dumps(asdict(row)), flush=True)
        return 0

    start = time.monotonic()
    deadline = start + args.budget_s
    where = (
        th.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"{platform.processor() or 'CPU'}, {args.threads} torch thread(s)"
    )
    command = "python benchmarks/bench_gpu.py " + " ".join(argv if argv is not None else sys.argv[1:])
    report = Report([f"`{command.strip()}` on {where}; torch {th.__version__}"
                     f"{', CUDA ' + str(th.version.cuda) if device.type == 'cuda' else ''}; {time.strftime('%Y-%m-%d')}."])  # fmt: skip

    sections: dict[str, float] = {}
    t0 = time.monotonic()
    report.checks += check_fused_critic(device)
    report.checks += check_device_buffers(device)
    sections["checks"] = time.monotonic() - t0
    if not args.skip_train:
        t0 = time.monotonic()
        report.checks += check_train(device, args.train_algos, args.train_steps, args.jobs, deadline, args.threads)
        sections["training"] = time.monotonic() - t0
    t0 = time.monotonic()
    for layer_norm in (True, False):
        report.critic.append(time_critic(device, layer_norm, max(args.steps // 2, 10), rounds=max(3, args.rounds)))
    sections["critic"] = time.monotonic() - t0
    t0 = time.monotonic()
    from sb3_latent.ope import measure_batched_speedup

    report.fqe = measure_batched_speedup(
        n_policies=20, n_steps=20 if args.quick else 500, n_transitions=2_000 if args.quick else 20_000, device=device
    )
    sections["fqe"] = time.monotonic() - t0
    t0 = time.monotonic()

    specs = []
    impls = ["ours"] if args.no_plain else ["ours", "plain"]
    for mode in args.modes:
        for impl in impls:
            for algo in args.algos:
                if (impl == "plain" or mode != "eager") and algo not in COMPILED_ALGOS:
                    continue
                specs.append(
                    {
                        "algo": algo,
                        "impl": impl,
                        "mode": mode,
                        "steps": args.steps,
                        "warmup": args.warmup,
                        "rounds": args.rounds,
                        "n_data": args.n_data,
                    }
                )
    eager = [s for s in specs if s["mode"] == "eager"]
    # CUDA graphs first: if the budget runs out, what is lost is the default-mode compile
    compiled = sorted((s for s in specs if s["mode"] != "eager"), key=lambda s: s["mode"] != "reduce-overhead")
    with tempfile.TemporaryDirectory() as tmp:
        lock = str(Path(tmp) / "timing.lock")
        # The compiles start first, in the background; the eager rows time in this process meanwhile
        # (the lock keeps their timed sections apart from the children's).
        with ThreadPoolExecutor(1) as pool:
            children = pool.submit(run_child_rows, compiled, args, deadline, lock) if compiled else None
            for spec in eager:
                if deadline - time.monotonic() < 10:
                    report.rows.append(Row(spec["algo"], spec["impl"], "eager", note="skipped: time budget spent"))
                    continue
                try:
                    report.rows.append(
                        time_row(
                            spec["algo"],
                            spec["impl"],
                            "eager",
                            device,
                            args.steps,
                            args.warmup,
                            args.rounds,
                            lock,
                            deadline,
                            args.n_data,
                        )
                    )
                except Exception as exc:  # one broken row must not lose the table
                    report.rows.append(
                        Row(spec["algo"], spec["impl"], "eager", note=f"failed: {type(exc).__name__}: {exc}"[:200])
                    )
            if children is not None:
                report.rows += children.result()

    report.rows.sort(key=lambda r: (TIMED_ALGOS.index(r.algo), r.impl, MODES.index(r.mode)))
    sections["steps"] = time.monotonic() - t0
    elapsed = time.monotonic() - start
    spent = ", ".join(f"{name} {sec:.0f} s" for name, sec in sections.items())
    report.header.append(
        f"Total {elapsed:.0f} s ({spent}; budget {args.budget_s:.0f} s). Timed rows: best of {args.rounds} rounds of {args.steps} "
        f"steps after {args.warmup} warm-up steps; a compiled row's `vs eager` is against an eager twin timed in the same "
        f"process, rounds interleaved. Obs {OBS_DIM}, act {ACT_DIM}; BC 400-300, TD3+BC 256-256 (batch 256), DQS / Diffusion-QL 3 x 256, "
        "T = 5 (batch 256), PLAS stock TD3 400-300 + CVAE decoder 750-750 (batch 100)."
    )
    table = report.markdown()
    print(table, end="")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    ok = all(c.ok for c in report.checks)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
