"""``pplkit export cpl``: the segment ``.npz`` that CPL's ``FeedbackBuffer`` reads.

CPL (jhejna/cpl, ``research/datasets/feedback_buffer.py``) loads an npz of segments —
``obs (N, L, obs_dim)``, ``action (N, L, act_dim)``, ``reward (N, L)`` — and one score key
(its ``label_key``). It never stores pair labels: at sampling time it pairs segments and
derives the label from the scores, ``y = 1·(s₁ < s₂) + 0.5·(s₁ = s₂)``, where ``y = 1``
means the *second* segment is preferred. In ``comparison`` mode segment ``i`` is paired
with ``i + N/2``; in ``rank`` mode with a random other segment.

Layouts:

* ``pairs`` (default, reproduces our labels exactly in ``comparison`` mode): the first
  half holds segment ``a`` of every pair, the second half segment ``b``
  (``N = 2M``, segments repeated where pairs share them). Key ``label`` is a per-segment
  score built from our label: ``label[i] = ℓ``, ``label[i + M] = 1 − ℓ``. Then CPL's rule
  gives ``y = 1 − ℓ`` — pplkit's "a preferred" (ℓ = 1) becomes CPL's "first preferred"
  (y = 0), and ties stay ties — whatever label model (Bradley–Terry samples included) made ℓ.
* ``segments``: the ``K`` distinct segments once each, for CPL's ``rank`` mode, which
  labels random pairs by comparing a raw score key.

Both layouts also carry every score model as ``score_<model> (N,)`` and the references
``segment (N,)``, ``policy (N,)``, ``timestep (N, L)`` (``pairs`` adds ``pair (N,)``).

Beside the npz goes a CPL config fragment (``OUT`` with suffix ``.yaml``, :func:`cpl_config`):
the ``dataset_kwargs`` that read it as written. ``capacity`` must be the number of pairs M
(``pairs``) or of segments K (``segments``): in ``comparison`` mode CPL keeps the first
``2·capacity`` segments and pairs ``i`` with ``i + capacity``, so any other value pairs the
wrong segments without an error (CPL's shipped configs set 2,500 or 10,000).
``segment_length: null`` keeps whole segments (a crop draws independent starts for the two
segments of a pair).

Images (``images=``, or the rollouts' own ``frames/*``): CPL's image datasets (its
``scripts/render_metaworld_dataset.py``, read by the same ``FeedbackBuffer``) replace ``obs``
with the rendered segments, ``obs (N, L, 3, H, W) uint8``, channels first (its image wrapper
returns ``render(...).transpose(2, 0, 1)``), 64 × 64 in its configs. pplkit writes the same
``obs``; the state observations stay beside it as ``state_obs (N, L, obs_dim) float32``,
which CPL ignores. Every segment written must have frames. The image ``obs`` is gathered and
written into the npz a block of segments at a time (:data:`IMAGE_BLOCK_SEGMENTS`), so memory
holds one block of frames, not ``N · L`` of them (CPL itself loads the whole npz).
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from pplkit.errors import PplkitError
from pplkit.export.config import CPL_LAYOUTS, ExportConfig
from pplkit.export.frames import export_frames, frames_origin, require_cover
from pplkit.export.source import ExportResult, ExportSource, load_source
from pplkit.storage.atomic import atomic_output, claim_output
from pplkit.storage.images import Frames
from pplkit.storage.paths import refuse_overlap
from pplkit.storage.views import gather

LAYOUTS = CPL_LAYOUTS  # declared once, with the export options
# Segments per block of the image obs written to the npz (64 steps of 64 x 64 frames: 50 MB).
IMAGE_BLOCK_SEGMENTS = 64


class SegmentImages:
    """CPL's image ``obs (N, L, 3, H, W) uint8`` of ``N`` segments, produced a block of segments at a time."""

    def __init__(self, frames: Frames, first_rows: np.ndarray, length: int, block_segments: int | None = None) -> None:
        self.frames = frames
        self.first_rows = np.asarray(first_rows, dtype=np.int64)
        self.length = int(length)
        self.block_segments = int(block_segments or IMAGE_BLOCK_SEGMENTS)
        H, W = frames.size
        self.shape = (len(self.first_rows), self.length, 3, H, W)
        self.dtype = np.dtype(np.uint8)

    def blocks(self) -> Iterator[np.ndarray]:
        """``(n, L, 3, H, W)`` blocks, in segment order."""
        for lo in range(0, len(self.first_rows), self.block_segments):
            rows = self.first_rows[lo:lo + self.block_segments, None] + np.arange(self.length)
            yield np.ascontiguousarray(gather(self.frames.image, rows).transpose(0, 1, 4, 2, 3))

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = np.concatenate(list(self.blocks())) if len(self.first_rows) else np.zeros(self.shape, np.uint8)
        return out if dtype is None else out.astype(dtype)


