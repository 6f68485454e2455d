"""The one offline training loop: any SB3 off-policy algorithm, trained from a fixed buffer.

SB3's ``learn()`` alternates env steps and gradient steps. Offline there are no env steps:
:func:`train_offline` calls the algorithm's own ``train(gradient_steps, batch_size)`` in chunks
and advances ``num_timesteps`` by one per gradient step, calling the callbacks once per step.
So "timesteps" are gradient steps everywhere: in ``EvalCallback``'s ``eval_freq``,
``CheckpointCallback``'s ``save_freq``, the progress bar and the logger.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv
from typing_extensions import Self

from sb3_latent.checkpoints import (
    CHECKPOINT_PREFIX,
    AtomicCheckpointCallback,
    DeferredInterrupt,
    latest_checkpoint,
    save_interrupt_checkpoint,
)
from sb3_latent.data import DatasetError, OfflineData
from sb3_latent.data.spaces import boxes_match
from sb3_latent.evaluation import OfflineEvalCallback, find_callbacks


def _next_base(cls: type) -> type:
    """The class after :class:`OfflineAlgorithm` in ``cls``'s MRO (``OffPolicyAlgorithm``, or e.g. ``TD3``)."""
    mro = cls.__mro__
    return mro[mro.index(OfflineAlgorithm) + 1]


def _spaces_match(a: spaces.Space, b: spaces.Space) -> bool:
    if isinstance(a, spaces.Box) and isinstance(b, spaces.Box):
        return boxes_match(a, b)
    return spaces.flatdim(a) == spaces.flatdim(b)


def check_model_matches(model: OffPolicyAlgorithm, buffer: ReplayBuffer, dataset_id: str | None = None) -> None:
    """Raise :class:`DatasetError` if ``model`` cannot learn from ``buffer`` (different spaces)."""
    problems = []
    if spaces.flatdim(model.observation_space) != spaces.flatdim(buffer.observation_space):
        problems.append(f"observations: model {model.observation_space}, data {buffer.observation_space}")
    if not _spaces_match(model.action_space, buffer.action_space):
        problems.append(f"actions: model {model.action_space}, data {buffer.action_space}")
    if problems:
        raise DatasetError(
            f"The model's spaces do not match {dataset_id or 'the data'}: " + "; ".join(problems)
            + ". Build the model on data.make_env() (or the wrapper the data was encoded for)."
        )


def _period(callback: BaseCallback | None) -> list[int]:
    """Frequencies (in steps) of callbacks we know, so chunks never straddle their events."""
    freqs = []
    for cb in find_callbacks(callback, BaseCallback):
        for attr in ("eval_freq", "save_freq", "check_freq", "log_freq"):
            value = getattr(cb, attr, None)
            if isinstance(value, int) and value > 0:
                freqs.append(value)
    return freqs


