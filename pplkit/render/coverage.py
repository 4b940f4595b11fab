"""Which recorded steps get a frame: every step (and each episode's final observation), or a subset.

A :class:`Coverage` is the sorted set of step rows (rows of ``steps/*``) to render and
whether the episodes' final observations are rendered too (only when every step is, which is
when an images file has ``frames/final_image``):

* :func:`every_step`: all ``T`` rows plus the ``E`` final observations (``pplkit render``
  without ``--labels``, ``record --render``);
* :func:`labelled_steps`: the rows that a labels file's segments cover, the union of
  ``segments/step_index[k] … + segments/length[k] − 1``; the labels' provenance must name the
  rollouts' content checksum, since labels index steps by row;
* :func:`given_steps`: an explicit list of rows.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import PplkitError

MODES = ("all", "segments", "steps")


@dataclasses.dataclass(frozen=True)
class Coverage:
    """The steps to render.

    Attributes:
        rows: ``(F,) int64`` rows of ``steps/*``, strictly increasing.
        final: render each episode's final observation (only with every step).
        mode: ``all``, ``segments`` (a labels file's) or ``steps`` (given rows).
        labels: ``{"path", "content_sha256"}`` of the labels file (``segments``), else ``None``.
    """

    rows: np.ndarray
    final: bool
    mode: str
    labels: dict[str, Any] | None = None

    @property
    def n_frames(self) -> int:
        """F, frames of steps (final observations not counted)."""
        return int(len(self.rows))

    def describe(self) -> dict[str, Any]:
        """What goes into the render provenance (JSON-able)."""
        return {"mode": self.mode, "n_frames": self.n_frames, "final": self.final, "labels": self.labels}


def every_step(n_steps: int) -> Coverage:
    """Every step row ``0 … n_steps − 1`` and the final observations."""
    return Coverage(np.arange(int(n_steps), dtype=np.int64), True, "all")


def given_steps(rows: Any, n_steps: int) -> Coverage:
    """Step rows ``rows`` (any order, repeats allowed), checked against ``0 … n_steps − 1``."""
    rows = np.unique(np.asarray(rows, dtype=np.int64).ravel())
    if rows.size and (rows[0] < 0 or rows[-1] >= n_steps):
        raise PplkitError(f"step rows must lie in 0..{n_steps - 1}, got {int(rows[0])}..{int(rows[-1])}",
                          "pass rows of steps/* of these rollouts")
    if rows.size == n_steps:
        return every_step(n_steps)
    return Coverage(rows, False, "steps")


def labelled_steps(labels_path: Path | str, rollouts_sha256: str, n_steps: int) -> Coverage:
    """The step rows that the segments of ``labels_path`` (a labels or dataset file) cover.

    Raises :class:`PplkitError` if the labels were made from other rollouts (their provenance
    names another content checksum) or do not say which.
    """
    from pplkit.storage.labels import read_labels

    labels = read_labels(labels_path)
    ref = labels.provenance.get("rollouts") if isinstance(labels.provenance, dict) else None
    recorded = ref.get("content_sha256") if isinstance(ref, dict) else None
    if not recorded:
        raise PplkitError(f"labels {labels_path} do not record the checksum of their rollouts "
                          "(provenance.rollouts.content_sha256)", "re-create them with pplkit label")
    if recorded != rollouts_sha256:
        raise PplkitError(f"labels {labels_path} were made from rollouts with content checksum {str(recorded)[:12]}…, "
                          f"these rollouts have {rollouts_sha256[:12]}…",
                          "pass the rollouts file the labels were made from (its path is in the labels' provenance)")
    start = np.asarray(labels.segment_step_index, dtype=np.int64)
    length = np.asarray(labels.segment_length, dtype=np.int64)
    if start.size and (start.min() < 0 or (start + length).max() > n_steps):
        raise PplkitError(f"labels {labels_path} have segments outside the rollouts' {n_steps} steps",
                          "pass the rollouts file the labels were made from")
    covered = np.zeros(int(n_steps) + 1, dtype=np.int64)
    np.add.at(covered, start, 1)
    np.add.at(covered, start + length, -1)
    rows = np.flatnonzero(np.cumsum(covered)[:n_steps] > 0).astype(np.int64)
    return Coverage(rows, False, "segments",
                    {"path": str(labels_path), "content_sha256": str(labels.attrs.get("content_sha256", ""))})


__all__ = ["MODES", "Coverage", "every_step", "given_steps", "labelled_steps"]
