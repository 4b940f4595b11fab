"""A dataset file opened for learning: :class:`PreferenceDataset`, its checks, disk access and batches.

A dataset file (``pplkit export hdf5``) keeps every recorded step once, flat, and refers to
segments by the row of their first step; a batch of ``B`` pairs of ``L``-step segments is a
gather of ``2B × L`` rows. :class:`PreferenceDataset` does that gather in RAM (default) or,
with ``lazy=True``, from disk through :meth:`pplkit.storage.views.DiskArray.windows`: an
uncompressed array is memory-mapped read-only, so a batch reads only the pages its windows
touch; a compressed one is read window by window in file order through HDF5's chunk cache.
``fields`` restricts a batch to the per-step arrays a learner uses (the rest is never read).

A file with rendered frames (``frames/*``, ``pplkit export hdf5 --images``) adds
``image_a``/``image_b (B, L, H, W, 3) uint8`` to batches (field ``image``). In RAM the
frames are decoded once when the file is loaded (F·H·W·3 bytes); with ``lazy=True`` a batch
reads only its ``2·B·L`` frames (one compressed HDF5 chunk each), keeping decoded frames in
a bounded least-recently-used cache (its share of ``cache_bytes``). Segment ``k``'s frames
are the ``L`` consecutive frame rows from the one showing its first step (found once, when
the file is loaded, by a binary search of ``frames/step_index``); a segment whose steps lack
frames raises :class:`~pplkit.errors.PplkitError` when a batch asks for its images.

The file is checked when opened with the checks ``pplkit validate`` makes
(:mod:`pplkit.storage.file_checks`); the metadata comes from
:class:`pplkit.loader.metadata.DatasetInfo` and the torch views from
:mod:`pplkit.loader.torch_adapter`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.loader.fields import FIELDS, IMAGE_FIELD, LABEL_FIELDS, NEVER_READ, ON_DISK_PREFIXES, STEP_FIELDS
from pplkit.loader.metadata import DatasetInfo
from pplkit.storage.file_checks import array_problem, dataset_references, missing_arrays
from pplkit.storage.images import segment_frame_rows
from pplkit.storage.integrity import nonfinite_problem
from pplkit.storage.labels import LABEL_DEFINITIONS
from pplkit.storage.reader import read_arrays
from pplkit.storage.safe_open import list_arrays, open_h5, read_attr
from pplkit.storage.schema import resolve_dims, spec_for
from pplkit.storage.views import DiskArray, FileHandle


def _gather_windows_ram(array: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    return array[starts[:, None] + np.arange(width)] if width > 1 else array[starts]


class PreferenceDataset(DatasetInfo):
    """Preference pairs of an exported pplkit dataset file.

    ``len(ds)`` pairs; ``ds[i]`` one pair; ``ds.sample(B, rng)`` / ``ds.iterate(B)`` batches
    (dicts of numpy arrays, keys in :data:`BATCH_KEYS`); ``ds.torch()`` a
    ``torch.utils.data.Dataset``; ``ds.transitions()`` D4RL-style flat arrays;
    ``ds.episodes()`` one dict per episode. ``lazy=True`` keeps per-step arrays and policy
    labels on disk (the file is reopened in each process, so DataLoader workers work).
    ``lazy_images`` does the same for the frames alone (default: as ``lazy``).
    """

    def __init__(self, path: Path | str, lazy: bool = False, cache_bytes: int = 64 << 20,
                 lazy_images: bool | None = None) -> None:
        self.path = Path(path)
        self.lazy = bool(lazy)
        self.lazy_images = self.lazy if lazy_images is None else bool(lazy_images)
        self._cache_bytes = int(cache_bytes)
        self._file: FileHandle | None = None  # lazy mode's file, one per process (pplkit.storage.views)
        self._datasets: dict[str, h5py.Dataset] = {}
        self._disk: dict[str, DiskArray] = {}
        self._pid: int | None = None
        with open_h5(self.path) as f:
            kind = read_attr(f, "kind")
            if kind != "dataset":
                what = {"rollouts": "recorded episodes without labels", "labels": "labels without their steps"}.get(kind, "not a dataset")
                raise DatasetFileError(
                    f"{self.path} is a {kind} file ({what}); pplkit.load reads dataset files",
                    "make one with pplkit label (for a rollouts file) and pplkit export hdf5 LABELS OUT.h5",
                )
            try:
                group = f["policy_labels"] if "policy_labels" in f else None
                self._group_attrs = {} if group is None else {"policy_labels": {k: read_attr(group, k) for k in group.attrs}}
            except Exception as exc:  # noqa: BLE001 - damaged attribute storage
                raise DatasetFileError(f"{self.path} is damaged ({type(exc).__name__}: {exc})", "re-create it") from exc
            disk_names = self._check_layout(f)
        # steps/sim_state and frames/final_image (never in a batch) stay on disk in both modes.
        def in_ram(n: str) -> bool:
            if n == "frames/image":
                return not self.lazy_images
            return n not in NEVER_READ and (not self.lazy or not n.startswith(ON_DISK_PREFIXES))

        small = [n for n in disk_names if in_ram(n)]
        arrays, attrs = read_arrays(self.path, kinds=("dataset",), names=small)
        self._arrays = arrays
        self.attrs = attrs
        self._check_references()
        self._check_finite(disk_names)

    def _check_finite(self, names: list[str]) -> None:
        """Refuse NaN/±inf where the schema requires finite values, as pplkit validate does (lazy: read in blocks)."""
        for name in names:
            if name in self._arrays:
                problem = nonfinite_problem(name, np.asarray(self._arrays[name]))
            else:
                problem = None
                ds = self._dataset(name)
                if ds.dtype.kind != "f":
                    continue
                step = max(1, (16 << 20) // max(1, ds.dtype.itemsize * int(np.prod(ds.shape[1:], dtype=np.int64))))
                for i in range(0, ds.shape[0], step):
                    try:
                        block = ds[i:i + step]
                    except Exception as exc:  # noqa: BLE001 - damaged storage raises assorted h5py errors
                        raise DatasetFileError(f"{self.path}: array {name} cannot be read ({type(exc).__name__})",
                                               "the file is damaged; run pplkit validate") from exc
                    problem = nonfinite_problem(name, block)
                    if problem is not None:
                        problem = problem.replace("(first at index ", f"(first in rows {i}…: index ")
                        break
            if problem is not None:
                raise DatasetFileError(f"{self.path}: {problem}", "the file is damaged or was made by other code; run pplkit validate")

    # ---------------------------------------------------------------- checks
    def _check_layout(self, f: h5py.File) -> list[str]:
        """Names of the schema arrays in ``f``; raises if a required one is missing or malformed
        (:func:`pplkit.storage.file_checks.missing_arrays` and :func:`~pplkit.storage.file_checks.array_problem`,
        as ``pplkit validate``)."""
        try:
            datasets = list_arrays(f)
            names = [n for n in datasets if spec_for(n) is not None]
            missing = missing_arrays(datasets, "dataset")
            if missing:
                raise DatasetFileError(f"{self.path}: {missing[0]}", "the file is damaged or incomplete; re-export it")
            for n in names:
                spec = spec_for(n)
                assert spec is not None
                problem = array_problem(datasets[n], n, spec)
                if problem is not None:
                    raise DatasetFileError(f"{self.path}: {problem}", "the file is damaged; run pplkit validate")
            _, problems = resolve_dims({n: datasets[n].shape for n in names})
        except DatasetFileError:
            raise
        except Exception as exc:  # noqa: BLE001 - damaged storage raises assorted h5py errors
            raise DatasetFileError(f"{self.path} is damaged ({type(exc).__name__}: {exc})", "re-create it") from exc
        if problems:
            raise DatasetFileError(f"{self.path}: {problems[0]}", "the file is damaged; run pplkit validate")
        self._shapes = {n: tuple(datasets[n].shape) for n in names}
        return names

    def _check_references(self) -> None:
        """Offsets and indices must stay inside the arrays they index (else a damaged file):
        :func:`pplkit.storage.file_checks.dataset_references`, as ``pplkit validate``."""
        L = self.segment_length
        problems = dataset_references(self._arrays, self._shapes, L)
        if problems:
            raise DatasetFileError(f"{self.path}: {problems[0]}", "the file is damaged; run pplkit validate")
        start = np.asarray(self._arrays["segments/step_index"], dtype=np.int64)
        self._segment_frame = self._check_frames(self._shapes["steps/rewards"][0], start, L) if self.has_images else None
        if self.label_score not in self.scores:
            raise DatasetFileError(f"{self.path}: label_score {self.label_score!r} has no scores/ array")
        if self.label_definitions > LABEL_DEFINITIONS:
            raise DatasetFileError(f"{self.path} has label definitions {self.label_definitions}; this pplkit knows up to "
                                   f"{LABEL_DEFINITIONS}", "upgrade pplkit")

    def _check_frames(self, T: int, starts: np.ndarray, L: int) -> np.ndarray:
        """Check ``frames/*`` against the steps; return each segment's first frame row (−1: not covered)."""
        if "frames/step_index" not in self._shapes or "frames/image" not in self._shapes:
            raise DatasetFileError(f"{self.path} has only one of frames/image and frames/step_index",
                                   "the file is damaged or incomplete; re-export it")
        index = np.asarray(self._arrays["frames/step_index"], dtype=np.int64)
        problem = None
        if index.size and (np.any(np.diff(index) <= 0) or index[0] < 0 or index[-1] >= T):
            problem = f"frames/step_index is not strictly increasing inside 0..{T - 1}"
        if problem is None and self.attrs.get("render") in (None, ""):
            problem = "it has frames but no render attribute"
        if problem:
            raise DatasetFileError(f"{self.path}: {problem}", "the file is damaged; run pplkit validate")
        return segment_frame_rows(index, starts, L)

    # ---------------------------------------------------------------- disk access
    def _handle(self) -> h5py.File:
        """The open file of this process (reopened after a fork: h5py handles do not survive one)."""
        if self._file is None or self._pid != os.getpid():
            # decoded chunks are cached per array by its DiskArray; HDF5's own cache stays small
            self._file = FileHandle(self.path, ("dataset",))
            self._datasets = {}
            self._disk = {}
            self._pid = os.getpid()
        try:
            return self._file.file
        except DatasetFileError as exc:
            raise DatasetFileError(f"cannot reopen {self.path} ({exc.what})", "the file moved or was damaged after loading") from exc

    def _dataset(self, name: str) -> h5py.Dataset:
        """The open h5py dataset ``name`` (cached: looking one up costs about as much as a small read)."""
        f = self._handle()
        if name not in self._datasets:
            self._datasets[name] = f[name]
        return self._datasets[name]

    def _on_disk(self, name: str) -> DiskArray:
        """Array ``name`` on disk in this process, read by windows (memory map or HDF5; made once)."""
        self._handle()
        if name not in self._disk:
            assert self._file is not None
            # cache_bytes is shared by the batch fields' arrays
            self._disk[name] = DiskArray(self._file, name, self._shapes[name], self._dataset(name).dtype,
                                         cache_bytes=self._cache_bytes // len(FIELDS))
        return self._disk[name]

    def _windows(self, name: str, starts: np.ndarray, width: int) -> np.ndarray:
        if name in self._arrays:
            return _gather_windows_ram(self._arrays[name], starts, width)
        try:
            return self._on_disk(name).windows(starts, width)
        except (OSError, KeyError, ValueError) as exc:
            raise DatasetFileError(f"{self.path}: cannot read {name} ({exc})", "the file is damaged; run pplkit validate") from exc

    @property
    def mapped_arrays(self) -> list[str]:
        """Arrays a lazy dataset reads through a memory map (uncompressed, laid out in order); the rest go through HDF5."""
        if not self.lazy:
            return []
        return [n for n in self._shapes if n.startswith(ON_DISK_PREFIXES) and self._on_disk(n).mapped]

    def _full(self, name: str) -> np.ndarray:
        if name in self._arrays:
            return self._arrays[name]
        try:
            return self._handle()[name][()]
        except (OSError, KeyError) as exc:
            raise DatasetFileError(f"{self.path}: cannot read {name} ({exc})", "the file is damaged") from exc

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_file"] = None  # never pickle an open HDF5 handle; each process opens its own
        state["_datasets"] = {}
        state["_disk"] = {}
        state["_pid"] = None
        return state

    def close(self) -> None:
        """Close the file handle of lazy mode (in-RAM datasets hold none)."""
        for array in self._disk.values():
            array.release()
        self._disk = {}
        if self._file is not None:
            self._file.close()
            self._file = None
            self._datasets = {}

    def __enter__(self) -> PreferenceDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- batches
    def get_batch(self, pairs: np.ndarray, fields: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """The batch of the given pair rows ``(B,)``: dict of arrays, keys in :data:`BATCH_KEYS`.

        ``fields`` (names in :data:`FIELDS`, e.g. ``("obs", "act")`` or ``("image",)``) limits the
        per-step, policy-label and image keys to those; ``None`` gives all the file has (images
        included where it has frames). Per-pair keys are always there.
        """
        wanted = self._fields(fields)
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1)
        M, B, L = len(self), len(pairs), self.segment_length
        if B and (pairs.min() < -M or pairs.max() >= M):
            raise IndexError(f"pair index out of range 0..{M - 1}")
        pairs = pairs % max(M, 1)
        a = self._arrays["pairs/a"][pairs]
        b = self._arrays["pairs/b"][pairs]
        segments = np.concatenate([a, b])
        starts = self._arrays["segments/step_index"][segments].astype(np.int64)
        batch: dict[str, np.ndarray] = {}
        for key, name in STEP_FIELDS.items():
            if key in wanted:
                both = self._windows(name, starts, L)
                batch[f"{key}_a"], batch[f"{key}_b"] = both[:B], both[B:]
        if self._has_policy_labels:
            for key, name in LABEL_FIELDS.items():
                if key in wanted:
                    both = self._windows(name, segments, 1)
                    batch[f"{key}_a"], batch[f"{key}_b"] = both[:B], both[B:]
        if IMAGE_FIELD in wanted and self._segment_frame is not None:
            first = self._segment_frame[segments]
            if B and first.min() < 0:
                i = int(np.flatnonzero(first < 0)[0])
                k = int(segments[i])
                raise PplkitError(
                    f"{self.path}: segment {k} (pair {int(pairs[i % B])}) has steps without rendered frames",
                    "re-export with an images file that covers the labelled segments (pplkit export hdf5 --images), "
                    "or ask for fields without 'image'")
            both = self._windows("frames/image", first, L)
            batch["image_a"], batch["image_b"] = both[:B], both[B:]
        batch["segment_a"], batch["segment_b"] = a, b
        policy = self._arrays["segments/policy"][segments]
        batch["policy_a"], batch["policy_b"] = policy[:B], policy[B:]
        batch["score_a"] = self._arrays["pairs/score_a"][pairs]
        batch["score_b"] = self._arrays["pairs/score_b"][pairs]
        batch["pair"] = pairs
        batch["label"] = self._arrays["pairs/label"][pairs]
        batch["probability"] = self._arrays["pairs/probability"][pairs]
        if "pairs/flip_probability" in self._arrays:
            batch["flip_probability"] = self._arrays["pairs/flip_probability"][pairs]
        return batch

    def _fields(self, fields: Iterable[str] | None) -> set[str]:
        if fields is None:
            return set(FIELDS)
        wanted = {fields} if isinstance(fields, str) else set(fields)
        unknown = sorted(wanted - set(FIELDS))
        if unknown:
            raise PplkitError(f"unknown batch field {unknown[0]!r}", f"use some of {', '.join(FIELDS)}")
        if IMAGE_FIELD in wanted and not self.has_images:
            raise PplkitError(f"{self.path} has no rendered frames, so batches have no images",
                              "render the rollouts (pplkit render) and export with pplkit export hdf5 --images")
        return wanted

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        """Pair ``index`` as a dict of arrays without the batch dimension (``obs_a (L, obs_dim)`` …)."""
        if not isinstance(index, (int, np.integer)):
            raise TypeError("index a PreferenceDataset with an int; use get_batch(indices) for many pairs")
        batch = self.get_batch(np.array([index]))
        return {k: v[0] for k, v in batch.items()}

    def sample(self, batch_size: int, rng: np.random.Generator | int | None = None,
               fields: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """``batch_size`` pairs drawn uniformly with replacement using ``rng`` (a Generator or a seed)."""
        if len(self) == 0:
            raise PplkitError(f"{self.path} holds no pairs", "re-label with pairs and re-export")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        return self.get_batch(gen.integers(0, len(self), size=int(batch_size)), fields)

    def iterate(self, batch_size: int, shuffle: bool = True, seed: int | None = None,
                drop_last: bool = False, fields: Iterable[str] | None = None) -> Iterator[dict[str, np.ndarray]]:
        """One pass over all pairs in batches (shuffled with ``seed`` if ``shuffle``)."""
        order = np.random.default_rng(seed).permutation(len(self)) if shuffle else np.arange(len(self))
        stop = len(order) - (len(order) % batch_size if drop_last else 0)
        for i in range(0, stop, batch_size):
            yield self.get_batch(order[i:i + batch_size], fields)

    def torch(self, fields: Iterable[str] | None = None) -> Any:
        """A ``torch.utils.data.Dataset`` of pairs: ``[i]`` one pair, ``[list]`` a whole batch (dicts of arrays)."""
        from pplkit.loader import torch_adapter

        return torch_adapter.__getattr__("TorchPairs")(self, fields)

    def torch_loader(self, batch_size: int, *, shuffle: bool = True, seed: int = 0, drop_last: bool = False,
                     sampler: Any = None, num_workers: int = 0, fields: Iterable[str] | None = None,
                     **loader_kwargs: Any) -> Any:
        """A ``torch.utils.data.DataLoader`` of whole batches (dicts of tensors, shapes as :data:`BATCH_KEYS`).

        Each batch is one :meth:`get_batch` (one gather, not ``B`` item reads and a stack), made
        in a worker when ``num_workers > 0``. Forked workers write each batch into a slot of a
        shared-memory ring made before they start, and the loader copies it out (≈ 1 ms for
        256 × 64 steps); other start methods send one packed array through the pipe. Torch's
        own route, a fresh shared-memory segment and file descriptor per tensor, costs more
        than the gather itself here and makes extra workers useless. ``sampler`` draws pair indices, e.g.
        ``torch.utils.data.DistributedSampler(ds.torch())`` so each rank of a multi-GPU trainer
        reads disjoint pairs (call its ``set_epoch`` each epoch); by default pairs are shuffled
        with ``seed`` (a new order each pass) or taken in order. Other keyword arguments go to
        the DataLoader (``pin_memory``, ``persistent_workers``, ``multiprocessing_context`` …).
        """
        from pplkit.loader.torch_adapter import make_torch_loader

        return make_torch_loader(self, batch_size, shuffle=shuffle, seed=seed, drop_last=drop_last, sampler=sampler,
                                 num_workers=num_workers, fields=fields, **loader_kwargs)

    # ---------------------------------------------------------------- whole data
    def transitions(self) -> dict[str, np.ndarray]:
        """D4RL-style flat arrays of every step (lazy mode reads them all).

        ``observations``/``next_observations (T, obs_dim)``, ``actions (T, act_dim)``,
        ``rewards``/``terminals``/``timeouts (T,)``, and ``infos/action_log_probs (T,)``,
        ``infos/action_mean``/``infos/action_log_std (T, act_dim)``, ``infos/policy (T,)``,
        ``infos/success (T,)``, ``infos/episode``/``infos/timestep (T,)``.
        """
        obs = self._full("steps/observations")
        length = self._arrays["episodes/length"].astype(np.int64)
        episode = np.repeat(np.arange(len(length)), length)  # from the checked offsets, not steps/episode
        last = self._arrays["episodes/offset"].astype(np.int64) + length - 1
        nxt = np.empty_like(obs)
        nxt[:-1] = obs[1:]
        nxt[last] = self._arrays["episodes/final_observation"]
        return {
            "observations": obs,
            "actions": self._full("steps/actions"),
            "rewards": self._full("steps/rewards"),
            "next_observations": nxt,
            "terminals": self._full("steps/terminations"),
            "timeouts": self._full("steps/truncations"),
            "infos/action_log_probs": self._full("steps/log_prob"),
            "infos/action_mean": self._full("steps/dist_mean"),
            "infos/action_log_std": self._full("steps/dist_log_std"),
            "infos/policy": self._full("steps/policy"),
            "infos/success": self._full("steps/success"),
            "infos/episode": episode.astype(np.int32),
            "infos/timestep": self._full("steps/timestep"),
        }

    def episodes(self) -> Iterator[dict[str, Any]]:
        """Each episode as a dict: ``observations (N+1, obs_dim)`` (final one last), ``actions (N, act_dim)``,
        ``rewards``/``terminations``/``truncations``/``success``/``log_prob (N,)``, ``dist_mean``/``dist_log_std
        (N, act_dim)``, and ``id``, ``policy`` (index), ``policy_id``, ``seed``, ``return``, ``goal``; where
        every step has a frame and the file has the final views, ``images (N+1, H, W, 3) uint8`` (the final
        observation's view last, as ``observations``)."""
        a = self._arrays
        every_frame = (self.has_images and self._shapes["frames/image"][0] == self.n_steps
                       and "frames/final_image" in self._shapes)
        ids = a["policies/id"]
        fields = {"actions": "steps/actions", "rewards": "steps/rewards", "terminations": "steps/terminations",
                  "truncations": "steps/truncations", "success": "steps/success", "log_prob": "steps/log_prob",
                  "dist_mean": "steps/dist_mean", "dist_log_std": "steps/dist_log_std"}
        for e in range(self.n_episodes):
            lo = int(a["episodes/offset"][e])
            sl = slice(lo, lo + int(a["episodes/length"][e]))
            ep: dict[str, Any] = {"id": e}
            obs = self._slice("steps/observations", sl)
            ep["observations"] = np.concatenate([obs, a["episodes/final_observation"][e][None]])
            if every_frame:  # frame rows are step rows
                final = self._slice("frames/final_image", slice(e, e + 1))
                ep["images"] = np.concatenate([self._slice("frames/image", sl), final])
            for key, name in fields.items():
                ep[key] = self._slice(name, sl)
            pol = int(a["episodes/policy"][e])
            ep.update(policy=pol, policy_id=str(ids[pol]), seed=int(a["episodes/seed"][e]),
                      **{"return": float(a["episodes/return"][e])},
                      goal=a["episodes/goal"][e] if "episodes/goal" in a else None)
            yield ep

    def _slice(self, name: str, sl: slice) -> np.ndarray:
        if name in self._arrays:
            return self._arrays[name][sl]
        try:
            return self._handle()[name][sl]
        except (OSError, KeyError) as exc:
            raise DatasetFileError(f"{self.path}: cannot read {name} ({exc})", "the file is damaged") from exc