def train_offline(
    model: OffPolicyAlgorithm,
    data: OfflineData | ReplayBuffer,
    n_gradient_steps: int,
    eval_env: gym.Env | VecEnv | None = None,
    eval_freq: int = 10_000,
    n_eval_episodes: int = 10,
    callback: BaseCallback | list[BaseCallback] | None = None,
    progress_bar: bool = True,
    log_interval: int = 1_000,
    chunk_size: int = 100,
    checkpoint_dir: str | Path | None = None,
    checkpoint_freq: int | None = None,
    best_model_save_path: str | Path | None = None,
    eval_log_path: str | Path | None = None,
    deterministic_eval: bool = True,
    reset_num_timesteps: bool = True,
    tb_log_name: str = "run",
    final_evaluation: bool = False,
    keep_checkpoints: int | None = None,
    best_step: Callable[[], int | None] | None = None,
) -> OffPolicyAlgorithm:
    """Train ``model`` for ``n_gradient_steps`` gradient steps on ``data`` without stepping any env.

    :param model: any SB3 ``OffPolicyAlgorithm`` (TD3, SAC, DDPG, sb3-contrib's TQC, our DQS...),
        built on an env with the data's spaces; the env is reset once by SB3 but never stepped.
    :param data: an :class:`OfflineData` (copied into an :class:`OfflineReplayBuffer` on the model's
        device) or a ready replay buffer (e.g. ``LatentActionWrapper.latent_buffer(data)``).
    :param eval_env: if given, evaluated every ``eval_freq`` gradient steps for ``n_eval_episodes``
        episodes; logs ``eval/mean_reward`` and, when the data has reference scores,
        ``eval/normalized_score``.
    :param chunk_size: gradient steps per call of ``model.train()``; shrunk to divide every
        callback frequency it finds (eval, checkpoint, logging) so each fires on the exact step.
        Ctrl-C is honoured between chunks (a second Ctrl-C stops at once, without a new
        checkpoint), so the Ctrl-C checkpoint's label is the number of updates its weights had.
    :param eval_log_path: folder for ``evaluations.npz`` (as EvalCallback's ``log_path``).
    :param checkpoint_dir: if given, a checkpoint every ``checkpoint_freq`` steps (default
        ``eval_freq``, or 10,000 when that is 0) and one more on Ctrl-C; resume with
        :func:`resume_offline`.
    :param reset_num_timesteps: False continues the step count (resuming); then
        ``n_gradient_steps`` is the number of further steps, and the evaluations already in
        ``eval_log_path`` up to the checkpoint's step are kept (the curve goes on).
    :param keep_checkpoints: keep only the newest K checkpoints, plus the one at the best
        evaluation's step (None: keep all).
    :param best_step: the step whose checkpoint pruning keeps (default: the best evaluation's;
        e.g. the OPE-best step when there is no eval env).
    :param final_evaluation: evaluate once more at the last step unless an evaluation fell there
        (``eval_freq=0`` with this: only the final evaluation).
    :return: the trained model. ``model.offline_stats`` holds the measured gradient steps/s.
    """
    buffer, score_fn = _training_buffer(model, data, eval_env)
    if n_gradient_steps < 0:
        raise ValueError(f"n_gradient_steps must be >= 0, got {n_gradient_steps}")
    model.replay_buffer = buffer
    eval_callback = None if eval_env is None else _eval_callback(
        model, eval_env, score_fn, n_eval_episodes=n_eval_episodes, eval_freq=eval_freq, log_path=eval_log_path,
        best_model_save_path=best_model_save_path, deterministic=deterministic_eval, resumed=not reset_num_timesteps,
    )  # fmt: skip
    own = _own_callbacks(eval_callback, checkpoint_dir, checkpoint_freq or eval_freq or 10_000, keep_checkpoints, best_step)
    chained = CallbackList(_callback_list(callback) + own)
    total_timesteps, chained_cb = model._setup_learn(
        n_gradient_steps, chained, reset_num_timesteps, tb_log_name, progress_bar
    )
    chunk = math.gcd(chunk_size, *[f for f in [log_interval, *_period(chained)] if f > 0])
    chained_cb.on_training_start(locals(), globals())
    for cb in own:  # ours count from step 0 of the run, also when resuming
        cb.n_calls = model.num_timesteps
    progress = _Progress(model.num_timesteps, updates=model.num_timesteps)
    try:
        _run_chunks(model, chained_cb, total_timesteps, chunk, log_interval, progress,
                    eval_callback if final_evaluation else None)  # fmt: skip
    except KeyboardInterrupt:
        _on_interrupt(model, checkpoint_dir, progress.updates)
        raise
    finally:
        model.offline_stats = progress.stats(model, eval_callback)  # type: ignore[attr-defined]
    chained_cb.on_training_end()
    return model


def _training_buffer(
    model: OffPolicyAlgorithm, data: OfflineData | ReplayBuffer, eval_env: gym.Env | VecEnv | None
) -> tuple[ReplayBuffer, Callable[[Any], Any] | None]:
    """The replay buffer ``model`` trains on and the normalized-score function, its spaces checked against ``model``'s."""
    if isinstance(data, OfflineData):
        dataset_id = data.dataset_id
        buffer: ReplayBuffer = data.to_replay_buffer(device=model.device)
        score_fn = data.normalized_score if data.has_ref_scores else None
    else:
        dataset_id, buffer, score_fn = None, data, getattr(data, "score_fn", None)
    check_model_matches(model, buffer, dataset_id)
    if eval_env is not None and not (
        _spaces_match(eval_env.action_space, model.action_space)
        and spaces.flatdim(eval_env.observation_space) == spaces.flatdim(model.observation_space)
    ):
        raise DatasetError(
            f"eval_env spaces ({eval_env.observation_space}, {eval_env.action_space}) do not match the model's "
            f"({model.observation_space}, {model.action_space}); evaluate on data.make_env() or the wrapper the model acts in."
        )
    return buffer, score_fn