def save_npz(handle: BinaryIO, arrays: dict[str, Any], compress: bool = False) -> None:
    """``np.savez`` (or ``savez_compressed``) of ``arrays``, writing a :class:`SegmentImages` block by block.

    Without one it is ``np.savez`` itself; with one, the same layout written member by member:
    a zip (ZIP64) of ``<key>.npy`` files, read by ``np.load``.
    """
    if not any(isinstance(value, SegmentImages) for value in arrays.values()):
        (np.savez_compressed if compress else np.savez)(handle, **arrays)
        return
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(handle, mode="w", compression=method, allowZip64=True) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                if isinstance(value, SegmentImages):
                    header = {"descr": np.lib.format.dtype_to_descr(value.dtype), "fortran_order": False,
                              "shape": value.shape}
                    np.lib.format.write_array_header_2_0(member, header)
                    for block in value.blocks():
                        member.write(block.tobytes())
                else:
                    np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def cpl_arrays(src: ExportSource, layout: str = "pairs", frames: Frames | None = None,
               frames_from: str = "the frames") -> dict[str, Any]:
    """The npz arrays of :func:`export_cpl` (see the module docstring for the layouts).

    With ``frames``, ``obs`` is CPL's image obs (a :class:`SegmentImages`, written block by
    block) and ``state_obs`` the state observations; every written segment needs frames.
    """
    lb, r = src.labels, src.rollouts
    if layout not in LAYOUTS:
        raise PplkitError(f"unknown CPL layout {layout!r}", f"use one of {', '.join(LAYOUTS)}")
    if layout == "pairs":
        if lb.n_pairs == 0:
            raise PplkitError(f"labels {src.labels_path} hold no pairs", "re-run pplkit label with pairs, or use --layout segments")
        segments = np.concatenate([lb.pair_a, lb.pair_b]).astype(np.int64)
    else:
        segments = np.arange(lb.n_segments, dtype=np.int64)
    rows = src.segment_rows(segments)
    arrays: dict[str, Any] = {}
    if frames is not None:
        arrays["obs"] = SegmentImages(frames, require_cover(frames, src, segments, origin=frames_from), src.length)
    arrays.update({
        ("state_obs" if frames is not None else "obs"): np.asarray(r.observations, dtype=np.float32)[rows],
        "action": np.asarray(r.actions, dtype=np.float32)[rows],
        "reward": np.asarray(r.rewards, dtype=np.float32)[rows],
    })
    if layout == "pairs":
        label = np.asarray(lb.label, dtype=np.float32)
        arrays["label"] = np.concatenate([label, 1.0 - label]).astype(np.float32)
        arrays["pair"] = np.tile(np.arange(lb.n_pairs, dtype=np.int64), 2)
    for name, values in sorted(lb.scores.items()):
        arrays[f"score_{name}"] = np.asarray(values, dtype=np.float64)[segments]
    arrays["segment"] = segments
    arrays["policy"] = np.asarray(lb.segment_policy, dtype=np.int32)[segments]
    arrays["timestep"] = np.asarray(r.timestep, dtype=np.int32)[rows]
    return arrays


