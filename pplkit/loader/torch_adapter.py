"""The loader's torch adapter: a map-style ``torch.utils.data.Dataset`` of pairs (:class:`TorchPairs`) and a
DataLoader of whole batches (:func:`make_torch_loader`, :class:`PairLoader`), whose workers hand batches
back packed in a shared-memory ring (forked workers) or as one array (other start methods).

Importing this module does not import torch: the two torch subclasses are built on first use
(module ``__getattr__``) and stay attributes of this module, so they pickle (spawned workers).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from pplkit.errors import PplkitError

if TYPE_CHECKING:
    from pplkit.loader.dataset import PreferenceDataset


def make_torch_loader(dataset: PreferenceDataset, batch_size: int, *, shuffle: bool = True, seed: int = 0,
                      drop_last: bool = False, sampler: Any = None, num_workers: int = 0,
                      fields: Iterable[str] | None = None, **loader_kwargs: Any) -> Any:
    """:meth:`pplkit.loader.dataset.PreferenceDataset.torch_loader` (see there)."""
    import torch
    from torch.utils.data import BatchSampler, RandomSampler, SequentialSampler

    pairs = __getattr__("TorchPairs")(dataset, fields)
    if sampler is None:
        sampler = RandomSampler(pairs, generator=torch.Generator().manual_seed(seed)) if shuffle else SequentialSampler(pairs)
    packer: Any = None
    if num_workers:
        import multiprocessing

        context = loader_kwargs.get("multiprocessing_context")
        method = context if isinstance(context, str) else (context.get_start_method() if context is not None
                                                             else multiprocessing.get_start_method())
        if method == "fork" and len(dataset):
            _, slot_bytes = _layout(dataset.get_batch(np.zeros(int(batch_size), dtype=np.int64), fields))
            prefetch = loader_kwargs.get("prefetch_factor") or 2
            packer = _RingPacker(num_workers, prefetch + 2, slot_bytes)
        else:
            packer = _PipePacker()
    return __getattr__("PairLoader")(pairs, packer, sampler=BatchSampler(sampler, int(batch_size), drop_last),
                                     batch_size=None, num_workers=num_workers, collate_fn=packer or _tensors,
                                     **loader_kwargs)


def _torch_pairs_class() -> type:
    import torch.utils.data

    class TorchPairs(torch.utils.data.Dataset):
        """Map-style torch dataset over a :class:`PreferenceDataset` (one pair per item).

        Works with ``DataLoader(..., num_workers=n)``: a lazy dataset reopens its file in
        each worker process. Indexed with a list it returns the whole batch (what
        :meth:`PreferenceDataset.torch_loader` uses, with a ``BatchSampler``).
        """

        def __init__(self, dataset: PreferenceDataset, fields: Iterable[str] | None = None) -> None:
            self.dataset = dataset
            self.fields = None if fields is None else tuple(sorted(dataset._fields(fields)))

        def __len__(self) -> int:
            return len(self.dataset)

        def __getitem__(self, index: int | Sequence[int]) -> dict[str, np.ndarray]:
            if isinstance(index, (int, np.integer)):
                return {k: v[0] for k, v in self.dataset.get_batch(np.array([int(index)]), self.fields).items()}
            return self.dataset.get_batch(np.asarray(index, dtype=np.int64), self.fields)

        def __getitems__(self, indices: Sequence[int]) -> list[dict[str, np.ndarray]]:
            # DataLoader(batch_size=B) asks for a batch's items at once: one gather, then split.
            batch = self.dataset.get_batch(np.asarray(indices, dtype=np.int64), self.fields)
            return [{k: v[i] for k, v in batch.items()} for i in range(len(indices))]

    TorchPairs.__module__ = __name__
    TorchPairs.__qualname__ = "TorchPairs"
    return TorchPairs


def _tensors(batch: dict[str, np.ndarray]) -> dict[str, Any]:
    """A batch's arrays as tensors sharing their memory."""
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


_ALIGN = 64
Layout = tuple[tuple[str, str, tuple[int, ...], int], ...]


