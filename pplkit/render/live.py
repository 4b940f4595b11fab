"""Frames while recording (``pplkit record --render``): the frame source the recorder is handed.

:class:`LiveFrames` selects the OpenGL backend for this process (it must come before anything
imports MuJoCo: :func:`pplkit.render.backend.use_backend` raises otherwise) and gives the
recorder one :class:`~pplkit.render.frames.FrameRenderer` per env. Frames are the same
pixels :func:`pplkit.render.rollouts.render_rollouts` renders later from the stored states
(same settings and backend; tests/test_render_rollouts.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import gymnasium as gym
import numpy as np

from pplkit.errors import PplkitError
from pplkit.render.backend import choose_backend, use_backend
from pplkit.render.frames import FrameRenderer, RenderSettings, model_camera


class LiveFrames:
    """Renders an env's current state at ``settings`` (a :class:`pplkit.record.slot.FrameSource`).

    Attributes:
        settings: the settings, ``backend`` set (chosen here when it is ``""``).
        size: frame height and width in pixels.
        attrs: the ``render`` attribute of the file (settings, MuJoCo version, coverage ``all``).
    """

    def __init__(self, settings: RenderSettings) -> None:
        import dataclasses

        backend = settings.backend or choose_backend()
        use_backend(backend)  # before MuJoCo is imported (raises if it was, with another backend)
        self.settings = dataclasses.replace(settings, backend=backend)
        self.size = int(settings.size)
        self.attrs: dict[str, Any] = {**self.settings.to_attrs(),
                                      "coverage": {"mode": "all", "final": True, "labels": None, "while_recording": True}}
        self._renderers: list[FrameRenderer] = []

    def check(self, env: gym.Env) -> None:
        """Raise :class:`PplkitError` unless ``env`` is a MuJoCo env whose model has the camera."""
        from pplkit.record.sim_state import sim_state_spec

        if sim_state_spec(env) is None:
            raise PplkitError(f"{env.spec.id if env.spec else 'this env'} is not a MuJoCo env: it has nothing to render",
                              "render Meta-World or Gymnasium MuJoCo tasks; drop --render")
        model_camera(cast(Any, env.unwrapped).model, self.settings.camera, env.spec.id if env.spec else "this env")

    def renderer(self, env: gym.Env) -> Callable[[], np.ndarray]:
        """``env``'s current state as ``(size, size, 3) uint8``; a camera the model lacks raises :class:`PplkitError`."""
        renderer = FrameRenderer(env, self.settings)  # a camera the model lacks: PplkitError (model_camera)
        self._renderers.append(renderer)
        return renderer.render_current

    def close(self) -> None:
        """Release the renderers' OpenGL contexts."""
        for renderer in self._renderers:
            renderer.close()
        self._renderers = []


__all__ = ["LiveFrames"]
