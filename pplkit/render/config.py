"""The options of a rendering (``pplkit render``, a recipe's ``[images]``), declared once.

:class:`RenderConfig` carries its option schema (:mod:`pplkit.options`): ``pplkit render``'s
options are generated from it and a recipe's ``[images]`` section is checked by it, so a
value is refused the same way in both. :meth:`RenderConfig.settings` gives the
:class:`~pplkit.render.frames.RenderSettings` the renderer uses (and records in provenance).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from pplkit.errors import PplkitError
from pplkit.options import CheckedConfig, option
from pplkit.render.backend import BACKENDS
from pplkit.render.frames import CAMERA_PRESETS, RenderSettings

MAX_SIZE = 1024
QUALITIES = ("fast", "full")
IMAGE_STEPS = ("all", "segments")


@dataclasses.dataclass(frozen=True)
class RenderConfig(CheckedConfig):
    """Every option of ``pplkit render`` but its inputs and output (docs/RENDERING.md).

    Attributes:
        size: image height and width in pixels (CPL's image datasets: 64).
        camera: a camera of the model (Meta-World: ``corner``, ``corner2``, ``topview`` …) or a
            preset of :data:`~pplkit.render.frames.CAMERA_PRESETS` (``cpl``: CPL's zoomed corner2).
        hide_goal: do not draw the model's ``goal`` site (CPL's image envs hide it).
        quality: ``fast`` (no shadows, reflections or multisampling) or ``full`` (the scene's own).
        backend: ``egl`` or ``osmesa``; ``None`` = EGL where it works, else OSMesa.
        processes: worker processes rendering side by side (not part of the result).
        steps: recipes only: ``all`` (every step and final observation) or ``segments`` (the
            steps the labelled segments cover; ``pplkit render --labels`` on the command line).
    """

    size: int = option(64, low=1, high=MAX_SIZE, help="Image height and width in pixels (CPL's image datasets: 64).",
                       hint="pass e.g. --size 64 (CPL's)")
    camera: str = option("corner", help="Camera of the model (Meta-World: corner, corner2, corner3, topview, …), or "
                                        "cpl: CPL's image view (corner2 zoomed in).", hint="pass e.g. --camera corner")
    hide_goal: bool = option(False, off_flag="--show-goal",
                             help="Do not draw the goal site (CPL's image envs hide it); default: drawn.")
    quality: str = option("fast", choices=QUALITIES,
                          help="fast: no shadows, reflections or multisampling (over 10× faster in software); "
                               "full: the scene's own.")
    backend: str | None = option(None, choices=BACKENDS,
                                 help="OpenGL backend: egl (GPU) or osmesa (software); default: EGL where it works, "
                                      "else OSMesa.")
    processes: int = option(1, low=1, help="Worker processes rendering side by side.", hint="pass e.g. --processes 2")
    steps: str = option("all", choices=IMAGE_STEPS, cli=False,
                        help="all: every step and final observation; segments: the steps labelled segments cover.")

    def check_rules(self) -> None:
        if not self.camera:
            raise PplkitError("the camera name is empty", "pass e.g. --camera corner")

    def settings(self) -> RenderSettings:
        """The renderer's settings (``backend`` "" = chosen when rendering starts)."""
        return RenderSettings(size=self.size, camera=self.camera, fast=self.quality == "fast",
                              backend=self.backend or "", hide_goal=self.hide_goal)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


__all__ = ["IMAGE_STEPS", "MAX_SIZE", "QUALITIES", "CAMERA_PRESETS", "RenderConfig"]
