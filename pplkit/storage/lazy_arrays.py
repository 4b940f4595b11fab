"""Arrays of an HDF5 file read on demand: windows of rows without loading the array.

The lazy loader (``pplkit.load(path, lazy=True)``) gathers a batch of ``n`` windows of
``width`` consecutive rows (``n`` segments of ``L`` steps) from arrays that stay on disk
(:meth:`pplkit.storage.views.DiskArray.windows`, which reads through a :class:`WindowReader`).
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
* **One row per chunk, deflate-compressed bytes** (``frames/image``: a 64 × 64 frame a chunk,
  gzip): HDF5 costs tens of microseconds per chunk, more than inflating a frame, so the
  chunks' file offsets are listed once (``chunk_iter``) and a batch's missing rows are read
  with ``os.pread`` (one read per run of chunks that follow each other in the file) and
  inflated with ``zlib`` (:class:`RowChunks`); the same decoded-row cache keeps them. Only
  for 1-byte elements (HDF5's shuffle filter is then the identity) and only deflate and
  shuffle filters; anything else goes through HDF5 as above.
* **Contiguous but not mappable** (e.g. big-endian): one HDF5 read per window.

A memmap is only made after checking that the run lies inside the file and the dtype is
plain numeric; nothing in the file is executed, and the mapping is read-only. Raw chunk reads
check that every chunk lies inside the file and inflates to exactly one row.
"""

from __future__ import annotations

import os
import zlib
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np

# Bytes per os.pread of consecutive raw chunks (RowChunks).
RAW_READ_BYTES = 4 << 20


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


