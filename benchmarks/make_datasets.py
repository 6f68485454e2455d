"""Record benchmark datasets with ``sb3_latent.collect``: two extra ones, or a D4RL-style Walker2d suite.

    python benchmarks/make_datasets.py --workdir /tmp/sb3_latent_bench                    # the two extra datasets
    python benchmarks/make_datasets.py --suite walker2d --workdir /tmp/sb3_latent_bench   # the Walker2d suite

Both print the MINARI_DATASETS_PATH to use (``WORKDIR/minari``).

``--suite bench`` (the default):

- ``bench/hopper/medium-v0``: Hopper-v5, 50k steps of one SAC policy after 60k env steps of
  training (30k deterministic + 10% Gaussian noise, 20k stochastic) — a "medium" dataset.
- ``bench/halfcheetah/mixed-v0``: HalfCheetah-v5, 40k steps, medium-replay-like: 5k uniform
  random, then one SAC run checkpointed at 10k..40k env steps (stochastic early, noisy late).

SAC behaviour policies are trained first when their checkpoints are missing (Hopper: the same
run as the bundled dataset's; ~12 min and ~8 min on one core). Reference scores: ``ref_min_score``
measured from a random policy (100 episodes), ``ref_max_score`` D4RL's expert reference for the
env (Hopper 3234.3, HalfCheetah 12135.0), so scores read like D4RL's but are not comparable to them.

``--suite walker2d``: five Walker2d-v5 datasets made as D4RL made its MuJoCo ones (Fu et al. 2020,
section 5), from one seeded SAC run trained here (SB3 defaults, ``learning_starts`` 10k as
rl-zoo's Walker2d SAC; ``--sac-steps``, default 300k, a checkpoint every ``--ckpt-every``):

- ``bench/walker2d/random-v0``: ``--dataset-steps`` steps of uniform random actions;
- ``bench/walker2d/expert-v0``: rollouts of the expert, the checkpoint with the best mean return
  over ``--select-episodes`` evaluation episodes;
- ``bench/walker2d/medium-v0``: rollouts of the medium policy, the earliest checkpoint (not after
  the expert) whose mean return reaches ``--medium-fraction`` (1/3) of the expert's
  (:func:`select_checkpoints`);
- ``bench/walker2d/medium-replay-v0``: the SAC run's replay buffer up to the medium checkpoint,
  every transition the run collected until then (uniform random ones first, then the learning
  policy's); terminations and time-limit truncations told apart, next observations at episode
  ends the true final ones;
- ``bench/walker2d/medium-expert-v0``: the medium and expert datasets' episodes, concatenated.

Rollouts sample from the SAC policy (``--deterministic`` for its mean action), every episode
reset with its own seed. Reference scores, the same in the five datasets: ``ref_min_score`` the
mean return of uniform random actions, ``ref_max_score`` the expert's (in the rollouts' mode),
each over ``--ref-episodes`` (100) seeded episodes. D4RL records 1M steps per dataset; the
default here is 200k. ``WORKDIR/walker2d_manifest.json`` records the command, seeds, budgets,
every checkpoint's evaluation and SHA-256, the replay buffer's SHA-256, the reference scores and
each dataset's size and normalized score; ``--manifest-out`` copies it (e.g. to
``benchmarks/results/walker2d_suite/manifest.json``). A finished SAC run (``WORKDIR/walker2d_sac``,
with ``run.json``) is reused when its settings match; the datasets are always rewritten.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


def make_bench_datasets(workdir: Path, hopper: bool = True) -> None:
    """``--suite bench``: ``bench/hopper/medium-v0`` and ``bench/halfcheetah/mixed-v0``; ``--suite halfcheetah``
    (``hopper=False``): the HalfCheetah one alone, the one the suite grid uses."""
    from sb3_latent.collect import BehaviourPolicy, collect

    hopper_ckpt, cheetah_ckpt = workdir / "hopper_sac", workdir / "halfcheetah_sac"
    if hopper:
        train_sac("Hopper-v5", hopper_ckpt, "sac_hopper", 60_000)
    train_sac("HalfCheetah-v5", cheetah_ckpt, "sac_halfcheetah", 40_000)

    sac = lambda d, p, s, n, **kw: BehaviourPolicy.sb3(d / f"{p}_{s}_steps.zip", n, algo="sac", **kw)  # noqa: E731
    if hopper:
        hopper_policies = [
            sac(hopper_ckpt, "sac_hopper", 60_000, 30_000, noise_std=0.1),
            sac(hopper_ckpt, "sac_hopper", 60_000, 20_000, deterministic=False),
        ]
        collect("Hopper-v5", "bench/hopper/medium-v0", hopper_policies, seed=1,
                ref_max_score=D4RL_REF_MAX["Hopper-v5"], author="sb3-latent", overwrite=True)  # fmt: skip
    cheetah = [
        BehaviourPolicy.random(5_000),
        sac(cheetah_ckpt, "sac_halfcheetah", 10_000, 8_000, deterministic=False),
        sac(cheetah_ckpt, "sac_halfcheetah", 20_000, 9_000, deterministic=False),
        sac(cheetah_ckpt, "sac_halfcheetah", 30_000, 9_000, noise_std=0.1),
        sac(cheetah_ckpt, "sac_halfcheetah", 40_000, 9_000, noise_std=0.1),
    ]
    collect("HalfCheetah-v5", "bench/halfcheetah/mixed-v0", cheetah, seed=2,
            ref_max_score=D4RL_REF_MAX["HalfCheetah-v5"], author="sb3-latent", overwrite=True)  # fmt: skip
    if hopper:
        describe("bench/hopper/medium-v0", hopper_policies)
    describe("bench/halfcheetah/mixed-v0", cheetah)


# ----------------------------------------------------------------------------------------------
# --suite walker2d: a D4RL-style suite from one SAC run trained here
# ----------------------------------------------------------------------------------------------
#: the five datasets, by their name in the suite's namespace
SUITE_NAMES = ("random", "medium", "medium-replay", "medium-expert", "expert")
#: offsets added to ``--seed``: one range per use, so no two uses share an episode seed
#: (each episode ``i`` of a use is reset with ``seed + offset + i``)
SEED_OFFSETS = {
    "sac": 0,
    "random": 1_000_000,
    "medium": 2_000_000,
    "expert": 3_000_000,
    "select": 4_000_000,
    "ref_random": 5_000_000,
    "ref_expert": 6_000_000,
}
MANIFEST_NAME = "walker2d_manifest.json"
RUN_DIR_NAME = "walker2d_sac"


@dataclass(frozen=True)
class SuiteConfig:
    """Settings of the Walker2d suite (each one a ``--flag`` of the script)."""

    env_id: str = "Walker2d-v5"
    namespace: str = "bench/walker2d"  # dataset ids: f"{namespace}/{name}-v0"
    seed: int = 0  # SAC's seed; the other seeds are seed + SEED_OFFSETS[use]
    sac_steps: int = 300_000  # env steps of the SAC run
    ckpt_every: int = 10_000  # a checkpoint every this many env steps
    learning_starts: int = 10_000  # uniform random steps before SAC learns (rl-zoo's Walker2d value)
    device: str = "cpu"  # SAC's torch device
    dataset_steps: int = 200_000  # steps of the random, medium and expert datasets each
    medium_fraction: float = 1 / 3  # the medium policy reaches this fraction of the expert's return
    select_episodes: int = 10  # evaluation episodes per checkpoint, to pick the expert and medium ones
    ref_episodes: int = 100  # episodes measuring each reference score
    deterministic: bool = False  # roll the SAC policies out with their mean action (default: sampled)

    def dataset_id(self, name: str) -> str:
        return f"{self.namespace}/{name}-v0"

    def seeds(self) -> dict[str, int]:
        return {use: self.seed + offset for use, offset in SEED_OFFSETS.items()}

    def training(self) -> dict[str, Any]:
        """The settings a SAC run depends on (a finished run with the same ones is reused)."""
        return {k: getattr(self, k) for k in ("env_id", "seed", "sac_steps", "ckpt_every", "learning_starts", "device")}


def sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes, as a hex string (the committed suites' hash: ``sb3_latent.data.suites``)."""
    from sb3_latent.data.suites import file_sha256

    return file_sha256(path)


