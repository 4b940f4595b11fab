"""Synthetic frames of a synthetic recording (tests.fixtures_dataset), written as a real images file.

Frame ``f`` of step row ``t`` is a smooth picture that still tells steps apart: a colour
gradient shifted by ``t`` (so JPEG, which Minari uses, keeps it close) with the step row
written into the top-left 4 × 4 block (``R = t % 256``, ``G = t // 256``, ``B = 7``) and, for
an episode's final view, ``B = 200``. Tests compare what exporters and the loader return with
:func:`frame_of_step` exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pplkit.storage.images import Frames, write_images
from tests.fixtures_dataset import DatasetFiles

SIZE = 32
RENDER = {"size": SIZE, "camera": "corner", "fast": True, "backend": "osmesa", "mujoco_version": "test"}


def frame_of_step(t: int, size: int = SIZE, final: bool = False) -> np.ndarray:
    """The synthetic ``(size, size, 3) uint8`` frame of step row ``t`` (``final``: an episode's final view)."""
    y, x = np.mgrid[0:size, 0:size]
    image = np.stack([(x * 4 + t) % 256, (y * 4 + 2 * t) % 256, np.full_like(x, (3 * t) % 256)], axis=-1)
    image[:4, :4] = (t % 256, t // 256, 200 if final else 7)
    return image.astype(np.uint8)


def synthetic_frames(files: DatasetFiles, steps: np.ndarray | None = None, *, final: bool = True,
                     size: int = SIZE, sha256: str | None = None) -> Frames:
    """Frames of ``steps`` (default: every step) of ``files``' rollouts; ``final``: with frames/final_image."""
    r = files.rollouts
    steps = np.arange(r.n_steps, dtype=np.int64) if steps is None else np.asarray(steps, dtype=np.int64)
    image = np.stack([frame_of_step(int(t), size) for t in steps]) if len(steps) else np.zeros((0, size, size, 3), np.uint8)
    last = np.asarray(r.episode_offset) + np.asarray(r.episode_length) - 1
    final_image = np.stack([frame_of_step(int(t), size, final=True) for t in last]) if final else None
    return Frames(image, steps, dict(RENDER, size=size),
                  {"path": str(files.rollouts_path), "content_sha256": sha256 or files.rollouts_sha256,
                   "n_steps": r.n_steps, "n_episodes": r.n_episodes},
                  final_image)


def write_synthetic_images(path: Path, files: DatasetFiles, steps: np.ndarray | None = None, **kwargs: object) -> Frames:
    """Write :func:`synthetic_frames` to the images file ``path``; return the frames written."""
    frames = synthetic_frames(files, steps, **kwargs)  # type: ignore[arg-type]
    write_images(path, frames)
    return frames


def segment_steps(files: DatasetFiles) -> np.ndarray:
    """The sorted step rows the labels' segments cover (what ``pplkit render --labels`` renders)."""
    lb = files.labels
    rows = np.asarray(lb.segment_step_index, dtype=np.int64)[:, None] + np.arange(lb.length)
    return np.unique(rows)
