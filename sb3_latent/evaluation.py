"""The one evaluation routine: roll a policy out in its env, report return and normalized score; Monte-Carlo returns."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_latent.atomic import atomic_write, save_model

#: maps raw env returns to normalized scores, e.g. ``OfflineData.normalized_score``
ScoreFn = Callable[[np.ndarray], np.ndarray]


@dataclass
class EvalResult:
    """Returns and lengths of ``n`` evaluation episodes; normalized scores when the data has refs."""

    returns: np.ndarray
    lengths: np.ndarray
    normalized_scores: np.ndarray | None

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def mean_normalized_score(self) -> float | None:
        return None if self.normalized_scores is None else float(np.mean(self.normalized_scores))

    def __str__(self) -> str:
        text = f"return {self.mean_return:.1f} +/- {np.std(self.returns):.1f} over {len(self.returns)} episodes"
        if self.normalized_scores is not None:
            text += f", normalized score {self.mean_normalized_score:.1f} +/- {np.std(self.normalized_scores):.1f}"
        return text


def monitored(env: gym.Env | VecEnv) -> gym.Env | VecEnv:
    """Wrap a single env in SB3's Monitor (so returns are the env's, not a wrapper's) unless it has one."""
    if isinstance(env, VecEnv) or isinstance(env, Monitor):
        return env
    inner: Any = env
    while isinstance(inner, gym.Wrapper):
        if isinstance(inner, Monitor):
            return env
        inner = inner.env
    return Monitor(env)


def vec_env(env: gym.Env, seed: int | None = None) -> VecEnv:
    """``env`` (monitored) as a one-env ``DummyVecEnv``, seeded so its first reset uses ``seed``."""
    vec = DummyVecEnv([lambda: monitored(env)])  # type: ignore[list-item, return-value]
    if seed is not None:
        vec.seed(seed)
    return vec


def _result(returns: Any, lengths: Any, score_fn: ScoreFn | None) -> EvalResult:
    returns_arr = np.asarray(returns, dtype=np.float64)
    scores = None if score_fn is None else np.asarray(score_fn(returns_arr))
    return EvalResult(returns_arr, np.asarray(lengths), scores)


def evaluate(
    model: Any,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    score_fn: ScoreFn | None = None,
    seed: int | None = None,
) -> EvalResult:
    """Evaluate ``model`` (anything with SB3's ``predict``) for ``n_eval_episodes`` episodes.

    :param seed: Seeds the first reset of a single ``env`` (a VecEnv keeps its own seeding).
    """
    if seed is not None and not isinstance(env, VecEnv):
        env = vec_env(env, seed)
    returns, lengths = evaluate_policy(
        model, monitored(env), n_eval_episodes=n_eval_episodes, deterministic=deterministic, return_episode_rewards=True
    )
    return _result(returns, lengths, score_fn)


