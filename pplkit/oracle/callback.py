"""The SB3 callback of a training run: evaluations, checkpoints, resume checkpoints and progress, at scheduled steps only.

The callback does one integer comparison per environment step (SB3 calls it anyway); all
other work happens only at evaluation, checkpoint and progress steps, in
:class:`pplkit.oracle.run.TrainingRun`.
"""

from __future__ import annotations

from typing import Any

from pplkit.oracle.run import TrainingRun


def make_callback(run: TrainingRun) -> Any:
    """An SB3 ``BaseCallback`` that drives ``run`` (see the module docstring)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class OracleCallback(BaseCallback):
        """Evaluate, save checkpoints, checkpoint for resume and report progress at scheduled steps only."""

        def __init__(self) -> None:
            super().__init__(verbose=0)
            self._next = 0
            self._resume_due = False

        def _on_rollout_start(self) -> None:
            # a resume checkpoint is taken between two steps, once the last one's transition is
            # stored and its gradient step done: nothing is pending, so a resume is exact
            if self._resume_due:
                self._resume_due = False
                run.save_resume(self.model, self.model.num_timesteps)

        def _on_training_start(self) -> None:
            self._schedule(self.model.num_timesteps)

        def _schedule(self, step: int) -> None:
            c = run.config

            def after(every: int) -> int:
                return (step // every + 1) * every if every > 0 else c.steps + 1

            self._next_progress = after(run.progress_every)
            self._next_eval = after(c.eval_every)
            self._next_dense = after(run.dense_every)
            if c.dense_until is not None and self._next_dense > c.dense_until:  # past the window: none more
                self._next_dense = c.steps + 1
            self._next_ckpt = after(c.checkpoint_every)
            self._next = min(self._next_progress, self._next_eval, self._next_dense, self._next_ckpt)

        def _on_step(self) -> bool:
            step = self.num_timesteps
            if step < self._next:  # the only per-step work
                return True
            stop = False
            if step >= self._next_eval:
                stop = run.evaluate(self.model, step)
            elif step >= self._next_dense:
                run.dense_save(self.model, step)
            if step >= self._next_ckpt and step < run.config.steps and not stop:
                self._resume_due = True  # written at the next rollout start (see _on_rollout_start)
            run.reporter.step(step)
            self._schedule(step)
            return not stop

    return OracleCallback()
