"""Rendering recorded steps to images, from the simulator states that ``record`` stores.

* Entry points: :func:`pplkit.render.backend.choose_backend` (which OpenGL MuJoCo uses),
  :class:`pplkit.render.frames.FrameRenderer` (states → uint8 frames).
* Config: :class:`pplkit.render.frames.RenderSettings` (size, camera, quality flags, backend).
* Output: ``(N, H, W, 3)`` uint8 frames.

MuJoCo picks its OpenGL backend once, when ``mujoco`` is first imported, from the
``MUJOCO_GL`` variable; so rendering runs in a process that calls
:func:`~pplkit.render.backend.use_backend` before anything imports MuJoCo.
"""
