"""The small SB3 callbacks of a fine-tune run: its start, Ctrl-C, and the gradient-step count."""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback

from sb3_latent.checkpoints import DeferredInterrupt
from sb3_latent.evaluation import OfflineEvalCallback
from sb3_latent.finetune.adapt import warm_up_critic


def online_gradient_steps(model: object) -> int:
    """Gradient steps made since the fine-tune started (``_n_updates`` counts the offline ones too)."""
    return int(getattr(model, "_n_updates", 0) - getattr(model, "_finetune_start_updates", 0))


class GradientStepLogger(BaseCallback):
    """Logs ``time/gradient_steps``, the fine-tune's gradient steps, next to SB3's env steps (``time/total_timesteps``)."""

    def _on_step(self) -> bool:
        self.logger.record("time/gradient_steps", online_gradient_steps(self.model))
        return True


class StopOnInterrupt(BaseCallback):
    """Stops ``learn()`` at the end of the current env step once a Ctrl-C is pending."""

    def __init__(self, interrupt: DeferredInterrupt):
        super().__init__()
        self.interrupt = interrupt

    def _on_step(self) -> bool:
        return not self.interrupt.pending


class OnlineStart(BaseCallback):
    """What happens once ``learn()`` has set up, before the first env step.

    A new run: the evaluation at step 0 (the offline policy's score), then the critic warm-up
    (:func:`~sb3_latent.finetune.adapt.warm_up_critic`); from here gradient steps count as the
    fine-tune's. A resumed run: the ``train()`` call SB3 makes right after the checkpoint's env
    step (the checkpoint was saved by a callback of that step, before it), so a resumed run makes
    as many updates as an uninterrupted one.
    """

    def __init__(self, eval_callback: OfflineEvalCallback | None, critic_warmup_steps: int, resumed: bool):
        super().__init__()
        self.eval_callback, self.critic_warmup_steps, self.resumed = eval_callback, critic_warmup_steps, resumed

    def _on_training_start(self) -> None:
        model = self.model
        if self.resumed:
            every = model.train_freq.frequency  # type: ignore[union-attr]
            n = model.gradient_steps if model.gradient_steps >= 0 else every
            if n > 0 and model.num_timesteps > model.learning_starts and model.num_timesteps % every == 0:
                model.train(gradient_steps=n, batch_size=model.batch_size)
            return
        if self.eval_callback is not None:
            self.eval_callback.evaluate_now()
        warm_up_critic(model, self.critic_warmup_steps)
        model._finetune_start_updates = model._n_updates  # type: ignore[attr-defined]

    def _on_step(self) -> bool:
        return True
