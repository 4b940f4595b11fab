"""How long a training takes here: the estimate ``pplkit build`` states before it trains an oracle."""

from __future__ import annotations

from pplkit.oracle.config import TrainConfig

# Measured here (2-core machine, one torch thread, 256×256 SAC, Meta-World): ≈ 50 env steps/s
# of learning, and evaluations add about a third at --eval-every 1000.
TRAIN_STEPS_PER_SECOND = 50.0
EVAL_OVERHEAD = 1.35


def estimated_training_seconds(config: TrainConfig) -> float:
    """Wall seconds a full ``config.steps`` run takes on one thread here (evaluations included)."""
    scale = (256 * 256) / max(1, max(config.net) ** 2)  # the gradient step dominates: ∝ width²
    return config.steps / (TRAIN_STEPS_PER_SECOND * min(scale, 4.0)) * EVAL_OVERHEAD


def describe_training(config: TrainConfig) -> str:
    """One line: what training ``config`` starts and how long it may take."""
    seconds = estimated_training_seconds(config)
    span = f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"
    demos = f" with {config.demos} demonstrations" if config.demos else " from scratch"
    stop = (" (stops early once the oracle bar is confirmed)" if config.early_stop else "")
    return (f"train SAC on {config.env}{demos} for up to {config.steps:,} steps, ≈ {span} on one CPU thread here{stop}")
