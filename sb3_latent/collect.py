"""Record a Minari dataset from any Gymnasium env with one or several behaviour policies.

Episodes are written to disk as they are recorded (:class:`sb3_latent.recording.DatasetWriter`:
the files :func:`minari.create_dataset_from_buffers` writes, in chunks), which needs neither jax
nor Minari's ``DataCollector``, and holds only ``flush_steps`` steps in memory. Env ids go through
:func:`sb3_latent.registration.resolve_env_id`: ``PointMaze_UMaze-v3`` (gymnasium-robotics imported
when installed), ``gymnasium_robotics:PointMaze_UMaze-v3``, or the envs of ``gym_packages``.

Example::

    from sb3_latent.collect import BehaviourPolicy, collect
    collect("Pendulum-v1", "me/pendulum/mixed-v0",
            [BehaviourPolicy.random(n_steps=5_000),
             BehaviourPolicy.sb3("ckpt/sac_pendulum.zip", n_steps=5_000, noise_std=0.1)])
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from tqdm import tqdm  # tqdm.auto wants ipywidgets in notebooks

from sb3_latent.recording import REF_SCORE_KEYS, CollectError, DatasetWriter, check_dataset_id, dataset_metadata

ActFn = Callable[[Any], np.ndarray]
#: the SB3 classes a behaviour policy zip may be (``algo=`` names one)
SB3_ALGOS = ("SAC", "TD3", "DDPG", "PPO", "A2C")


@dataclass
class BehaviourPolicy:
    """One component of the behaviour mixture: a policy and the number of env steps it records.

    :param name: ``"random"`` or a path to an SB3 model zip (``algo`` names its class).
    :param n_steps: env steps recorded with this policy (its last episode is cut there and
        marked truncated, which bootstraps like a time limit).
    :param deterministic: for an SB3 model, act with its deterministic action.
    :param noise_std: std of Gaussian noise added to each action, as a fraction of half the
        action range; the result is clipped to the action space.
    :param epsilon: probability of replacing an action by a uniformly random one.
    """

    name: str
    n_steps: int
    algo: str | None = None
    deterministic: bool = True
    noise_std: float = 0.0
    epsilon: float = 0.0

    @classmethod
    def random(cls, n_steps: int) -> BehaviourPolicy:
        return cls("random", n_steps)

    @classmethod
    def sb3(cls, path: str | Path, n_steps: int, algo: str | None = None, **kwargs: Any) -> BehaviourPolicy:
        return cls(str(path), n_steps, algo=algo, **kwargs)

    @classmethod
    def parse(cls, text: str) -> BehaviourPolicy:
        """Parse the CLI form ``NAME:N_STEPS[:key=value,...]``, e.g. ``sac.zip:20000:noise_std=0.1``.

        :raises CollectError: (a ``ValueError``) saying what is wrong with ``text``.
        """
        parts = text.split(":")
        if len(parts) < 2:
            raise CollectError(
                f"--policy {text!r}: expected NAME:N_STEPS[:key=value,...], e.g. random:10000 or "
                "ckpt.zip:20000:noise_std=0.1,deterministic=false"
            )
        kwargs: dict[str, Any] = {}
        fields = {f.name: f.type for f in dataclasses.fields(cls)}
        try:
            for item in ",".join(parts[2:]).split(",") if len(parts) > 2 else []:
                key, _, value = item.partition("=")
                if key not in fields or key in ("name", "n_steps"):
                    raise CollectError(
                        f"--policy {text!r}: unknown option {key!r}; accepted: algo, deterministic, noise_std, epsilon"
                    )
                kwargs[key] = value.lower() in ("1", "true", "yes") if key == "deterministic" else (
                    value if key == "algo" else float(value)
                )
            n_steps = float(parts[1])
        except CollectError:
            raise
        except ValueError as exc:
            raise CollectError(f"--policy {text!r}: {exc} (N_STEPS and noise_std/epsilon are numbers)") from None
        if not n_steps.is_integer() or n_steps < 0:
            raise CollectError(f"--policy {text!r}: N_STEPS must be a whole number >= 0, got {parts[1]!r}")
        return cls(parts[0], int(n_steps), **kwargs)

    def check(self) -> None:
        """Load the component's model once, before any step is recorded (torch's RNG left as it was).

        :raises FileNotFoundError: for a missing model zip.
        :raises ValueError: for an unknown ``algo`` or a file that is no SB3 model.
        """
        if self.name == "random":
            return
        import torch

        with torch.random.fork_rng(devices=[]):
            load_sb3_model(self.name, self.algo)

    def make(self, env: gym.Env, rng: np.random.Generator) -> ActFn:
        """The function ``obs -> action`` this component acts with in ``env``."""
        space = env.action_space
        assert isinstance(space, spaces.Box)
        if self.name == "random":
            base: ActFn = lambda obs: rng.uniform(space.low, space.high).astype(space.dtype)  # noqa: E731
        else:
            model = load_sb3_model(self.name, self.algo)
            base = lambda obs: model.predict(obs, deterministic=self.deterministic)[0]  # noqa: E731
        half_range = (space.high - space.low) / 2.0

        def act(obs: Any) -> np.ndarray:
            if self.epsilon > 0 and rng.random() < self.epsilon:
                return rng.uniform(space.low, space.high).astype(space.dtype)
            action = np.asarray(base(obs), dtype=space.dtype)
            if self.noise_std > 0:
                action = action + rng.normal(0.0, self.noise_std, size=action.shape) * half_range
            return np.clip(action, space.low, space.high).astype(space.dtype)

        return act


def load_sb3_model(path: str, algo: str | None = None) -> Any:
    """Load an SB3 (or sb3-contrib / sb3-latent) model zip; ``algo`` names its class, else tried in turn."""
    import stable_baselines3 as sb3

    classes = {name.lower(): getattr(sb3, name) for name in SB3_ALGOS}
    if not Path(path).exists():
        raise FileNotFoundError(f"Behaviour policy {path!r} not found (expected 'random' or an SB3 model .zip).")
    if algo is not None:
        if algo.lower() not in classes:
            raise ValueError(f"algo={algo!r} is not one of {sorted(classes)}")
        return classes[algo.lower()].load(path, device="cpu")
    errors = []
    for cls in classes.values():
        try:
            return cls.load(path, device="cpu")
        except Exception as exc:  # noqa: BLE001 - try the next class
            errors.append(f"{cls.__name__}: {exc}")
    raise ValueError(f"Could not load {path} as an SB3 model; pass algo=... ({'; '.join(errors)[:500]})")


def _stack(space: spaces.Space, items: list) -> Any:
    """Stack a list of observations/actions of ``space`` into Minari's per-episode layout."""
    if isinstance(space, spaces.Dict):
        return {key: _stack(sub, [it[key] for it in items]) for key, sub in space.spaces.items()}
    if isinstance(space, spaces.Tuple):
        return tuple(_stack(sub, [it[i] for it in items]) for i, sub in enumerate(space.spaces))
    return np.asarray(items, dtype=space.dtype)


