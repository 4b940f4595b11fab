"""Writing a schema-v1 file crash-safely: checked against the schema, hashed, atomic, and safe on a full disk.

:func:`write_h5` takes a flat mapping ``"group/array" -> ndarray`` (or an array source,
:mod:`pplkit.storage.sources`, whose rows are written block by block, so a file larger than
memory never is in memory) and root attributes; it checks them against
:mod:`pplkit.storage.schema`, stores a SHA-256 of every array in the array's ``sha256``
attribute, and writes atomically (:func:`pplkit.storage.atomic.atomic_output`) through
:func:`h5_writer`, which turns a full disk into one :class:`~pplkit.errors.PplkitError`
instead of a damaged HDF5 library state.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pplkit._version import __version__
from pplkit.errors import PplkitError
from pplkit.sizes import human
from pplkit.storage.atomic import atomic_output
from pplkit.storage.checksums import ArrayHasher, array_sha256, content_sha256
from pplkit.storage.chunking import COMPRESSIONS, chunk_rows_of
from pplkit.storage.schema import FILE_KINDS, SCHEMA_VERSION, ArraySpec, resolve_dims, spec_for, specs_for_kind
from pplkit.storage.sources import RowBlocks, RowColumn, coalesce_blocks, is_source

STR_DTYPE = h5py.string_dtype("utf-8")


def default_command() -> str:
    """The command line that created a file (stored in its ``command`` attribute)."""
    return " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else ""


def _check_cast(name: str, dtype: np.dtype, target: np.dtype) -> None:
    if dtype != target and not np.can_cast(dtype, target, casting="same_kind") and not (
        dtype.kind in "iub" and target.kind in "iubf"
    ):
        raise ValueError(f"array {name!r} has dtype {dtype}, schema says {target}")


def _as_spec_array(name: str, value: Any) -> np.ndarray:
    spec = spec_for(name)
    if spec is None:
        raise ValueError(f"array {name!r} is not in schema v{SCHEMA_VERSION}")
    if spec.dtype == "str":
        items = [x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in np.asarray(value, dtype=object).ravel()]
        return np.array(items, dtype=object).reshape(np.shape(value))
    array = np.asarray(value)
    target = np.dtype(spec.dtype)
    if array.dtype != target:
        _check_cast(name, array.dtype, target)
        array = array.astype(target)
    return array


def _fill_streamed(f: h5py.File, group: list[tuple[str, Any]], key_of: Callable[[Any], str],
                   blocks: Iterable[Mapping[str, np.ndarray]]) -> dict[str, str]:
    """Write the rows of one pass of a source into its (already created) datasets; return their checksums."""
    hashers = {name: ArrayHasher(src.shape, f[name].dtype) for name, src in group}
    row_bytes = sum(int(np.prod(src.shape[1:], dtype=np.int64)) * f[name].dtype.itemsize for name, src in group)
    lo = 0
    for block in coalesce_blocks(({name: b[key_of(src)] for name, src in group} for b in blocks), row_bytes):
        n = None
        for name, src in group:
            rows = np.asarray(block[name])
            ds = f[name]
            if rows.ndim != len(src.shape) or tuple(rows.shape[1:]) != src.shape[1:]:
                raise ValueError(f"array {name!r}: a block of shape {rows.shape} does not fit shape {src.shape}")
            if n is None:
                n = rows.shape[0]
            elif rows.shape[0] != n:
                raise ValueError(f"array {name!r}: blocks of one pass differ in rows ({rows.shape[0]} vs {n})")
            if lo + n > src.shape[0]:
                raise ValueError(f"array {name!r}: its source gives more than the {src.shape[0]} rows it declares")
            if rows.dtype != ds.dtype:
                _check_cast(name, rows.dtype, ds.dtype)
                rows = rows.astype(ds.dtype)
            ds[lo:lo + n] = rows
            hashers[name].update(rows)
        lo += n or 0
    for name, src in group:
        if lo != src.shape[0]:
            raise ValueError(f"array {name!r}: its source gave {lo} rows, it declares {src.shape[0]}")
    return {name: h.hexdigest() for name, h in hashers.items()}


def _attr_value(value: Any) -> Any:
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, sort_keys=True)
    if value is None:
        return ""
    return value


# Files up to this size are built in memory and written with one plain write (see h5_writer).
IN_MEMORY_MAX_BYTES = 1 << 30
# ... but a file written from array sources (streamed) only up to this size: the image would
# otherwise hold the whole file in memory, which streaming is there to avoid.
STREAMED_IN_MEMORY_MAX_BYTES = 16 << 20


def _free_bytes(folder: Path) -> int | None:
    import shutil

    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def no_space_error(final: Path, needed: int | None = None, free: int | None = None) -> PplkitError:
    """The one message for a full disk."""
    # in the unit that fits (a labels file of 25 kB is not "0.0 MB")
    sizes = f" (it needs about {human(needed)}, {human(free)} are free)" if needed is not None and free is not None else ""
    return PplkitError(f"no space left on device writing {final}{sizes}", "free disk space or write to another folder, then rerun")


def _is_no_space(exc: BaseException) -> bool:
    return getattr(exc, "errno", None) == 28 or "No space left" in str(exc) or "errno = 28" in str(exc)


@contextlib.contextmanager
def h5_writer(tmp: Path, final: Path, size_hint: int, *, streamed: bool = False, **kwargs: Any) -> Iterator[h5py.File]:
    """An h5py file to write whose bytes end up at ``tmp``; errors of a full disk become :class:`PplkitError`.

    HDF5 fails badly on a full disk: the write error surfaces while the file is closed, as a
    ``RuntimeError``, and leaves the library in a state in which the next clean-up can
    segfault. So a file of up to :data:`IN_MEMORY_MAX_BYTES` (``size_hint``: its arrays'
    bytes) is built in memory (HDF5's core driver, no backing store) and written with one
    plain ``write``, whose ``ENOSPC`` is an ordinary ``OSError`` that nothing else depends
    on. A larger file is written directly, after checking the free space of its folder; a
    disk that still fills up is handled by closing what h5py has open and mapping the error.
    A ``streamed`` file (written from array sources, whose data is never all in memory) is
    built in memory only up to :data:`STREAMED_IN_MEMORY_MAX_BYTES`.
    """
    tmp, final = Path(tmp), Path(final)
    if size_hint <= (min(IN_MEMORY_MAX_BYTES, STREAMED_IN_MEMORY_MAX_BYTES) if streamed else IN_MEMORY_MAX_BYTES):
        f = h5py.File(f"{tmp.name}-image", "w", driver="core", backing_store=False, **kwargs)
        try:
            yield f
            f.flush()
            image = f.id.get_file_image()
        finally:
            f.close()
        free = _free_bytes(final.parent)
        try:
            tmp.write_bytes(image)
        except OSError as exc:
            if _is_no_space(exc):
                raise no_space_error(final, len(image), free) from exc
            raise
        return
    free = _free_bytes(final.parent)
    if free is not None and free < size_hint:
        raise no_space_error(final, size_hint, free)
    sink = _FullDiskSink(open(tmp, "w+b", buffering=0))  # noqa: SIM115 - closed below
    try:
        f = h5py.File(sink, "w", **kwargs)
        try:
            yield f
            f.flush()
        finally:
            f.close()
    finally:
        sink.raw.close()
    if sink.error is not None:
        if _is_no_space(sink.error):
            raise no_space_error(final, size_hint, free) from sink.error
        raise PplkitError(f"could not write {final}: {sink.error.strerror or sink.error}",
                          "check free disk space and permissions of the folder") from sink.error


class _FullDiskSink:
    """A file object for h5py that keeps the first write error instead of handing it to HDF5.

    HDF5 meets a failed write in the middle of clean-up code (closing an attribute, a
    dataset), where h5py can only print it and go on with a damaged library state, and a
    later clean-up segfaults. So after the first ``OSError`` the sink drops every further
    write as if it had succeeded; HDF5 finishes and closes normally, and :func:`h5_writer`
    raises the kept error (the file, left incomplete, is removed by the caller).
    """

    def __init__(self, raw: Any) -> None:
        self.raw = raw
        self.error: OSError | None = None
        self._pos = 0

    def seek(self, offset: int, whence: int = 0) -> int:
        if self.error is None:
            self._pos = self.raw.seek(offset, whence)
        elif whence == 0:
            self._pos = offset
        elif whence == 1:
            self._pos += offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def write(self, data: Any) -> int:
        n = len(memoryview(data).cast("B"))
        if self.error is None:
            try:
                self.raw.seek(self._pos)
                written = 0
                view = memoryview(data).cast("B")
                while written < n:
                    written += self.raw.write(view[written:])
            except OSError as exc:
                self.error = exc
        self._pos += n
        return n

    def readinto(self, buf: Any) -> int:
        view = memoryview(buf).cast("B")
        try:
            self.raw.seek(self._pos)
            got = self.raw.readinto(view)
        except OSError:
            got = 0
        got = got or 0
        view[got:] = bytes(len(view) - got)  # what was dropped reads as zeros
        self._pos += len(view)
        return len(view)

    def read(self, n: int = -1) -> bytes:
        buf = bytearray(max(0, n))
        self.readinto(buf)
        return bytes(buf)

    def truncate(self, size: int | None = None) -> int:
        if self.error is None:
            try:
                return self.raw.truncate(self._pos if size is None else size)
            except OSError as exc:
                self.error = exc
        return self._pos if size is None else size

    def flush(self) -> None:
        if self.error is None:
            try:
                self.raw.flush()
            except OSError as exc:
                self.error = exc


def write_h5(
    path: Path | str,
    kind: str,
    arrays: Mapping[str, Any],
    attrs: Mapping[str, Any] | None = None,
    *,
    group_attrs: Mapping[str, Mapping[str, Any]] | None = None,
    compression: str | None = None,
    command: str | None = None,
    overwrite: bool = True,
) -> str:
    """Write a schema-v1 file of ``kind`` atomically; return its ``content_sha256``.

    ``arrays`` maps ``group/array`` to data or to an array source (:func:`is_source`:
    :class:`ArraySource`, a :class:`RowBlocks` column, an on-disk view), whose rows are
    written block by block and hashed as they go: the file and every checksum are the same
    as from the whole array, and memory stays at a few blocks whatever the file's size.
    Dict/list attribute values are stored as JSON. Uncompressed arrays are stored contiguous
    (a lazy reader can memory-map them); with ``compression`` they are chunked (per-step
    arrays by :data:`STEP_CHUNK_ROWS` rows) for random segment reads.
    """
    if kind not in FILE_KINDS:
        raise ValueError(f"unknown file kind {kind!r}")
    if compression not in COMPRESSIONS:
        raise PplkitError(f"unknown compression {compression!r}", "use gzip, lzf or none")
    data: dict[str, Any] = {}
    for name, value in arrays.items():
        if is_source(value):
            spec = spec_for(name)
            if spec is None:
                raise ValueError(f"array {name!r} is not in schema v{SCHEMA_VERSION}")
            if spec.dtype == "str" or len(value.shape) == 0:
                raise ValueError(f"array {name!r}: only numeric arrays with rows can be written from a source")
            _check_cast(name, np.dtype(value.dtype), np.dtype(spec.dtype))
            data[name] = value
        else:
            data[name] = _as_spec_array(name, value)
    specs: dict[str, ArraySpec] = {}
    for name in data:
        spec = spec_for(name)
        assert spec is not None  # both branches above raised on a name outside the schema
        if kind not in spec.kinds:
            raise ValueError(f"array {name!r} does not belong in a {kind} file")
        specs[name] = spec
    missing = [s.name for s in specs_for_kind(kind) if s.is_required(kind) and "*" not in s.name and s.name not in data]
    if missing:
        raise ValueError(f"{kind} file lacks required arrays {missing}")
    _, problems = resolve_dims({n: tuple(a.shape) for n, a in data.items()})
    if problems:
        raise ValueError("inconsistent arrays: " + "; ".join(problems))

    streamed = {name: value for name, value in data.items() if is_source(value)}
    checksums = {name: array_sha256(a) for name, a in data.items() if name not in streamed}
    root: dict[str, Any] = {  # the root attributes: numbers and strings
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "pplkit_version": __version__,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": default_command() if command is None else command,
        # streamed arrays are hashed while written: the real value replaces this one in place
        "content_sha256": content_sha256(checksums) if not streamed else "0" * 64,
    }
    root.update({k: _attr_value(v) for k, v in (attrs or {}).items()})

    def nbytes(name: str, a: Any) -> int:
        if name in streamed:
            return int(np.prod(a.shape, dtype=np.int64)) * np.dtype(specs[name].dtype).itemsize
        return a.nbytes if a.dtype != object else sum(len(str(x)) + 16 for x in a.ravel())

    size_hint = sum(nbytes(n, a) for n, a in data.items()) + (1 << 20)
    with atomic_output(path, overwrite=overwrite) as tmp:
        with h5_writer(tmp, Path(path), size_hint, track_order=True, streamed=bool(streamed)) as f:
            for key, value in root.items():
                f.attrs[key] = value
            for name, array in data.items():
                dtype = np.dtype(specs[name].dtype) if name in streamed else array.dtype
                shape = tuple(array.shape)
                kwargs: dict[str, Any] = {}
                if dtype.kind == "O":
                    kwargs["dtype"] = STR_DTYPE
                # Uncompressed arrays are contiguous, so a lazy reader can map them (storage.lazy_arrays);
                # compressed ones are chunked for random segment reads.
                array_compression = compression or specs[name].compression
                if array_compression and len(shape) >= 1 and shape[0] > 0 and dtype.kind != "O" and all(shape[1:]):
                    kwargs["chunks"] = (min(shape[0], chunk_rows_of(name, shape, dtype)), *shape[1:])
                    kwargs["compression"] = array_compression
                    kwargs["shuffle"] = True
                if name in streamed:
                    ds = f.create_dataset(name, shape=shape, dtype=dtype, **kwargs)
                else:
                    ds = f.create_dataset(name, data=array, **kwargs)
                    ds.attrs["sha256"] = checksums[name]
            for parent, group in _stream_groups(streamed):
                if isinstance(parent, RowBlocks):
                    found = _fill_streamed(f, group, lambda src: src.key, parent.blocks())
                else:  # a lone source: its blocks are the one column of the pass
                    found = _fill_streamed(f, group, lambda _src: "", ({"": b} for b in parent.blocks()))
                for name, digest in found.items():
                    f[name].attrs["sha256"] = digest
                checksums.update(found)
            if streamed:
                root["content_sha256"] = content_sha256(checksums)
                f.attrs.modify("content_sha256", root["content_sha256"])
            for group_name, gattrs in (group_attrs or {}).items():
                g = f.require_group(group_name)
                for key, value in gattrs.items():
                    g.attrs[key] = _attr_value(value)
            f.flush()
    return root["content_sha256"]


def _stream_groups(streamed: Mapping[str, Any]) -> list[tuple[Any, list[tuple[str, Any]]]]:
    """Sources by the pass that fills them: the columns of one :class:`RowBlocks` together, others alone."""
    groups: dict[int, tuple[Any, list[tuple[str, Any]]]] = {}
    for name, src in streamed.items():
        parent = src.parent if isinstance(src, RowColumn) else src
        groups.setdefault(id(parent), (parent, []))[1].append((name, src))
    return list(groups.values())

