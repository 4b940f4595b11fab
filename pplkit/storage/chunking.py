"""How arrays are laid out in a file: the compression choices and the rows per chunk.

:data:`COMPRESSIONS` are the HDF5 compressions pplkit writes (``None`` = uncompressed and
contiguous, which a lazy reader can memory-map); :data:`COMPRESSION_NAMES` the words an
option accepts for them (``none``, ``gzip``, ``lzf``; :func:`compression_or_none` reads
them). A compressed array is chunked by :func:`chunk_rows` rows: the schema's rows where it
gives them, :data:`~pplkit.storage.schema.STEP_CHUNK_ROWS` for per-step arrays, otherwise
about :data:`CHUNK_BYTES` a chunk. No pplkit file has chunks over :data:`MAX_CHUNK_BYTES`.
"""

from __future__ import annotations

import numpy as np

from pplkit.errors import PplkitError
from pplkit.storage.schema import STEP_CHUNK_ROWS, spec_for

COMPRESSIONS = (None, "gzip", "lzf")
# the words of a --compression option (and of a recipe's compression key), read by compression_or_none
COMPRESSION_NAMES = ("none", "gzip", "lzf")
CHUNK_BYTES = 64 << 10
MAX_CHUNK_BYTES = 64 << 20


def compression_or_none(value: str | None) -> str | None:
    """A compression as users write it (``none``, ``gzip``, ``lzf``, any case) → ``None``, ``"gzip"`` or ``"lzf"``."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise PplkitError(f"compression {value!r} is not a name", "use gzip, lzf or none")
    value = value.strip().lower()
    return None if value in ("", "none") else value


def chunk_rows(name: str, array: np.ndarray) -> int:
    """Rows per chunk: 256 for per-step arrays; about 64 KiB of data for the others.

    Per-segment arrays such as ``policy_labels/dist_mean (K, L, act_dim)`` have large rows,
    and random reads of a few hundred segments should not pull megabytes of chunks each.
    """
    return chunk_rows_of(name, tuple(array.shape), array.dtype)


def chunk_rows_of(name: str, shape: tuple[int, ...], dtype: np.dtype) -> int:
    """:func:`chunk_rows` of an array known by its ``shape`` and ``dtype`` (an array source)."""
    spec = spec_for(name)
    if spec is not None and spec.chunk_rows:
        return spec.chunk_rows
    if name.startswith("steps/"):
        return STEP_CHUNK_ROWS
    row_bytes = max(1, int(np.prod(shape[1:], dtype=np.int64)) * np.dtype(dtype).itemsize)
    return int(min(4096, max(1, CHUNK_BYTES // row_bytes)))
