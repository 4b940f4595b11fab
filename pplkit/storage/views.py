"""Read-only on-disk views of a file's arrays: rows read when asked for, never the whole array.

A :class:`DiskArray` stands for one numeric dataset of a pplkit file (``shape``, ``dtype``,
``len``) and reads only what it is indexed with: ``a[i]``, ``a[lo:hi]``, ``a[rows]`` for an
integer array of any shape (read as a few contiguous slabs of at most
:data:`SLAB_ROWS` rows and :data:`SLAB_BYTES` bytes around the sorted rows, so a batch of
nearby steps is one read) or a boolean mask. ``blocks()`` yields the rows in order, a block
at a time (at most :data:`SLAB_BYTES`), which makes a view an array source of
:func:`pplkit.storage.writer.write_h5` (a file copied into another block by block).
``np.asarray(view)`` reads it all, for code that needs the whole array. ``windows(starts,
width)`` gathers windows of consecutive rows, the loader's batches (memory-mapped where the
array is uncompressed and laid out in order: :mod:`pplkit.storage.lazy_arrays`). It is the
one class of an array on disk: the rollouts of ``read_rollouts(lazy=True)``, the steps an
export copies and the lazy loader's arrays are all ``DiskArray`` s.

The views of one file share one :class:`FileHandle`, opened (with :func:`~pplkit.storage.safe_open.open_h5`'s
checks) on the first read and closed by :meth:`FileHandle.close` or when the last view goes;
a pickled view (an executor sharing it) carries only the path and reopens it;
:func:`close_views` closes the files behind the views among a mapping of arrays.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pplkit.errors import DatasetFileError
from pplkit.storage.lazy_arrays import WindowReader
from pplkit.storage.safe_open import open_h5

# Rows per read of blocks() and at most per slab of an indexed read.
SLAB_ROWS = 1 << 16
# ... and at most this many bytes per read (rows of frames are 12 KiB each at 64 x 64).
SLAB_BYTES = 16 << 20
# Sorted rows further apart than this (or than GAP_BYTES of rows) are read as separate slabs.
GAP_ROWS = 1024
GAP_BYTES = 256 << 10


class FileHandle:
    """A pplkit file opened read-only on first use and shared by its views."""

    def __init__(self, path: Path | str, kinds: tuple[str, ...] | None = None) -> None:
        self._start(path, kinds)

    def _start(self, path: Path | str, kinds: tuple[str, ...] | None) -> None:
        """A closed handle of ``path``: what ``__init__`` makes, and ``__setstate__`` in another process."""
        self.path = Path(path)
        self.kinds = kinds
        self._stack: contextlib.ExitStack | None = None
        self._file: h5py.File | None = None
        # views are read from several threads (the annotation server's clip requests): one opener at a time,
        # else two threads open the file twice and one handle is dropped while the other thread reads it
        self._lock = threading.Lock()

    @property
    def file(self) -> h5py.File:
        """The open file."""
        with self._lock:
            if self._file is None:
                stack = contextlib.ExitStack()
                self._file = stack.enter_context(open_h5(self.path, self.kinds))
                self._stack = stack
            return self._file

    def close(self) -> None:
        """Close the file (a later read opens it again)."""
        with self._lock:
            if self._stack is not None:
                with contextlib.suppress(Exception):
                    self._stack.close()
            self._stack, self._file = None, None

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "kinds": self.kinds}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._start(state["path"], state["kinds"])

    def __del__(self) -> None:  # pragma: no cover - depends on the garbage collector
        self.close()


class DiskArray(np.lib.mixins.NDArrayOperatorsMixin):
    """Dataset ``name`` of the file behind ``handle``, read on demand (see the module docstring).

    ``shape`` and ``dtype`` are the dataset's (checked against the schema by whoever made
    the view, :func:`pplkit.storage.rollouts.read_rollouts`). Arithmetic, comparisons and
    ufuncs (``view == 1``, ``np.isnan(view)``) read the whole array first: they are there so
    a view can stand in for an array anywhere, not for large arrays.
    """

    def __array_ufunc__(self, ufunc: Any, method: str, *inputs: Any, **kwargs: Any) -> Any:
        inputs = tuple(np.asarray(x) if isinstance(x, DiskArray) else x for x in inputs)
        if "out" in kwargs:
            kwargs["out"] = tuple(np.asarray(x) if isinstance(x, DiskArray) else x for x in kwargs["out"])
        return getattr(ufunc, method)(*inputs, **kwargs)

    def __init__(self, handle: FileHandle, name: str, shape: tuple[int, ...], dtype: Any,
                 cache_bytes: int = 64 << 20) -> None:
        self.handle = handle
        self.name = name
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self.cache_bytes = int(cache_bytes)  # decoded chunks :meth:`windows` may keep (a compressed array)
        self._reader: WindowReader | None = None
        self._reader_file: h5py.File | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_reader"] = state["_reader_file"] = None  # a memory map and decoded chunks stay in their process
        return state

    # ---- array-like attributes
    @property
    def ndim(self) -> int:
        """Number of dimensions."""
        return len(self.shape)

    @property
    def size(self) -> int:
        """Number of elements."""
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def nbytes(self) -> int:
        """Bytes of the whole array in memory."""
        return self.size * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"DiskArray({str(self.handle.path)!r}, {self.name!r}, shape={self.shape}, dtype={self.dtype})"

    @property
    def _ds(self) -> h5py.Dataset:
        return self.handle.file[self.name]

    def _read(self, key: Any) -> np.ndarray:
        """``dataset[key]``; a damaged file raises :class:`~pplkit.errors.DatasetFileError`, as reading it whole would."""
        try:
            return self._ds[key]
        except DatasetFileError:
            raise
        except Exception as exc:  # noqa: BLE001 - damaged chunks raise OSError, ValueError, ...
            raise DatasetFileError(f"{self.handle.path} is damaged ({type(exc).__name__} reading {self.name}: {exc})",
                                   "re-create it, or restore a copy") from exc

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self._read(()) if self.shape[0] else np.zeros(self.shape, self.dtype)
        return out if dtype is None else out.astype(dtype, copy=False)

    # ---- reads
    @property
    def slab_rows(self) -> int:
        """Rows per read: :data:`SLAB_ROWS`, fewer where rows are large (at most :data:`SLAB_BYTES` a read)."""
        row_bytes = max(1, int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize)
        return int(max(1, min(SLAB_ROWS, SLAB_BYTES // row_bytes)))

    @property
    def _gap_rows(self) -> int:
        row_bytes = max(1, int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize)
        return int(max(1, min(GAP_ROWS, GAP_BYTES // row_bytes)))

    def blocks(self, rows: int | None = None) -> Iterator[np.ndarray]:
        """The rows in order, ``rows`` at a time (default :attr:`slab_rows`: a block never exceeds 16 MiB)."""
        rows = self.slab_rows if rows is None else int(rows)
        for lo in range(0, self.shape[0], rows):
            yield self._read(slice(lo, min(self.shape[0], lo + rows)))

    def __getitem__(self, key: Any) -> Any:
        rest: tuple[Any, ...] = ()
        if isinstance(key, tuple):
            key, rest = (key[0], key[1:]) if key else (slice(None), ())
        if isinstance(key, (int, np.integer)):
            i = int(key) + (self.shape[0] if int(key) < 0 else 0)
            if not 0 <= i < self.shape[0]:
                raise IndexError(f"index {int(key)} is out of bounds for {self.name} with {self.shape[0]} rows")
            out = self._read(i)
        elif isinstance(key, slice):
            lo, hi, step = key.indices(self.shape[0])
            out = self._read(slice(lo, hi, step)) if step > 0 else self[np.arange(lo, hi, step)]
        elif key is Ellipsis:
            out = np.asarray(self)
        else:
            index = np.asarray(key)
            if index.dtype == bool:
                if index.shape != self.shape[:1]:
                    raise IndexError(f"boolean index of shape {index.shape} does not match {self.name} with {self.shape[0]} rows")
                index = np.flatnonzero(index)
            if index.dtype.kind not in "iu":
                raise IndexError(f"{self.name}: only integers, slices and integer or boolean arrays index a DiskArray")
            out = self.take(index)
        return out[(slice(None), *rest)] if rest and np.ndim(out) else (out[rest] if rest else out)

    # ---- windows of rows (the loader's batches)
    @property
    def window_reader(self) -> WindowReader:
        """How :meth:`windows` reads (:class:`pplkit.storage.lazy_arrays.WindowReader`), made once per open file."""
        f = self.handle.file
        if self._reader is None or self._reader_file is not f:
            self._reader = WindowReader(f[self.name], self.handle.path, self.cache_bytes)
            self._reader_file = f
        return self._reader

    def windows(self, starts: np.ndarray, width: int) -> np.ndarray:
        """Rows ``starts[i] … starts[i] + width − 1`` for each ``i``: ``(n, width, *row)``, or ``(n, *row)`` if width 1.

        Read through a memory map where the array is uncompressed and in order, else through
        a bounded cache of decoded chunks (:mod:`pplkit.storage.lazy_arrays`).
        """
        return self.window_reader.windows(starts, width)

    @property
    def mapped(self) -> bool:
        """Whether :meth:`windows` reads through a memory map (else through HDF5 or raw chunk reads)."""
        return self.window_reader.mapped

    @property
    def raw_chunks(self) -> bool:
        """Whether :meth:`windows` reads rows as raw deflated chunks (one frame a chunk)."""
        return self.window_reader.raw_chunks

    def release(self) -> None:
        """Drop what :meth:`windows` keeps (memory map, decoded chunks); the file handle stays as it is."""
        if self._reader is not None:
            self._reader.close()
        self._reader = self._reader_file = None

    def astype(self, dtype: Any, copy: bool = True) -> np.ndarray:
        """The whole array, read and cast."""
        return np.asarray(self).astype(dtype, copy=copy)

    def take(self, rows: np.ndarray) -> np.ndarray:
        """``array[rows]`` for integer ``rows`` of any shape: ``rows.shape + shape[1:]``.

        The distinct rows are read in sorted order as contiguous slabs (nearby rows share one
        read; no slab exceeds :attr:`slab_rows` rows), then put in the order asked for.
        """
        rows = np.asarray(rows, dtype=np.int64)
        n = self.shape[0]
        flat = rows.ravel()
        if flat.size and (flat.min() < -n or flat.max() >= n):
            raise IndexError(f"row index out of bounds for {self.name} with {n} rows")
        flat = np.where(flat < 0, flat + n, flat)
        out = np.empty((flat.size, *self.shape[1:]), dtype=self.dtype)
        if flat.size:
            unique, inverse = np.unique(flat, return_inverse=True)
            values = np.empty((unique.size, *self.shape[1:]), dtype=self.dtype)
            # cut where rows jump by more than the gap, and wherever a slab would exceed slab_rows
            slab = self.slab_rows
            cuts = np.flatnonzero(np.diff(unique) > self._gap_rows) + 1
            bounds = np.concatenate([[0], cuts, [unique.size]]).astype(np.int64)
            for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
                while a < b:
                    lo = int(unique[a])
                    c = a + int(np.searchsorted(unique[a:b], lo + slab))
                    hi = int(unique[c - 1]) + 1
                    values[a:c] = self._read(slice(lo, hi))[unique[a:c] - lo]
                    a = c
            out[:] = values[inverse.ravel()]
        return out.reshape(rows.shape + self.shape[1:])


def gather(array: Any, rows: np.ndarray, dtype: Any = None) -> np.ndarray:
    """``array[rows]`` as an ndarray for an in-memory array or a :class:`DiskArray` (reads only those rows)."""
    out = array.take(rows) if isinstance(array, DiskArray) else np.asarray(array)[rows]
    return out if dtype is None else np.asarray(out, dtype=dtype)


def close_views(arrays: dict[str, Any]) -> None:
    """Close the files behind any on-disk views among ``arrays`` (they reopen on the next read)."""
    for value in arrays.values():
        if isinstance(value, DiskArray):
            value.handle.close()