def checkpoint_path(run_dir: Path, step: int) -> Path:
    """Where SB3's ``CheckpointCallback`` (prefix ``sac``) saves the model at env step ``step``."""
    return run_dir / f"sac_{step}_steps.zip"


def replay_buffer_arrays(model: Any) -> dict[str, np.ndarray]:
    """The transitions of an off-policy SB3 model's replay buffer (one env), oldest first.

    Actions in env units; ``terminations`` = ``dones`` without SB3's ``timeouts`` (its
    ``handle_timeout_termination`` records ``TimeLimit.truncated``: truncated and not terminated),
    ``truncations`` = ``timeouts``. ``next_observations`` at an episode's end are the true final
    observations (SB3 stores ``terminal_observation`` there, not the reset one).

    :raises ValueError: for a buffer that wrapped around (older transitions overwritten), several
        envs, or one without ``timeouts``.
    """
    buffer = model.replay_buffer
    if buffer.n_envs != 1 or not buffer.handle_timeout_termination or buffer.optimize_memory_usage:
        raise ValueError("expected a replay buffer of one env with handle_timeout_termination and separate next obs")
    if buffer.full and buffer.pos != 0:
        raise ValueError(f"the replay buffer ({buffer.buffer_size}) wrapped around: its oldest transitions are gone")
    n = buffer.buffer_size if buffer.full else buffer.pos
    dones = buffer.dones[:n, 0].astype(bool)
    timeouts = buffer.timeouts[:n, 0].astype(bool)
    return {
        "observations": buffer.observations[:n, 0].copy(),
        "next_observations": buffer.next_observations[:n, 0].copy(),
        "actions": model.policy.unscale_action(buffer.actions[:n, 0]).astype(np.float32),
        "rewards": buffer.rewards[:n, 0].astype(np.float64),
        "terminations": dones & ~timeouts,
        "truncations": timeouts,
    }


