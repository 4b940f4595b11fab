"""Rendered frames of recorded steps: the ``frames/*`` arrays and the ``images`` file kind.

A frame is the view of one step's state s_t (the state ``steps/sim_state[t]`` restores), as
``uint8 (H, W, 3)`` RGB. Frames come in step order with the row of ``steps/*`` they show:

* ``frames/image (F, H, W, 3) uint8``, one frame per HDF5 chunk, always compressed, so a
  segment's read touches its ``L`` frames and nothing else;
* ``frames/step_index (F,) int64``, strictly increasing rows of ``steps/*``;
* optionally, where every step has a frame, ``frames/final_image (E, H, W, 3) uint8``: each
  episode's final observation s_T, which no step row holds (Minari's T + 1 observations).

Every step may have a frame (``pplkit render`` without a labels file, ``record --render``),
or only the steps labelled segments cover. The root attribute ``render`` holds the settings
they were rendered with (:class:`pplkit.render.frames.RenderSettings` attributes, MuJoCo
version and backend included).

An ``images`` file (``pplkit render``) holds only frames and refers to its rollouts file by
path and content checksum (root attribute ``rollouts``); ``rollouts`` and ``dataset`` files
may carry ``frames/*`` themselves. :meth:`Frames.rows_of_steps` maps step rows to frame
rows, which is how the loader gathers ``image_a``/``image_b``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.reader import read_arrays
from pplkit.storage.views import close_views
from pplkit.storage.writer import write_h5

FRAME_KEYS = ("frames/image", "frames/step_index", "frames/final_image")


@dataclass
class Frames:
    """Frames of some steps of one rollouts file.

    Attributes:
        image: ``(F, H, W, 3) uint8`` RGB frames, in memory or an on-disk view
            (:class:`pplkit.storage.views.DiskArray`), or an array source while writing.
        step_index: ``(F,) int64`` row of ``steps/*`` each frame shows, strictly increasing.
        render: the render settings (JSON-able dict: size, camera, fast, backend, mujoco_version).
        rollouts: ``{"path", "content_sha256", "n_steps", "n_episodes"}`` of the rollouts file
            the steps are rows of (an ``images`` file's reference; empty where the frames live
            in that file).
        final_image: ``(E, H, W, 3) uint8`` view of each episode's final observation, or ``None``.
    """

    image: Any
    step_index: np.ndarray
    render: dict[str, Any]
    rollouts: dict[str, Any] = field(default_factory=dict)
    final_image: Any = None

    @property
    def n_frames(self) -> int:
        """F."""
        return int(len(self.step_index))

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return int(self.image.shape[1]), int(self.image.shape[2])

    def covers(self, steps: np.ndarray) -> bool:
        """Whether every row in ``steps`` (any shape) has a frame."""
        steps = np.asarray(steps, dtype=np.int64).ravel()
        if steps.size == 0:
            return True
        pos = np.searchsorted(self.step_index, steps)
        return bool(np.all(pos < self.n_frames) and np.all(self.step_index[np.minimum(pos, self.n_frames - 1)] == steps))

    def rows_of_steps(self, steps: np.ndarray) -> np.ndarray:
        """Frame rows (same shape as ``steps``) of step rows ``steps``.

        Raises :class:`PplkitError` naming the first step without a frame.
        """
        steps = np.asarray(steps, dtype=np.int64)
        flat = steps.ravel()
        pos = np.searchsorted(self.step_index, flat)
        ok = pos < self.n_frames
        ok[ok] = self.step_index[pos[ok]] == flat[ok]
        if not np.all(ok):
            first = int(flat[~ok][0])
            raise PplkitError(f"step row {first} has no rendered frame ({self.n_frames} frames)",
                              "render every step (pplkit render without --labels), or the labels' segments")
        return pos.reshape(steps.shape)

    def to_arrays(self) -> dict[str, Any]:
        """The ``frames/*`` arrays of the schema."""
        arrays = {"frames/image": self.image, "frames/step_index": np.asarray(self.step_index, dtype=np.int64)}
        if self.final_image is not None:
            arrays["frames/final_image"] = self.final_image
        return arrays

    def root_attrs(self) -> dict[str, Any]:
        """Root attributes of a file holding these frames (``render``; an images file also ``rollouts``)."""
        attrs: dict[str, Any] = {"render": json.dumps(self.render, sort_keys=True)}
        if self.rollouts:
            attrs["rollouts"] = json.dumps(self.rollouts, sort_keys=True)
            attrs["n_frames"] = self.n_frames
        return attrs

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any], attrs: dict[str, Any], path: Path | str = "<memory>") -> Frames | None:
        """The frames of a file's arrays and attributes, or ``None`` if it has none."""
        if "frames/image" not in arrays and "frames/step_index" not in arrays:
            return None
        if "frames/image" not in arrays or "frames/step_index" not in arrays:
            raise DatasetFileError(f"{path} has only one of {', '.join(FRAME_KEYS)}", "the file is damaged or incomplete")
        try:
            render = json.loads(attrs["render"])
            rollouts = json.loads(attrs["rollouts"]) if "rollouts" in attrs else {}
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetFileError(f"{path} has frames but no valid render attribute", "the file is damaged or incomplete") from exc
        return cls(arrays["frames/image"], np.asarray(arrays["frames/step_index"], dtype=np.int64), render, rollouts,
                   arrays.get("frames/final_image"))


def segment_frame_rows(step_index: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    """Frame row of the first step of each segment, ``-1`` where a step of the segment has no frame.

    ``step_index (F,)``: strictly increasing step rows with frames; ``starts (K,)``: step row
    of each segment's first step; segments are ``length`` consecutive steps. Because
    ``step_index`` strictly increases, a segment is covered exactly when its first and last
    steps are ``length − 1`` frame rows apart, so its frames are rows ``r … r + length − 1``.
    """
    index = np.asarray(step_index, dtype=np.int64)
    starts = np.asarray(starts, dtype=np.int64)
    F = len(index)
    if F == 0:
        return np.full(starts.shape, -1, dtype=np.int64)
    first = np.searchsorted(index, starts)
    last = first + int(length) - 1
    ok = (last < F) & (first < F)
    ok[ok] &= (index[first[ok]] == starts[ok]) & (index[last[ok]] == starts[ok] + int(length) - 1)
    return np.where(ok, first, -1).astype(np.int64)


def check_frames(frames: Frames, n_steps: int | None = None) -> list[str]:
    """Problems of ``frames`` (empty if consistent); ``n_steps``: T of the steps they index."""
    problems = []
    shape = tuple(frames.image.shape)
    if len(shape) != 4 or shape[3] != 3:
        problems.append(f"frames/image: shape {shape}, expected (F, H, W, 3)")
    elif shape[0] != frames.n_frames:
        problems.append(f"frames/image has {shape[0]} frames, frames/step_index {frames.n_frames}")
    if np.dtype(frames.image.dtype) != np.uint8:
        problems.append(f"frames/image: dtype {frames.image.dtype}, expected uint8")
    idx = frames.step_index
    if idx.size:
        if np.any(np.diff(idx) <= 0):
            problems.append("frames/step_index: not strictly increasing")
        if idx[0] < 0 or (n_steps is not None and idx[-1] >= n_steps):
            problems.append(f"frames/step_index: rows outside 0..{'T-1' if n_steps is None else n_steps - 1}")
    if n_steps is None and frames.rollouts:
        n_steps = frames.rollouts.get("n_steps")
        if isinstance(n_steps, int) and idx.size and idx[-1] >= n_steps:
            problems.append(f"frames/step_index: rows outside 0..{n_steps - 1} of the rollouts file")
    if frames.final_image is not None:
        fshape = tuple(frames.final_image.shape)
        if len(shape) == 4 and fshape[1:] != shape[1:]:
            problems.append(f"frames/final_image: frames of shape {fshape[1:]}, frames/image {shape[1:]}")
        if n_steps is not None and frames.n_frames != n_steps:
            problems.append("frames/final_image: only where every step has a frame")
        n_episodes = frames.rollouts.get("n_episodes") if frames.rollouts else None
        if isinstance(n_episodes, int) and fshape[0] != n_episodes:
            problems.append(f"frames/final_image has {fshape[0]} frames, the rollouts {n_episodes} episodes")
    for key in ("size", "camera"):
        if key not in frames.render:
            problems.append(f"attribute render: lacks {key!r}")
    return problems


def write_images(path: Path | str, frames: Frames, *, command: str | None = None) -> str:
    """Check and write an ``images`` file atomically; return its content checksum.

    ``frames.image`` may be an array source (:func:`pplkit.storage.sources.is_source`), written
    block by block; ``frames.rollouts`` must name the rollouts file.
    """
    if not frames.rollouts.get("content_sha256"):
        raise ValueError("an images file must refer to its rollouts file (frames.rollouts)")
    problems = check_frames(frames)
    if problems:
        raise ValueError("inconsistent frames: " + "; ".join(problems))
    return write_h5(path, "images", frames.to_arrays(), frames.root_attrs(), command=command)


def read_frames(path: Path | str, *, lazy: bool = True, kinds: tuple[str, ...] = ("images", "rollouts", "dataset")) -> Frames | None:
    """The frames of an images (or rollouts, or dataset) file, or ``None`` if it has none.

    ``lazy``: ``image`` stays on disk as a view (read per indexed frame); ``step_index`` is
    read into memory. Raises :class:`DatasetFileError` if the file is bad.
    """
    arrays, attrs = read_arrays(path, kinds=kinds, names=list(FRAME_KEYS), lazy=("frames/image", "frames/final_image") if lazy else ())
    try:
        frames = Frames.from_arrays(arrays, attrs, path)
        if frames is None:
            if attrs.get("kind") == "images":
                raise DatasetFileError(f"{path} lacks required array frames/image", "the file is damaged or incomplete")
            return None
        n_steps = attrs.get("n_steps") if attrs.get("kind") != "images" else None
        problems = check_frames(frames, int(n_steps) if n_steps is not None else None)
    finally:
        close_views(arrays)  # a view reopens the file when read
    if problems:
        raise DatasetFileError(f"{path}: {problems[0]}", "the file is damaged; run pplkit validate")
    return frames


def read_images(path: Path | str, *, lazy: bool = True) -> Frames:
    """The frames of an ``images`` file (see :func:`read_frames`)."""
    frames = read_frames(path, lazy=lazy, kinds=("images",))
    assert frames is not None
    return frames


__all__ = ["FRAME_KEYS", "Frames", "check_frames", "read_frames", "read_images", "segment_frame_rows", "write_images"]
