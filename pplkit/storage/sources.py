"""Array sources: arrays known by shape and dtype whose rows come in blocks, written without being in memory.

:func:`pplkit.storage.writer.write_h5` takes, beside in-memory arrays, an *array source*
(:class:`ArraySource`, a column of :class:`RowBlocks`, or anything with ``shape``,
``dtype`` and ``blocks()`` such as an on-disk view :class:`pplkit.storage.views.DiskArray`)
and writes its rows block by block; :func:`coalesce_blocks` joins small blocks into writes
of about :data:`WRITE_BLOCK_BYTES` per array.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

import numpy as np

# Rows gathered from a source before one write: at most this many bytes per array.
WRITE_BLOCK_BYTES = 8 << 20


class ArraySource:
    """An array known by its ``shape`` and ``dtype`` whose rows come in blocks, in order.

    ``blocks()`` returns an iterable of ``(n_i, *shape[1:])`` arrays with ``sum(n_i) ==
    shape[0]``; it is called once per write. :func:`write_h5` writes such an array block by
    block into a chunked dataset, hashing it on the way, so only a block is ever in memory.
    Anything with ``shape``, ``dtype`` and ``blocks()`` (e.g.
    :class:`pplkit.storage.views.DiskArray`) is a source too.
    """

    def __init__(self, shape: tuple[int, ...], dtype: Any, blocks: Callable[[], Iterable[np.ndarray]]) -> None:
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self._blocks = blocks

    def __len__(self) -> int:
        return self.shape[0]

    def blocks(self) -> Iterable[np.ndarray]:
        """The rows, block after block."""
        return self._blocks()


class RowBlocks:
    """Several arrays with the same rows whose blocks are produced together, in one pass.

    ``columns`` maps a key to the (shape, dtype) of its whole array (all with the same
    ``shape[0]``); ``blocks()`` yields mappings key → block, each with the same number of
    rows for every key. :meth:`column` gives the array of one key, to put in the mapping
    handed to :func:`write_h5`; the columns of one ``RowBlocks`` are filled in a single pass
    (e.g. one read of every journal chunk of a recording, not one per array).
    """

    def __init__(self, columns: Mapping[str, tuple[tuple[int, ...], Any]],
                 blocks: Callable[[], Iterable[Mapping[str, np.ndarray]]]) -> None:
        self.columns = {k: (tuple(int(n) for n in shape), np.dtype(dtype)) for k, (shape, dtype) in columns.items()}
        rows = {shape[0] for shape, _ in self.columns.values()}
        if len(rows) > 1:
            raise ValueError(f"columns of one RowBlocks need the same number of rows, got {sorted(rows)}")
        self._blocks = blocks

    def blocks(self) -> Iterable[Mapping[str, np.ndarray]]:
        """Mappings key → rows, block after block."""
        return self._blocks()

    def column(self, key: str) -> RowColumn:
        """The array of ``key``."""
        return RowColumn(self, key)


class RowColumn:
    """One array of a :class:`RowBlocks` (``shape``, ``dtype``)."""

    def __init__(self, parent: RowBlocks, key: str) -> None:
        self.parent, self.key = parent, key
        self.shape, self.dtype = parent.columns[key]

    def __len__(self) -> int:
        return self.shape[0]


def is_source(value: Any) -> bool:
    """Whether ``value`` is an array source (written block by block) rather than array data."""
    return isinstance(value, RowColumn) or (not isinstance(value, np.ndarray) and hasattr(value, "blocks")
                                            and hasattr(value, "shape") and hasattr(value, "dtype"))


def coalesce_blocks(blocks: Iterable[Mapping[str, np.ndarray]], row_bytes: int) -> Iterator[dict[str, np.ndarray]]:
    """Blocks joined into runs of about :data:`WRITE_BLOCK_BYTES` (fewer, larger HDF5 writes)."""
    limit = max(1, WRITE_BLOCK_BYTES // max(1, row_bytes))
    pending: list[Mapping[str, np.ndarray]] = []
    rows = 0
    for block in blocks:
        n = len(next(iter(block.values()))) if block else 0
        if n == 0:
            continue
        pending.append(block)
        rows += n
        if rows >= limit:
            yield {k: np.concatenate([b[k] for b in pending]) if len(pending) > 1 else np.asarray(pending[0][k]) for k in block}
            pending, rows = [], 0
    if pending:
        yield {k: np.concatenate([b[k] for b in pending]) if len(pending) > 1 else np.asarray(pending[0][k]) for k in pending[0]}