def replay_episodes(arrays: dict[str, np.ndarray], n_steps: int, first_seed: int | None = None) -> Iterator[Any]:
    """The first ``n_steps`` transitions of :func:`replay_buffer_arrays` as Minari ``EpisodeBuffer`` s.

    The last episode is cut at ``n_steps`` when it runs on, and marked truncated (as ``collect``
    cuts its last episode). Only the first episode has a reset seed (``first_seed``, the model's
    seed): SB3's vec env resets unseeded after its first reset.

    :raises ValueError: when a next observation inside an episode is not the following step's
        observation (the buffer is not one sequence of episodes).
    """
    from minari.data_collector import EpisodeBuffer

    n = min(int(n_steps), len(arrays["rewards"]))
    terms, truncs = arrays["terminations"][:n].copy(), arrays["truncations"][:n].copy()
    if n and not (terms[-1] or truncs[-1]):
        truncs[-1] = True
    ends = np.flatnonzero(terms | truncs)
    obs, next_obs = arrays["observations"], arrays["next_observations"]
    start = 0
    for end in ends:
        steps = slice(start, end + 1)
        if not np.array_equal(next_obs[start:end], obs[start + 1 : end + 1]):
            raise ValueError(f"transitions {start}..{end}: a next observation differs from the next step's observation")
        yield EpisodeBuffer(
            seed=first_seed if start == 0 else None,
            observations=np.concatenate([obs[steps], next_obs[end : end + 1]]),
            actions=arrays["actions"][steps],
            rewards=arrays["rewards"][steps],
            terminations=terms[steps],
            truncations=truncs[steps],
        )
        start = end + 1


