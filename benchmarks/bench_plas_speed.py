"""PLAS speed: gradient steps/s of the TD3 phase at the reference sizes, ours against a plain loop.

    python benchmarks/bench_plas_speed.py [--threads 2] [--steps 300]   # writes results/plas_speed.md

Reference sizes: actor 400-300, CVAE decoder 750-750 (latent 2 x action_dim), twin critics
400-300, batch 256, Hopper's dimensions (11-D observations, 3-D actions), 100k transitions.
The plain loop is the same maths as :class:`sb3_latent.plas.PLAS` (critic on the dataset's
actions, actor through the frozen decoder, lambda-mixed twin target) written as a bare PyTorch
loop with the data already in tensors: the framework around our step (SB3's train loop, buffer
sampling, logging, callbacks of ``train_offline``) should cost only a few percent against it.
"""

from __future__ import annotations

import argparse
import copy
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces

OBS_DIM, ACT_DIM, N, BATCH = 11, 3, 100_000, 256
RESULTS = Path(__file__).resolve().parent / "results"


class ShapeEnv(gym.Env):
    """Hopper's spaces, nothing else: the TD3 phase never steps it."""

    observation_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = spaces.Box(-1, 1, (ACT_DIM,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action):
        return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}


def make_data():
    from sb3_latent.data import OfflineData

    rng = np.random.default_rng(0)
    return OfflineData.from_arrays(
        rng.normal(size=(N, OBS_DIM)), rng.uniform(-1, 1, (N, ACT_DIM)), rng.normal(size=N), rng.normal(size=(N, OBS_DIM)),
        rng.random(N) < 0.01, np.zeros(N, bool), ShapeEnv.observation_space, ShapeEnv.action_space,
    )


def ours(variant: str, env, buffer, steps: int) -> float:
    from stable_baselines3 import TD3

    from sb3_latent import train_offline
    from sb3_latent.plas import PLAS, LatentTD3Policy

    kwargs = dict(batch_size=BATCH, seed=0, device="cpu")
    if variant == "reference":
        model = PLAS(LatentTD3Policy, env, policy_kwargs=env.policy_kwargs(), **kwargs)
    else:
        policy_kwargs = env.policy_kwargs() if variant == "decoding" else {"critic_input": "latent"}
        model = TD3(LatentTD3Policy, env, policy_delay=1, target_policy_noise=0.0, policy_kwargs=policy_kwargs, **kwargs)
    train_offline(model, buffer, 20, progress_bar=False, log_interval=0)  # warm-up
    train_offline(model, buffer, steps, progress_bar=False, log_interval=0)
    return model.offline_stats["gradient_steps_per_s"]


def _mlp(inp: int, out: int, hidden: list[int], tanh: bool = False) -> th.nn.Sequential:
    layers: list[th.nn.Module] = []
    for h in hidden:
        layers += [th.nn.Linear(inp, h), th.nn.ReLU()]
        inp = h
    layers.append(th.nn.Linear(inp, out))
    if tanh:
        layers.append(th.nn.Tanh())
    return th.nn.Sequential(*layers)


def make_plain_step(data, cvae, batch_size: int = BATCH, device: th.device | str = "cpu") -> Callable[[], None]:
    """One gradient step of the reference PLAS update as a bare PyTorch closure (TD3 + BCQ-style soft
    clipped double Q), with the data already in tensors on ``device``; sizes follow ``data`` and ``cvae``."""
    th.manual_seed(0)
    obs_dim, act_dim, n = data.observations.shape[1], data.actions.shape[1], len(data)
    cvae = cvae.to(device)
    max_latent = 2.0  # the reference's latent bound: actor tanh in [-1, 1] times 2
    actor = _mlp(obs_dim, cvae.latent_dim, [400, 300], tanh=True).to(device)
    q1, q2 = (_mlp(obs_dim + act_dim, 1, [400, 300]).to(device) for _ in range(2))
    actor_t, q1_t, q2_t = copy.deepcopy(actor), copy.deepcopy(q1), copy.deepcopy(q2)
    actor_opt = th.optim.Adam(actor.parameters(), lr=1e-4)
    critic_opt = th.optim.Adam([*q1.parameters(), *q2.parameters()], lr=1e-3)
    obs, act, next_obs = (
        th.as_tensor(x, device=device) for x in (data.observations, data.scaled_actions(), data.next_observations)
    )
    rew = th.as_tensor(data.rewards, device=device)[:, None]
    done = th.as_tensor(data.terminations, dtype=th.float32, device=device)[:, None]
    critic_p, critic_tp = [*q1.parameters(), *q2.parameters()], [*q1_t.parameters(), *q2_t.parameters()]
    actor_p, actor_tp = list(actor.parameters()), list(actor_t.parameters())

    def step() -> None:
        idx = th.randint(n, (batch_size,), device=device)
        s, a, s2, r, d = obs[idx], act[idx], next_obs[idx], rew[idx], done[idx]
        with th.no_grad():
            x2 = th.cat([s2, cvae.decode(s2, max_latent * actor_t(s2))], 1)
            t1, t2 = q1_t(x2), q2_t(x2)
            y = r + (1 - d) * 0.99 * (0.75 * th.min(t1, t2) + 0.25 * th.max(t1, t2))
        x = th.cat([s, a], 1)
        critic_loss = F.mse_loss(q1(x), y) + F.mse_loss(q2(x), y)
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        critic_loss.item()  # SB3 logs the loss each step; so does this loop
        actor_loss = -q1(th.cat([s, cvae.decode(s, max_latent * actor(s))], 1)).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        actor_loss.item()
        with th.no_grad():
            th._foreach_lerp_(critic_tp, critic_p, 0.005)
            th._foreach_lerp_(actor_tp, actor_p, 0.005)

    return step