def config_path(out: Path | str) -> Path:
    """The config fragment beside ``out``: the same name with suffix ``.yaml``."""
    return Path(out).with_suffix(".yaml")


def cpl_config(npz: Path | str, layout: str, n_segments: int, label_key: str,
               images: tuple[int, int] | None = None) -> str:
    """CPL's ``dataset`` / ``dataset_kwargs`` for the npz written (YAML text).

    ``n_segments`` is N of the npz: ``capacity`` is N/2 pairs (``pairs``) or N (``segments``).
    ``images``: (H, W) where ``obs`` holds images (comments name CPL's image settings).
    """
    capacity = n_segments // 2 if layout == "pairs" else n_segments
    mode = "comparison" if layout == "pairs" else "rank"
    what = "number of pairs: CPL keeps 2*capacity segments and pairs i with i + capacity" if layout == "pairs" \
        else "number of segments"
    return (
        f"# CPL (jhejna/cpl) dataset settings for {Path(npz).name}, written by pplkit export cpl --layout {layout}.\n"
        "# Merge into a CPL config; other values of capacity or segment_length pair or crop the wrong steps.\n"
        "dataset: FeedbackBuffer\n"
        "dataset_kwargs:\n"
        f"  path: {Path(npz).resolve()}\n"
        f"  capacity: {capacity}  # the {what}\n"
        "  segment_length: null  # whole segments: a crop draws different starts for the two segments\n"
        f"  label_key: {label_key}\n"
        f"  mode: {mode}\n"
        + ("" if images is None else
           f"# obs holds images (N, L, 3, {images[0]}, {images[1]}) uint8, as CPL's image datasets; its image configs\n"
           "# (configs/mw_image_*) add processor: RandomCrop and network_kwargs.encoder_class: DrQv2Encoder.\n")
    )


def export_cpl(config: ExportConfig, labels: Path | str, out: Path | str, *, rollouts: Path | str | None = None,
               images: Path | str | None = None) -> ExportResult:
    """Write CPL's segment npz to ``out`` atomically and the matching config fragment to
    :func:`config_path` (``details["config"]``).

    ``config``: the export's options; this format reads ``cpl_layout`` (``pairs`` or
    ``segments``) and ``cpl_compress`` (``np.savez_compressed``).

    ``images``: an images file of the labels' rollouts (default: the rollouts' own frames, if
    any): ``obs`` becomes CPL's image obs ``(N, L, 3, H, W) uint8`` (see the module docstring)."""
    layout, compress = config.cpl_layout, config.cpl_compress
    yaml_path = config_path(out)
    if yaml_path == Path(out):
        raise PplkitError(f"output {out} ends in .yaml, the name of its CPL config", "name the npz OUT.npz")
    inputs = {"the labels file it reads": labels, "the rollouts file it reads": rollouts, "the images file it reads": images}
    refuse_overlap({"--out": out, "its CPL config": yaml_path}, inputs)
    with claim_output(out):  # a second export of the same file fails now, not after the work
        src = load_source(labels, rollouts)
        refuse_overlap({"--out": out, "its CPL config": yaml_path},
                       {"the rollouts file the labels were made from": src.rollouts_path})
        frames, _ = export_frames(src, images)
        arrays = cpl_arrays(src, layout, frames, frames_origin(src, images))
        n = int(arrays["obs"].shape[0])
        label_key = "label" if layout == "pairs" else f"score_{src.labels.label_score}"
        text = cpl_config(out, layout, n, label_key, None if frames is None else frames.size)
        with atomic_output(out) as tmp:
            with open(tmp, "wb") as handle:
                save_npz(handle, arrays, compress)
        with atomic_output(yaml_path) as tmp:
            tmp.write_text(text)
    capacity = n // 2 if layout == "pairs" else n
    return ExportResult(Path(out), "cpl", src.labels.n_pairs if layout == "pairs" else 0, n,
                        {"layout": layout, "segments_written": n, "keys": sorted(arrays), "config": str(yaml_path),
                         "capacity": capacity, "label_key": label_key,
                         "images": None if frames is None else list(frames.size)})
