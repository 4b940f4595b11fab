"""A contact sheet of one labelled pair: the frames of segment a above those of segment b.

So a person can see what a label compares: :func:`pair_frames` gathers every ``every``-th
step's frame of both segments of pair ``m`` (steps ``0, every, 2·every … < L`` of each
segment), and :func:`write_contact_sheet` draws them as a PNG (matplotlib's Agg canvas, no
pyplot state) titled with the label, P(a ≻ b), both scores and both behaviour policies.

The frames come from a ``dataset`` file that carries them (``pplkit export hdf5 --images``),
or from a labels (or dataset) file together with an ``images`` file rendered from the labels'
rollouts (checked by content checksum), or a rollouts file recorded with ``--render``.

Layout, in pixels (the PNG is exactly :func:`sheet_size` big): a title band of
:data:`TITLE_PX`, then per segment a caption band of :data:`CAPTION_PX` and a row of frames,
each frame drawn ``zoom = max(1, 128 // max(H, W))`` times its size (nearest neighbour),
:data:`GAP_PX` apart, inside a margin of :data:`MARGIN_PX`; the width is at least
:data:`MIN_WIDTH_PX` so the captions fit.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.storage.atomic import atomic_output
from pplkit.storage.h5 import open_h5, read_attr
from pplkit.storage.images import Frames, read_frames
from pplkit.storage.labels import Labels, read_labels
from pplkit.storage.views import gather

TITLE_PX = 54
CAPTION_PX = 34
GAP_PX = 4
MARGIN_PX = 8
MIN_WIDTH_PX = 560
# A power of two: width / DPI * DPI is then exact in floating point, so the PNG is exactly sheet_size().
DPI = 64
BACKGROUND = 255


@dataclasses.dataclass
class PairFrames:
    """The frames of one pair and what the sheet writes about it.

    Attributes:
        pair: row of ``pairs/*``.
        segments: ``(2,)`` segment rows of a and b.
        offsets: ``(n,)`` steps within the segments whose frames are shown.
        steps: ``(2, n)`` rows of ``steps/*`` shown.
        frames: ``(2, n, H, W, 3) uint8``, row 0 segment a, row 1 segment b.
        title: the sheet's title lines; ``captions``: one per segment.
    """

    pair: int
    segments: np.ndarray
    offsets: np.ndarray
    steps: np.ndarray
    frames: np.ndarray
    title: str
    captions: tuple[str, str]


def _label_text(label: float) -> str:
    if label > 0.5:
        return f"label {label:g} (a preferred)"
    if label < 0.5:
        return f"label {label:g} (b preferred)"
    return f"label {label:g} (tie)"


def _frames_of(path: Path, labels: Labels, images: Path | str | None) -> Frames:
    """The frames that show ``labels``' steps: ``images``' (checked by checksum), else the file's own."""
    if images is None:
        frames = read_frames(path, lazy=True, kinds=("labels", "dataset"))
        if frames is None:
            raise PplkitError(f"{path} has no rendered frames",
                              "render the rollouts (pplkit render) and pass the images file with --images, or plot a "
                              "dataset exported with pplkit export hdf5 --images")
        return frames
    images = Path(images)
    frames = read_frames(images, lazy=True, kinds=("images", "rollouts"))
    if frames is None:
        raise PplkitError(f"{images} has no rendered frames", "pass an images file (pplkit render)")
    with open_h5(images) as f:
        kind, own = read_attr(f, "kind"), read_attr(f, "content_sha256")
    rendered = frames.rollouts.get("content_sha256") if kind == "images" else own
    entry = labels.provenance.get("rollouts") if isinstance(labels.provenance, dict) else None
    expected = entry.get("content_sha256") if isinstance(entry, dict) else None
    if not expected or rendered != expected:
        raise PplkitError(
            f"{images} shows rollouts with content checksum {str(rendered)[:12]}…, but the labels {path} were made from "
            f"rollouts with {str(expected)[:12] + '…' if expected else 'an unrecorded checksum'}",
            "pass the images file rendered from the labels' rollouts")
    return frames


def pair_frames(path: Path | str, pair: int, *, every: int = 8, images: Path | str | None = None) -> PairFrames:
    """The frames of pair ``pair`` of a labels or dataset file (every ``every``-th step of each segment).

    Raises :class:`PplkitError` without frames, for a pair out of range, or where a shown step
    has no frame.
    """
    path = Path(path)
    if every < 1:
        raise PplkitError(f"--every {every} must be at least 1", "pass e.g. --every 8")
    labels = read_labels(path)
    M = labels.n_pairs
    if not -M <= pair < M or M == 0:
        raise PplkitError(f"pair {pair} is out of range: {path} has {M} pairs", f"pass a pair 0..{max(M - 1, 0)}")
    pair = int(pair) % M
    frames = _frames_of(path, labels, images)
    L = int(labels.length)
    segments = np.array([labels.pair_a[pair], labels.pair_b[pair]], dtype=np.int64)
    offsets = np.arange(0, L, int(every), dtype=np.int64)
    steps = np.asarray(labels.segment_step_index, dtype=np.int64)[segments][:, None] + offsets
    shown = gather(frames.image, frames.rows_of_steps(steps))
    ids = [p.id for p in labels.policies]
    policy = np.asarray(labels.segment_policy)[segments]
    scores = (float(labels.score_a[pair]), float(labels.score_b[pair]))
    episode = np.asarray(labels.segment_episode)[segments]
    start = np.asarray(labels.segment_start)[segments]
    title = (f"{path.name} · pair {pair} · {_label_text(float(labels.label[pair]))} · "
             f"P(a≻b) = {float(labels.probability[pair]):.3f}\n"
             f"score model {labels.label_score} · frames every {every} steps of {L}")

    def caption(i: int, side: str) -> str:
        return (f"{side}: segment {int(segments[i])} · policy {ids[int(policy[i])]} · score {scores[i]:.4g} · "
                f"episode {int(episode[i])}, t = {int(start[i])}…{int(start[i]) + L - 1}")

    captions = (caption(0, "a"), caption(1, "b"))
    return PairFrames(pair, segments, offsets, steps, np.asarray(shown, dtype=np.uint8), title, captions)


def zoom_of(frame_shape: tuple[int, ...]) -> int:
    """How many screen pixels each frame pixel gets."""
    return max(1, 128 // max(int(frame_shape[0]), int(frame_shape[1])))


def sheet_size(n: int, frame_shape: tuple[int, ...]) -> tuple[int, int]:
    """``(width, height)`` in pixels of the PNG of ``n`` frames per row of ``frame_shape (H, W, …)``."""
    z = zoom_of(frame_shape)
    h, w = int(frame_shape[0]) * z, int(frame_shape[1]) * z
    width = max(MIN_WIDTH_PX, 2 * MARGIN_PX + n * w + (n - 1) * GAP_PX)
    height = TITLE_PX + 2 * (CAPTION_PX + h) + MARGIN_PX
    return width, height


def frame_box(row: int, column: int, frame_shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    """``(top, left, height, width)`` in PNG pixels of frame ``column`` of row ``row`` (0: a, 1: b)."""
    z = zoom_of(frame_shape)
    h, w = int(frame_shape[0]) * z, int(frame_shape[1]) * z
    top = TITLE_PX + CAPTION_PX + row * (h + CAPTION_PX)
    return top, MARGIN_PX + column * (w + GAP_PX), h, w


def compose(pf: PairFrames) -> np.ndarray:
    """The sheet's picture ``(height, width, 3) uint8`` without text: frames upscaled on white."""
    n = pf.frames.shape[1]
    shape = pf.frames.shape[2:]
    width, height = sheet_size(n, shape)
    z = zoom_of(shape)
    canvas = np.full((height, width, 3), BACKGROUND, dtype=np.uint8)
    for row in range(2):
        for col in range(n):
            top, left, h, w = frame_box(row, col, shape)
            canvas[top:top + h, left:left + w] = np.repeat(np.repeat(pf.frames[row, col], z, axis=0), z, axis=1)
    return canvas


def write_contact_sheet(pf: PairFrames, out: Path | str) -> Path:
    """Draw ``pf`` into the PNG ``out`` (atomically), :func:`sheet_size` pixels big."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    canvas = compose(pf)
    height, width = canvas.shape[:2]
    fig = Figure(figsize=(width / DPI, height / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    # the picture fills the figure, one image pixel per PNG pixel; the text goes on top of its white bands
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.imshow(canvas, interpolation="nearest", aspect="auto", extent=(0, width, height, 0))
    ax.set_axis_off()
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)

    def text(x: float, y: float, s: str, size: float = 10, **kw: Any) -> None:  # points: 10 pt = 8.9 px at 64 dpi
        ax.text(x, y, s, va="top", ha="left", fontsize=size, family="DejaVu Sans", **kw)

    text(MARGIN_PX, 6, pf.title, weight="bold")
    shape = pf.frames.shape[2:]
    for row in range(2):
        top, _, _, _ = frame_box(row, 0, shape)
        text(MARGIN_PX, top - CAPTION_PX + 4, pf.captions[row])
        for col, offset in enumerate(pf.offsets.tolist()):
            _, left, _, _ = frame_box(row, col, shape)
            text(left + 2, top - 13, f"+{offset}", size=8, color="0.3")
    out = Path(out)
    with atomic_output(out) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return out


def contact_sheet(path: Path | str, pair: int, out: Path | str, *, every: int = 8,
                  images: Path | str | None = None) -> PairFrames:
    """Write the contact sheet of pair ``pair`` of ``path`` to the PNG ``out``; return what it shows."""
    pf = pair_frames(path, pair, every=every, images=images)
    write_contact_sheet(pf, out)
    return pf
