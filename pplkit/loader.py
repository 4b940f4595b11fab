"""Stage 5, the loader: ``pplkit.load(path)`` reads an exported dataset file as batches of preference pairs.

* Entry point: :func:`load` (public as ``pplkit.load``).
* Config: its arguments (``lazy``, ``cache_bytes``).
* Output: a :class:`PreferenceDataset` (batches of pairs, transitions, episodes; torch views).

The loader imports only :mod:`pplkit.storage` (and the env description): a dataset file is
read without any of the code that made it.

A dataset file (``pplkit export hdf5``) keeps every recorded step once, flat, and refers to
segments by the row of their first step; a batch of ``B`` pairs of ``L``-step segments is a
gather of ``2B × L`` rows. :class:`PreferenceDataset` does that gather in RAM (default) or,
with ``lazy=True``, from disk through :class:`pplkit.storage.lazy_arrays.OnDiskArray`: an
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

Batches are dicts of numpy arrays (``B`` pairs, ``L`` steps), keys as in :data:`BATCH_KEYS`.
Label convention: ``label = 1`` means segment ``a`` is preferred, ``0`` ``b``, ``0.5`` a tie;
``probability`` is P(a ≻ b) under the label model.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.h5 import (
    check_declared_size,
    check_dtype,
    list_arrays,
    open_h5,
    read_arrays,
    read_attr,
    resolve_dims,
)
from pplkit.storage.labels import LABEL_DEFINITIONS
from pplkit.storage.lazy_arrays import OnDiskArray
from pplkit.storage.schema import spec_for, specs_for_kind

# key: (shape, dtype, meaning). Keys ending in _a have a _b twin for segment b.
BATCH_KEYS: dict[str, tuple[str, str, str]] = {
    "obs_a": ("(B, L, obs_dim)", "float32", "observations s_t of segment a"),
    "act_a": ("(B, L, act_dim)", "float32", "actions a_t of segment a"),
    "rew_a": ("(B, L)", "float32", "rewards r_t of segment a"),
    "success_a": ("(B, L)", "bool", "info['success'] after each step (false without a success signal)"),
    "timestep_a": ("(B, L)", "int32", "t within the episode, 0-based"),
    "segment_a": ("(B,)", "int64", "row of segments/* of segment a"),
    "policy_a": ("(B,)", "int32", "behaviour policy of segment a (row of ds.policies)"),
    "score_a": ("(B,)", "float64", "score of segment a under the label's score model"),
    "log_prob_a": ("(B, L)", "float32", "policy label: log-prob of each action (nats); only with policy labels"),
    "dist_mean_a": ("(B, L, act_dim)", "float32", "policy label: action-distribution mean; only with policy labels"),
    "dist_log_std_a": ("(B, L, act_dim)", "float32", "policy label: action-distribution log-std; only with policy labels"),
    "pair": ("(B,)", "int64", "row of pairs/* of the pair"),
    "label": ("(B,)", "float32", "1 = a preferred, 0 = b preferred, 0.5 = tie"),
    "probability": ("(B,)", "float64", "P(a preferred over b) under the label model"),
    "flip_probability": ("(B,)", "float64", "probability the label flips under score noise; only where stored"),
    "image_a": ("(B, L, H, W, 3)", "uint8", "rendered RGB frame of each step's state s_t of segment a; only with frames"),
}

_STEP_FIELDS = {"obs": "steps/observations", "act": "steps/actions", "rew": "steps/rewards",
                "success": "steps/success", "timestep": "steps/timestep"}
_LABEL_FIELDS = {"log_prob": "policy_labels/log_prob", "dist_mean": "policy_labels/dist_mean",
                 "dist_log_std": "policy_labels/dist_log_std"}
_IMAGE_FIELD = "image"
# Arrays the lazy mode leaves on disk; everything else (per episode / segment / pair) is small.
_ON_DISK_PREFIXES = ("steps/", "policy_labels/log_prob", "policy_labels/dist_", "frames/image")
# Never in a batch, so never read by the loader (restoring/rendering states, Minari's s_T view).
_NEVER_READ = ("steps/sim_state", "frames/final_image")
# Batch fields: a field ``f`` gives keys ``f_a`` and ``f_b``; per-pair keys are always included.
FIELDS: tuple[str, ...] = (*_STEP_FIELDS, *_LABEL_FIELDS, _IMAGE_FIELD)


def _gather_windows_ram(array: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    return array[starts[:, None] + np.arange(width)] if width > 1 else array[starts]


class PreferenceDataset:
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
        self._file: h5py.File | None = None
        self._datasets: dict[str, h5py.Dataset] = {}
        self._disk: dict[str, OnDiskArray] = {}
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
            return n not in _NEVER_READ and (not self.lazy or not n.startswith(_ON_DISK_PREFIXES))

        small = [n for n in disk_names if in_ram(n)]
        arrays, attrs = read_arrays(self.path, kinds=("dataset",), names=small)
        self._arrays = arrays
        self.attrs = attrs
        self._check_references()
        self._check_finite(disk_names)

    def _check_finite(self, names: list[str]) -> None:
        """Refuse NaN/±inf where the schema requires finite values, as pplkit validate does (lazy: read in blocks)."""
        from pplkit.storage.validate import nonfinite_problem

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
        """Names of the schema arrays in ``f``; raises if a required one is missing or malformed."""
        try:
            datasets = list_arrays(f)
            names = [n for n in datasets if spec_for(n) is not None]
            missing = [s.name for s in specs_for_kind("dataset")
                       if s.is_required("dataset") and "*" not in s.name and s.name not in datasets]
            if missing:
                raise DatasetFileError(f"{self.path} lacks required array {missing[0]}", "the file is damaged or incomplete; re-export it")
            if not any(n.startswith("scores/") for n in names):
                raise DatasetFileError(f"{self.path} has no scores/* array", "the file is damaged or incomplete; re-export it")
            for n in names:
                spec = spec_for(n)
                assert spec is not None
                check_dtype(datasets[n], n, spec.dtype, self.path)
                check_declared_size(datasets[n], n)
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
        """Offsets and indices must stay inside the arrays they index (else a damaged file)."""
        a = self._arrays
        T = self._shapes["steps/rewards"][0]
        K = self._shapes["segments/step_index"][0]
        L = self.segment_length
        if L < 1:
            raise DatasetFileError(f"{self.path}: segment_length {L} is not positive", "the file is damaged; re-export it")
        offset, length = a["episodes/offset"].astype(np.int64), a["episodes/length"].astype(np.int64)
        problem = None
        tiles = not len(offset) or (np.all(length > 0) and offset[0] == 0 and np.all(offset[1:] == offset[:-1] + length[:-1])
                                    and offset[-1] + length[-1] == T)
        if not tiles:
            problem = "episodes/offset and episodes/length do not tile steps/*"
        seg_ep = a["segments/episode"].astype(np.int64)
        start = a["segments/step_index"].astype(np.int64)
        if problem is None and K and (seg_ep.min() < 0 or seg_ep.max() >= len(offset)):
            problem = "segments/episode refers to episodes that do not exist"
        if problem is None and K and (np.any(start < offset[seg_ep]) or np.any(start + L > offset[seg_ep] + length[seg_ep])):
            problem = "a segment lies outside its episode"
        for name in ("pairs/a", "pairs/b"):
            ref = a[name]
            if problem is None and ref.size and (ref.min() < 0 or ref.max() >= K):
                problem = f"{name} refers to segments that do not exist"
        if problem is None and self._has_policy_labels and self._shapes["policy_labels/log_prob"] != (K, L):
            problem = f"policy_labels/log_prob has shape {self._shapes['policy_labels/log_prob']}, expected ({K}, {L})"
        P = len(a["policies/id"])
        for name in ("segments/policy", "episodes/policy"):
            ref = a[name]
            if problem is None and ref.size and (ref.min() < 0 or ref.max() >= P):
                problem = f"{name} refers to policies that do not exist"
        if problem:
            raise DatasetFileError(f"{self.path}: {problem}", "the file is damaged; run pplkit validate")
        self._segment_frame = self._check_frames(T, start, L) if self.has_images else None
        if self.label_score not in self.scores:
            raise DatasetFileError(f"{self.path}: label_score {self.label_score!r} has no scores/ array")
        if self.label_definitions > LABEL_DEFINITIONS:
            raise DatasetFileError(f"{self.path} has label definitions {self.label_definitions}; this pplkit knows up to "
                                   f"{LABEL_DEFINITIONS}", "upgrade pplkit")

    def _check_frames(self, T: int, starts: np.ndarray, L: int) -> np.ndarray:
        """Check ``frames/*`` against the steps; return each segment's first frame row (−1: not covered)."""
        from pplkit.storage.images import segment_frame_rows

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

    @property
    def has_images(self) -> bool:
        """Whether the file has rendered frames (batches then hold ``image_a``/``image_b``)."""
        return "frames/image" in self._shapes or "frames/step_index" in self._shapes

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """``(H, W, 3)`` of the frames, or ``None`` without frames."""
        return tuple(self._shapes["frames/image"][1:]) if self.has_images else None  # type: ignore[return-value]

    @property
    def render(self) -> dict[str, Any] | None:
        """How the frames were rendered (size, camera, backend, MuJoCo version …), or ``None`` without frames."""
        return self._json_attr("render") if self.has_images else None

    # ---------------------------------------------------------------- disk access
    def _handle(self) -> h5py.File:
        """The open file of this process (reopened after a fork: h5py handles do not survive one)."""
        if self._file is None or self._pid != os.getpid():
            try:
                # Decoded chunks are cached per array by OnDiskArray; HDF5's own cache stays small.
                self._file = h5py.File(self.path, "r")
            except OSError as exc:
                raise DatasetFileError(f"cannot reopen {self.path} ({exc})", "the file moved or was damaged after loading") from exc
            self._datasets = {}
            self._disk = {}
            self._pid = os.getpid()
        return self._file

    def _dataset(self, name: str) -> h5py.Dataset:
        """The open h5py dataset ``name`` (cached: looking one up costs about as much as a small read)."""
        f = self._handle()
        if name not in self._datasets:
            self._datasets[name] = f[name]
        return self._datasets[name]

    def _on_disk(self, name: str) -> OnDiskArray:
        """The lazy reader of array ``name`` in this process (memory map or HDF5; made once)."""
        self._handle()
        if name not in self._disk:
            # cache_bytes is shared by the batch fields' arrays
            self._disk[name] = OnDiskArray(self._dataset(name), self.path, self._cache_bytes // len(FIELDS))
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
        return [n for n in self._shapes if n.startswith(_ON_DISK_PREFIXES) and self._on_disk(n).mapped]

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
            array.close()
        self._disk = {}
        if self._file is not None:
            self._file.close()
            self._file = None
            self._datasets = {}

    def __enter__(self) -> PreferenceDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- metadata
    def __len__(self) -> int:
        return int(self._shapes["pairs/a"][0])

    def __repr__(self) -> str:
        mode = "lazy" if self.lazy else "in RAM"
        return (f"PreferenceDataset({str(self.path)!r}, {len(self)} pairs, {self.n_segments} segments of {self.segment_length} "
                f"steps, {self.n_episodes} episodes, env {self.env_description.env_id}, {mode})")

    @property
    def n_segments(self) -> int:
        """Number of segments K."""
        return int(self._shapes["segments/step_index"][0])

    @property
    def n_steps(self) -> int:
        """Number of recorded steps T."""
        return int(self._shapes["steps/rewards"][0])

    @property
    def n_episodes(self) -> int:
        """Number of recorded episodes E."""
        return int(self._shapes["episodes/offset"][0])

    @property
    def segment_length(self) -> int:
        """Segment length L."""
        try:
            return int(self.attrs["segment_length"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetFileError(f"{self.path} lacks a valid segment_length attribute") from exc

    @property
    def label_score(self) -> str:
        """The score model the labels use (a key of :attr:`scores`)."""
        return str(self.attrs.get("label_score", ""))

    @property
    def label_definitions(self) -> int:
        """The file's ``label_definitions`` (docs/SCHEMA.md): 3 for current labels, 1 for files written before it."""
        try:
            return int(self.attrs.get("label_definitions", 1))
        except (TypeError, ValueError) as exc:
            raise DatasetFileError(f"{self.path}: malformed label_definitions attribute") from exc

    @property
    def scores(self) -> dict[str, np.ndarray]:
        """Segment scores ``(K,) float64`` by score model."""
        return {n.split("/", 1)[1]: v for n, v in self._arrays.items() if n.startswith("scores/")}

    @property
    def _has_policy_labels(self) -> bool:
        return "policy_labels/log_prob" in self._shapes

    @property
    def has_policy_labels(self) -> bool:
        """Whether segments carry policy labels (batches then hold ``log_prob_a`` …)."""
        return self._has_policy_labels

    @property
    def policy_label_mode(self) -> str | None:
        """``true``, ``pseudo`` or ``noisy``; ``None`` without policy labels."""
        return str(self._group_attrs.get("policy_labels", {}).get("mode", "true")) if self._has_policy_labels else None

    def _json_attr(self, key: str, required: bool = True) -> Any:
        text = self.attrs.get(key)
        if text in (None, ""):
            if required:
                raise DatasetFileError(f"{self.path} lacks the {key!r} attribute", "re-export it with pplkit export hdf5")
            return None
        try:
            return json.loads(text)
        except (TypeError, ValueError) as exc:
            raise DatasetFileError(f"{self.path}: attribute {key!r} is not valid JSON") from exc

    @property
    def provenance(self) -> dict[str, Any]:
        """How the labels were made (score/label models, oracle, seeds, source files)."""
        return self._json_attr("provenance")

    @property
    def reference_scores(self) -> dict[str, Any] | None:
        """``{"ref_min_score", "ref_max_score", "random": {...}, "oracle": {...}}`` or ``None``."""
        return self._json_attr("reference_scores", required=False)

    def normalized_score(self, returns: np.ndarray | float) -> np.ndarray:
        """D4RL-style ``(R − ref_min) / (ref_max − ref_min)``; raises without both references."""
        ref = self.reference_scores or {}
        lo, hi = ref.get("ref_min_score"), ref.get("ref_max_score")
        if lo is None or hi is None or hi == lo:
            raise PplkitError(f"{self.path} has no usable reference scores", "re-export with pplkit export hdf5 --reference-episodes N")
        return (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)

    @property
    def env_description(self) -> Any:
        """The :class:`pplkit.envs.EnvDescription` the data was recorded in."""
        from pplkit.envs import EnvDescription

        try:
            return EnvDescription.from_json(self.attrs["env_description"])
        except (KeyError, PplkitError) as exc:
            raise DatasetFileError(f"{self.path} has no valid env_description attribute", "re-export it") from exc

    def make_env(self, seed: int | None = None) -> Any:
        """Rebuild the environment (same id, kwargs, time limit; ``seed`` overrides the recorded one)."""
        from pplkit.envs import make_env

        desc = self.env_description
        return make_env(desc if seed is None else desc.with_seed(seed))

    def _space(self, key: str) -> Any:
        from pplkit.storage.spaces import space_from_json

        try:
            return space_from_json(self.attrs[key])
        except (KeyError, PplkitError) as exc:
            raise DatasetFileError(f"{self.path} has no valid {key} attribute", "re-export it") from exc

    @property
    def observation_space(self) -> Any:
        """The Gymnasium observation space of the env."""
        return self._space("observation_space")

    @property
    def action_space(self) -> Any:
        """The Gymnasium action space of the env."""
        return self._space("action_space")

    @property
    def policies(self) -> Any:
        """The behaviour-policy table as a pandas DataFrame (row = policy index in batches)."""
        from pplkit.storage.rollouts import policies_frame, policies_from_arrays

        return policies_frame(policies_from_arrays(self._arrays))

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
        for key, name in _STEP_FIELDS.items():
            if key in wanted:
                both = self._windows(name, starts, L)
                batch[f"{key}_a"], batch[f"{key}_b"] = both[:B], both[B:]
        if self._has_policy_labels:
            for key, name in _LABEL_FIELDS.items():
                if key in wanted:
                    both = self._windows(name, segments, 1)
                    batch[f"{key}_a"], batch[f"{key}_b"] = both[:B], both[B:]
        if _IMAGE_FIELD in wanted and self._segment_frame is not None:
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
        if _IMAGE_FIELD in wanted and not self.has_images:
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
        return __getattr__("TorchPairs")(self, fields)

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
        import torch
        from torch.utils.data import BatchSampler, RandomSampler, SequentialSampler

        pairs = self.torch(fields)
        if sampler is None:
            sampler = RandomSampler(pairs, generator=torch.Generator().manual_seed(seed)) if shuffle else SequentialSampler(pairs)
        packer: Any = None
        if num_workers:
            import multiprocessing

            context = loader_kwargs.get("multiprocessing_context")
            method = context if isinstance(context, str) else (context.get_start_method() if context is not None
                                                                 else multiprocessing.get_start_method())
            if method == "fork" and len(self):
                _, slot_bytes = _layout(self.get_batch(np.zeros(int(batch_size), dtype=np.int64), fields))
                prefetch = loader_kwargs.get("prefetch_factor") or 2
                packer = _RingPacker(num_workers, prefetch + 2, slot_bytes)
            else:
                packer = _PipePacker()
        return __getattr__("PairLoader")(pairs, packer, sampler=BatchSampler(sampler, int(batch_size), drop_last),
                                         batch_size=None, num_workers=num_workers, collate_fn=packer or _tensors,
                                         **loader_kwargs)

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
