"""The HDF5 file format's entry points, by the names the stages and the docs use.

The format's code lives in one module per concept; this module gathers their public names
so that ``from pplkit.storage.h5 import write_h5, open_h5, read_arrays`` keeps working:

* :mod:`pplkit.storage.sources`: array sources (rows in blocks, written without being in memory);
* :mod:`pplkit.storage.chunking`: the compression choices and the rows per chunk;
* :mod:`pplkit.storage.writer`: the crash-safe writer (:func:`write_h5`, :func:`h5_writer`);
* :mod:`pplkit.storage.safe_open`: the safe reader (:func:`open_h5`), attributes and dtype checks;
* :mod:`pplkit.storage.reader`: a file's arrays checked against the schema (:func:`read_arrays`);
* :func:`~pplkit.storage.schema.resolve_dims`: the sizes of the schema's symbolic dimensions.
"""

from __future__ import annotations

from pplkit.storage.chunking import (
    CHUNK_BYTES,
    COMPRESSION_NAMES,
    COMPRESSIONS,
    MAX_CHUNK_BYTES,
    chunk_rows,
    chunk_rows_of,
    compression_or_none,
)
from pplkit.storage.reader import read_arrays
from pplkit.storage.safe_open import (
    EXPANSION_FLOOR_BYTES,
    MAX_EXPANSION,
    check_declared_size,
    check_dtype,
    check_safe,
    damaged_file,
    is_hdf5_error,
    json_attr,
    list_arrays,
    open_h5,
    read_attr,
)
from pplkit.storage.schema import resolve_dims
from pplkit.storage.sources import WRITE_BLOCK_BYTES, ArraySource, RowBlocks, RowColumn, coalesce_blocks, is_source
from pplkit.storage.writer import (
    IN_MEMORY_MAX_BYTES,
    STR_DTYPE,
    STREAMED_IN_MEMORY_MAX_BYTES,
    default_command,
    h5_writer,
    no_space_error,
    write_h5,
)

__all__ = [
    "CHUNK_BYTES", "COMPRESSIONS", "COMPRESSION_NAMES", "EXPANSION_FLOOR_BYTES", "IN_MEMORY_MAX_BYTES",
    "MAX_CHUNK_BYTES", "MAX_EXPANSION", "STREAMED_IN_MEMORY_MAX_BYTES", "STR_DTYPE", "WRITE_BLOCK_BYTES",
    "ArraySource", "RowBlocks", "RowColumn", "check_declared_size", "check_dtype", "check_safe", "chunk_rows",
    "chunk_rows_of", "coalesce_blocks", "compression_or_none", "damaged_file", "default_command", "h5_writer",
    "is_hdf5_error", "is_source", "json_attr", "list_arrays", "no_space_error", "open_h5", "read_arrays",
    "read_attr", "resolve_dims", "write_h5",
]
