"""Units of rendering work: runs of whole episodes, rendered in a process whose OpenGL backend is set.

A :class:`RenderJob` names the rollouts file (by path and content checksum), the episodes of
one unit and the step rows of each to render; :func:`render_unit` renders them and returns
the unit's frames (:data:`UNIT_KEYS`), which the driver journals and later writes into the
images file. A unit reads the rows it needs from the rollouts file itself, so a job is small
whatever the number of steps (units on a cluster need the file on a shared filesystem).

For each episode the env is reset as recorded (``episodes/seed``), then every row is
restored (:func:`pplkit.record.sim_state.restore_step`) and rendered; the final observation
s_T is the last row restored and stepped with its recorded action (the step reproduces bit
for bit, so the view is the one a live render after that step shows).

MuJoCo fixes its OpenGL backend when it is first imported (``MUJOCO_GL``). :func:`render_unit`
therefore renders in this process only if MuJoCo is not imported yet (it then selects the
backend) or was imported with the job's backend; otherwise — a Ray worker that already
stepped envs, a test process — it renders in a fresh child process (:func:`worker_pool`)
that inherits the backend's environment variables before it imports anything.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from pplkit.executor import kill_pool
from pplkit.render.backend import backend_environment, use_backend
from pplkit.render.frames import RenderSettings

# What a unit returns: frames of its rows in order, their rows, and (every-step coverage) the
# views of its episodes' final observations.
UNIT_KEYS = ("image", "step_index", "final_image", "episodes", "seconds")


@dataclasses.dataclass(frozen=True)
class RenderJob:
    """One unit: episodes ``episodes`` of a rollouts file, rows ``rows[i]`` of episode ``episodes[i]``.

    Attributes:
        unit: the unit's index (its journal key).
        rollouts_path: the rollouts file (read by the unit).
        rollouts_sha256: its content checksum (a unit refuses a file that changed).
        settings: render settings, ``backend`` set.
        episodes: episode rows (of ``episodes/*``), increasing.
        rows: per episode, ``(n_i,) int64`` step rows to render, increasing (may be empty).
        final: also render each episode's final observation.
    """

    unit: int
    rollouts_path: str
    rollouts_sha256: str
    settings: RenderSettings
    episodes: tuple[int, ...]
    rows: tuple[np.ndarray, ...]
    final: bool

    @property
    def n_frames(self) -> int:
        """Frames this unit renders, final observations included."""
        return int(sum(len(r) for r in self.rows)) + (len(self.episodes) if self.final else 0)


def backend_ready(backend: str) -> bool:
    """Whether this process can render with ``backend`` (MuJoCo not imported yet, or imported with it)."""
    return "mujoco" not in sys.modules or os.environ.get("MUJOCO_GL") == backend


def render_unit(job: RenderJob) -> dict[str, np.ndarray]:
    """Render one unit here if this process can use the backend, else in a fresh child process.

    Returns ``image (n, H, W, 3) uint8``, ``step_index (n,) int64``, ``final_image (e, H, W, 3)
    uint8`` (``e = 0`` unless ``job.final``), ``episodes (e,) int64`` and ``seconds`` (the
    rendering time, float64 scalar).
    """
    if backend_ready(job.settings.backend):
        return render_here(job)
    with worker_pool(1, job.settings.backend) as pool:
        return pool.submit(render_here, job).result()


# Per process: the rollouts being rendered and one env with its renderer (built once per worker).
_open: dict[str, Any] = {}


def _rollouts(job: RenderJob) -> Any:
    from pplkit.errors import PplkitError
    from pplkit.storage.rollouts import read_rollouts

    key = (job.rollouts_path, job.rollouts_sha256)
    r = _open.get("rollouts")
    if r is None or _open.get("rollouts_key") != key:
        r = read_rollouts(job.rollouts_path, lazy=True)
        _open.update(rollouts=r, rollouts_key=key)
    if r.attrs.get("content_sha256") != job.rollouts_sha256:
        _open.pop("rollouts", None)
        _open.pop("rollouts_key", None)
        raise PplkitError(f"rollouts file {job.rollouts_path} changed while it was being rendered",
                          "render it again (without --resume)")
    return r


def _renderer(job: RenderJob, env_json: str) -> tuple[Any, Any]:
    from pplkit.envs import EnvDescription, make_env
    from pplkit.render.frames import FrameRenderer

    key = (env_json, job.settings)
    if _open.get("renderer_key") != key:
        old = _open.pop("renderer", None)
        if old is not None:
            old[1].close()
            old[0].close()
        env = make_env(EnvDescription.from_json(env_json))
        _open.update(renderer=(env, FrameRenderer(env, job.settings)), renderer_key=key)
    return _open["renderer"]


def render_here(job: RenderJob) -> dict[str, np.ndarray]:
    """Render ``job`` in this process (see :func:`render_unit` for the result)."""
    from pplkit.record.sim_state import SimStateSpec, restore_step

    use_backend(job.settings.backend)
    r = _rollouts(job)
    env, renderer = _renderer(job, r.env.to_json())
    spec = SimStateSpec.from_attrs(r.sim_state_spec)
    size = job.settings.size
    n = int(sum(len(rows) for rows in job.rows))
    image = np.empty((n, size, size, 3), np.uint8)
    step_index = np.empty(n, np.int64)
    final = np.empty((len(job.episodes) if job.final else 0, size, size, 3), np.uint8)
    t0 = time.perf_counter()
    i = 0
    for e, (episode, rows) in enumerate(zip(job.episodes, job.rows)):
        lo = int(r.episode_offset[episode])
        length = int(r.episode_length[episode])
        seed = int(r.episode_seed[episode])
        hi = lo + length
        first = int(rows[0]) if len(rows) else hi - 1
        last = int(rows[-1]) if len(rows) and not job.final else hi - 1
        # One read of the rows this episode needs (states, observations), then restore them in order.
        states = np.asarray(r.sim_state[first:last + 1], dtype=np.float64)
        observations = np.asarray(r.observations[first:last + 1])
        reset: int | None = seed  # the first restore resets the env with its seed, the rest do not
        for row in rows:
            j = int(row) - first
            restore_step(env, spec, states[j], observations[j], int(row) - lo, reset_seed=reset)
            reset = None
            image[i] = renderer.render_current()
            step_index[i] = int(row)
            i += 1
        if job.final:
            j = hi - 1 - first
            restore_step(env, spec, states[j], observations[j], length - 1, reset_seed=reset)
            env.step(np.asarray(r.actions[hi - 1]))
            final[e] = renderer.render_current()
    return {"image": image, "step_index": step_index, "final_image": final,
            "episodes": np.asarray(job.episodes, np.int64), "seconds": np.asarray(time.perf_counter() - t0)}


def _init_worker() -> None:
    # Ctrl-C goes to the driver, which stops the workers itself (no traceback from each of them).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@contextlib.contextmanager
def worker_pool(processes: int, backend: str) -> Iterator[concurrent.futures.ProcessPoolExecutor]:
    """``processes`` fresh worker processes (spawn) that render with ``backend``.

    The backend's variables are in this process's environment while the workers start, so
    each worker has them before anything in it imports MuJoCo. On any error (Ctrl-C
    included) the workers are stopped at once instead of finishing their units.
    """
    saved = {k: os.environ.get(k) for k in backend_environment(backend)}
    os.environ.update(backend_environment(backend))
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=max(1, int(processes)),
                                                  mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_init_worker)
    try:
        yield pool
    except BaseException:
        kill_pool(pool)
        raise
    else:
        pool.shutdown(wait=True)
    finally:  # this process keeps its own settings
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


__all__ = ["UNIT_KEYS", "RenderJob", "backend_ready", "render_here", "render_unit", "worker_pool"]
