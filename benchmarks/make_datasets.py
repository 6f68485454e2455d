"""Record the two extra benchmark datasets with ``sb3_latent.collect`` (beside the bundled one).

    python benchmarks/make_datasets.py --workdir /tmp/sb3_latent_bench   # prints the MINARI_DATASETS_PATH to use

- ``bench/hopper/medium-v0``: Hopper-v5, 50k steps of one SAC policy after 60k env steps of
  training (30k deterministic + 10% Gaussian noise, 20k stochastic) — a "medium" dataset.
- ``bench/halfcheetah/mixed-v0``: HalfCheetah-v5, 40k steps, medium-replay-like: 5k uniform
  random, then one SAC run checkpointed at 10k..40k env steps (stochastic early, noisy late).

SAC behaviour policies are trained first when their checkpoints are missing (Hopper: the same
run as the bundled dataset's; ~12 min and ~8 min on one core). Reference scores: ``ref_min_score``
measured from a random policy (100 episodes), ``ref_max_score`` D4RL's expert reference for the
env (Hopper 3234.3, HalfCheetah 12135.0), so scores read like D4RL's but are not comparable to them.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

D4RL_REF_MAX = {"Hopper-v5": 3234.3, "HalfCheetah-v5": 12135.0}


def train_sac(env_id: str, ckpt_dir: Path, prefix: str, steps: int, every: int = 10_000) -> None:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CheckpointCallback

    if (ckpt_dir / f"{prefix}_{steps}_steps.zip").exists():
        return
    torch.set_num_threads(1)
    model = SAC("MlpPolicy", env_id, seed=0, learning_starts=5_000, device="cpu")
    model.learn(steps, callback=CheckpointCallback(every, str(ckpt_dir), name_prefix=prefix))


def describe(dataset_id: str, policies: list) -> None:
    """Print the dataset's normalized scores: overall, per behaviour policy (by where episodes start)."""
    from sb3_latent.data import load

    data = load(dataset_id)
    scores = data.normalized_score(data.episode_returns())
    print(
        f"{dataset_id}: {len(data)} transitions, {data.n_episodes} episodes, ref scores "
        f"{data.ref_min_score:.1f} / {data.ref_max_score:.1f}; normalized score mean {scores.mean():.1f}, "
        f"best episode {scores.max():.1f}"
    )
    owner = np.searchsorted(np.cumsum([p.n_steps for p in policies]), data.episode_starts, side="right")
    for i, policy in enumerate(policies):
        mine = scores[owner == i]
        if len(mine):
            print(f"  {Path(policy.name).name} ({policy.n_steps} steps): {len(mine)} episodes, mean {mine.mean():.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/sb3_latent_bench"))
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(args.workdir / "minari")

    from sb3_latent.collect import BehaviourPolicy, collect

    hopper_ckpt, cheetah_ckpt = args.workdir / "hopper_sac", args.workdir / "halfcheetah_sac"
    train_sac("Hopper-v5", hopper_ckpt, "sac_hopper", 60_000)
    train_sac("HalfCheetah-v5", cheetah_ckpt, "sac_halfcheetah", 40_000)

    sac = lambda d, p, s, n, **kw: BehaviourPolicy.sb3(d / f"{p}_{s}_steps.zip", n, algo="sac", **kw)  # noqa: E731
    hopper = [
        sac(hopper_ckpt, "sac_hopper", 60_000, 30_000, noise_std=0.1),
        sac(hopper_ckpt, "sac_hopper", 60_000, 20_000, deterministic=False),
    ]
    collect("Hopper-v5", "bench/hopper/medium-v0", hopper, seed=1, ref_max_score=D4RL_REF_MAX["Hopper-v5"],
            author="sb3-latent", overwrite=True)  # fmt: skip
    cheetah = [
        BehaviourPolicy.random(5_000),
        sac(cheetah_ckpt, "sac_halfcheetah", 10_000, 8_000, deterministic=False),
        sac(cheetah_ckpt, "sac_halfcheetah", 20_000, 9_000, deterministic=False),
        sac(cheetah_ckpt, "sac_halfcheetah", 30_000, 9_000, noise_std=0.1),
        sac(cheetah_ckpt, "sac_halfcheetah", 40_000, 9_000, noise_std=0.1),
    ]
    collect("HalfCheetah-v5", "bench/halfcheetah/mixed-v0", cheetah, seed=2,
            ref_max_score=D4RL_REF_MAX["HalfCheetah-v5"], author="sb3-latent", overwrite=True)  # fmt: skip
    describe("bench/hopper/medium-v0", hopper)
    describe("bench/halfcheetah/mixed-v0", cheetah)
    print(f"export MINARI_DATASETS_PATH={args.workdir / 'minari'}")


if __name__ == "__main__":
    main()
