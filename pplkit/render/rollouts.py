"""Render a rollouts file's steps into an ``images`` file: :func:`render_rollouts` (``pplkit render``).

The steps to render (:mod:`pplkit.render.coverage`) are cut into units of whole consecutive
episodes (:func:`split_units`: at most :data:`UNIT_FRAMES` frames, at least
``min(E, MIN_UNITS)`` units, whatever the number of processes, so a resume may use another
``processes``). Units run in ``processes`` fresh worker processes (spawn; each gets the
backend's environment before it imports MuJoCo), or as units of an
:class:`~pplkit.executor.Executor` (``pplkit build --ray``); each returns its frames and this
process writes every file.

Crash safety, as ``record``: every finished unit goes to the journal ``.OUT.parts/``
(:class:`pplkit.record.journal.Journal`, one compressed chunk per unit, the manifest the
fingerprint of the rollouts' checksum, the settings, the coverage and the units);
``resume=True`` renders only the missing units. At the end the images file is assembled
atomically by streaming the chunks in order into it (:func:`pplkit.storage.images.write_images`
with array sources, a few megabytes in memory at a time) and the journal is removed. The same
arguments give the same file content (``content_sha256``), interrupted or not, with any
number of processes.

Provenance: the root attribute ``render`` holds the settings (size, camera, fast, backend,
MuJoCo version) and the coverage (mode, frames, labels file); ``rollouts`` names the rollouts
file by path and content checksum.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, cast

import numpy as np

from pplkit.errors import PplkitError
from pplkit.executor import Executor, Unit
from pplkit.record.journal import Journal
from pplkit.render.backend import choose_backend
from pplkit.render.config import RenderConfig
from pplkit.render.coverage import Coverage, every_step, given_steps, labelled_steps
from pplkit.render.frames import RenderSettings, model_camera
from pplkit.render.units import RenderJob, render_unit, worker_pool
from pplkit.storage.atomic import check_output_path
from pplkit.storage.h5 import ArraySource
from pplkit.storage.images import Frames, write_images
from pplkit.storage.paths import refuse_overlap

UNIT_FRAMES = 512  # frames per unit at most (about one Meta-World episode; 6 MB at 64×64)
MIN_UNITS = 16  # at least this many units where there are as many episodes (balance, little lost to a kill)
JOURNAL_FORMAT = 1


@dataclasses.dataclass
class RenderProgress:
    """Snapshot passed to the progress callback: frames (final observations included)."""

    frames_done: int
    frames_total: int
    frames_this_run: int
    elapsed_s: float
    resumed_units: int


@dataclasses.dataclass
class RenderResult:
    """Outcome of :func:`render_rollouts`.

    Attributes:
        path: the images file written.
        content_sha256: its content checksum.
        n_frames: frames of steps (``frames/image``).
        n_final: frames of final observations (``frames/final_image``; 0 unless every step).
        rendered_frames: frames rendered by this run (resumed units not counted).
        resumed_units / n_units: units taken from the journal / all units.
        render_seconds: wall time of the rendering phase (workers started to last unit back).
        seconds: everything, reading the inputs and writing the file included.
        file_bytes: size of the images file on disk.
        render: the ``render`` attribute written (settings and coverage).
    """

    path: Path
    content_sha256: str
    n_frames: int
    n_final: int
    rendered_frames: int
    resumed_units: int
    n_units: int
    render_seconds: float
    seconds: float
    file_bytes: int
    render: dict[str, Any]

    @property
    def frames_per_s(self) -> float:
        """Frames rendered by this run per second of the whole run."""
        return self.rendered_frames / self.seconds if self.seconds > 0 else float("nan")

    @property
    def bytes_per_frame(self) -> float:
        """Bytes of the file per frame (final observations included)."""
        total = self.n_frames + self.n_final
        return self.file_bytes / total if total else float("nan")


def split_units(episode_rows: list[np.ndarray], final: bool, unit_frames: int = UNIT_FRAMES,
                min_units: int = MIN_UNITS) -> list[list[int]]:
    """Episodes (rows of ``episode_rows`` with frames to render) grouped into units, in order.

    ``episode_rows[e]``: the step rows of episode e to render. Consecutive episodes are packed
    while a unit holds at most ``min(unit_frames, ceil(total / min_units))`` frames; an
    episode is never split. Episodes with nothing to render belong to no unit.
    """
    counts = [len(rows) + (1 if final else 0) for rows in episode_rows]
    total = sum(counts)
    target = max(1, min(unit_frames, -(-total // max(1, min_units))))
    units: list[list[int]] = []
    current: list[int] = []
    held = 0
    for e, n in enumerate(counts):
        if n == 0:
            continue
        if current and held + n > target:
            units.append(current)
            current, held = [], 0
        current.append(e)
        held += n
    if current:
        units.append(current)
    return units


def _episode_rows(coverage: Coverage, offsets: np.ndarray, lengths: np.ndarray) -> list[np.ndarray]:
    """The coverage's rows split by episode."""
    ends = np.concatenate([offsets, [offsets[-1] + lengths[-1]]]) if len(offsets) else np.zeros(1, np.int64)
    bounds = np.searchsorted(coverage.rows, ends)
    return [coverage.rows[bounds[e]:bounds[e + 1]] for e in range(len(offsets))]


