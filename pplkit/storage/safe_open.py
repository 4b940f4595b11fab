"""Opening a pplkit file safely, and reading its attributes.

:func:`open_h5` refuses anything that is not a pplkit file of the expected kind, and anything
unsafe to read: external and soft links, virtual datasets, external storage, filters that are
not available (:func:`check_safe`) and, per array, a declared size far beyond what the file
stores (:func:`check_declared_size`). An error HDF5 raises while the file is open becomes the
damaged-file refusal (:func:`damaged_file`). Every problem is raised as
:class:`~pplkit.errors.DatasetFileError`; nothing else escapes for a damaged file.
:func:`read_attr` and :func:`json_attr` read attributes; :func:`check_dtype` compares an
array's stored dtype with the schema's.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.chunking import MAX_CHUNK_BYTES
from pplkit.storage.schema import SCHEMA_VERSION

# A dataset may declare at most this many times the bytes it stores (plus a floor): beyond
# that it is a bogus size (fuzzed or hostile file) and reading it would exhaust memory.
MAX_EXPANSION = 1024
EXPANSION_FLOOR_BYTES = 64 << 20


def check_safe(f: h5py.File, path: Path) -> None:
    """Refuse links and storage that reach outside the file or need absent filters."""
    problems: list[str] = []

    def visit(name: str, link: Any) -> None:
        if isinstance(link, (h5py.ExternalLink,)):
            problems.append(f"{name} is an external link to {link.filename}")
        elif isinstance(link, h5py.SoftLink):
            problems.append(f"{name} is a soft link to {link.path}")

    f.visititems_links(visit)
    if problems:
        raise DatasetFileError(f"{path} is unsafe to read: {problems[0]}", "pplkit files contain no links")

    def visit_obj(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            if obj.is_virtual:
                problems.append(f"{name} is a virtual dataset")
                return
            plist = obj.id.get_create_plist()
            for i in range(plist.get_nfilters()):
                code = plist.get_filter(i)[0]
                if not h5py.h5z.filter_avail(code):
                    problems.append(f"{name} needs HDF5 filter {code}, which is not installed")
            if obj.external:
                problems.append(f"{name} stores its data in external file(s)")

    f.visititems(visit_obj)
    if problems:
        raise DatasetFileError(f"{path} is unsafe to read: {problems[0]}", "rewrite it with pplkit, or ask its author")


def check_declared_size(ds: h5py.Dataset, name: str) -> None:
    """Refuse a dataset that declares far more bytes than it stores (bogus or hostile size)."""
    declared = int(ds.size) * int(ds.dtype.itemsize)
    stored = int(ds.id.get_storage_size())
    try:
        file_bytes = os.path.getsize(ds.file.filename)
    except (OSError, TypeError, ValueError):
        file_bytes = None
    # A damaged dataspace can declare a contiguous array far larger than the file: its
    # "storage" then lies past the end of the file, and reading it would allocate it all.
    if file_bytes is not None and stored > file_bytes:
        raise DatasetFileError(
            f"array {name} claims {stored} bytes of storage but the file has only {file_bytes}",
            "the file is truncated or damaged; do not use it",
        )
    # HDF5 decodes whole chunks: a damaged chunk shape would make one read allocate gigabytes.
    if ds.chunks is not None:
        chunk_bytes = int(np.prod(ds.chunks, dtype=np.int64)) * int(ds.dtype.itemsize)
        if chunk_bytes > MAX_CHUNK_BYTES:
            raise DatasetFileError(
                f"array {name} has chunks of {chunk_bytes} bytes (pplkit writes at most {MAX_CHUNK_BYTES})",
                "the file is damaged or hostile; do not use it",
            )
    if declared > EXPANSION_FLOOR_BYTES and declared > MAX_EXPANSION * max(stored, 1):
        raise DatasetFileError(
            f"array {name} declares {declared} bytes but the file stores {stored}",
            "the file is damaged or hostile; do not use it",
        )


@contextlib.contextmanager
def open_h5(path: Path | str, kinds: tuple[str, ...] | None = None) -> Iterator[h5py.File]:
    """Open a pplkit file read-only after checking it is one, of one of ``kinds``, and safe."""
    path = Path(path)
    if not path.exists():
        raise DatasetFileError(f"file {path} does not exist", "check the path")
    if path.is_dir():
        raise DatasetFileError(f"{path} is a folder, not a pplkit file", "give the .h5 file inside it")
    try:
        is_hdf5 = h5py.is_hdf5(os.fspath(path))
    except Exception as exc:  # noqa: BLE001 - h5py raises assorted types on damaged files
        raise DatasetFileError(f"{path} cannot be read ({exc})") from exc
    if not is_hdf5:
        raise DatasetFileError(f"{path} is not an HDF5 file", "pass a file written by pplkit")
    try:
        f = h5py.File(path, "r")
    except Exception as exc:  # noqa: BLE001
        raise DatasetFileError(f"{path} is damaged or truncated ({exc})", "re-create it, or restore a copy") from exc
    try:
        try:
            version = f.attrs.get("schema_version")
            kind = f.attrs.get("kind")
        except Exception as exc:  # noqa: BLE001
            raise DatasetFileError(f"{path} is damaged: cannot read its attributes ({exc})") from exc
        if version is None or kind is None:
            raise DatasetFileError(f"{path} is not a pplkit file (no schema_version/kind attribute)", "pass a file written by pplkit")
        if not isinstance(kind, (str, bytes)):  # e.g. an array: a damaged or hand-made file
            raise DatasetFileError(f"{path} has a malformed kind attribute (a {type(kind).__name__}, not a string)",
                                   "pass a file written by pplkit")
        try:
            kind = kind.decode() if isinstance(kind, bytes) else str(kind)
        except UnicodeDecodeError as exc:
            raise DatasetFileError(f"{path} has a malformed kind attribute (not UTF-8)") from exc
        if isinstance(version, np.ndarray) and version.size != 1:
            raise DatasetFileError(f"{path} has a malformed schema_version (an array)")
        try:
            version = int(version)
        except (TypeError, ValueError) as exc:
            raise DatasetFileError(f"{path} has a malformed schema_version {version!r}") from exc
        if version > SCHEMA_VERSION:
            raise DatasetFileError(
                f"{path} has schema version {version}; this pplkit reads up to {SCHEMA_VERSION}",
                "upgrade pplkit",
            )
        if version < 1:
            raise DatasetFileError(f"{path} has an invalid schema version {version}")
        if kinds is not None and kind not in kinds:
            raise DatasetFileError(f"{path} is a {kind} file; expected a {' or '.join(kinds)} file", "pass the right file")
        try:
            check_safe(f, path)
        except DatasetFileError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise DatasetFileError(f"{path} is damaged ({exc})", "re-create it, or restore a copy") from exc
        try:
            yield f
        except PplkitError:
            raise
        except Exception as exc:
            # The one place every reader's h5py calls pass through: an error HDF5 raises while
            # reading (a bit flip: "incorrect metadata checksum") is the damaged-file refusal
            # validate gives, wherever in the reader it struck. Errors of the caller's own code stay bugs.
            if not is_hdf5_error(exc):
                raise
            raise damaged_file(path, exc) from exc
    finally:
        with contextlib.suppress(Exception):
            f.close()


def is_hdf5_error(exc: BaseException) -> bool:
    """Whether ``exc`` was raised inside h5py / HDF5 (its traceback passes through h5py), or is bad text in a file."""
    if isinstance(exc, UnicodeDecodeError):
        return True
    tb = exc.__traceback__
    while tb is not None:
        if "h5py" in tb.tb_frame.f_code.co_filename:
            return True
        tb = tb.tb_next
    return False


def damaged_file(path: Path | str, exc: BaseException) -> DatasetFileError:
    """The refusal of a file HDF5 cannot read: the same words ``pplkit validate`` and the loaders use."""
    return DatasetFileError(f"{path} is damaged ({type(exc).__name__}: {' '.join(str(exc).split())[:300]})",
                            "re-create it, or restore a copy")


def list_arrays(f: h5py.File) -> dict[str, h5py.Dataset]:
    """Every dataset in the file by its ``group/array`` path."""
    found: dict[str, h5py.Dataset] = {}

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            found[name] = obj

    f.visititems(visit)
    return found


def read_attr(f: h5py.File | h5py.Group, key: str, default: Any = None) -> Any:
    """An attribute as a Python value (bytes decoded, numpy scalars unwrapped)."""
    if key not in f.attrs:
        return default
    value = f.attrs[key]
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def json_attr(attrs: Mapping[str, Any], key: str, path: Path | str, *, required: bool = True,
              hint: str = "the file is damaged or not a complete pplkit file") -> Any:
    """Root attribute ``key`` of ``attrs`` (as :func:`read_attr` reads them), parsed as JSON.

    A missing or empty attribute is ``None``, or with ``required`` a :class:`DatasetFileError`
    (``hint`` says what to do); one that is not valid JSON always raises.
    """
    text = attrs.get(key)
    if text is None or (isinstance(text, str) and text == ""):
        if required:
            raise DatasetFileError(f"{path} lacks the {key!r} attribute", hint)
        return None
    try:
        return json.loads(text)
    except (TypeError, ValueError) as exc:
        raise DatasetFileError(f"{path}: attribute {key!r} is not valid JSON") from exc


def json_object_attr(attrs: Mapping[str, Any], key: str, path: Path | str) -> dict[str, Any] | None:
    """Optional root attribute ``key`` holding a JSON object (``reference_scores``): the object, or
    ``None`` if absent; any other JSON value, or text that is not JSON, is a damaged file."""
    value = json_attr(attrs, key, path, required=False)
    if value is not None and not isinstance(value, dict):
        raise DatasetFileError(f"{path}: attribute {key!r} is not a JSON object", "the file is damaged")
    return value


def check_dtype(ds: h5py.Dataset, name: str, expected: str, path: Path | str) -> None:
    """Raise if a stored dataset's dtype is not the schema's."""
    if expected == "str":
        ok = h5py.check_string_dtype(ds.dtype) is not None
    else:
        ok = ds.dtype == np.dtype(expected)
    if not ok:
        raise DatasetFileError(
            f"{path}: array {name} has dtype {ds.dtype}, schema says {expected}",
            "the file is damaged or was written by another tool",
        )