def _callback_list(callback: BaseCallback | list[BaseCallback] | None) -> list[BaseCallback]:
    return list(callback) if isinstance(callback, list) else ([callback] if callback else [])


def _eval_callback(
    model: OffPolicyAlgorithm, eval_env: gym.Env | VecEnv, score_fn: Callable[[Any], Any] | None, *,
    n_eval_episodes: int, eval_freq: int, log_path: str | Path | None, best_model_save_path: str | Path | None,
    deterministic: bool, resumed: bool,
) -> OfflineEvalCallback:  # fmt: skip
    """The run's evaluation; a resumed run's keeps the evaluations logged up to the checkpoint's step."""
    callback = OfflineEvalCallback(
        eval_env,
        score_fn=score_fn,
        n_eval_episodes=n_eval_episodes,
        eval_freq=eval_freq,
        log_path=None if log_path is None else str(log_path),
        best_model_save_path=None if best_model_save_path is None else str(best_model_save_path),
        deterministic=deterministic,
        verbose=model.verbose,
    )
    if resumed:
        callback.restore(model.num_timesteps)
    return callback


def _own_callbacks(
    eval_callback: OfflineEvalCallback | None, checkpoint_dir: str | Path | None, checkpoint_freq: int,
    keep_checkpoints: int | None, best_step: Callable[[], int | None] | None,
) -> list[BaseCallback]:  # fmt: skip
    """The evaluation and the periodic checkpoints (pruning keeps ``best_step()``'s, default the best evaluation's)."""
    own: list[BaseCallback] = [] if eval_callback is None else [eval_callback]
    if checkpoint_dir is not None:
        own.append(
            AtomicCheckpointCallback(
                checkpoint_freq, str(checkpoint_dir), CHECKPOINT_PREFIX, keep=keep_checkpoints,
                best_step=best_step or (None if eval_callback is None else eval_callback.best_step),
            )
        )  # fmt: skip
    return own


@dataclass
class _Progress:
    """Where a :func:`train_offline` call stands: its first step, the time spent in ``train()``."""

    start_step: int
    #: updates the weights have had (None: unknown, inside ``train()``)
    updates: int | None
    train_s: float = 0.0
    t0: float = field(default_factory=time.perf_counter)

    def record_time(self, model: OffPolicyAlgorithm) -> None:
        _record_time(model, model.num_timesteps - self.start_step, self.train_s, time.perf_counter() - self.t0)

    def stats(self, model: OffPolicyAlgorithm, eval_callback: OfflineEvalCallback | None) -> dict[str, Any]:
        """``model.offline_stats``: measured gradient steps/s, the evaluations' best and last scores."""
        steps = model.num_timesteps - self.start_step
        return {
            "gradient_steps": steps,
            "gradient_steps_per_s": steps / self.train_s if self.train_s > 0 else float("nan"),
            "wall_s": time.perf_counter() - self.t0,
            "best_normalized_score": None if eval_callback is None else _finite(eval_callback.best_normalized_score),
            "last_normalized_score": None if eval_callback is None else eval_callback.last_normalized_score,
            "last_mean_reward": None if eval_callback is None else _finite(eval_callback.last_mean_reward),
        }


def _run_chunks(
    model: OffPolicyAlgorithm, callback: BaseCallback, total_timesteps: int, chunk: int, log_interval: int,
    progress: _Progress, final_evaluation: OfflineEvalCallback | None,
) -> None:  # fmt: skip
    """Chunks of gradient steps up to ``total_timesteps`` (or a callback's stop), Ctrl-C honoured between chunks."""
    with DeferredInterrupt() as interrupt:
        continue_training = True
        while continue_training and model.num_timesteps < total_timesteps:
            continue_training = _train_chunk(model, callback, total_timesteps, chunk, progress)
            if log_interval > 0 and model.num_timesteps % log_interval == 0:
                progress.record_time(model)
                model.logger.dump(step=model.num_timesteps)
            if interrupt.pending:
                raise KeyboardInterrupt
        if final_evaluation is not None:
            final_evaluation.evaluate_now()


