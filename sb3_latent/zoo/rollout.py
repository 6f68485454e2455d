"""``sb3-latent enjoy`` as a Python function: a run folder's agent rolled out in its env.

By default ``enjoy`` replays the episodes of the evaluation that scored the loaded model. Training
(and fine-tuning) evaluates in one env whose first reset is seeded ``seed + 10_000``, used for every
evaluation in turn (SB3's ``evaluate_policy``: one reset, then one per finished episode), so the
k-th evaluation's episodes start after ``k * (eval_episodes + 1)`` resets. ``enjoy`` seeds its env
alike and makes those resets first; acting deterministically, the final model then scores
``summary.json``'s ``final_return`` and ``--load-best`` its ``best_return``. This holds for envs
whose randomness is drawn at reset (MuJoCo, classic control); an env that draws random numbers
while it steps gives other episodes. ``seed=`` rolls out fresh episodes instead.

Fine-tuning runs (``LOG_DIR/finetune-ALGO/``) open like training runs. SB3's online loop evaluates at
a step before that step's gradient update, so there the checkpoint of the final step is the policy
``final_return`` scored; ``final_model.zip`` has one update more.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_latent.evaluation import EvalResult, ScoreFn, monitored
from sb3_latent.registration import register_env_packages, resolve_env_id
from sb3_latent.zoo.config import ConfigError
from sb3_latent.zoo.runs import (
    EVALUATIONS,
    FINETUNE_PREFIX,
    SUMMARY_FILE,
    algo_folder,
    best_model_path,
    checkpoint_model_path,
    load_run,
    model_path,
    read_yaml,
    run_folder,
    run_ids,
)

#: training's evaluation env is seeded with the run's seed plus this (zoo/training.py, finetune/run.py)
EVAL_SEED_OFFSET = 10_000


def register_run_envs(run_dir: Path, gym_packages: Sequence[str] = ()) -> None:
    """Register the envs a run's env id needs: ``gym_packages``, the run's saved ``gym_packages``
    (``args.yml``), and its ``--env`` (module prefix, gymnasium-robotics); see :mod:`sb3_latent.registration`."""
    saved = read_yaml(run_dir / "args.yml") if (run_dir / "args.yml").is_file() else {}
    register_env_packages([*gym_packages, *(saved.get("gym_packages") or [])])
    if saved.get("env"):
        resolve_env_id(str(saved["env"]))


@dataclass(frozen=True)
class Seeding:
    """How the episodes are seeded: the first reset's seed, the resets made before the first episode."""

    seed: int
    skipped_resets: int = 0
    #: the step of the run's evaluation these episodes replay; None: fresh episodes
    replays_step: int | None = None

    def __str__(self) -> str:
        if self.replays_step is None:
            return f"env seeded {self.seed}"
        after = f", after the {self.skipped_resets} resets of the evaluations before it" if self.skipped_resets else ""
        return f"the episodes of the run's evaluation at step {self.replays_step}: env seeded {self.seed}{after}"


def evaluation_seeding(run_dir: Path, seed: int, eval_episodes: int, step: int) -> Seeding:
    """The seeding that replays the run's evaluation at ``step``; without one there, fresh episodes seeded as training's.

    :param seed: the run's seed (``args.yml``); :param eval_episodes: the run's episodes per evaluation.
    """
    timesteps: list[int] = []
    if (run_dir / EVALUATIONS).is_file():
        with np.load(run_dir / EVALUATIONS) as ev:
            timesteps = [int(t) for t in ev["timesteps"]]
    if step not in timesteps:
        return Seeding(seed + EVAL_SEED_OFFSET)
    summary = json.loads((run_dir / SUMMARY_FILE).read_text()) if (run_dir / SUMMARY_FILE).is_file() else {}
    # a resumed run seeded a new evaluation env when it resumed (summary.json's resumed_from)
    resumed_from = summary.get("resumed_from")
    start = int(resumed_from) if resumed_from is not None and step > resumed_from else -1
    earlier = sum(1 for t in timesteps if start < t < step)
    return Seeding(seed + EVAL_SEED_OFFSET, earlier * (eval_episodes + 1), step)


def play(
    model: Any,
    env: gym.Env,
    n_episodes: int,
    deterministic: bool = True,
    score_fn: ScoreFn | None = None,
    seeding: Seeding | None = None,
    raw_env: gym.Env | None = None,
) -> EvalResult:
    """Exactly ``n_episodes`` episodes in one unvectorised env, returns and lengths as training's evaluation has them.

    Returns are the Monitor's, as ``evaluate_policy`` reads them; unlike it nothing is reset after
    the last episode, so a ``RecordVideo`` wrapper records exactly these episodes.

    :param raw_env: the env below ``env``'s wrappers (video, the algorithm's), where the skipped resets
        happen, so that no wrapper sees them (default: ``env``).
    """
    seeding = seeding or Seeding(0)
    first_seed: int | None = seeding.seed
    below = env if raw_env is None else raw_env
    for i in range(seeding.skipped_resets):
        below.reset(seed=seeding.seed if i == 0 else None)
        first_seed = None
    monitor = monitored(env)
    assert isinstance(monitor, gym.Env)
    returns, lengths = [], []
    for episode in range(n_episodes):
        obs, _ = monitor.reset(seed=first_seed if episode == 0 else None)
        done, info = False, {}
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, _, terminated, truncated, info = monitor.step(action)
            done = terminated or truncated
        returns.append(float(info["episode"]["r"]))
        lengths.append(int(info["episode"]["l"]))
    returns_arr = np.asarray(returns, dtype=np.float64)
    scores = None if score_fn is None else np.asarray(score_fn(returns_arr))
    return EvalResult(returns_arr, np.asarray(lengths), scores)