def _row_chunk_table(ds: h5py.Dataset, path: Path | str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(offsets, sizes, raw)`` of each row's chunk where ``ds`` is stored one row per chunk, deflated, else ``None``.

    ``raw[i]``: chunk ``i`` was stored without deflate (HDF5 skips a filter that does not shrink it).
    """
    if ds.chunks is None or ds.ndim < 2 or int(ds.chunks[0]) != 1 or tuple(ds.chunks[1:]) != tuple(ds.shape[1:]):
        return None
    if ds.dtype.itemsize != 1 or ds.dtype.kind not in "biu" or ds.shape[0] == 0:
        return None
    plist = ds.id.get_create_plist()
    codes = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    if codes.count(h5py.h5z.FILTER_DEFLATE) != 1 or any(c not in (h5py.h5z.FILTER_DEFLATE, h5py.h5z.FILTER_SHUFFLE) for c in codes):
        return None
    n = int(ds.shape[0])
    if ds.id.get_num_chunks() != n:
        return None
    offsets = np.full(n, -1, dtype=np.int64)
    sizes = np.zeros(n, dtype=np.int64)
    masks = np.zeros(n, dtype=np.int64)

    def visit(info: h5py.h5d.StoreInfo) -> None:
        i = int(info.chunk_offset[0])
        offsets[i], sizes[i], masks[i] = info.byte_offset, info.size, info.filter_mask

    if hasattr(ds.id, "chunk_iter"):
        ds.id.chunk_iter(visit)
    else:  # pragma: no cover - HDF5 before 1.12.3
        for i in range(n):
            visit(ds.id.get_chunk_info(i))
    row_bytes = int(np.prod(ds.shape[1:], dtype=np.int64))
    file_bytes = os.path.getsize(path)
    raw = (masks & (1 << codes.index(h5py.h5z.FILTER_DEFLATE))) != 0
    if (np.any(offsets < 0) or np.any(offsets + sizes > file_bytes) or np.any(sizes <= 0)
            or np.any(sizes[raw] != row_bytes) or np.any(sizes > row_bytes + row_bytes // 100 + 1024)):
        return None  # not what pplkit writes: leave it to HDF5
    return offsets, sizes, raw


class RowChunks:
    """Rows of an array stored one deflated chunk per row, read with ``os.pread`` and ``zlib`` (module docstring).

    ``table`` is :func:`_row_chunk_table`'s; the file is opened read-only on first use in each process.
    """

    def __init__(self, path: Path | str, shape: tuple[int, ...], dtype: np.dtype,
                 table: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.path = Path(path)
        self.shape = shape
        self.dtype = np.dtype(dtype)
        self.offsets, self.sizes, self.raw = table
        self.row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self._fd: int | None = None
        self._pid: int | None = None

    def _file(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd = os.open(self.path, os.O_RDONLY)
            self._pid = os.getpid()
        return self._fd

    def read_rows(self, rows: np.ndarray) -> list[bytes]:
        """The decoded bytes of each of the sorted distinct ``rows`` (``row_bytes`` each)."""
        from pplkit.errors import DatasetFileError

        fd = self._file()
        rows = np.asarray(rows, dtype=np.int64)
        decoded: list[bytes] = []
        off, size = self.offsets[rows].tolist(), self.sizes[rows].tolist()
        raw = self.raw[rows].tolist()
        n, row_bytes = len(rows), self.row_bytes
        # runs of chunks that follow each other in the file: one pread each (at most RAW_READ_BYTES)
        i = 0
        while i < n:
            j, total = i + 1, size[i]
            while j < n and off[j] == off[j - 1] + size[j - 1] and total + size[j] <= RAW_READ_BYTES:
                total += size[j]
                j += 1
            data = os.pread(fd, total, off[i])
            if len(data) != total:
                raise DatasetFileError(f"{self.path}: a chunk lies past the end of the file", "the file is truncated")
            view, pos = memoryview(data), 0
            for k in range(i, j):
                piece = view[pos:pos + size[k]]
                pos += size[k]
                if raw[k]:
                    decoded.append(bytes(piece))
                    continue
                try:  # the stored size bounds the output: a chunk that inflates to more than a row is refused
                    row = zlib.decompress(piece, zlib.MAX_WBITS, row_bytes)
                except zlib.error as exc:
                    raise DatasetFileError(f"{self.path}: chunk of row {int(rows[k])} does not inflate ({exc})",
                                           "the file is damaged; run pplkit validate") from exc
                if len(row) != row_bytes:
                    raise DatasetFileError(f"{self.path}: chunk of row {int(rows[k])} does not hold one row",
                                           "the file is damaged; run pplkit validate")
                decoded.append(row)
            i = j
        return decoded

    def close(self) -> None:
        """Close the file (a later read opens it again)."""
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)
        self._fd = None

    def __del__(self) -> None:  # pragma: no cover - depends on the garbage collector
        self.close()


class WindowReader:
    """How windows of rows of one dataset of an open HDF5 file are read (see the module docstring).

    Not an array of its own: the on-disk array is :class:`pplkit.storage.views.DiskArray`,
    whose :meth:`~pplkit.storage.views.DiskArray.windows` makes one of these per open file.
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
        table = _row_chunk_table(ds, path) if self._chunk_rows == 1 else None
        self._raw = RowChunks(path, self.shape, self.dtype, table) if table is not None else None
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

    @property
    def raw_chunks(self) -> bool:
        """Whether rows are read as raw deflated chunks (:class:`RowChunks`), not through HDF5."""
        return self._raw is not None

    def windows(self, starts: np.ndarray, width: int) -> np.ndarray:
        """Rows ``starts[i] … starts[i] + width − 1`` for each ``i``: ``(n, width, *row)``, or ``(n, *row)`` if width 1."""
        starts = np.asarray(starts, dtype=np.int64)
        if self._map is not None:
            return self._map[starts[:, None] + np.arange(width)] if width > 1 else self._map[starts]
        if self._raw is not None and len(starts):
            out = self._windows_from_rows(starts, width)
        elif self._chunk_rows and len(starts):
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

    def _windows_from_rows(self, starts: np.ndarray, width: int) -> np.ndarray:
        """Windows of an array with one raw-readable chunk per row: missing rows decoded, the rest from the cache."""
        assert self._raw is not None
        wanted = starts[:, None] + np.arange(width)
        unique, inverse = np.unique(wanted, return_inverse=True)
        values = np.empty((len(unique), *self.shape[1:]), dtype=self.dtype)
        missing = []
        for i, k in enumerate(unique.tolist()):
            chunk = self._chunk(k)
            if chunk is None:
                missing.append(i)
            else:
                values[i] = chunk[0]
        if missing:
            decoded = self._raw.read_rows(unique[missing])
            keep = len(missing) - self._cache_chunks  # rows before this would leave the cache again at once
            for n, (i, row) in enumerate(zip(missing, decoded)):
                # a (1, *row) chunk as the HDF5 path caches it: a view of the decoded bytes, which it keeps alive
                chunk = np.frombuffer(row, dtype=self.dtype).reshape((1, *self.shape[1:]))
                values[i] = chunk[0]
                if n >= keep:
                    self._cache[int(unique[i])] = chunk
            while len(self._cache) > self._cache_chunks:
                self._cache.popitem(last=False)
        return values[inverse.reshape(wanted.shape)]

    def rows(self, sl: slice) -> np.ndarray:
        """``array[sl]`` as an in-memory array."""
        if self._map is not None:
            return np.array(self._map[sl])
        return self._ds[sl]

    def close(self) -> None:
        """Drop the memory map and cached chunks (unmapped once no batch view refers to it)."""
        self._map = None
        self._cache.clear()
        if self._raw is not None:
            self._raw.close()