def episode_returns(env: Any, act: Any, n_episodes: int, seed: int) -> np.ndarray:
    """Undiscounted returns of ``n_episodes`` whole episodes of ``act`` in ``env``, episode ``i`` reset with ``seed + i``."""
    returns = np.zeros(n_episodes)
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            returns[i] += float(reward)
            done = terminated or truncated
    return returns


def evaluate_policy_returns(
    env_id: str, policy: str | Path, n_episodes: int, seed: int, deterministic: bool
) -> np.ndarray:
    """:func:`episode_returns` of ``policy`` (``"random"``: uniform actions; else an SB3 SAC zip), seeded end to end."""
    import gymnasium as gym
    import torch

    from sb3_latent.collect import BehaviourPolicy

    env = gym.make(env_id)
    env.action_space.seed(seed)
    torch.manual_seed(seed)  # a sampling SAC policy draws from torch's RNG
    behaviour = BehaviourPolicy(
        "random" if policy == "random" else str(policy), 0, algo="sac", deterministic=deterministic
    )
    try:
        return episode_returns(env, behaviour.make(env, np.random.default_rng(seed)), n_episodes, seed)
    finally:
        env.close()


def select_checkpoints(returns: dict[int, float], medium_fraction: float = 1 / 3) -> tuple[int, int]:
    """(medium step, expert step) from the checkpoints' mean evaluation returns (by env step).

    The expert is the checkpoint with the highest mean return (the later one of a tie); the
    medium policy the earliest checkpoint, not after the expert, whose mean return reaches
    ``medium_fraction`` of the expert's: D4RL's "early-stopped at about a third of the expert".
    The expert itself qualifies, so both always exist.
    """
    if not returns:
        raise ValueError("no checkpoint to select from")
    best = max(returns.values())
    expert = max(step for step, value in returns.items() if value == best)
    target = min(medium_fraction * best, best)  # a non-positive best return: the expert's own level
    medium = min(step for step, value in returns.items() if step <= expert and value >= target)
    return medium, expert


def train_sac_run(cfg: SuiteConfig, run_dir: Path, progress: bool = True) -> dict[str, Any]:
    """Train the suite's SAC run into ``run_dir`` (checkpoints, ``replay_buffer.npz``, ``run.json``), or reuse it.

    A run whose ``run.json`` records the same :meth:`SuiteConfig.training` settings, with every
    file present, is reused as it is; otherwise its files are removed and it is trained again
    from the start. The replay buffer holds every transition (``buffer_size = sac_steps``).

    :return: ``run.json``'s content: the settings, wall time and env steps per second.
    """
    info_path = run_dir / "run.json"
    steps = list(range(cfg.ckpt_every, cfg.sac_steps + 1, cfg.ckpt_every))
    if info_path.exists():
        info = json.loads(info_path.read_text())
        files = [checkpoint_path(run_dir, s) for s in steps] + [run_dir / "replay_buffer.npz"]
        if info.get("training") == cfg.training() and all(f.exists() for f in files):
            print(f"reusing the SAC run in {run_dir} ({info['steps_per_s']:.1f} env steps/s when trained)")
            return info
    if run_dir.exists():
        for old in [
            *run_dir.glob("sac_*_steps.zip"),
            run_dir / "replay_buffer.npz",
            info_path,
            run_dir / "checkpoint_returns.json",
        ]:
            old.unlink(missing_ok=True)
    import stable_baselines3
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CheckpointCallback

    from sb3_latent.atomic import atomic_path, atomic_write_text

    torch.set_num_threads(1)
    model = SAC(
        "MlpPolicy",
        cfg.env_id,
        seed=cfg.seed,
        learning_starts=cfg.learning_starts,
        buffer_size=cfg.sac_steps,
        device=cfg.device,
    )
    started = time.perf_counter()
    model.learn(
        cfg.sac_steps,
        callback=CheckpointCallback(cfg.ckpt_every, str(run_dir), name_prefix="sac"),
        progress_bar=progress,
    )
    wall = time.perf_counter() - started
    with atomic_path(run_dir / "replay_buffer.npz") as tmp, open(tmp, "wb") as f:
        np.savez(f, **replay_buffer_arrays(model))
    info = {
        "training": cfg.training(),
        "wall_s": round(wall, 1),
        "steps_per_s": round(cfg.sac_steps / wall, 2),
        "torch_threads": torch.get_num_threads(),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
    }
    atomic_write_text(info_path, json.dumps(info, indent=2))
    return info