def _check_env(r: Any, settings: RenderSettings) -> None:
    """Refuse a camera the model lacks and states of another model, before any work."""
    from pplkit.envs import make_env
    from pplkit.record.sim_state import SimStateSpec, sim_state_spec

    env = make_env(r.env)
    try:
        current = sim_state_spec(env)
        recorded = SimStateSpec.from_attrs(r.sim_state_spec)
        if current is None or current.sizes != recorded.sizes:
            raise PplkitError(f"the simulator states of these rollouts (sizes {recorded.sizes}) do not fit the model of "
                              f"{r.env.env_id} here ({None if current is None else current.sizes})",
                              f"render with the versions that recorded them (MuJoCo {recorded.mujoco_version})")
        model_camera(cast(Any, env.unwrapped).model, settings.camera, r.env.env_id)
    finally:
        env.close()


def _manifest(rollouts_sha: str, render: dict[str, Any], coverage: Coverage, units: list[list[int]]) -> dict[str, Any]:
    rows_sha = hashlib.sha256(np.ascontiguousarray(coverage.rows, dtype="<i8").tobytes()).hexdigest()
    return {"format": JOURNAL_FORMAT, "args": {
        "rollouts_sha256": rollouts_sha, "settings": {k: render[k] for k in ("size", "camera", "fast", "backend",
                                                                             "mujoco_version")},
        "coverage": {"mode": coverage.mode, "final": coverage.final, "rows_sha256": rows_sha},
        "units": [[u[0], u[-1]] for u in units],
    }}


