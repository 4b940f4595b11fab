"""Which OpenGL backend MuJoCo renders with: EGL where a GPU driver works, else OSMesa (software).

MuJoCo reads ``MUJOCO_GL`` when ``mujoco`` is imported and cannot switch afterwards, and a
backend that fails can take the process down with it, so each candidate is tried in a
short child process (:func:`probe`) before this process commits to it (:func:`use_backend`).
"""

from __future__ import annotations

import os
import subprocess
import sys

from pplkit.errors import PplkitError

BACKENDS: tuple[str, ...] = ("egl", "osmesa")
# PyOpenGL, which MuJoCo's EGL and OSMesa contexts use, must load the same platform library.
_PYOPENGL_PLATFORM = {"egl": "egl", "osmesa": "osmesa"}
_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos=\"0 0 1\"/><geom size=\".1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "assert r.render().shape == (8, 8, 3)\n"
)
_INSTALL_HINT = ("for software rendering install OSMesa (Debian/Ubuntu: apt-get install libosmesa6; "
                 "see the README), or run on a machine with a GPU driver for EGL")


def backend_environment(backend: str) -> dict[str, str]:
    """The environment variables that select ``backend``."""
    if backend not in BACKENDS:
        raise PplkitError(f"unknown render backend {backend!r}", f"use one of {', '.join(BACKENDS)}")
    return {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": _PYOPENGL_PLATFORM[backend]}


def probe(backend: str, timeout: float = 60.0) -> str | None:
    """``None`` if MuJoCo renders with ``backend`` here (tried in a child process), else why not (one line)."""
    env = {**os.environ, **backend_environment(backend)}
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"{backend}: no answer in {timeout:.0f} s"
    if done.returncode == 0:
        return None
    lines = [ln for ln in done.stderr.strip().splitlines() if ln.strip()]
    return f"{backend}: {lines[-1] if lines else f'exit code {done.returncode}'}"


def choose_backend(preferred: str | None = None) -> str:
    """The backend to render with: ``preferred`` (or ``MUJOCO_GL`` if set) if it works, else EGL, else OSMesa.

    Raises :class:`PplkitError` naming what each candidate said when none works.
    """
    asked = preferred or os.environ.get("MUJOCO_GL") or None
    candidates = [asked] if asked else list(BACKENDS)
    reasons = []
    for backend in candidates:
        if backend not in BACKENDS:
            raise PplkitError(f"unknown render backend {backend!r}", f"use one of {', '.join(BACKENDS)}")
        why = probe(backend)
        if why is None:
            return backend
        reasons.append(why)
    raise PplkitError("MuJoCo cannot render here (" + "; ".join(reasons) + ")", _INSTALL_HINT)


def use_backend(backend: str) -> None:
    """Select ``backend`` for this process; raises if MuJoCo was already imported with another one."""
    if "mujoco" in sys.modules:
        current = os.environ.get("MUJOCO_GL", "")
        if current != backend:
            raise PplkitError(f"MuJoCo was imported before the render backend was chosen (MUJOCO_GL={current!r})",
                              "choose the backend before building any MuJoCo env, or render in a new process")
    os.environ.update(backend_environment(backend))