def _train_chunk(
    model: OffPolicyAlgorithm, callback: BaseCallback, total_timesteps: int, chunk: int, progress: _Progress
) -> bool:
    """One ``model.train()`` call up to the next chunk boundary, then one callback step per update.

    :return: False when a callback stopped training.
    """
    # realign to chunk boundaries after a resume, so events land on their step labels
    k = min(chunk - model.num_timesteps % chunk, total_timesteps - model.num_timesteps)
    chunk_end = model.num_timesteps + k
    model._update_current_progress_remaining(model.num_timesteps, total_timesteps)
    progress.updates, tick = None, time.perf_counter()
    model.train(gradient_steps=k, batch_size=model.batch_size)
    progress.updates, progress.train_s = chunk_end, progress.train_s + time.perf_counter() - tick
    continue_training = True
    for _ in range(k):
        model.num_timesteps += 1
        if not callback.on_step():
            continue_training = False
            break
    model.num_timesteps = chunk_end  # also when a callback stopped mid-chunk: k updates were made
    return continue_training


def _on_interrupt(model: OffPolicyAlgorithm, checkpoint_dir: str | Path | None, updates: int | None) -> None:
    """Ctrl-C: a checkpoint when the weights have had exactly ``num_timesteps`` updates (between chunks)."""
    if checkpoint_dir is not None and updates == model.num_timesteps:
        save_interrupt_checkpoint(model, checkpoint_dir, "gradient step")
    elif checkpoint_dir is not None:
        print(f"\nInterrupted inside a chunk of gradient steps: no new checkpoint; the last one in {checkpoint_dir} "
              "is where a resume starts.", file=sys.stderr)  # fmt: skip


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _record_time(model: OffPolicyAlgorithm, steps: int, train_s: float, wall_s: float) -> None:
    model.logger.record("time/total_timesteps", model.num_timesteps, exclude="tensorboard")
    model.logger.record("time/time_elapsed", int(wall_s), exclude="tensorboard")
    if train_s > 0:
        model.logger.record("time/gradient_steps_per_s", steps / train_s)


def resume_offline(
    model_class: type[OffPolicyAlgorithm],
    checkpoint_dir: str | Path,
    env: gym.Env | VecEnv,
    data: OfflineData | ReplayBuffer,
    total_gradient_steps: int,
    load_kwargs: dict[str, Any] | None = None,
    **train_kwargs: Any,
) -> OffPolicyAlgorithm:
    """Continue an interrupted :func:`train_offline` run from its last checkpoint up to ``total_gradient_steps``.

    The replay buffer is not in the checkpoint: it is rebuilt from ``data``.
    """
    path = latest_checkpoint(checkpoint_dir)
    if path is None:
        raise FileNotFoundError(f"No checkpoint ({CHECKPOINT_PREFIX}_<N>_steps.zip) in {checkpoint_dir} to resume from.")
    model = model_class.load(path, env=env, **(load_kwargs or {}))
    return train_offline_until(model, data, total_gradient_steps, resumed=True, checkpoint_dir=checkpoint_dir,
                               **train_kwargs)  # fmt: skip


def train_offline_until(
    model: OffPolicyAlgorithm,
    data: OfflineData | ReplayBuffer,
    total_gradient_steps: int,
    resumed: bool = False,
    **train_kwargs: Any,
) -> OffPolicyAlgorithm:
    """:func:`train_offline` up to ``total_gradient_steps`` in all: the one way a run starts or resumes.

    :param resumed: ``model`` was loaded from a checkpoint of the run: its step count, evaluations
        (``eval_log_path``) and checkpoints go on from there (:func:`resume_offline`, ``sb3-latent
        train --resume``).
    """
    remaining = max(0, total_gradient_steps - model.num_timesteps)
    return train_offline(model, data, remaining, reset_num_timesteps=not resumed, **train_kwargs)


#: SB3's off-policy arguments as they are offline, for every algorithm here and every SB3 one trained
#: offline: a replay buffer of one transition (never filled: the dataset's buffer replaces it in
#: :func:`train_offline`), no warm-up before the first gradient step.
OFFLINE_DEFAULTS: dict[str, Any] = {"buffer_size": 1, "learning_starts": 0}


