"""Stage 5, the loader: ``pplkit.load(path)`` reads an exported dataset file as batches of preference pairs.

* Entry point: :func:`load` (public as ``pplkit.load``).
* Config: its arguments (``lazy``, ``cache_bytes``).
* Output: a :class:`PreferenceDataset` (batches of pairs, transitions, episodes; torch views).

The loader imports only :mod:`pplkit.storage` (and the env description): a dataset file is
read without any of the code that made it. Its modules: :mod:`~pplkit.loader.fields` (what a
batch holds), :mod:`~pplkit.loader.metadata` (what the file says about itself),
:mod:`~pplkit.loader.dataset` (the opened file, checked with :mod:`pplkit.storage.file_checks`
as ``pplkit validate`` checks it; disk access and batches) and
:mod:`~pplkit.loader.torch_adapter` (torch Dataset and DataLoader, imported on first use).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pplkit.loader.dataset import PreferenceDataset
from pplkit.loader.fields import BATCH_KEYS, FIELDS

__all__ = ["BATCH_KEYS", "FIELDS", "PreferenceDataset", "load"]


def load(path: Path | str, lazy: bool = False, cache_bytes: int = 64 << 20,
         lazy_images: bool | None = None) -> PreferenceDataset:
    """Open an exported dataset file (``pplkit export hdf5``) as a :class:`PreferenceDataset`.

    In RAM by default; ``lazy=True`` reads per-step arrays and policy labels from disk per
    batch (memory-mapped where the file is uncompressed; ``cache_bytes``: decoded chunks kept
    per process for a compressed file, shared by its per-step, policy-label and frame arrays).
    A file with frames (``export hdf5 --images``) adds ``image_a``/``image_b (B, L, H, W, 3)
    uint8`` to batches: decoded into RAM when opened, or with ``lazy=True`` only the frames a
    batch needs; ``lazy_images`` chooses that for the frames alone (default: as ``lazy``), e.g.
    ``load(path, lazy_images=True)`` keeps the steps in RAM and the frames on disk. Raises
    :class:`~pplkit.errors.DatasetFileError` for anything that is not a valid dataset file.
    """
    return PreferenceDataset(path, lazy=lazy, cache_bytes=cache_bytes, lazy_images=lazy_images)


def __getattr__(name: str) -> Any:
    # the torch classes (pplkit.loader.TorchPairs, .PairLoader) are built on first use: importing pplkit.loader
    # does not import torch
    if name in ("TorchPairs", "PairLoader"):
        from pplkit.loader import torch_adapter

        return getattr(torch_adapter, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
