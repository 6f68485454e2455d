"""Offline to online: :func:`finetune` continues a trained model in its env with SB3's own ``learn()``.

Nothing here steps the env or calls ``train()`` in a loop of its own: the model's replay buffer
becomes a :class:`~sb3_latent.finetune.buffers.MixedReplayBuffer` (the dataset, then what is
collected), SB3's knobs are set for online learning (:mod:`sb3_latent.finetune.settings`), and
``OffPolicyAlgorithm.learn`` runs ``collect_rollouts`` / ``train`` as for any SB3 agent. Our
offline algorithms override ``learn()`` to train from the dataset, so SB3's is called explicitly.
Timesteps are env steps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent.bc import BC
from sb3_latent.checkpoints import (
    CHECKPOINT_DIR,
    CHECKPOINT_PREFIX,
    AtomicCheckpointCallback,
    DeferredInterrupt,
    save_interrupt_checkpoint,
)
from sb3_latent.data import OfflineData
from sb3_latent.data.spaces import scale_action
from sb3_latent.evaluation import OfflineEvalCallback, vec_env
from sb3_latent.finetune.adapt import bc_as_td3, env_action_recorder, env_action_space, scaled_decoder
from sb3_latent.finetune.buffers import MixedReplayBuffer, mixed_replay_buffer
from sb3_latent.finetune.callbacks import GradientStepLogger, OnlineStart, StopOnInterrupt, online_gradient_steps
from sb3_latent.finetune.cvae import CVAEUpdateCallback, OnlineCVAE
from sb3_latent.finetune.journal import OnlineRecorder, TransitionJournal
from sb3_latent.finetune.online_data import JOURNAL_DIR, ONLINE_DATASET_DIR, open_online_dataset
from sb3_latent.finetune.settings import FinetuneError, FinetuneSettings, configure
from sb3_latent.offline import check_model_matches
from sb3_latent.plas.agent import CVAE_FILE
from sb3_latent.plas.wrapper import find_latent_wrapper


def mixed_buffer(
    model: OffPolicyAlgorithm,
    env: gym.Env | VecEnv,
    data: OfflineData | ReplayBuffer,
    online_capacity: int,
    offline_fraction: float | None = None,
    reward_scale: float | None = None,
    reward_shift: float | None = None,
) -> MixedReplayBuffer:
    """The fine-tuning buffer of ``model``: ``data`` (PLAS: encoded by the env's latent wrapper), room for the rest.

    Rewards of new transitions get the dataset's transform (``OfflineData.reward_scale`` and
    ``reward_shift``) unless given.
    """
    wrapper = find_latent_wrapper(env)
    scale, shift = 1.0, 0.0
    if isinstance(data, OfflineData):
        scale, shift = data.reward_scale, data.reward_shift
        offline = wrapper.latent_buffer(data, device="cpu") if wrapper is not None else data.to_replay_buffer(device="cpu")
    else:
        offline = data
    check_model_matches(model, offline, getattr(data, "dataset_id", None))
    return mixed_replay_buffer(
        offline, online_capacity, device=model.device, offline_fraction=offline_fraction,
        reward_scale=scale if reward_scale is None else reward_scale, reward_shift=shift if reward_shift is None else reward_shift,
        env_action_fn=None if wrapper is None else scaled_decoder(wrapper),
    )  # fmt: skip


def _check_env(model: OffPolicyAlgorithm, env: gym.Env | VecEnv, what: str) -> None:
    if isinstance(env, VecEnv) and env.num_envs != 1:
        raise FinetuneError(f"{what} must be one env (a VecEnv of {env.num_envs} given).")
    if not isinstance(env.observation_space, spaces.Box) or env.observation_space.shape != model.observation_space.shape:
        raise FinetuneError(f"{what}'s observations {env.observation_space} are not the model's {model.observation_space}.")
    if env.action_space != model.action_space:
        raise FinetuneError(f"{what}'s actions {env.action_space} are not the model's {model.action_space} (PLAS acts in "
                            "its LatentActionWrapper: pass the wrapped env).")  # fmt: skip


def _recorder(
    save_dir: Path, freq: int, start_step: int, buffer: MixedReplayBuffer, model: OffPolicyAlgorithm,
    env: gym.Env | VecEnv, data: OfflineData | ReplayBuffer, recorded_env_actions: bool = False,
) -> OnlineRecorder:  # fmt: skip
    """The run's journal cut at ``start_step`` (its transitions back in ``buffer``), its dataset rewritten, the recorder.

    ``recorded_env_actions``: the buffer takes the journal's env actions as they are, not decoded
    again (the CVAE was updated since they were taken).
    """
    journal = TransitionJournal(save_dir / JOURNAL_DIR)
    rows = journal.cut(start_step)
    if len(rows.get("rewards", ())):
        taken = scale_action(env_action_space(env), rows["env_actions"]) if recorded_env_actions else None
        buffer.extend(rows, env_actions=taken)
    dataset = open_online_dataset(save_dir / ONLINE_DATASET_DIR, model, env, data)
    dataset.add(rows)
    return OnlineRecorder(journal, freq, dataset, env_action_recorder(env))


def finetune(
    model: OffPolicyAlgorithm,
    env: gym.Env | VecEnv,
    data: OfflineData | ReplayBuffer,
    n_env_steps: int,
    settings: FinetuneSettings | None = None,
    *,
    eval_env: gym.Env | VecEnv | None = None,
    eval_freq: int = 5_000,
    n_eval_episodes: int = 10,
    save_dir: str | Path | None = None,
    checkpoint_freq: int | None = None,
    keep_checkpoints: int | None = None,
    resume: bool = False,
    callback: BaseCallback | list[BaseCallback] | None = None,
    progress_bar: bool = False,
    log_interval: int = 1,
    seed: int | None = None,
    tb_log_name: str = "finetune",
    **setting_overrides: Any,
) -> OffPolicyAlgorithm:
    """Fine-tune ``model`` online in ``env`` for ``n_env_steps`` env steps, its replay buffer seeded with ``data``.

    :param model: any SB3 off-policy model trained offline (TD3, SAC, PLAS's TD3 in its latent
        wrapper, DQS, TD3+BC, IQL...). A :class:`~sb3_latent.bc.BC` becomes a TD3 with BC's actor
        and a fresh critic (:func:`~sb3_latent.finetune.adapt.bc_as_td3`), which is returned.
    :param env: the env it acts in (PLAS: the ``LatentActionWrapper``), one env; seeded with ``seed``.
    :param data: the dataset (an :class:`OfflineData`; PLAS: encoded with ``env.latent_buffer``) or
        a full SB3 replay buffer of it.
    :param n_env_steps: env steps of the whole fine-tune run (with ``resume``: including those done).
    :param settings: :class:`FinetuneSettings`; ``setting_overrides`` are its fields by keyword.
        PLAS's CVAE stays frozen unless ``cvae_update_freq > 0`` (:mod:`sb3_latent.finetune.cvae`:
        the policy's, ``env``'s and ``eval_env``'s copies updated together, the buffer re-encoded,
        ``save_dir/cvae.safetensors`` rewritten with each checkpoint).
    :param eval_env: evaluated before the first step (the offline score), every ``eval_freq`` env
        steps and at the end, ``n_eval_episodes`` episodes each (``evaluations.npz`` in ``save_dir``).
    :param save_dir: the run's folder: ``checkpoints/`` every ``checkpoint_freq`` env steps (default
        ``eval_freq``) and on Ctrl-C, ``evaluations.npz``, ``best_model.zip``, the journal of online
        transitions (``online/``) and the Minari dataset of them (``online_dataset/``).
    :param resume: ``model`` was loaded from the newest checkpoint in ``save_dir/checkpoints``:
        continue its step count, its evaluations and the transitions it had collected by then.
    :return: the fine-tuned model; ``model.finetune_stats`` has the online steps and gradient steps.
    """
    settings = FinetuneSettings.from_dict({**vars(settings or FinetuneSettings()), **setting_overrides})
    if n_env_steps < 0:
        raise FinetuneError(f"n_env_steps must be >= 0, got {n_env_steps}.")
    if resume and save_dir is None:
        raise FinetuneError("resume=True continues the run in save_dir: pass save_dir.")
    model, settings = _online_model(model, env, eval_env, settings, seed)
    # before the buffer: the wrappers get the policy's CVAE (a checkpoint's) and encode the dataset with it
    online_cvae = OnlineCVAE(model, (env, eval_env), settings) if settings.cvae_update_freq else None
    buffer = _online_buffer(model, env, data, settings, settings.buffer_size or max(n_env_steps, 1), seed)
    start_step = int(model.num_timesteps) if resume else 0
    freq, save = checkpoint_freq or eval_freq or 10_000, None if save_dir is None else Path(save_dir)
    recorder = None if save is None else _recorder(save, freq, start_step, buffer, model, env, data,
                                                   recorded_env_actions=online_cvae is not None)  # fmt: skip
    cvae_callback = None if online_cvae is None else _cvae_callback(online_cvae, buffer, freq, save, resume, start_step)
    interrupt = DeferredInterrupt()
    eval_callback = None if eval_env is None else _eval_callback(
        model, eval_env, data, buffer, n_eval_episodes, eval_freq, save, resume, start_step
    )  # fmt: skip
    own = _own_callbacks(recorder, interrupt, eval_callback, save, freq, keep_checkpoints, start_step)
    start = OnlineStart(None if resume else eval_callback, 0 if resume else settings.critic_warmup_steps, resumed=resume)
    chained = CallbackList([*([cvae_callback] if cvae_callback else []), start, *_callback_list(callback), *own])
    with interrupt:
        OffPolicyAlgorithm.learn(model, max(0, n_env_steps - start_step), callback=chained, log_interval=log_interval,
                                 tb_log_name=tb_log_name, reset_num_timesteps=not resume, progress_bar=progress_bar)  # fmt: skip
    if interrupt.pending:
        if recorder is not None and save is not None:
            _interrupt_checkpoint(model, recorder, cvae_callback, save)
        raise KeyboardInterrupt
    _finish(eval_callback, recorder, cvae_callback)
    model.finetune_stats = _stats(model, settings, buffer, recorder, online_cvae)  # type: ignore[attr-defined]
    return model


def _online_model(
    model: OffPolicyAlgorithm, env: gym.Env | VecEnv, eval_env: gym.Env | VecEnv | None, settings: FinetuneSettings,
    seed: int | None,
) -> tuple[OffPolicyAlgorithm, FinetuneSettings]:  # fmt: skip
    """The model that learns online (a BC: a TD3 with its actor), its envs checked, and the settings resolved for it."""
    from_bc = isinstance(model, BC)
    if from_bc:
        model = bc_as_td3(model, env, seed=seed)
    _check_env(model, env, "env")
    if eval_env is not None:
        if eval_env is env:
            raise FinetuneError("eval_env must be an env of its own: evaluating in the training env would cut its episodes.")
        _check_env(model, eval_env, "eval_env")
    return model, settings.resolved(model, from_bc)


def _online_buffer(
    model: OffPolicyAlgorithm, env: gym.Env | VecEnv, data: OfflineData | ReplayBuffer, settings: FinetuneSettings,
    capacity: int, seed: int | None,
) -> MixedReplayBuffer:  # fmt: skip
    """The model set up for SB3's ``learn()``: its mixed buffer, online settings, seed and env."""
    buffer = mixed_buffer(model, env, data, capacity, settings.offline_fraction)
    configure(model, settings)
    model.replay_buffer = buffer
    if seed is not None:
        model.set_random_seed(seed)
    model.set_env(env if isinstance(env, VecEnv) else vec_env(env, seed))
    return buffer


