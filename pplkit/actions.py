"""The map between a policy's [−1, 1] action square and an env's action Box, shared by record and label.

:class:`ActionScaler` is SB3's affine map (``scale_action`` / ``unscale_action``) in float32,
with the log-Jacobian a density in env units subtracts; :func:`pplkit.envs.action_box` refuses an
action space that is not a flat Box. ``pplkit.record.policies`` samples in the square and sends env
units to ``env.step``; ``pplkit.label.critic_pass`` maps the stored env-unit actions back to
the square the critics were trained in. Shapes: actions ``(..., act_dim)``, float32.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pplkit.envs import action_box

if TYPE_CHECKING:
    import gymnasium as gym


class ActionScaler:
    """The affine map between the policy's [-1, 1] square and the env's action Box (SB3's formulas).

    For a Box that is already [-1, 1] both directions are the identity (no rounding at all).
    """

    def __init__(self, space: gym.spaces.Box) -> None:
        space = action_box(space)
        self.low = np.asarray(space.low, dtype=np.float32)
        self.high = np.asarray(space.high, dtype=np.float32)
        self.unit = bool(np.all(self.low == -1.0) and np.all(self.high == 1.0))
        self.bounded = bool(np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high)))
        # log |d a_env / d a_unit| summed over dimensions, subtracted from unit-space densities
        half = (self.high.astype(np.float64) - self.low.astype(np.float64)) / 2.0
        self.log_jacobian = float(np.sum(np.log(half))) if self.bounded and not self.unit else 0.0

    def unscale(self, unit: np.ndarray) -> np.ndarray:
        """[-1, 1] → env units, float32 (SB3 ``unscale_action``)."""
        unit = np.asarray(unit, dtype=np.float32)
        if self.unit:
            return unit
        return (self.low + 0.5 * (unit + 1.0) * (self.high - self.low)).astype(np.float32)

    def scale(self, action: np.ndarray) -> np.ndarray:
        """env units → [-1, 1], float32 (SB3 ``scale_action``)."""
        action = np.asarray(action, dtype=np.float32)
        if self.unit:
            return action
        return (2.0 * ((action - self.low) / (self.high - self.low)) - 1.0).astype(np.float32)


__all__ = ["ActionScaler"]