def plain_loop(data, cvae, steps: int) -> float:
    """Steps/s of :func:`make_plain_step` on the CPU, after 20 warm-up steps."""
    step = make_plain_step(data, cvae)
    for _ in range(20):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - t0)


def cvae_steps_per_s(data, steps: int, hidden_sizes: tuple[int, ...] = (750, 750)) -> float:
    """Steps/s of PLAS's CVAE stage (``train_cvae``: its progress bar off, its NaN check and loss sums on)."""
    from sb3_latent.plas.cvae_training import train_cvae

    t0 = time.perf_counter()
    train_cvae(data, n_steps=steps, batch_size=100, hidden_sizes=hidden_sizes, progress_bar=False, device="cpu", seed=0)
    return steps / (time.perf_counter() - t0)


def plain_cvae_steps_per_s(data, steps: int, hidden_sizes: tuple[int, ...] = (750, 750)) -> float:
    """Steps/s of the same maths as a bare loop: the same model, loss and Adam, no checks, logging or bar."""
    from sb3_latent.models import ConditionalVAE

    th.manual_seed(0)
    obs = th.as_tensor(np.asarray(data.observations, dtype=np.float32))
    actions = th.as_tensor(np.asarray(data.scaled_actions(), dtype=np.float32))
    model = ConditionalVAE(obs.shape[1], actions.shape[1], hidden_sizes=hidden_sizes).train()
    optimizer = th.optim.Adam(model.parameters(), lr=1e-4)
    t0 = time.perf_counter()
    for _ in range(steps):
        idx = th.randint(len(obs), (100,))
        loss = model.loss(obs[idx], actions[idx])[0]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=300, help="timed gradient steps per measurement")
    parser.add_argument("--repeats", type=int, default=2, help="measurements per row; the best is reported")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    import tempfile

    from sb3_latent.models import ConditionalVAE
    from sb3_latent.plas import LatentActionWrapper

    data = make_data()
    with tempfile.TemporaryDirectory() as tmp:
        cvae = ConditionalVAE(OBS_DIM, ACT_DIM)
        cvae.save(Path(tmp) / "cvae.safetensors")
        cvae = ConditionalVAE.load(Path(tmp) / "cvae.safetensors")
        env = LatentActionWrapper(ShapeEnv(), str(Path(tmp) / "cvae.safetensors"))
        buffer = env.latent_buffer(data, device="cpu")
        rows = {
            "plain PyTorch loop (reference maths)": lambda: plain_loop(data, cvae, args.steps),
            "`PLAS` (reference variant c), train_offline": lambda: ours("reference", env, buffer, args.steps),
            "stock `TD3` + decoding critic (variant a), train_offline": lambda: ours("decoding", env, buffer, args.steps),
            "stock `TD3` + latent critic (variant b), train_offline": lambda: ours("latent", env, buffer, args.steps),
        }
        # interleave the repeats so a burst of load elsewhere hits every row alike
        results: dict[str, float] = {name: 0.0 for name in rows}
        for _ in range(args.repeats):
            for name, fn in rows.items():
                results[name] = max(results[name], fn())
        cvae_steps = max(1000, args.steps)
        sizes = [(750, 750), (256, 256)]  # the reference code's; the CPU suite's (zoo_configs/plas.yml, bench/*)
        cvae_rates = {(size, kind): 0.0 for size in sizes for kind in ("ours", "plain")}
        for _ in range(args.repeats):  # interleaved, as above
            for size in sizes:
                cvae_rates[size, "ours"] = max(cvae_rates[size, "ours"], cvae_steps_per_s(data, cvae_steps, size))
                cvae_rates[size, "plain"] = max(cvae_rates[size, "plain"], plain_cvae_steps_per_s(data, cvae_steps, size))

    plain = results["plain PyTorch loop (reference maths)"]
    lines = [
        f"PLAS TD3-phase speed, `python benchmarks/bench_plas_speed.py --threads {args.threads} --steps {args.steps} "
        f"--repeats {args.repeats}` "
        f"(CPU, {args.threads} torch threads, best of {args.repeats}, {time.strftime('%Y-%m-%d')}). Actor 400-300, decoder 750-750, "
        "twin critics 400-300, batch 256.",
        "",
        "| implementation | grad steps/s | vs plain loop |",
        "|---|---|---|",
        *[f"| {name} | {rate:.1f} | {rate / plain:.2f} |" for name, rate in results.items()],
        "",
        f"CVAE stage, batch 100, {cvae_steps} steps a measurement:",
        "",
        "| CVAE | implementation | grad steps/s | vs plain loop |",
        "|---|---|---|---|",
    ]
    for size in sizes:
        name, rate, bare = "-".join(map(str, size)), cvae_rates[size, "ours"], cvae_rates[size, "plain"]
        lines += [f"| {name} | plain PyTorch loop (same model, loss, Adam) | {bare:.1f} | 1.00 |",
                  f"| {name} | `train_cvae` (PLAS's CVAE stage) | {rate:.1f} | {rate / bare:.2f} |"]  # fmt: skip
    table = "\n".join(lines)
    print(table)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "plas_speed.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
