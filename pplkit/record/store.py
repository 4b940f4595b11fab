"""Where a recording keeps its finished episodes: :class:`EpisodeStore` (the journal, or memory).

With an output file every finished episode is one chunk of the crash-safe journal
(:class:`pplkit.record.journal.Journal`, behind ``--resume``); without, a dict in memory.
Either way an episode is the arrays of :func:`chunk_spec` keyed by (policy row, episode
index). :data:`EPISODE_KEYS` are its per-episode scalars, which the recorder keeps in memory
(the episode table) while the per-step arrays stay in the store.
"""

from __future__ import annotations

import numpy as np

from pplkit.errors import PplkitError
from pplkit.record.journal import Journal

# Per-episode scalars of a journal chunk, kept in memory while recording (the episode table).
EPISODE_KEYS = ("seed", "return", "episode_success", "terminated", "truncated", "final_observation", "goal", "length")


def chunk_spec(obs_dim: int, act_dim: int, sim_dim: int = 0,
               frame_size: int = 0) -> dict[str, tuple[tuple[int, ...] | None, str]]:
    """The arrays of one episode's chunk: key → (shape, a leading −1 for its T steps; dtype name).

    ``sim_dim``: width of ``sim_state`` (0 = none stored); ``frame_size``: side of ``frames`` and
    ``final_frame`` (0 = none).
    """
    s = frame_size
    return {**({"sim_state": ((-1, sim_dim), "float64")} if sim_dim else {}),
        **({"frames": ((-1, s, s, 3), "uint8"), "final_frame": ((s, s, 3), "uint8")} if s else {}),
        "observations": ((-1, obs_dim), "float32"), "actions": ((-1, act_dim), "float32"),
        "rewards": ((-1,), "float32"), "terminations": ((-1,), "bool"), "truncations": ((-1,), "bool"),
        "success": ((-1,), "bool"), "log_prob": ((-1,), "float32"), "dist_mean": ((-1, act_dim), "float32"),
        "dist_log_std": ((-1, act_dim), "float32"), "seed": ((), "int64"), "return": ((), "float64"),
        "episode_success": ((), "bool"), "terminated": ((), "bool"), "truncated": ((), "bool"),
        "final_observation": ((obs_dim,), "float32"), "goal": ((-1,), "float32"), "length": ((), "int64"),
    }


class EpisodeStore:
    """Where finished episodes go: the journal (with an output file) or memory."""

    def __init__(self, journal: Journal | None, spec: dict[str, tuple[tuple[int, ...] | None, str]],
                 compressed: bool = False) -> None:
        self.journal = journal
        self.spec = spec
        self.compressed = compressed  # chunks with frames: they compress several times
        self.memory: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    def done(self, n_policies: int) -> tuple[list[dict[int, int]], list[dict[int, bool]], dict[tuple[int, int], dict[str, np.ndarray]]]:
        """Lengths, success flags and episode-table rows (:data:`EPISODE_KEYS`) of the journaled episodes (resume)."""
        lengths: list[dict[int, int]] = [{} for _ in range(n_policies)]
        success: list[dict[int, bool]] = [{} for _ in range(n_policies)]
        table: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        if self.journal is None:
            return lengths, success, table
        for (p, k), path in sorted(self.journal.completed().items()):
            arrays = self.journal.load(path, self.spec) if p < n_policies else None
            if arrays is not None:  # an unreadable chunk was dropped: recorded again
                lengths[p][k] = int(arrays["length"])
                success[p][k] = bool(arrays["episode_success"])
                table[(p, k)] = {key: arrays[key] for key in EPISODE_KEYS}
        return lengths, success, table

    def put(self, p: int, k: int, arrays: dict[str, np.ndarray]) -> None:
        """Keep episode ``k`` of policy row ``p``."""
        if self.journal is not None:
            self.journal.append(p, k, arrays, compressed=self.compressed)
        else:
            self.memory[(p, k)] = arrays

    def get_one(self, p: int, k: int, key: str) -> np.ndarray:
        """Array ``key`` of episode ``k`` of policy row ``p`` (only that one read from its chunk)."""
        if self.journal is None:
            return self.memory[(p, k)][key]
        try:
            with np.load(self.journal.chunk_path(p, k), allow_pickle=False) as data:
                return data[key]
        except (OSError, ValueError, KeyError) as exc:
            raise PplkitError(f"journal chunk of policy {p} episode {k} vanished from {self.journal.folder}",
                              "another process touched the journal; rerun with --resume") from exc

    def get(self, p: int, k: int) -> dict[str, np.ndarray]:
        """The arrays of episode ``k`` of policy row ``p``."""
        if self.journal is None:
            return self.memory[(p, k)]
        arrays = self.journal.load(self.journal.chunk_path(p, k), self.spec)
        if arrays is None:
            raise PplkitError(f"journal chunk of policy {p} episode {k} vanished from {self.journal.folder}",
                              "another process touched the journal; rerun with --resume")
        return arrays


__all__ = ["EPISODE_KEYS", "EpisodeStore", "chunk_spec"]