def _cvae_callback(
    online_cvae: OnlineCVAE, buffer: MixedReplayBuffer, freq: int, save: Path | None, resume: bool, start_step: int
) -> CVAEUpdateCallback:
    online_cvae.buffer = buffer
    if resume:  # the journal's latents were chosen for the CVAE of their time
        online_cvae.reencode()
    callback = CVAEUpdateCallback(online_cvae, freq, None if save is None else save / CVAE_FILE, resumed=resume)
    callback.n_calls = start_step
    return callback


def _eval_callback(
    model: OffPolicyAlgorithm, eval_env: gym.Env | VecEnv, data: OfflineData | ReplayBuffer, buffer: MixedReplayBuffer,
    n_eval_episodes: int, eval_freq: int, save: Path | None, resume: bool, start_step: int,
) -> OfflineEvalCallback:  # fmt: skip
    """The evaluation in ``eval_env``; a resumed run's keeps the evaluations logged up to ``start_step``."""
    score_fn = data.normalized_score if isinstance(data, OfflineData) and data.has_ref_scores else buffer.score_fn
    callback = OfflineEvalCallback(
        eval_env, score_fn=score_fn, n_eval_episodes=n_eval_episodes, eval_freq=eval_freq, verbose=model.verbose,
        log_path=None if save is None else str(save), best_model_save_path=None if save is None else str(save),
    )  # fmt: skip
    if resume:
        callback.restore(start_step)
    return callback