def render_rollouts(
    config: RenderConfig,
    rollouts_path: Path | str,
    out_path: Path | str,
    *,
    steps: Any = None,
    labels_path: Path | str | None = None,
    resume: bool = False,
    executor: Executor | None = None,
    progress: Callable[[RenderProgress], None] | None = None,
    command: str | None = None,
) -> RenderResult:
    """Render recorded steps of ``rollouts_path`` from their simulator states into the images file ``out_path``.

    Args:
        config: the rendering's options (checked when built): size (pixels), camera, quality,
            ``backend`` (``None`` = chosen here, :func:`pplkit.render.backend.choose_backend`:
            EGL, else OSMesa), and ``processes``, worker processes rendering side by side
            (ignored with ``executor``).
        rollouts_path: a rollouts file with ``steps/sim_state`` (``pplkit record`` of a MuJoCo env).
        out_path: the images file to write (atomically; replaced if it exists).
        steps: render only these step rows (any shape); ``None`` with ``labels_path=None``
            renders every step and each episode's final observation (``frames/final_image``).
        labels_path: render only the rows the segments of this labels (or dataset) file
            cover; its provenance must name the rollouts' content checksum.
        resume: continue the journal of an interrupted run with the same arguments.
        executor: run the units on it (:mod:`pplkit.executor`), e.g. Ray tasks.
        progress: called with a :class:`RenderProgress` after each unit.

    Frames are ``uint8 (H, W, 3)`` RGB, ``H = W = config.size``; frame f shows the state
    ``steps/sim_state[step_index[f]]``. Raises :class:`PplkitError` for bad input, before any work.
    """
    from pplkit.storage.rollouts import read_rollouts

    t_start = time.perf_counter()
    rollouts_path, out = Path(rollouts_path), Path(out_path)
    if steps is not None and labels_path is not None:
        raise PplkitError("give the steps to render or a labels file, not both")
    settings, processes = config.settings(), config.processes
    if not rollouts_path.is_file():
        raise PplkitError(f"rollouts file {rollouts_path} does not exist", "check the path")
    check_output_path(out)
    refuse_overlap({"--out": out}, {"the rollouts file it renders": rollouts_path, "the labels file it reads": labels_path})
    r = read_rollouts(rollouts_path, lazy=True)
    if r.attrs.get("kind") != "rollouts":
        raise PplkitError(f"{rollouts_path} is a {r.attrs.get('kind')} file", "pass the rollouts file (pplkit record)")
    if r.sim_state is None:
        raise PplkitError(f"{rollouts_path} has no simulator states (steps/sim_state), so its steps cannot be rendered",
                          "record a MuJoCo env with pplkit record (states are stored by default; not with --no-sim-state)")
    rollouts_sha = str(r.attrs["content_sha256"])
    if labels_path is not None:
        coverage = labelled_steps(labels_path, rollouts_sha, r.n_steps)
    elif steps is not None:
        coverage = given_steps(steps, r.n_steps)
    else:
        coverage = every_step(r.n_steps)
    if coverage.n_frames == 0:
        raise PplkitError("there is no step to render", "pass a labels file with segments, or some step rows")

    # This process renders nothing (its workers do, each with the backend set before MuJoCo is
    # imported), so it leaves its own MUJOCO_GL alone.
    settings = dataclasses.replace(settings, backend=settings.backend or choose_backend())
    backend = settings.backend
    _check_env(r, settings)
    render = {**settings.to_attrs(), "coverage": coverage.describe()}
    offsets = np.asarray(r.episode_offset, dtype=np.int64)
    lengths = np.asarray(r.episode_length, dtype=np.int64)
    per_episode = _episode_rows(coverage, offsets, lengths)
    units = split_units(per_episode, coverage.final)
    size = settings.size
    n_final = r.n_episodes if coverage.final else 0
    total = coverage.n_frames + n_final

    from pplkit.sizes import check_disk

    check_disk(f"rendering {total} frames of {size}×{size}", 2.0 * total * size * size * 3, out.parent,
               "render fewer steps (--labels), a smaller --size, or write to another folder")
    manifest = _manifest(rollouts_sha, render, coverage, units)
    expected = {"image": ((-1, size, size, 3), "uint8"), "step_index": ((-1,), "int64"),
                "final_image": ((-1, size, size, 3), "uint8"), "episodes": ((-1,), "int64")}
    with Journal.open(out, manifest, resume=resume, activity="rendering", items="units") as journal:
        done = _completed(journal, units, per_episode, coverage.final, expected)
        jobs = [RenderJob(u, str(rollouts_path.resolve()), rollouts_sha, settings, tuple(units[u]),
                          tuple(per_episode[e] for e in units[u]), coverage.final)
                for u in range(len(units)) if u not in done]
        state = {"done": sum(sum(len(per_episode[e]) + (1 if coverage.final else 0) for e in units[u]) for u in done),
                 "now": 0}
        t0 = time.perf_counter()

        def keep(job: RenderJob, arrays: dict[str, np.ndarray]) -> None:
            if not np.array_equal(arrays["step_index"], np.concatenate(job.rows)):
                raise RuntimeError(f"unit {job.unit} returned frames of other rows")  # pragma: no cover - a bug
            journal.append(0, job.unit, {k: arrays[k] for k in expected}, compressed=True)
            state["done"] += job.n_frames
            state["now"] += job.n_frames
            if progress is not None:
                progress(RenderProgress(state["done"], total, state["now"], time.perf_counter() - t0, len(done)))

        if progress is not None:
            progress(RenderProgress(state["done"], total, 0, 0.0, len(done)))
        if jobs:
            _run(jobs, keep, processes, executor, backend)
        render_seconds = time.perf_counter() - t0
        frames = Frames(image=_chunk_source(journal, len(units), "image", (coverage.n_frames, size, size, 3)),
                        step_index=coverage.rows, render=render,
                        rollouts={"path": str(rollouts_path), "content_sha256": rollouts_sha, "n_steps": r.n_steps,
                                  "n_episodes": r.n_episodes},
                        final_image=_chunk_source(journal, len(units), "final_image", (n_final, size, size, 3))
                        if coverage.final else None)
        try:
            digest = write_images(out, frames, command=command)
        except PplkitError as exc:
            raise PplkitError(exc.what, f"{exc.hint or 'free disk space'}; the rendered units are kept in "
                              f"{journal.folder}: rerun the same command with --resume to write the file") from exc
        journal.remove()
    r.close()
    return RenderResult(out, digest, coverage.n_frames, n_final, state["now"], len(done), len(units), render_seconds,
                        time.perf_counter() - t_start, os.path.getsize(out), render)