def _layout(batch: dict[str, np.ndarray]) -> tuple[Layout, int]:
    """Where each array of ``batch`` lies in one packed buffer: ``(key, dtype, shape, byte offset)``, total bytes."""
    layout, total = [], 0
    for key, value in batch.items():
        layout.append((key, value.dtype.str, tuple(value.shape), total))
        total += -(-value.nbytes // _ALIGN) * _ALIGN
    return tuple(layout), total


def _pack_into(flat: np.ndarray, batch: dict[str, np.ndarray], layout: Layout) -> None:
    for (_, _, _, offset), value in zip(layout, batch.values()):
        flat[offset:offset + value.nbytes] = np.ascontiguousarray(value).reshape(-1).view(np.uint8)


def _unpack(flat: np.ndarray, layout: Layout) -> dict[str, Any]:
    """Tensors viewing the arrays packed in ``flat``."""
    import torch

    out = {}
    for key, dtype, shape, offset in layout:
        dt = np.dtype(dtype)
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        out[key] = torch.from_numpy(flat[offset:offset + n].view(dt).reshape(shape))
    return out


class _PipePacker:
    """Worker side (spawned workers): a batch as one uint8 array, which crosses the pipe as bytes."""

    def __call__(self, batch: dict[str, np.ndarray]) -> tuple[np.ndarray, Layout]:
        layout, total = _layout(batch)
        flat = np.empty(total, dtype=np.uint8)
        _pack_into(flat, batch, layout)
        return flat, layout

    def unpack(self, packed: tuple[np.ndarray, Layout]) -> dict[str, Any]:
        return _unpack(*packed)


class _RingPacker:
    """Worker side (forked workers): a batch written into a slot of a shared ring; only (slot, layout) is sent.

    The ring is anonymous shared memory mapped before the workers fork, so writing to it costs
    no page faults after the first pass. Worker ``w`` cycles through its own ``slots_per_worker``
    slots. The DataLoader keeps at most ``prefetch_factor`` batches of a worker in flight and
    hands out a worker's next index only once its oldest batch is returned, so with
    ``prefetch_factor + 2`` slots a slot is never rewritten before the loader has copied it out.
    """

    def __init__(self, workers: int, slots_per_worker: int, slot_bytes: int) -> None:
        import mmap

        self.slots_per_worker = slots_per_worker
        self.slot_bytes = slot_bytes
        self.ring = mmap.mmap(-1, workers * slots_per_worker * slot_bytes)  # MAP_SHARED | MAP_ANONYMOUS
        self._count = 0

    def _slot(self, slot: int) -> np.ndarray:
        return np.frombuffer(self.ring, dtype=np.uint8, count=self.slot_bytes, offset=slot * self.slot_bytes)

    def __call__(self, batch: dict[str, np.ndarray]) -> tuple[int, Layout]:
        from torch.utils.data import get_worker_info

        layout, total = _layout(batch)
        if total > self.slot_bytes:
            raise PplkitError(f"a batch of {total} bytes does not fit the loader's {self.slot_bytes}-byte slots")
        info = get_worker_info()
        slot = (0 if info is None else info.id) * self.slots_per_worker + self._count % self.slots_per_worker
        self._count += 1
        _pack_into(self._slot(slot), batch, layout)
        return slot, layout

    def unpack(self, packed: tuple[int, Layout]) -> dict[str, Any]:
        slot, layout = packed
        return _unpack(self._slot(slot).copy(), layout)  # a private copy: the slot is reused


def _pair_loader_class() -> type:
    import torch.utils.data

    class PairLoader(torch.utils.data.DataLoader):
        """The DataLoader of :meth:`PreferenceDataset.torch_loader`: batches as dicts of tensors.

        With workers, each batch arrives packed (in a shared ring slot, or as one array) and
        is unpacked here into tensors.
        """

        def __init__(self, dataset: Any, packer: Any, **kwargs: Any) -> None:
            super().__init__(dataset, **kwargs)
            self._packer = packer

        # why the ignore below: torch types DataLoader.__iter__ as its private _BaseDataLoaderIter; a PairLoader
        # yields the unpacked batches instead (a DataLoader's users only iterate it)
        def __iter__(self) -> Iterator[dict[str, Any]]:  # type: ignore[override]
            batches = super().__iter__()
            if self._packer is None:
                yield from batches
            else:
                for packed in batches:
                    yield self._packer.unpack(packed)

    PairLoader.__module__ = __name__
    PairLoader.__qualname__ = "PairLoader"
    return PairLoader


def __getattr__(name: str) -> Any:
    # TorchPairs subclasses torch's Dataset; build it on first use so importing pplkit does
    # not import torch, and keep it a module attribute so it pickles (spawned workers).
    makers = {"TorchPairs": _torch_pairs_class, "PairLoader": _pair_loader_class}
    if name in makers:
        if name not in globals():
            globals()[name] = makers[name]()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