def _own_callbacks(
    recorder: OnlineRecorder | None, interrupt: DeferredInterrupt, eval_callback: OfflineEvalCallback | None,
    save: Path | None, freq: int, keep_checkpoints: int | None, start_step: int,
) -> list[BaseCallback]:  # fmt: skip
    """Logging, the journal, Ctrl-C, the evaluation and the checkpoints, counting from ``start_step``."""
    own = [GradientStepLogger(), *([recorder] if recorder else []), StopOnInterrupt(interrupt),
           *([eval_callback] if eval_callback else [])]  # fmt: skip
    if save is not None:  # after the recorder: the transitions of a checkpoint's step are on disk before it
        own.append(AtomicCheckpointCallback(freq, str(save / CHECKPOINT_DIR), CHECKPOINT_PREFIX, keep=keep_checkpoints,
                                            best_step=None if eval_callback is None else eval_callback.best_step))  # fmt: skip
    for cb in own:
        cb.n_calls = start_step
    return own


def _callback_list(callback: BaseCallback | list[BaseCallback] | None) -> list[BaseCallback]:
    return list(callback) if isinstance(callback, list) else ([callback] if callback else [])


def _interrupt_checkpoint(
    model: OffPolicyAlgorithm, recorder: OnlineRecorder, cvae_callback: CVAEUpdateCallback | None, save: Path
) -> None:
    """Ctrl-C: the journal and the CVAE on disk first, then the checkpoint they belong to."""
    recorder.flush()
    if cvae_callback is not None:
        cvae_callback.save()
    save_interrupt_checkpoint(model, save / CHECKPOINT_DIR, "env step")


def _finish(
    eval_callback: OfflineEvalCallback | None, recorder: OnlineRecorder | None, cvae_callback: CVAEUpdateCallback | None
) -> None:
    """The final evaluation, the journal's last transitions and the CVAE written."""
    if eval_callback is not None:
        eval_callback.evaluate_now()
    if recorder is not None:
        recorder.finish()
    if cvae_callback is not None:
        cvae_callback.save()


def _stats(
    model: OffPolicyAlgorithm, settings: FinetuneSettings, buffer: MixedReplayBuffer, recorder: OnlineRecorder | None,
    online_cvae: OnlineCVAE | None,
) -> dict[str, Any]:  # fmt: skip
    """``model.finetune_stats``: the online steps, gradient steps, settings, transitions and CVAE updates."""
    return {
        "env_steps": int(model.num_timesteps),
        "gradient_steps": online_gradient_steps(model),
        "settings": vars(settings),
        "offline_transitions": buffer.n_offline,
        "online_transitions": buffer.n_online,
        "online_episodes": None if recorder is None or recorder.dataset is None else recorder.dataset.n_episodes,
        "cvae_updates": None if online_cvae is None else online_cvae.n_updates,
    }