def evaluate_checkpoints(cfg: SuiteConfig, run_dir: Path) -> list[dict[str, Any]]:
    """Mean return of every checkpoint over ``select_episodes`` seeded episodes, with its SHA-256.

    Cached in ``run_dir/checkpoint_returns.json`` (reused for a checkpoint with the same hash and settings).
    """
    from sb3_latent.atomic import atomic_write_text

    cache_path = run_dir / "checkpoint_returns.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    seed = cfg.seeds()["select"]
    rows = []
    for step in range(cfg.ckpt_every, cfg.sac_steps + 1, cfg.ckpt_every):
        path = checkpoint_path(run_dir, step)
        row = {
            "step": step,
            "sha256": sha256(path),
            "episodes": cfg.select_episodes,
            "seed": seed,
            "deterministic": cfg.deterministic,
        }
        cached = cache.get(str(step), {})
        if all(cached.get(k) == v for k, v in row.items()):
            row = cached
        else:
            returns = evaluate_policy_returns(cfg.env_id, path, cfg.select_episodes, seed, cfg.deterministic)
            row.update(mean_return=float(returns.mean()), std_return=float(returns.std()))
            cache[str(step)] = row
            atomic_write_text(cache_path, json.dumps(cache, indent=2))
        print(f"  checkpoint {step:>7d}: mean return {row['mean_return']:8.1f} over {cfg.select_episodes} episodes")
        rows.append(row)
    return rows


def write_episodes(
    dataset_id: str,
    env_id: str,
    episodes: Iterable[Any],
    ref_scores: dict[str, Any],
    description: str,
    algorithm_name: str,
) -> Any:
    """Write Minari ``EpisodeBuffer`` s as the dataset ``dataset_id`` recorded on ``env_id`` (replacing one).

    The files and metadata ``sb3_latent.collect`` writes (same writer, same env spec), with the
    given reference scores; the episodes are renumbered from 0.
    """
    import gymnasium as gym

    from sb3_latent.recording import DatasetWriter, dataset_metadata

    spec = gym.spec(env_id)
    env = gym.make(env_id)
    metadata = dataset_metadata(
        dataset_id,
        spec,
        spec,
        measure_ref_scores=False,
        algorithm_name=algorithm_name,
        author="sb3-latent",
        description=description,
    )
    writer = DatasetWriter(dataset_id, spec, env.observation_space, env.action_space, metadata, overwrite=True)
    env.close()
    try:
        for episode in episodes:
            writer.add(dataclasses.replace(episode, id=writer.n_episodes))
        return writer.commit(ref_scores)
    except BaseException:
        writer.discard()
        raise


def stored_episodes(dataset_id: str) -> Iterator[Any]:
    """The episodes of a local Minari dataset as ``EpisodeBuffer`` s, with their reset seeds, one at a time."""
    import h5py
    from minari.data_collector import EpisodeBuffer

    from sb3_latent.data import open_minari

    dataset = open_minari(dataset_id)
    with h5py.File(Path(dataset.storage.data_path) / "main_data.hdf5", "r") as f:
        seeds = [f[f"episode_{i}"].attrs.get("seed") for i in dataset.episode_indices]
    for episode, seed in zip(dataset.storage.get_episodes(dataset.episode_indices), seeds, strict=True):
        yield EpisodeBuffer(
            seed=None if seed is None else int(seed),
            observations=episode["observations"],
            actions=episode["actions"],
            rewards=episode["rewards"],
            terminations=episode["terminations"],
            truncations=episode["truncations"],
        )


