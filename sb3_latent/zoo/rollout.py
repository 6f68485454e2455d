"""``sb3-latent enjoy`` as a Python function: a run folder's agent rolled out in its env."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym

from sb3_latent.evaluation import EvalResult, rollouts
from sb3_latent.registration import register_env_packages, resolve_env_id
from sb3_latent.zoo.config import ConfigError
from sb3_latent.zoo.registry import get_algo
from sb3_latent.zoo.runs import load_run, model_path, read_yaml, run_folder


def register_run_envs(run_dir: Path, gym_packages: Sequence[str] = ()) -> None:
    """Register the envs a run's env id needs: ``gym_packages``, the run's saved ``gym_packages``
    (``args.yml``), and its ``--env`` (module prefix, gymnasium-robotics); see :mod:`sb3_latent.registration`."""
    saved = read_yaml(run_dir / "args.yml") if (run_dir / "args.yml").is_file() else {}
    register_env_packages([*gym_packages, *(saved.get("gym_packages") or [])])
    if saved.get("env"):
        resolve_env_id(str(saved["env"]))


def enjoy(
    algo: str,
    dataset: str,
    log_folder: str = "logs",
    exp_id: int = 0,
    n_episodes: int = 10,
    deterministic: bool = False,
    render: bool = False,
    record_video: str | None = None,
    device: str = "auto",
    gym_packages: Sequence[str] = (),
) -> EvalResult:
    """Roll out a trained agent in its env; print the returns and the normalized score; return an EvalResult.

    :param gym_packages: modules to import first, registering the envs they define (``--gym-packages``);
        the run's own saved ones are imported too.
    """
    spec = get_algo(algo)
    if n_episodes < 1:
        raise ConfigError(f"--n-episodes must be >= 1, got {n_episodes}.")
    run_dir = run_folder(log_folder, spec.name, dataset, exp_id)
    register_run_envs(run_dir, gym_packages)
    env_kwargs = {}
    if record_video:
        env_kwargs["render_mode"] = "rgb_array"
    elif render:
        env_kwargs["render_mode"] = "human"

    def check_and_record(env: gym.Env) -> gym.Env:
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
                env, record_video, episode_trigger=lambda _: True, name_prefix=f"{spec.name}-{run_dir.name}"
            )
        return env

    loaded = load_run(run_dir, device=device, env_kwargs=env_kwargs, env_hook=check_and_record)
    model, env = loaded.model, loaded.env
    print(f"Loaded {model_path(run_dir)}")
    result = rollouts(model, env, n_episodes, deterministic, loaded.score_fn, seed=loaded.seed + 20_000)
    for i, ret in enumerate(result.returns):
        line = f"episode {i + 1}: return {ret:.1f}, length {int(result.lengths[i])}"
        if result.normalized_scores is not None:
            line += f", normalized score {result.normalized_scores[i]:.1f}"
        print(line)
    print(f"{spec.name} on {dataset} ({run_dir}): {result}")
    if record_video:
        env.close()
        print(f"Videos in {record_video}")
    return result
