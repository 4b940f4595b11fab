"""Arrays of an HDF5 file read on demand: windows of rows without loading the array.

The lazy loader (``pplkit.load(path, lazy=True)``) gathers a batch of ``n`` windows of
``width`` consecutive rows (``n`` segments of ``L`` steps) from arrays that stay on disk.
How fast that can be depends on how the array is stored:

* **Unfiltered and laid out in order** (contiguous, which pplkit writes for uncompressed
  arrays, or chunked with every chunk following the previous one in the file, which older
  pplkit files are): the array's bytes form one run in the file, so it is opened as a
  read-only ``numpy.memmap`` and a batch is one numpy gather. With a warm page cache that is
  numpy-in-RAM speed; with a cold one the kernel reads only the pages the windows touch.
* **Chunked otherwise** (compressed, or chunks out of order): the chunks a batch's windows
  touch are found, the ones not in this array's decoded-chunk cache are read (one HDF5 read
  per run of consecutive missing chunks, in file order), and the windows are gathered from
  the needed chunks laid side by side. The cache (``cache_bytes``, least recently used out
  first) keeps decoded chunks between batches, so a file that fits it is decoded once.
* **Contiguous but not mappable** (e.g. big-endian): one HDF5 read per window.

A memmap is only made after checking that the run lies inside the file and the dtype is
plain numeric; nothing in the file is executed, and the mapping is read-only.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np


def _in_order_offset(ds: h5py.Dataset) -> int | None:
    """File offset of ``ds``'s first byte if its bytes are one in-order unfiltered run, else ``None``."""
    if ds.dtype.kind not in "biuf" or ds.size == 0:
        return None
    if ds.chunks is None:
        offset = ds.id.get_offset()
        return None if offset is None else int(offset)
    if ds.id.get_create_plist().get_nfilters():  # compression, shuffle, checksums … are all filters
        return None
    c = int(ds.chunks[0])
    if tuple(ds.chunks[1:]) != tuple(ds.shape[1:]):
        return None  # chunks split rows: a row is not contiguous
    n_chunks = -(-int(ds.shape[0]) // c)
    if ds.id.get_num_chunks() != n_chunks:
        return None  # unallocated chunks (fill value) are not in the file
    chunk_bytes = c * int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize
    offsets = [ds.id.get_chunk_info_by_coord((i * c,) + (0,) * (ds.ndim - 1)).byte_offset for i in range(n_chunks)]
    if offsets[0] is None or any(o != offsets[0] + i * chunk_bytes for i, o in enumerate(offsets)):
        return None
    return int(offsets[0])


class OnDiskArray:
    """One array of an open HDF5 file, read by windows of rows (see the module docstring).

    ``shape``/``dtype`` as the dataset's; :meth:`windows` returns ``(n, width, *row)``
    (``(n, *row)`` for width 1); :meth:`rows` one slice; ``mapped`` says which path is used;
    ``cache_bytes`` bounds the decoded chunks kept for a chunked array that is not mapped.
    """

    def __init__(self, ds: h5py.Dataset, path: Path | str, cache_bytes: int = 64 << 20) -> None:
        self._ds = ds
        self.shape: tuple[int, ...] = tuple(int(s) for s in ds.shape)
        self.dtype = np.dtype(ds.dtype)
        self._map: np.ndarray | None = None
        # Memory type of HDF5 reads: the file's own for bool (an int8 enum: bytes copied as they
        # are, no per-element enum conversion), else the numpy dtype's (HDF5 converts if needed).
        self._mtype = ds.id.get_type() if self.dtype == np.bool_ else h5py.h5t.py_create(self.dtype)
        self._chunk_rows = int(ds.chunks[0]) if ds.chunks is not None else 0
        row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_chunks = max(4, int(cache_bytes) // max(1, self._chunk_rows * row_bytes))
        offset = _in_order_offset(ds)
        if offset is not None and self.dtype.isnative:
            nbytes = int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize
            if offset + nbytes <= os.path.getsize(path):
                # A plain ndarray view: batches gathered from it are ndarrays, not memmaps.
                self._map = np.memmap(path, dtype=self.dtype, mode="r", offset=offset, shape=self.shape).view(np.ndarray)

    @property
    def mapped(self) -> bool:
        """Whether reads go through a memory map (else through HDF5)."""
        return self._map is not None

    def windows(self, starts: np.ndarray, width: int) -> np.ndarray:
        """Rows ``starts[i] … starts[i] + width − 1`` for each ``i``: ``(n, width, *row)``, or ``(n, *row)`` if width 1."""
        starts = np.asarray(starts, dtype=np.int64)
        if self._map is not None:
            return self._map[starts[:, None] + np.arange(width)] if width > 1 else self._map[starts]
        if self._chunk_rows and len(starts):
            out = self._windows_from_chunks(starts, width)
        else:
            out = self._windows_one_read_each(starts, width)
        return out if width > 1 else out[:, 0]

    def _read(self, first: int, count: int, out: np.ndarray) -> None:
        """Rows ``first … first + count − 1`` straight into ``out`` (HDF5's low-level read)."""
        rest = self.shape[1:]
        fspace = self._ds.id.get_space()
        fspace.select_hyperslab((first,) + (0,) * len(rest), (count, *rest))
        self._ds.id.read(h5py.h5s.create_simple((count, *rest)), fspace, out, mtype=self._mtype)

    def _windows_one_read_each(self, starts: np.ndarray, width: int) -> np.ndarray:
        out = np.empty((len(starts), width, *self.shape[1:]), dtype=self.dtype)
        for i in np.argsort(starts, kind="stable").tolist():  # file order
            self._read(int(starts[i]), width, out[i])
        return out

    def _chunk(self, k: int) -> np.ndarray | None:
        chunk = self._cache.get(k)
        if chunk is not None:
            self._cache.move_to_end(k)
        return chunk

    def _windows_from_chunks(self, starts: np.ndarray, width: int) -> np.ndarray:
        c, n_rows = self._chunk_rows, self.shape[0]
        lo, hi = starts // c, (starts + width - 1) // c
        cover = np.zeros(-(-n_rows // c) + 1, dtype=np.int64)
        np.add.at(cover, lo, 1)
        np.add.at(cover, hi + 1, -1)
        needed = np.flatnonzero(np.cumsum(cover[:-1]) > 0)  # every chunk some window touches, in file order
        chunks = {int(k): self._chunk(int(k)) for k in needed}
        missing = [k for k, v in chunks.items() if v is None]
        if missing:
            runs = np.split(np.asarray(missing), np.flatnonzero(np.diff(missing) > 1) + 1)
            for run in runs:
                first, last = int(run[0]), int(run[-1])
                rows = min((last + 1) * c, n_rows) - first * c
                block = np.empty((rows, *self.shape[1:]), dtype=self.dtype)
                self._read(first * c, rows, block)
                for k in range(first, last + 1):  # copies: a cached chunk must not keep its whole block alive
                    chunks[k] = self._cache[k] = block[(k - first) * c:(k - first + 1) * c].copy()
            while len(self._cache) > self._cache_chunks:
                self._cache.popitem(last=False)
        # The needed chunks side by side: a window's chunks are consecutive there, so its rows are too.
        buffer = np.concatenate([chunks[int(k)] for k in needed])
        base = np.searchsorted(needed, lo) * c + (starts - lo * c)
        return buffer[base[:, None] + np.arange(width)]

    def rows(self, sl: slice) -> np.ndarray:
        """``array[sl]`` as an in-memory array."""
        if self._map is not None:
            return np.array(self._map[sl])
        return self._ds[sl]

    def close(self) -> None:
        """Drop the memory map and cached chunks (unmapped once no batch view refers to it)."""
        self._map = None
        self._cache.clear()
