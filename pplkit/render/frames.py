"""Frames of recorded steps: restore each step's simulator state, render it, return uint8 images."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class RenderSettings:
    """How frames are rendered (all of it goes into the provenance of an images file).

    Attributes:
        size: height and width in pixels (CPL's image datasets: 64).
        camera: a camera of the model (Meta-World: ``corner``, ``topview``, ``corner2`` …).
        fast: shadows, reflections and multisampling off. At 64×64 they change little, and
            with software rendering they cost over 10× (a 4096² shadow map per frame).
        backend: ``egl`` or ``osmesa`` (:mod:`pplkit.render.backend`), recorded as used.
    """

    size: int = 64
    camera: str = "corner"
    fast: bool = True
    backend: str = ""

    def to_attrs(self) -> dict[str, Any]:
        import mujoco

        return {**asdict(self), "mujoco_version": mujoco.__version__}


class FrameRenderer:
    """Renders frames of one env (built from the recording's description) at ``settings``."""

    def __init__(self, env: gym.Env, settings: RenderSettings) -> None:
        import mujoco

        self.env = env
        self.settings = settings
        base = env.unwrapped
        model = base.model
        names = [model.camera(i).name for i in range(model.ncam)]
        if settings.camera not in names:
            raise ValueError(f"camera {settings.camera!r} is not in this model (cameras: {', '.join(names) or 'none'})")
        if settings.fast:
            model.vis.quality.offsamples = 0  # read when the renderer's buffers are made
        self._renderer = mujoco.Renderer(model, settings.size, settings.size)
        if settings.fast:
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

    def render_current(self) -> np.ndarray:
        """The env's current state as ``(size, size, 3)`` uint8."""
        self._renderer.update_scene(self.env.unwrapped.data, camera=self.settings.camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()
