"""The frames an export carries: from an ``images`` file, or from the rollouts' own ``frames/*``.

Frames are rows of one rollouts file's steps, so an images file (``pplkit render``) fits the
labels only if it was rendered from the very rollouts the labels were made from: its root
attribute ``rollouts.content_sha256`` must equal the checksum of the labels' rollouts (for
a labels source, the verified checksum of the rollouts file; for a dataset source, the one
its labels' provenance records). A rollouts file written by ``record --render`` (or a dataset
file that carries frames) holds them itself. :func:`export_frames` finds the frames, and
:func:`require_cover` refuses frames that leave a step of a segment an export needs without
a picture, naming the first such segment.

The frames stay on disk (:class:`pplkit.storage.views.DiskArray`): exporters copy or gather
them block by block, never the whole array.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.export.source import ExportSource
from pplkit.storage.h5 import open_h5, read_attr
from pplkit.storage.images import Frames, read_frames, read_images, segment_frame_rows


def rollouts_checksum(src: ExportSource) -> str | None:
    """Content checksum of the rollouts the labels' step rows index.

    A labels source: the rollouts file's, verified by :func:`~pplkit.export.source.load_source`.
    A dataset source holds the steps itself; its labels' provenance names the rollouts file
    they were copied from.
    """
    if src.labels_path != src.rollouts_path:
        return src.rollouts_sha256
    entry = src.labels.provenance.get("rollouts")
    digest = entry.get("content_sha256") if isinstance(entry, dict) else None
    return str(digest) if digest else None


def export_frames(src: ExportSource, images: Path | str | None = None) -> tuple[Frames | None, dict[str, Any] | None]:
    """The frames to export and, for an images file, its provenance entry ``{"path", "content_sha256"}``.

    ``images``: an ``images`` file rendered from the labels' rollouts (checked by checksum).
    Without it, the rollouts file's (or dataset source's) own ``frames/*``, or ``(None, None)``.
    """
    if images is None:
        return read_frames(src.rollouts_path, lazy=True, kinds=("rollouts", "dataset")), None
    path = Path(images)
    if not path.is_file():
        raise PplkitError(f"images file {path} does not exist", "render it with pplkit render ROLLOUTS --out IMAGES")
    frames = read_images(path, lazy=True)
    with open_h5(path) as f:
        images_sha = str(read_attr(f, "content_sha256", ""))
    expected = rollouts_checksum(src)
    rendered = frames.rollouts.get("content_sha256")
    if expected is None or rendered != expected:
        have = f"{expected[:12]}…" if expected else "an unrecorded checksum"
        raise PplkitError(
            f"images file {path} was rendered from rollouts with content checksum {str(rendered)[:12]}…, but the labels "
            f"{src.labels_path} index rollouts {src.rollouts_path} with {have}",
            "render the labels' rollouts file: pplkit render ROLLOUTS --out IMAGES (or pass its images file)",
        )
    if frames.rollouts.get("n_steps") not in (None, src.rollouts.n_steps):
        raise PplkitError(f"images file {path} counts {frames.rollouts.get('n_steps')} steps, the rollouts "
                          f"{src.rollouts.n_steps}", "the images file is damaged; render it again")
    return frames, {"path": str(path), "content_sha256": images_sha}


def require_cover(frames: Frames, src: ExportSource, segments: np.ndarray | None = None, *,
                  origin: str = "the frames") -> np.ndarray:
    """Frame row of the first step of each of ``segments (n,)`` (default: every labelled segment).

    Raises :class:`PplkitError` naming the first segment with a step that has no frame.
    """
    starts = np.asarray(src.labels.segment_step_index, dtype=np.int64)
    segments = np.arange(len(starts), dtype=np.int64) if segments is None else np.asarray(segments, dtype=np.int64)
    rows = segment_frame_rows(frames.step_index, starts[segments], src.length)
    bad = np.flatnonzero(rows < 0)
    if bad.size:
        k = int(segments[bad[0]])
        raise PplkitError(
            f"{origin} lack frames of labelled segment {k} (steps {int(starts[k])}…{int(starts[k]) + src.length - 1}; "
            f"{bad.size} of {len(segments)} segments lack frames, {frames.n_frames} frames in all)",
            "render every step of the rollouts (pplkit render ROLLOUTS --out IMAGES), or at least the labels' segments",
        )
    return rows


def frames_origin(src: ExportSource, images: Path | str | None) -> str:
    """How error messages name where the frames came from."""
    return f"images file {images}" if images is not None else f"the frames/* of {src.rollouts_path}"