def _run_dir(algo: str, dataset: str, log_folder: str, exp_id: int) -> Path:
    folder = algo_folder(algo)
    if folder.startswith(FINETUNE_PREFIX) and not run_ids(log_folder, folder, dataset):
        raise ConfigError(
            f"No fine-tuning run of {folder.removeprefix(FINETUNE_PREFIX)} on {dataset} in {Path(log_folder) / folder}/: "
            "fine-tune one with `sb3-latent finetune --run RUN_DIR --n-timesteps N`."
        )
    return run_folder(log_folder, folder, dataset, exp_id)


def _model_file(run_dir: Path, load_best: bool, load_checkpoint: int | None, load_last_checkpoint: bool) -> Path:
    chosen = [flag for flag, on in (("--load-best", load_best), ("--load-checkpoint", load_checkpoint is not None),
                                    ("--load-last-checkpoint", load_last_checkpoint)) if on]  # fmt: skip
    if len(chosen) > 1:
        raise ConfigError(f"{' and '.join(chosen)}: give one model to load.")
    if load_best:
        return best_model_path(run_dir)
    if load_checkpoint is not None or load_last_checkpoint:
        return checkpoint_model_path(run_dir, load_checkpoint)
    return model_path(run_dir)


def enjoy(
    algo: str,
    dataset: str,
    log_folder: str = "logs",
    exp_id: int = 0,
    n_episodes: int | None = None,
    deterministic: bool = True,
    render: bool = False,
    record_video: str | None = None,
    device: str = "auto",
    gym_packages: Sequence[str] = (),
    load_best: bool = False,
    load_checkpoint: int | None = None,
    load_last_checkpoint: bool = False,
    seed: int | None = None,
) -> EvalResult:
    """Roll out a trained agent in its env; print the returns and the normalized score; return an EvalResult.

    :param algo: the algorithm, or ``finetune-ALGO`` for a fine-tuning run of it (``LOG_DIR/finetune-ALGO/``).
    :param n_episodes: episodes to roll out (default: the run's episodes per evaluation).
    :param deterministic: act deterministically, as training evaluates (False: sample, ``--stochastic``).
    :param load_best: the run's ``best_model.zip`` instead of its final model.
    :param load_checkpoint: the run's checkpoint at this step instead (``checkpoints/rl_model_<N>_steps.zip``).
    :param load_last_checkpoint: its latest checkpoint instead.
    :param seed: seed fresh episodes with it (default: replay the episodes of the evaluation at the
        loaded model's step, see the module docstring).
    :param gym_packages: modules to import first, registering the envs they define (``--gym-packages``);
        the run's own saved ones are imported too.
    """
    if n_episodes is not None and n_episodes < 1:
        raise ConfigError(f"--n-episodes must be >= 1, got {n_episodes}.")
    run_dir = _run_dir(algo, dataset, log_folder, exp_id)
    model_file = _model_file(run_dir, load_best, load_checkpoint, load_last_checkpoint)
    register_run_envs(run_dir, gym_packages)
    env_kwargs = {}
    if record_video:
        env_kwargs["render_mode"] = "rgb_array"
    elif render:
        env_kwargs["render_mode"] = "human"
    below: list[gym.Env] = []  # the raw env, where play() makes the skipped resets

    def check_and_record(env: gym.Env) -> gym.Env:
        below.append(env)
        if record_video or render:
            try:
                env.reset(seed=0)
                env.render()
            except Exception as exc:  # noqa: BLE001 -- whatever the renderer raises, explained with the flag
                flag = "--record-video" if record_video else "--render"
                raise ConfigError(
                    f"{flag}: the env cannot render here ({type(exc).__name__}: {exc}). MuJoCo envs without a "
                    "display need MUJOCO_GL=egl or MUJOCO_GL=osmesa (and that library installed)."
                ) from None
        if record_video:
            env = gym.wrappers.RecordVideo(
                env, record_video, episode_trigger=lambda _: True, name_prefix=f"{run_dir.parent.name}-{run_dir.name}"
            )
        return env

    loaded = load_run(run_dir, device=device, env_kwargs=env_kwargs, env_hook=check_and_record, model_file=model_file)
    model, env = loaded.model, loaded.env
    eval_episodes = int(loaded.saved_args.get("eval_episodes", 10))
    n_episodes = eval_episodes if n_episodes is None else n_episodes
    if seed is None:
        seeding = evaluation_seeding(run_dir, loaded.seed, eval_episodes, int(model.num_timesteps))
    else:
        seeding = Seeding(seed)
    print(f"Loaded {model_file} ({'deterministic' if deterministic else 'stochastic'} actions; {seeding})")
    result = play(model, env, n_episodes, deterministic, loaded.score_fn, seeding, raw_env=below[0] if below else None)
    for i, ret in enumerate(result.returns):
        line = f"episode {i + 1}: return {ret:.1f}, length {int(result.lengths[i])}"
        if result.normalized_scores is not None:
            line += f", normalized score {result.normalized_scores[i]:.1f}"
        print(line)
    print(f"{run_dir.parent.name} on {dataset} ({run_dir}): {result}")
    if record_video:
        env.close()
        print(f"Videos in {record_video}")
    return result