def dataset_summary(dataset_id: str) -> dict[str, Any]:
    """Size, ends and scores of a dataset, read back with ``sb3_latent.data.load``.

    ``normalized_score``: the mean over its episodes of each episode's normalized return (the
    last, cut episode of a rollout dataset included).
    """
    from sb3_latent.data import load

    data = load(dataset_id)
    returns = data.episode_returns()
    return {
        "transitions": len(data),
        "episodes": data.n_episodes,
        "terminations": int(data.terminations.sum()),
        "truncations": int(data.truncations.sum()),
        "mean_return": round(float(returns.mean()), 2),
        "normalized_score": round(float(data.normalized_score(returns).mean()), 2),
    }


def build_walker2d_suite(cfg: SuiteConfig, workdir: Path, command: str, progress: bool = True) -> dict[str, Any]:
    """Train (or reuse) the SAC run, pick the checkpoints, measure the references, write the five datasets.

    Datasets go to the current ``MINARI_DATASETS_PATH``; the manifest to ``workdir/walker2d_manifest.json``.

    :return: the manifest.
    """
    import gymnasium
    import minari
    import torch

    from sb3_latent.atomic import atomic_write_text
    from sb3_latent.collect import BehaviourPolicy, collect

    started = time.perf_counter()
    run_dir = workdir / RUN_DIR_NAME
    seeds = cfg.seeds()
    print(f"SAC on {cfg.env_id}: {cfg.sac_steps} env steps, a checkpoint every {cfg.ckpt_every}, seed {cfg.seed}")
    run = train_sac_run(cfg, run_dir, progress)
    print(f"evaluating {cfg.sac_steps // cfg.ckpt_every} checkpoints")
    checkpoints = evaluate_checkpoints(cfg, run_dir)
    medium_step, expert_step = select_checkpoints(
        {row["step"]: row["mean_return"] for row in checkpoints}, cfg.medium_fraction
    )
    by_step = {row["step"]: row for row in checkpoints}
    medium_zip, expert_zip = checkpoint_path(run_dir, medium_step), checkpoint_path(run_dir, expert_step)

    random_returns = evaluate_policy_returns(cfg.env_id, "random", cfg.ref_episodes, seeds["ref_random"], False)
    expert_returns = evaluate_policy_returns(
        cfg.env_id, expert_zip, cfg.ref_episodes, seeds["ref_expert"], cfg.deterministic
    )
    ref_min, ref_max = float(random_returns.mean()), float(expert_returns.mean())
    refs = {"ref_min_score": ref_min, "ref_max_score": ref_max, "num_episodes_average_score": cfg.ref_episodes}
    print(f"reference scores over {cfg.ref_episodes} episodes: random {ref_min:.1f}, expert {ref_max:.1f}")

    mode = "mean actions" if cfg.deterministic else "sampled actions"
    origin = (
        f"SAC on {cfg.env_id}, seed {cfg.seed}, {cfg.sac_steps} env steps (benchmarks/make_datasets.py "
        f"--suite walker2d)"
    )
    ref_text = (
        f"ref_min_score: uniform random actions, ref_max_score: the expert ({mode}), {cfg.ref_episodes} episodes each."
    )
    medium_text = f"the checkpoint at {medium_step} env steps ({mode})"
    expert_text = f"the checkpoint at {expert_step} env steps ({mode})"
    sac = lambda path: BehaviourPolicy.sb3(path, cfg.dataset_steps, algo="sac", deterministic=cfg.deterministic)  # noqa: E731
    rollouts = {
        "random": ([BehaviourPolicy.random(cfg.dataset_steps)], "uniform random actions"),
        "medium": ([sac(medium_zip)], f"the medium policy of {origin}: {medium_text}"),
        "expert": ([sac(expert_zip)], f"the expert policy of {origin}: {expert_text}"),
    }
    for name, (policies, what) in rollouts.items():
        torch.manual_seed(seeds[name])  # a sampling SAC policy draws from torch's RNG
        collect(
            cfg.env_id,
            cfg.dataset_id(name),
            policies,
            seed=seeds[name],
            ref_min_score=ref_min,
            ref_max_score=ref_max,
            ref_episodes=cfg.ref_episodes,
            author="sb3-latent",
            overwrite=True,
            progress_bar=progress,
            description=f"{cfg.env_id}, {cfg.dataset_steps} steps of {what}. {ref_text}",
        )

    arrays = dict(np.load(run_dir / "replay_buffer.npz"))
    write_episodes(
        cfg.dataset_id("medium-replay"),
        cfg.env_id,
        replay_episodes(arrays, medium_step, cfg.seed),
        refs,
        f"{cfg.env_id}: the replay buffer of {origin} up to its medium checkpoint ({medium_step} transitions: "
        f"{cfg.learning_starts} uniform random, then the learning policy's). {ref_text}",
        f"SAC replay buffer (first {medium_step} env steps)",
    )
    both = (cfg.dataset_id("medium"), cfg.dataset_id("expert"))
    write_episodes(
        cfg.dataset_id("medium-expert"),
        cfg.env_id,
        (ep for d in both for ep in stored_episodes(d)),
        refs,
        f"{cfg.env_id}: the episodes of {both[0]} ({medium_text}) then those of {both[1]} ({expert_text}). {ref_text}",
        "sb3-latent: medium + expert datasets concatenated",
    )

    datasets = {cfg.dataset_id(name): dataset_summary(cfg.dataset_id(name)) for name in SUITE_NAMES}
    replay_path = run_dir / "replay_buffer.npz"
    manifest = {
        "command": command,
        "config": dataclasses.asdict(cfg),
        "seeds": seeds,
        "sac": {
            **run,
            "checkpoints": checkpoints,
            "replay_buffer": {
                "path": str(replay_path),
                "sha256": sha256(replay_path),
                "transitions": len(arrays["rewards"]),
            },
            "selection_rule": (
                "expert: the checkpoint with the highest mean return over select_episodes episodes; medium: the "
                "earliest checkpoint not after the expert whose mean return >= medium_fraction x the expert's"
            ),
        },
        "medium": {
            "step": medium_step,
            "path": str(medium_zip),
            "sha256": by_step[medium_step]["sha256"],
            "mean_return": by_step[medium_step]["mean_return"],
            "fraction_of_expert": round(by_step[medium_step]["mean_return"] / by_step[expert_step]["mean_return"], 3)
            if by_step[expert_step]["mean_return"]
            else None,
        },
        "expert": {
            "step": expert_step,
            "path": str(expert_zip),
            "sha256": by_step[expert_step]["sha256"],
            "mean_return": by_step[expert_step]["mean_return"],
        },
        "reference_scores": {
            "ref_min_score": ref_min,
            "ref_max_score": ref_max,
            "episodes": cfg.ref_episodes,
            "random_std": float(random_returns.std()),
            "expert_std": float(expert_returns.std()),
            "random_seed": seeds["ref_random"],
            "expert_seed": seeds["ref_expert"],
            "expert_deterministic": cfg.deterministic,
        },
        "datasets": datasets,
        "minari_datasets_path": os.environ.get("MINARI_DATASETS_PATH"),
        "versions": {
            "gymnasium": gymnasium.__version__,
            "minari": minari.__version__,
            "torch": torch.__version__,
            "mujoco": _version("mujoco"),
        },
        "wall_s": round(time.perf_counter() - started, 1),
    }
    atomic_write_text(workdir / MANIFEST_NAME, json.dumps(manifest, indent=2))
    return manifest


