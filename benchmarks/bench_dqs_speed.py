"""Gradient steps per second of DQS's variants: our DQS vs a plain PyTorch loop of the same maths.

Reference sizes (DQS / Diffusion-QL): denoiser 3 x 256 Mish, T = 5, twin critics 3 x 256, batch 256.
Both sides sample their batch on the device from the same synthetic dataset; the plain loop is
the update written CleanRL-style (two ``nn.Sequential`` critics, no SB3). Rounds alternate
ours / plain and the best round of each counts, so load from other processes hurts both alike.

    python benchmarks/bench_dqs_speed.py                       # CPU, 2 threads, all variants
    python benchmarks/bench_dqs_speed.py --device cuda --steps 500
    OMP_WAIT_POLICY=ACTIVE python benchmarks/bench_dqs_speed.py   # spinning OpenMP threads

Prints a markdown table: steps/s of ours and of the plain loop, their ratio, and the denoiser
calls per gradient step (with gradient in brackets).
"""

from __future__ import annotations

import os

# Sleeping (not spinning) OpenMP workers: on a shared 2-core machine, spinning threads of one
# process stall the other's barriers (measured here: 1.5 vs 20 DQS steps/s under load).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import copy
import math
import platform
import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from sb3_latent.data import OfflineData
from sb3_latent.dqs import DQS
from sb3_latent.models.diffusion import make_schedule

# "late+final": "late" with its chain's 0 -> clean step kept (``late_final_step=True``), as before issue 16.
VARIANTS = ("late", "late+final", "late_as_published", "full", "none")
CALLS = {"late": "8 (3)", "late+final": "9 (4)", "late_as_published": "7 (2)", "full": "11 (6)", "none": "1 (1)"}


def synthetic_data(obs_dim: int, act_dim: int, n: int = 50_000, seed: int = 0) -> tuple[OfflineData, gym.Env]:
    rng = np.random.default_rng(seed)
    obs_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
    obs = rng.standard_normal((n, obs_dim)).astype(np.float32)
    data = OfflineData.from_arrays(
        obs,
        rng.uniform(-1, 1, (n, act_dim)),
        rng.standard_normal(n),
        np.roll(obs, -1, 0),
        rng.random(n) < 0.001,
        np.arange(n) % 1000 == 999,
        obs_space,
        act_space,
    )

    class Env(gym.Env):  # only its spaces matter: SB3 resets it once, nothing steps it
        observation_space, action_space = obs_space, act_space

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(obs_dim, np.float32), {}

    return data, Env()


# ----------------------------------------------------------------------------------------------
# The plain loop: the same update, written directly in PyTorch
# ----------------------------------------------------------------------------------------------
class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", th.exp(-math.log(10000.0) * th.arange(half) / (half - 1)))

    def forward(self, t):
        x = t.float()[:, None] * self.freqs[None]
        return th.cat([x.sin(), x.cos()], -1)


class Denoiser(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden=256):
        super().__init__()
        self.time_mlp = nn.Sequential(SinusoidalPosEmb(16), nn.Linear(16, 32), nn.Mish(), nn.Linear(32, 16))
        self.mid = nn.Sequential(
            nn.Linear(obs_dim + act_dim + 16, hidden),
            nn.Mish(),
            nn.Linear(hidden, hidden),
            nn.Mish(),
            nn.Linear(hidden, hidden),
            nn.Mish(),
            nn.Linear(hidden, act_dim),
        )

    def forward(self, x, t, s):
        return self.mid(th.cat([x, self.time_mlp(t), s], -1))


def ln_critic(in_dim, hidden=256):
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.LayerNorm(hidden),
        nn.Tanh(),
        nn.Linear(hidden, hidden),
        nn.LayerNorm(hidden),
        nn.Mish(),
        nn.Linear(hidden, hidden),
        nn.LayerNorm(hidden),
        nn.Mish(),
        nn.Linear(hidden, 1),
    )


