"""Rendering recorded steps to images, from the simulator states that ``record`` stores.

* Entry points: :func:`pplkit.render.rollouts.render_rollouts` (a rollouts file → an
  ``images`` file, ``pplkit render``), :class:`pplkit.render.live.LiveFrames` (frames while
  recording, ``record --render``), :func:`pplkit.render.backend.choose_backend` (which
  OpenGL MuJoCo uses), :class:`pplkit.render.frames.FrameRenderer` (an env's state → a frame).
* Config: :class:`pplkit.render.frames.RenderSettings` (size, camera, quality flags, backend);
  :mod:`pplkit.render.coverage` (every step, or the steps labelled segments cover).
* Work: :mod:`pplkit.render.units` (units of whole episodes, rendered in worker processes or
  as executor units).
* Output: ``(N, H, W, 3)`` uint8 frames (docs/RENDERING.md).

MuJoCo picks its OpenGL backend once, when ``mujoco`` is first imported, from the
``MUJOCO_GL`` variable; so rendering runs in a process that calls
:func:`~pplkit.render.backend.use_backend` before anything imports MuJoCo.
"""