def _version(package: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return None


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    defaults = SuiteConfig()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--suite",
        choices=("bench", "halfcheetah", "walker2d"),
        default="bench",
        help="bench: the two extra datasets (default); halfcheetah: its HalfCheetah one alone; walker2d: the "
        "D4RL-style Walker2d suite",
    )
    parser.add_argument(
        "--workdir",
        type=Path,
        default=Path("/tmp/sb3_latent_bench"),
        help="datasets in WORKDIR/minari, SAC runs and the manifest beside them",
    )
    suite = parser.add_argument_group("--suite walker2d")
    suite.add_argument("--seed", type=int, default=defaults.seed, help="SAC's seed (the other seeds derive from it)")
    suite.add_argument("--sac-steps", type=int, default=defaults.sac_steps, help="env steps of the SAC run")
    suite.add_argument("--ckpt-every", type=int, default=defaults.ckpt_every, help="a checkpoint every N env steps")
    suite.add_argument("--learning-starts", type=int, default=defaults.learning_starts)
    suite.add_argument("--device", default=defaults.device, help="SAC's torch device")
    suite.add_argument(
        "--dataset-steps",
        type=int,
        default=defaults.dataset_steps,
        help="steps of the random, medium and expert datasets each (D4RL: 1M)",
    )
    suite.add_argument("--medium-fraction", type=float, default=defaults.medium_fraction)
    suite.add_argument(
        "--select-episodes", type=int, default=defaults.select_episodes, help="evaluation episodes per checkpoint"
    )
    suite.add_argument(
        "--ref-episodes", type=int, default=defaults.ref_episodes, help="episodes measuring each reference score"
    )
    suite.add_argument("--deterministic", action="store_true", help="SAC policies act with their mean action")
    suite.add_argument("--manifest-out", type=Path, default=None, help="also copy the manifest here")
    suite.add_argument("--no-progress", action="store_true", help="no progress bars or checkpoint messages")
    args = parser.parse_args(argv)
    if args.suite == "walker2d":
        if min(args.sac_steps, args.ckpt_every, args.dataset_steps, args.select_episodes, args.ref_episodes) < 1:
            parser.error("--sac-steps, --ckpt-every, --dataset-steps, --select-episodes, --ref-episodes must be >= 1")
        if args.sac_steps % args.ckpt_every:
            parser.error(f"--sac-steps {args.sac_steps} must be a multiple of --ckpt-every {args.ckpt_every}")
        if not 0 <= args.learning_starts < args.sac_steps:
            parser.error("--learning-starts must be >= 0 and below --sac-steps")
        if not 0 < args.medium_fraction < 1:
            parser.error("--medium-fraction must lie in (0, 1)")
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any] | None:
    args = parse_args(argv)
    os.environ["MINARI_DATASETS_PATH"] = str(args.workdir / "minari")
    if args.suite in ("bench", "halfcheetah"):
        make_bench_datasets(args.workdir, hopper=args.suite == "bench")
        print(f"export MINARI_DATASETS_PATH={args.workdir / 'minari'}")
        return None
    cfg = SuiteConfig(
        seed=args.seed,
        sac_steps=args.sac_steps,
        ckpt_every=args.ckpt_every,
        learning_starts=args.learning_starts,
        device=args.device,
        dataset_steps=args.dataset_steps,
        medium_fraction=args.medium_fraction,
        select_episodes=args.select_episodes,
        ref_episodes=args.ref_episodes,
        deterministic=args.deterministic,
    )
    words = sys.argv[1:] if argv is None else list(argv)
    command = shlex.join(["python", "benchmarks/make_datasets.py", *words])
    manifest = build_walker2d_suite(cfg, args.workdir, command, progress=not args.no_progress)
    text = json.dumps(manifest, indent=2)
    print(text)
    if args.manifest_out is not None:
        args.manifest_out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.workdir / MANIFEST_NAME, args.manifest_out)
    for dataset_id, row in manifest["datasets"].items():
        print(
            f"{dataset_id}: {row['transitions']} transitions, {row['episodes']} episodes, "
            f"normalized score {row['normalized_score']:.1f}"
        )
    print(f"export MINARI_DATASETS_PATH={args.workdir / 'minari'}")
    return manifest


if __name__ == "__main__":
    main()