class OfflineAlgorithm(OffPolicyAlgorithm):
    """Base of every algorithm of ours: ``learn()`` trains from a dataset with :func:`train_offline`.

    A subclass derives from it alone (BC, IQL, DQS) or from it and the SB3 algorithm whose networks
    and update it reuses (``TD3BC(OfflineAlgorithm, TD3)``, ``PLAS(OfflineAlgorithm, TD3)``). Either
    way its ``__init__`` calls ``super().__init__`` with its own arguments, sets its attributes, then
    ``if _init_setup_model: self._setup_model(); self.set_dataset(dataset)``.

    The dataset is attached with ``dataset=`` or :meth:`set_dataset`, never in ``_setup_model``
    (``load()`` re-runs it and must not re-read data); it is not saved with the model.

    Constructor arguments are checked by :meth:`check_arguments`, which the zoo calls too, so a bad
    value gets the same message from the constructor and from the command line.
    """

    dataset: OfflineData | None = None
    #: ``learn()``'s default ``tb_log_name``
    default_tb_log_name: ClassVar[str] = "run"
    #: constructor argument -> the values it accepts; read by :meth:`check_arguments` and the zoo
    choices: ClassVar[dict[str, tuple[Any, ...]]] = {}

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule,
        **kwargs: Any,
    ):
        """The next class's ``__init__`` (SB3's ``OffPolicyAlgorithm`` or e.g. ``TD3``) with :data:`OFFLINE_DEFAULTS`.

        On ``OffPolicyAlgorithm`` itself: no gSDE and Box actions only, as SB3's TD3 fixes for
        itself. On an SB3 algorithm: ``_init_setup_model=False``, as that algorithm would build its
        networks before the subclass has set its own attributes; the subclass builds them.

        :param kwargs: the remaining arguments of the next class (``batch_size``, ``tau``, ``gamma``,
            ``policy_kwargs``, ``verbose``, ``seed``, ``device``...).
        """
        kwargs = {**OFFLINE_DEFAULTS, **kwargs}
        if _next_base(type(self)) is OffPolicyAlgorithm:
            kwargs.update(sde_support=False, supported_action_spaces=(spaces.Box,))
        else:
            kwargs["_init_setup_model"] = False
        super().__init__(policy, env, learning_rate, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def check_arguments(cls, **values: Any) -> None:
        """Raise :class:`ValueError` for constructor arguments that cannot work, with the message the CLI shows.

        Only the given arguments are checked: each of :attr:`choices`; a subclass adds the checks of
        values wrong together (then it is given every argument, defaults filled).
        """
        for key, options in cls.choices.items():
            if key in values and not any(values[key] is o or (isinstance(o, str) and values[key] == o) for o in options):
                raise ValueError(f"{key} must be one of {', '.join(str(o) for o in options)}, got {values[key]!r}")

    def set_dataset(self, dataset: OfflineData | None) -> None:
        if dataset is not None:
            dataset.check_spaces(self.observation_space, self.action_space, what="model")
        self.dataset = dataset

    def _training_data(self) -> OfflineData | ReplayBuffer:
        """What ``learn()`` trains on: the attached dataset (PLAS: its buffer in the latent space)."""
        assert self.dataset is not None
        return self.dataset

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dataset"]

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: BaseCallback | list[BaseCallback] | None = None,
        log_interval: int = 1_000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        dataset: OfflineData | None = None,
        **train_offline_kwargs: Any,
    ) -> Self:
        """``total_timesteps`` gradient steps on the attached dataset (the env only evaluates).

        Runs :func:`train_offline` (callbacks, logger, progress bar, evaluation, checkpoints as
        there; ``log_interval`` counts gradient steps); extra keyword arguments go to it
        (``eval_env``, ``eval_freq``, ``n_eval_episodes``, ``checkpoint_dir``...). A model loaded
        without an env gets ``dataset.make_env()``.

        :param tb_log_name: default :attr:`default_tb_log_name`.
        :param dataset: attach this dataset first (as :meth:`set_dataset`).
        """
        if dataset is not None:
            self.set_dataset(dataset)
        if self.dataset is None:
            raise ValueError(
                f"{type(self).__name__} learns offline from a dataset: pass dataset=sb3_latent.data.load(...) "
                "to the constructor, call model.set_dataset(data), or use model.learn(..., dataset=data)."
            )
        if self.env is None:  # e.g. after load() without env
            self.set_env(self.dataset.make_env())
        train_offline(
            self, self._training_data(), total_timesteps, callback=callback, log_interval=log_interval,
            tb_log_name=self.default_tb_log_name if tb_log_name is None else tb_log_name,
            reset_num_timesteps=reset_num_timesteps, progress_bar=progress_bar, **train_offline_kwargs,
        )
        return self