def rollouts(
    model: Any, env: gym.Env, n_episodes: int, deterministic: bool = True, score_fn: ScoreFn | None = None, seed: int = 0
) -> EvalResult:
    """Exactly ``n_episodes`` episodes in one unvectorised env, first reset seeded with ``seed``.

    Unlike :func:`evaluate` nothing is reset after the last episode, so a ``RecordVideo`` wrapper
    records exactly these episodes (``sb3-latent enjoy``).
    """
    returns, lengths = [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        total, steps, done = 0.0, 0, False
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
        returns.append(total)
        lengths.append(steps)
    return _result(returns, lengths, score_fn)


def discounted_returns(
    rewards: Sequence[float] | np.ndarray, gamma: float, terminated: bool = True, tail_value: float = 0.0
) -> np.ndarray:
    """Monte-Carlo returns ``G_t = sum_{k>=t} gamma^(k-t) r_k`` of one episode of T rewards.

    An episode that ``terminated`` has nothing after its last step (G_T = 0). One cut by a time
    limit (``terminated=False``) would have gone on: ``tail_value`` stands for the value of its
    final state, ``G_T = tail_value`` (0 by default: then G_t is biased low by
    ``gamma^(T-t) V(s_T)``, see :func:`tail_weights`).
    """
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    out = np.empty_like(r)
    g = 0.0 if terminated else float(tail_value)
    for t in range(len(r) - 1, -1, -1):
        g = r[t] + gamma * g
        out[t] = g
    return out


def tail_weights(length: int, gamma: float) -> np.ndarray:
    """``gamma^(T-t)`` for t = 0..T-1: the weight in G_t of what a truncated episode did not see."""
    return gamma ** (length - np.arange(length, dtype=np.float64))


def episode_success(info: dict[str, Any], reached: bool = False) -> bool | None:
    """Whether a finished episode succeeded, from its last step's ``info``; None when the env says nothing.

    SB3's ``is_success`` (HER, most goal envs); Minari's mazes' ``success`` (``reached``: the goal
    was reached at some step, since the mazes by default keep going after reaching it);
    FrankaKitchen's ``tasks_to_complete`` (every task of the episode done).
    """
    if "is_success" in info:
        return bool(info["is_success"])
    if "success" in info:
        return bool(reached or info["success"])
    if "tasks_to_complete" in info:
        return len(info["tasks_to_complete"]) == 0
    return None


class OfflineEvalCallback(EvalCallback):
    """SB3's :class:`EvalCallback` that also logs the normalized score and every env's success signal.

    The evaluation is SB3's own ``EvalCallback._on_step``, so everything it logs stays
    (``eval/mean_reward``, ``eval/success_rate``, ``callback_on_new_best``,
    ``callback_after_eval``). Added:

    - the normalized score of each evaluation (``eval/normalized_score``,
      ``eval/best_normalized_score``, ``normalized_scores`` in ``evaluations.npz``) when
      ``score_fn`` is given;
    - success from the mazes' ``success`` and Kitchen's ``tasks_to_complete`` besides SB3's
      ``is_success`` (:func:`episode_success`): ``eval/success_rate`` and ``successes``;
    - crash-safe files: ``evaluations.npz`` and ``best_model.zip`` are written to a temporary
      name and renamed, so a killed run never leaves half a file;
    - :meth:`restore` to continue the curve of a resumed run. Timesteps are gradient steps.
    """

    def __init__(self, eval_env: gym.Env | VecEnv, score_fn: ScoreFn | None = None, **kwargs: Any):
        super().__init__(monitored(eval_env), **kwargs)
        self.score_fn = score_fn
        self.evaluations_normalized: list[list[float]] = []
        self.last_normalized_score: float | None = None
        self.best_normalized_score = -np.inf
        self.last_success_rate: float | None = None
        self.last_eval_timestep: int | None = None
        self._episode_returns: list[float] = []
        self._reached: dict[int, bool] = {}
        # SB3 writes these non-atomically: it gets a scratch name, we rename; the best model we save ourselves
        self.evaluations_path = None if self.log_path is None else f"{self.log_path}.npz"
        if self.log_path is not None:
            self.log_path = os.path.join(os.path.dirname(self.log_path), ".evaluations.scratch")
        self.best_model_path = (
            None if self.best_model_save_path is None else os.path.join(self.best_model_save_path, "best_model.zip")
        )
        self.best_model_save_path = None

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        # Called by evaluate_policy for each counted step, before it stores a finished episode's
        # return: the same return it stores, so the score is recorded before SB3 dumps the logger.
        info, i = locals_["info"], locals_["i"]
        if not locals_["done"]:
            self._reached[i] = self._reached.get(i, False) or bool(info.get("success", False))
            return
        success = episode_success(info, self._reached.pop(i, False))
        if success is not None:
            self._is_success_buffer.append(success)
        ret = info["episode"]["r"] if "episode" in info else locals_["current_rewards"][i]
        self._episode_returns.append(float(ret))
        if len(self._episode_returns) == self.n_eval_episodes:
            self._record_episodes(np.asarray(self._episode_returns, dtype=np.float64))

    def _record_episodes(self, returns: np.ndarray) -> None:
        self.logger.record("eval/std_reward", float(np.std(returns)))
        if self.score_fn is not None:
            scores = np.asarray(self.score_fn(returns), dtype=np.float64)
            self.last_normalized_score = float(np.mean(scores))
            self.best_normalized_score = max(self.best_normalized_score, self.last_normalized_score)
            self.evaluations_normalized.append(scores.tolist())
            self.logger.record("eval/normalized_score", self.last_normalized_score)
            self.logger.record("eval/best_normalized_score", self.best_normalized_score)
            if self.verbose >= 1:
                print(f"Normalized score: {self.last_normalized_score:.1f} +/- {np.std(scores):.1f}")

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return super()._on_step()
        self._episode_returns, self._reached = [], {}
        best = self.best_mean_reward
        continue_training = super()._on_step()
        self.last_eval_timestep = self.num_timesteps
        self.last_success_rate = float(np.mean(self._is_success_buffer)) if self._is_success_buffer else None
        if self.evaluations_path is not None:
            atomic_write(self.evaluations_path, self._write_npz)
        if self.best_model_path is not None and self.best_mean_reward > best:
            save_model(self.model, self.best_model_path)
        return continue_training

    def best_step(self) -> int | None:
        """The step of the evaluation with the highest mean return so far (None before the first)."""
        if not self.evaluations_results:
            return None
        return int(self.evaluations_timesteps[int(np.argmax([np.mean(r) for r in self.evaluations_results]))])

    def evaluate_now(self) -> bool:
        """Evaluate at the current step unless the last evaluation was there (a run's final evaluation)."""
        if self.last_eval_timestep == self.model.num_timesteps:
            return True
        freq, self.eval_freq = self.eval_freq, 1
        try:
            self.num_timesteps = self.model.num_timesteps
            return self._on_step()
        finally:
            self.eval_freq = freq

    def _write_npz(self, file: Any) -> None:
        extra: dict[str, Any] = {}
        if self.evaluations_successes:
            extra["successes"] = self.evaluations_successes
        if self.evaluations_normalized:
            extra["normalized_scores"] = self.evaluations_normalized
        np.savez(
            file,
            timesteps=self.evaluations_timesteps,
            results=self.evaluations_results,
            ep_lengths=self.evaluations_length,
            **extra,
        )
        if self.log_path is not None:  # SB3's own scratch copy is not needed any more
            Path(f"{self.log_path}.npz").unlink(missing_ok=True)

    def restore(self, until_step: int) -> None:
        """Reload ``evaluations.npz`` rows up to ``until_step`` (a resumed run's checkpoint), best scores included."""
        if self.evaluations_path is None or not os.path.isfile(self.evaluations_path):
            return
        with np.load(self.evaluations_path) as saved:
            keep = np.asarray(saved["timesteps"]) <= until_step
            self.evaluations_timesteps = np.asarray(saved["timesteps"])[keep].tolist()
            self.evaluations_results = np.asarray(saved["results"])[keep].tolist()
            self.evaluations_length = np.asarray(saved["ep_lengths"])[keep].tolist()
            if "successes" in saved:
                self.evaluations_successes = np.asarray(saved["successes"])[keep].tolist()
            if "normalized_scores" in saved:
                self.evaluations_normalized = np.asarray(saved["normalized_scores"])[keep].tolist()
        if self.evaluations_results:
            self.best_mean_reward = float(max(np.mean(r) for r in self.evaluations_results))
        if self.evaluations_timesteps:
            self.last_eval_timestep = int(self.evaluations_timesteps[-1])
        if self.evaluations_normalized:
            self.best_normalized_score = float(max(np.mean(r) for r in self.evaluations_normalized))
            self.last_normalized_score = float(np.mean(self.evaluations_normalized[-1]))


def find_callbacks(callback: BaseCallback | None, kind: type) -> list:
    """All callbacks of type ``kind`` inside ``callback`` (CallbackLists and event children included)."""
    if callback is None:
        return []
    found = [callback] if isinstance(callback, kind) else []
    for child in getattr(callback, "callbacks", []) or []:
        found += find_callbacks(child, kind)
    for attr in ("callback", "callback_on_new_best"):
        found += find_callbacks(getattr(callback, attr, None), kind)
    return found
