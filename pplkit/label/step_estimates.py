"""What the critic pass returns: per-step oracle quantities (:class:`StepEstimates`) and its counts (:class:`PassStats`).

Plain numpy records, apart from the torch pass that fills them (:mod:`pplkit.label.critic_pass`),
so that the score models and the label stage's settings import without torch. Re-exported by
:mod:`pplkit.label.critic`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

ProgressFn = Callable[[int, int], None]  # progress(done, total) of a pass


@dataclasses.dataclass
class PassStats:
    """What the critic pass did: distinct states, (state, action) critic evaluations, seconds.

    ``mc_*``: mc-advantage's Monte-Carlo pass (distinct states rolled out from, env steps, seconds).
    """

    value_states: int = 0
    critic_pairs: int = 0
    kl_states: int = 0
    critic_seconds: float = 0.0
    kl_seconds: float = 0.0
    kl_clamped_states: int = 0
    mc_states: int = 0
    mc_env_steps: int = 0
    mc_seconds: float = 0.0


@dataclasses.dataclass
class StepEstimates:
    """Per-step oracle quantities, (T,) float64; 0 where ``has_value`` / ``has_kl`` is false.

    ``q`` = Q(s_t, a_t) of the recorded action; ``v``/``v_var`` = V(s_t) and the variance of
    that N-sample mean; ``v_soft``/``v_soft_var`` likewise for V_soft; ``kl`` = KL(β ‖ π*)(s_t)
    with the config's log-std floor; ``kl_unbounded`` the same KL without it and
    ``kl_clamped (T,) bool`` the steps where the floor changed a log-std (``None`` without a floor).
    """

    q: np.ndarray
    v: np.ndarray
    v_var: np.ndarray
    v_soft: np.ndarray
    v_soft_var: np.ndarray
    kl: np.ndarray
    has_value: np.ndarray
    has_kl: np.ndarray
    stats: PassStats
    kl_unbounded: np.ndarray | None = None
    kl_clamped: np.ndarray | None = None


__all__ = ["PassStats", "ProgressFn", "StepEstimates"]