def iter_episodes(
    env: gym.Env, act: ActFn, n_steps: int, seed: int, first_id: int = 0, progress: Any = None
) -> Iterator[Any]:
    """Step ``env`` with ``act`` for ``n_steps`` steps, yielding each finished episode as a Minari ``EpisodeBuffer``.

    Episode ``i`` (counted from ``first_id``) has id ``i`` and is reset with seed ``seed + i``; the
    last one is cut at ``n_steps`` and marked truncated.
    """
    from minari.data_collector import EpisodeBuffer

    steps, episode_id = 0, first_id
    while steps < n_steps:
        ep_seed = seed + episode_id
        obs, _ = env.reset(seed=ep_seed)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        while True:
            action = act(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            steps += 1
            if progress is not None:
                progress.update(1)
            cut = steps >= n_steps and not (terminated or truncated)
            terms.append(bool(terminated))
            truncs.append(bool(truncated or cut))
            if terminated or truncated or cut:
                break
        yield EpisodeBuffer(
            id=episode_id,
            seed=ep_seed,
            observations=_stack(env.observation_space, observations),
            actions=_stack(env.action_space, actions),
            rewards=np.asarray(rewards, dtype=np.float64),
            terminations=np.asarray(terms),
            truncations=np.asarray(truncs),
        )
        episode_id += 1


def record_episodes(env: gym.Env, act: ActFn, n_steps: int, seed: int, first_id: int = 0, progress: Any = None) -> list:
    """:func:`iter_episodes` as a list (every episode in memory)."""
    return list(iter_episodes(env, act, n_steps, seed, first_id, progress))


def collect(
    env_id: str,
    dataset_id: str,
    policies: Sequence[BehaviourPolicy],
    seed: int = 0,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    ref_policy: str | None = None,
    ref_episodes: int = 100,
    description: str | None = None,
    author: str | None = None,
    overwrite: bool = False,
    progress_bar: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    gym_packages: Iterable[str] = (),
    flush_steps: int = 20_000,
) -> Any:
    """Record a Minari dataset ``dataset_id`` from ``env_id`` with a mixture of behaviour policies.

    Everything that can be checked is checked before the first step (the dataset id, the env id,
    every behaviour and reference policy). Episodes are written every ``flush_steps`` steps into a
    hidden staging folder, and the dataset appears under ``dataset_id`` once complete (with
    ``overwrite``, the old one is replaced only then). A crash or Ctrl-C while recording keeps the
    episodes finished so far as the dataset ``dataset_id``, marked incomplete in its metadata
    (:data:`sb3_latent.recording.INTERRUPTED_KEY`, and its description), or writes nothing when no
    episode had finished; a message on stderr says which, and the exception is raised again.

    :param env_id: a Gymnasium id, ``module:id`` (``module`` is imported; the dataset records the
        id without it), or an id registered by one of ``gym_packages``.
    :param ref_min_score: reference return of a poor (random) policy; with ``ref_max_score`` or
        ``ref_policy`` given and this left None, Minari measures a random policy over
        ``ref_episodes`` episodes.
    :param ref_max_score: reference return of an expert; or give ``ref_policy`` (an SB3 zip)
        to measure it over ``ref_episodes`` episodes. Without either, the dataset has no
        normalized score.
    :param gym_packages: modules to import first, registering their envs (``--gym-packages``).
    :param flush_steps: write the finished episodes to disk once they hold this many steps.
    :raises CollectError: (a ``ValueError``) for bad input, before recording.
    :return: the new :class:`minari.MinariDataset` (in ``MINARI_DATASETS_PATH``).
    """
    from sb3_latent.registration import resolve_env_id

    expert = _checked_policies(dataset_id, policies, ref_max_score, ref_policy)
    record_id = resolve_env_id(env_id, gym_packages)  # without a module prefix: what Minari records
    env = gym.make(record_id, **(env_kwargs or {}))
    if not isinstance(env.action_space, spaces.Box):
        raise CollectError(f"{env_id} has action space {env.action_space}; sb3-latent records continuous (Box) actions only.")
    record_spec = env.spec if env_kwargs else gym.spec(record_id)
    mix = ", ".join(f"{Path(p.name).name} x {p.n_steps}" for p in policies)
    metadata = {
        "algorithm_name": f"sb3-latent collect ({mix})",
        "author": author,
        "description": description or f"Recorded with sb3-latent collect from {env_id}: {mix}.",
        "ref_min_score": ref_min_score,
        "ref_max_score": ref_max_score,
        "expert_policy": expert,
        "num_episodes_average_score": ref_episodes,
    }
    writer = DatasetWriter(
        dataset_id,
        record_spec,
        env.observation_space,
        env.action_space,
        _static_metadata(env_id, dataset_id, record_spec, metadata),
        overwrite=overwrite,
        flush_steps=flush_steps,
    )
    total = sum(p.n_steps for p in policies)
    try:
        _record(env, writer, policies, seed, total, progress_bar)
        full = dataset_metadata(dataset_id, record_spec, record_spec, **metadata)  # measures ref scores if asked
    except BaseException as exc:
        _keep_after_crash(writer, exc, total, record_spec, metadata)
        raise
    return writer.commit({k: full[k] for k in REF_SCORE_KEYS if k in full})


def _checked_policies(
    dataset_id: str, policies: Sequence[BehaviourPolicy], ref_max_score: float | None, ref_policy: str | None
) -> ActFn | None:
    """Check the dataset id and every policy before the first step; returns the reference policy's act function."""
    if not policies:
        raise CollectError("collect needs at least one behaviour policy (e.g. BehaviourPolicy.random(10_000)).")
    if ref_max_score is not None and ref_policy is not None:
        raise CollectError("Give ref_max_score or ref_policy, not both.")
    check_dataset_id(dataset_id)
    try:
        for policy in policies:
            policy.check()
        if ref_policy is None:
            return None
        import torch

        with torch.random.fork_rng(devices=[]):  # loaded before recording, the recording's RNG as before
            model = load_sb3_model(ref_policy)
    except ValueError as exc:
        raise CollectError(str(exc)) from None
    return lambda obs: model.predict(obs, deterministic=True)[0]


def _static_metadata(env_id: str, dataset_id: str, record_spec: Any, metadata: dict[str, Any]) -> dict[str, Any]:
    """The dataset's metadata without the reference scores (measured, when asked, after recording)."""
    try:
        return dataset_metadata(dataset_id, record_spec, record_spec, measure_ref_scores=False, **metadata)
    except ValueError as exc:  # gymnasium: a spec with a callable entry point cannot be saved as JSON
        raise CollectError(
            f"{env_id}: Minari cannot save its env spec ({exc}); register the env with a string entry point, "
            "gym.register(id, entry_point='my_module:MyEnv')."
        ) from None


def _record(
    env: gym.Env, writer: DatasetWriter, policies: Sequence[BehaviourPolicy], seed: int, total: int, progress_bar: bool
) -> None:
    """Every policy's steps in turn, episode ids and reset seeds going on from one policy to the next."""
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    with tqdm(total=total, desc=f"collect {writer.dataset_id}", disable=not progress_bar) as bar:
        for policy in policies:
            act = policy.make(env, rng)
            for episode in iter_episodes(env, act, policy.n_steps, seed, first_id=writer.n_episodes, progress=bar):
                writer.add(episode)


def _keep_after_crash(
    writer: DatasetWriter, exc: BaseException, total: int, record_spec: Any, metadata: dict[str, Any]
) -> None:
    """Reference scores given as numbers are kept; measuring them is not attempted after a crash."""
    explicit = metadata["expert_policy"] is None and metadata["ref_min_score"] is not None and metadata["ref_max_score"] is not None
    refs = dataset_metadata(writer.dataset_id, record_spec, record_spec, **metadata) if explicit else {}
    wanted = metadata["expert_policy"] is not None or metadata["ref_max_score"] is not None
    _keep_finished(writer, exc, total, {k: refs[k] for k in REF_SCORE_KEYS if k in refs}, wanted and not explicit)


def _keep_finished(
    writer: DatasetWriter, exc: BaseException, total_steps: int, ref_scores: dict[str, Any], refs_dropped: bool
) -> None:
    """After ``exc`` stopped a recording: commit the finished episodes, or nothing; say which on stderr."""
    finished = f"{writer.n_episodes} finished episodes ({writer.n_steps} of {total_steps} steps)"
    when = " while measuring the reference scores" if writer.n_steps >= total_steps else ""
    reason = f"{type(exc).__name__}{f' ({exc})' if str(exc) else ''}{when}"
    where = f"collect {writer.dataset_id}: recording stopped by {reason}"
    unchanged = f"; the existing {writer.dataset_id} is unchanged" if writer.target.exists() else ""
    if writer.n_episodes == 0:
        writer.discard()
        print(f"{where}; no episode had finished: nothing was written{unchanged}.", file=sys.stderr)
        return
    try:
        writer.commit(ref_scores, interrupted=f"recording stopped by {reason}, {finished}")
    except BaseException as commit_exc:  # noqa: BLE001 - reported, then the first exception is raised again
        writer.discard()
        print(
            f"{where}; writing its {finished} failed too ({type(commit_exc).__name__}: {commit_exc}): "
            f"nothing was written{unchanged}.",
            file=sys.stderr,
        )
        return
    print(
        f"{where}; its {finished} are saved as the dataset {writer.dataset_id}, marked incomplete in its metadata"
        + (" and without the reference scores it was to measure" if refs_dropped else "")
        + ".",
        file=sys.stderr,
    )
