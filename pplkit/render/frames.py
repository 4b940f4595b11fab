"""Frames of recorded steps: restore each step's simulator state, render it, return uint8 images."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from pplkit.errors import PplkitError

if TYPE_CHECKING:  # annotations only: gymnasium is imported where an env is made
    import gymnasium as gym


@dataclass(frozen=True)
class CameraPreset:
    """A named view: a camera of the model moved and zoomed (rendering only; physics is untouched).

    Attributes:
        camera: the model's camera it starts from.
        fovy: vertical field of view in degrees.
        pos: camera position (x, y, z) in metres, in its parent body's frame (MuJoCo's ``cam_pos``).
        flip_rows: store the image bottom row first, as mujoco_py returned it.
    """

    camera: str
    fovy: float
    pos: tuple[float, float, float]
    flip_rows: bool = False


# CPL's image environments (Meta-World, 64×64) render corner2 zoomed from 60° to 20° and
# moved from (1.3, -0.2, 1.1) to (1.5, -0.35, 1.1), which frames the table across tasks.
# They rendered through mujoco_py, whose images come bottom row first (OpenGL's order) and
# were used unflipped; Meta-World's cameras were set up for that, so the view that
# mujoco.Renderer returns top row first is upside down and the preset flips it back.
CAMERA_PRESETS: dict[str, CameraPreset] = {
    "cpl": CameraPreset(camera="corner2", fovy=20.0, pos=(1.5, -0.35, 1.1), flip_rows=True)}


@dataclass(frozen=True)
class RenderSettings:
    """How frames are rendered (all of it goes into the provenance of an images file).

    Attributes:
        size: height and width in pixels (CPL's image datasets: 64).
        camera: a camera of the model (Meta-World: ``corner``, ``topview``, ``corner2`` …).
        fast: shadows, reflections and multisampling off. At 64×64 they change little, and
            with software rendering they cost over 10× (a 4096² shadow map per frame).
        backend: ``egl`` or ``osmesa`` (:mod:`pplkit.render.backend`), recorded as used.
        hide_goal: the model's ``goal`` site is not drawn (CPL's image envs hide it).
    """

    size: int = 64
    camera: str = "corner"
    fast: bool = True
    backend: str = ""
    hide_goal: bool = False

    def to_attrs(self) -> dict[str, Any]:
        import mujoco

        attrs = {**asdict(self), "mujoco_version": mujoco.__version__}
        if self.camera in CAMERA_PRESETS:
            attrs["camera_preset"] = asdict(CAMERA_PRESETS[self.camera])
        return attrs


def model_camera(model: Any, camera: str, env_id: str = "this env") -> str:
    """The camera of ``model`` that ``camera`` (a camera name, or a preset of :data:`CAMERA_PRESETS`) draws from.

    Raises :class:`~pplkit.errors.PplkitError` naming the model's cameras and the presets when it has none such.
    """
    preset = CAMERA_PRESETS.get(camera)
    name = preset.camera if preset is not None else camera
    cameras = [model.camera(i).name for i in range(model.ncam)]
    if name not in cameras:
        what = f"camera {camera!r}" + (f" (preset of {name!r})" if preset is not None else "")
        raise PplkitError(f"{what} is not in the model of {env_id}",
                          f"use one of {', '.join(cameras) or '(the model has no camera)'}, or a preset: "
                          f"{', '.join(CAMERA_PRESETS)}")
    return name


class FrameRenderer:
    """Renders frames of one env (built from the recording's description) at ``settings``."""

    def __init__(self, env: gym.Env, settings: RenderSettings) -> None:
        import mujoco

        self.env = env
        self.settings = settings
        base: Any = env.unwrapped  # a MuJoCo env: `model` and `data` are MujocoEnv's, not Env's
        model = base.model
        preset = CAMERA_PRESETS.get(settings.camera)
        self._flip = preset is not None and preset.flip_rows
        self._camera = model_camera(model, settings.camera, env.spec.id if env.spec else "this env")
        if preset is not None:  # the model is this renderer's env's own; only drawing reads these
            cam = model.camera(self._camera).id
            model.cam_fovy[cam] = preset.fovy
            model.cam_pos[cam] = preset.pos
        if settings.hide_goal:
            goal = [i for i in range(model.nsite) if model.site(i).name == "goal"]
            for i in goal:  # transparent: drawn as nothing, positions and physics unchanged
                model.site_rgba[i, 3] = 0.0
        if settings.fast:
            model.vis.quality.offsamples = 0  # read when the renderer's buffers are made
        self._renderer = mujoco.Renderer(model, settings.size, settings.size)
        if settings.fast:
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

    def render_current(self) -> np.ndarray:
        """The env's current state as ``(size, size, 3)`` uint8."""
        self._renderer.update_scene(cast(Any, self.env.unwrapped).data, camera=self._camera)
        frame = self._renderer.render()
        return np.ascontiguousarray(frame[::-1]) if self._flip else frame.copy()

    def close(self) -> None:
        self._renderer.close()