def _completed(journal: Journal, units: list[list[int]], per_episode: list[np.ndarray], final: bool,
               expected: dict[str, Any]) -> set[int]:
    """Units whose journal chunk is readable and holds the frames of the unit's rows."""
    done = set()
    for (p, u), path in sorted(journal.completed().items()):
        arrays = journal.load(path, expected) if p == 0 and u < len(units) else None
        if arrays is None:
            continue
        rows = np.concatenate([per_episode[e] for e in units[u]])
        if (np.array_equal(arrays["step_index"], rows) and np.array_equal(arrays["episodes"], units[u])
                and len(arrays["final_image"]) == (len(units[u]) if final else 0)):
            done.add(u)
        else:
            path.unlink()
    return done


def _chunk_source(journal: Journal, n_units: int, key: str, shape: tuple[int, ...]) -> ArraySource:
    """``key`` of every unit's chunk, in unit order, as an array source (one chunk in memory at a time)."""

    def blocks() -> Iterator[np.ndarray]:
        for u in range(n_units):
            path = journal.folder / f"p000-e{u:07d}.npz"
            try:
                with np.load(path, allow_pickle=False) as data:
                    block = data[key]
            except (OSError, ValueError, KeyError) as exc:
                raise PplkitError(f"journal chunk of unit {u} vanished from {journal.folder}",
                                  "another process touched the journal; rerun with --resume") from exc
            if block.dtype != np.uint8 or block.shape[1:] != shape[1:]:
                raise PplkitError(f"journal chunk of unit {u} in {journal.folder} is damaged", "rerun with --resume")
            yield block

    return ArraySource(shape, np.uint8, blocks)


def _run(jobs: list[RenderJob], keep: Callable[[RenderJob, dict[str, np.ndarray]], None], processes: int,
         executor: Executor | None, backend: str) -> None:
    """Render ``jobs`` in worker processes (or on ``executor``), handing each result to ``keep`` here."""
    if executor is not None:
        units = [Unit(f"render unit {j.unit} (episodes {j.episodes[0]}-{j.episodes[-1]})", render_unit, (j,))
                 for j in jobs]
        executor.run(units, on_result=lambda i, arrays: keep(jobs[i], arrays))
        return
    import concurrent.futures
    from concurrent.futures.process import BrokenProcessPool

    with worker_pool(min(processes, len(jobs)), backend) as pool:
        # A few units in flight per worker: results come back in any order, each journaled at once.
        pending: dict[Any, RenderJob] = {}
        queue = list(jobs)
        while queue or pending:
            while queue and len(pending) < 2 * processes:
                job = queue.pop(0)
                pending[pool.submit(render_unit, job)] = job
            finished, _ = concurrent.futures.wait(pending, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in finished:
                job = pending.pop(future)
                try:
                    arrays = future.result()
                except BrokenProcessPool as exc:
                    raise PplkitError("a rendering worker process died (out of memory, or the OpenGL library crashed)",
                                      "rerun with --resume to continue; try --processes 1 or --backend osmesa") from exc
                keep(job, arrays)


__all__ = ["MIN_UNITS", "UNIT_FRAMES", "RenderProgress", "RenderResult", "render_rollouts",
           "split_units"]
