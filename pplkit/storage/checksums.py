"""SHA-256 checksums of arrays, files and whole datasets.

An array's checksum is taken over a canonical byte form (little-endian, C order; strings as
UTF-8 joined by NUL) so it does not depend on HDF5 layout, chunking or compression. A file's
``content_sha256`` hashes the sorted ``name=checksum`` lines of all its arrays: two files with
the same arrays have the same content checksum, whatever their creation time.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np


def _little_endian(dtype: np.dtype) -> np.dtype:
    dtype = np.dtype(dtype)
    dtype = dtype.newbyteorder("<") if dtype.byteorder not in ("|", "=", "<") else dtype
    return dtype.newbyteorder("<") if dtype.byteorder == "=" else dtype


def _header(dtype: np.dtype, shape: tuple[int, ...]) -> bytes:
    return f"{_little_endian(dtype).str}{list(shape)}\n".encode()


def canonical_bytes(array: np.ndarray) -> bytes:
    """The bytes an array's checksum is computed over."""
    array = np.asarray(array)
    if array.dtype.kind in ("O", "U", "S"):
        items = [x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in array.ravel()]
        header = f"str{list(array.shape)}\n".encode()
        return header + b"\x00".join(s.encode("utf-8") for s in items)
    dtype = _little_endian(array.dtype)
    return _header(dtype, array.shape) + np.ascontiguousarray(array, dtype=dtype).tobytes()


def array_sha256(array: np.ndarray) -> str:
    """Hex SHA-256 of an array's canonical bytes (dtype and shape included)."""
    return hashlib.sha256(canonical_bytes(array)).hexdigest()


class ArrayHasher:
    """:func:`array_sha256` of a numeric array fed in row blocks, without holding the array.

    ``shape`` and ``dtype`` are the whole array's (they open the canonical bytes); blocks of
    rows then follow in order, each ``(n, *shape[1:])``. :meth:`hexdigest` checks that the
    blocks added up to ``shape[0]`` rows and returns exactly what :func:`array_sha256` gives
    for the concatenated array.
    """

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype | str) -> None:
        self.shape = tuple(int(n) for n in shape)
        self.dtype = _little_endian(np.dtype(dtype))
        if self.dtype.kind in ("O", "U", "S"):
            raise TypeError("ArrayHasher takes numeric arrays; hash strings with array_sha256")
        self.rows = 0
        self._digest = hashlib.sha256(_header(self.dtype, self.shape))

    def update(self, block: np.ndarray) -> None:
        """Add the next rows, ``(n, *shape[1:])`` (cast to the array's dtype)."""
        block = np.asarray(block)
        if tuple(block.shape[1:]) != self.shape[1:] or block.ndim != len(self.shape):
            raise ValueError(f"block of shape {block.shape} does not fit an array of shape {self.shape}")
        data = np.ascontiguousarray(block, dtype=self.dtype).reshape(-1).view(np.uint8)
        if data.size:
            self._digest.update(data.data)
        self.rows += int(block.shape[0])

    def hexdigest(self) -> str:
        """The checksum; raises if the rows fed differ from ``shape[0]``."""
        if self.rows != self.shape[0]:
            raise ValueError(f"{self.rows} rows hashed, the array has {self.shape[0]}")
        return self._digest.hexdigest()


def content_sha256(array_checksums: Mapping[str, str]) -> str:
    """Checksum of a whole file from its arrays' checksums."""
    lines = "".join(f"{name}={digest}\n" for name, digest in sorted(array_checksums.items()))
    return hashlib.sha256(lines.encode()).hexdigest()


def file_sha256(path: Path | str, chunk_bytes: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes (checkpoints, recipes)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(chunk_bytes), b""):
            digest.update(block)
    return digest.hexdigest()