class PlainDQS:
    def __init__(self, data: OfflineData, variant: str, device: th.device, batch_size: int = 256, T: int = 5):
        obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
        self.variant, self.batch_size, self.T, self.device = variant, batch_size, T, device
        self.obs = th.as_tensor(data.observations, device=device)
        self.next_obs = th.as_tensor(data.next_observations, device=device)
        self.act = th.as_tensor(data.scaled_actions(), device=device)
        self.rew = th.as_tensor(data.rewards, device=device)[:, None]
        self.done = th.as_tensor(data.terminations, device=device).float()[:, None]
        mean, std = th.as_tensor(data.obs_mean, device=device), th.as_tensor(data.obs_std, device=device)
        self.normalize = lambda o: (o - mean) / std
        alpha, sigma = make_schedule("cosine", T)
        self.alpha, self.sigma = alpha.to(device), sigma.to(device)
        a_prev = th.cat([th.ones(1, device=device), self.alpha[:-1]])
        s_prev = th.cat([th.zeros(1, device=device), self.sigma[:-1]])
        a_step, var = self.alpha / a_prev, self.sigma**2 - (self.alpha / a_prev) ** 2 * s_prev**2
        self.c0, self.ct = a_prev * var / self.sigma**2, a_step * s_prev**2 / self.sigma**2
        self.std = (var * s_prev**2 / self.sigma**2).sqrt()
        self.actor = Denoiser(obs_dim, act_dim).to(device)
        self.ema = copy.deepcopy(self.actor).requires_grad_(False)
        self.q1, self.q2 = ln_critic(obs_dim + act_dim).to(device), ln_critic(obs_dim + act_dim).to(device)
        self.q1_t, self.q2_t = (
            copy.deepcopy(self.q1).requires_grad_(False),
            copy.deepcopy(self.q2).requires_grad_(False),
        )
        self.actor_opt = th.optim.AdamW(self.actor.parameters(), lr=3e-4, weight_decay=0.01)
        self.critic_opt = th.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=3e-4)
        self.step_count = 0

    def p_sample(self, model, x, s, t_from, t_to=0):
        for t in range(t_from, t_to - 1, -1):
            tt = th.full((x.shape[0],), t, device=self.device, dtype=th.long)
            eps = model(x, tt, s)
            x0 = ((x - self.sigma[t] * eps) / self.alpha[t]).clamp(-1, 1)
            x = self.c0[t] * x0 + self.ct[t] * x
            if t > 0:
                x = x + self.std[t] * th.randn_like(x)
        return x.clamp(-1, 1)

    def train_step(self):
        idx = th.randint(len(self.obs), (self.batch_size,), device=self.device)
        s, s2 = self.normalize(self.obs[idx]), self.normalize(self.next_obs[idx])
        a, r, d = self.act[idx], self.rew[idx], self.done[idx]
        if self.variant != "none":
            with th.no_grad():
                a2 = self.p_sample(self.ema, th.randn_like(a), s2, self.T - 1)
                sa2 = th.cat([s2, a2], -1)
                y = r + (1 - d) * 0.99 * th.min(self.q1_t(sa2), self.q2_t(sa2))
            sa = th.cat([s, a], -1)
            critic_loss = F.mse_loss(self.q1(sa), y) + F.mse_loss(self.q2(sa), y)
            self.critic_opt.zero_grad()
            critic_loss.backward()
            nn.utils.clip_grad_norm_([*self.q1.parameters(), *self.q2.parameters()], 9.0)
            self.critic_opt.step()
        t = th.randint(self.T, (a.shape[0],), device=self.device)
        eps = th.randn_like(a)
        bc_loss = F.mse_loss(self.actor(self.alpha[t, None] * a + self.sigma[t, None] * eps, t, s), eps)
        loss = bc_loss
        if self.variant != "none":
            if self.variant == "full":
                x0 = self.p_sample(self.actor, th.randn_like(a), s, self.T - 1)
            else:
                n = int(0.4 * self.T)
                x_n = self.alpha[n] * a + self.sigma[n] * th.randn_like(a)
                # late: n steps n -> .. -> 1 -> level 0, which the cosine schedule makes the clean
                # action (sigma_0 = 0.0064); as published: one step labelled n - 1.
                last = {"late": 1, "late+final": 0}.get(self.variant, n - 1)
                first = n - 1 if self.variant == "late_as_published" else n
                x0 = self.p_sample(self.actor, x_n, s, first, last)
            sx = th.cat([s, x0], -1)
            q1, q2 = self.q1(sx), self.q2(sx)
            loss = bc_loss - q1.mean() / q2.abs().mean().detach()
        self.actor_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), 9.0)
        self.actor_opt.step()
        if self.step_count % 5 == 0:
            th._foreach_lerp_(list(self.ema.parameters()), list(self.actor.parameters()), 0.005)
        if self.variant != "none":
            for net, target in ((self.q1, self.q1_t), (self.q2, self.q2_t)):
                th._foreach_lerp_(list(target.parameters()), list(net.parameters()), 0.005)
        self.step_count += 1


def sync(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize()


def time_plain(plain: PlainDQS, steps: int) -> float:
    sync(plain.device)
    start = time.perf_counter()
    for _ in range(steps):
        plain.train_step()
    sync(plain.device)
    return steps / (time.perf_counter() - start)


def time_ours(model: DQS, steps: int) -> float:
    model.learn(steps, reset_num_timesteps=False, log_interval=steps)
    return model.offline_stats["gradient_steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--steps", type=int, default=100, help="gradient steps per timed round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--obs-dim", type=int, default=11)
    parser.add_argument("--act-dim", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=256)
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    device = th.device(
        "cuda" if args.device == "auto" and th.cuda.is_available() else args.device.replace("auto", "cpu")
    )
    data, env = synthetic_data(args.obs_dim, args.act_dim)
    rows = []
    for variant in args.variants:
        th.manual_seed(0)
        model = DQS(
            "DiffusionPolicy",
            env,
            dataset=data,
            q_guidance="late" if variant == "late+final" else variant,
            late_final_step=True if variant == "late+final" else None,
            batch_size=args.batch_size,
            n_action_candidates=1 if variant == "none" else 50,
            device=device,
            seed=0,
        )
        plain = PlainDQS(data, variant, device, args.batch_size)
        model.learn(args.warmup, log_interval=args.warmup)
        for _ in range(args.warmup):
            plain.train_step()
        ours_best = plain_best = 0.0
        for _ in range(args.rounds):
            ours_best = max(ours_best, time_ours(model, args.steps))
            plain_best = max(plain_best, time_plain(plain, args.steps))
        rows.append((variant, ours_best, plain_best))

    where = (
        th.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"{platform.processor() or 'CPU'}, {args.threads} torch threads"
    )
    print(
        f"\nGradient steps/s, batch {args.batch_size}, obs {args.obs_dim}, act {args.act_dim}, T = 5, "
        f"denoiser and critics 3 x 256; {where}; best of {args.rounds} rounds of {args.steps} steps.\n"
    )
    print(
        "| q_guidance | DQS (ours) steps/s | plain PyTorch steps/s | ours / plain | denoiser calls per step (with grad) |"
    )
    print("|---|---:|---:|---:|---|")
    for variant, ours, plain_rate in rows:
        print(f"| {variant} | {ours:.1f} | {plain_rate:.1f} | {ours / plain_rate:.2f} | {CALLS[variant]} |")


if __name__ == "__main__":
    main()
