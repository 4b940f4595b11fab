"""``pplkit export pt``: Preference-Transformer / Uni-RLHF query arrays, as npz or HDF5.

One row per pair (``M`` rows), segment ``a`` first:

| key | shape | dtype | meaning |
|---|---|---|---|
| ``observations``, ``observations_2`` | (M, L, obs_dim) | float32 | s_t of segment a / b |
| ``actions``, ``actions_2`` | (M, L, act_dim) | float32 | a_t |
| ``next_observations``, ``next_observations_2`` | (M, L, obs_dim) | float32 | s_{t+1} (after the last step: the final observation) |
| ``rewards``, ``rewards_2`` | (M, L) | float32 | r_t |
| ``timestep_1``, ``timestep_2`` | (M, L) | int32 | 1 … L, the position in the query (PT's convention) |
| ``start_indices``, ``start_indices_2`` | (M,) | int64 | segment's first row in PT's row space (below); −1 where it has none |
| ``step_indices``, ``step_indices_2`` | (M,) | int64 | row of the segment's first step in the flat steps (``segments/step_index``) |
| ``in_pt_rows`` | (M,) | bool | both segments of the pair exist in PT's row space |
| ``labels`` | (M, 2) | float32 | one-hot: ``[1, 0]`` first (a) better, ``[0, 1]`` second, ``[0.5, 0.5]`` tie |

``labels = [ℓ, 1 − ℓ]`` for pplkit's label ℓ (1 = a preferred).

PT's row space. PT's loader indexes the rows of ``d4rl.qlearning_dataset`` of the D4RL-style
arrays (``pplkit.load(...).transitions()``: ``timeouts`` = ``steps/truncations``). That
function walks rows 0 … T−2 and skips every row with ``timeouts`` set, so it drops the last
step of every time-limited episode and the file's very last row. Flat row t becomes
PT row t − #{dropped rows before t}; a segment that holds a dropped row (it ends at a
truncated episode's last step, or at the file's last row) has no PT row (−1).

PT's own label layout (``label_dir``, default ``<OUT stem>_pt_labels/`` beside OUT): the three
files PT's ``new_preference_reward_main.py`` reads from ``<data_dir>/<env>/`` — ``indices_num{M'}``
and ``indices_2_num{M'}`` (PT start rows of the first / second segments) and ``label_human``
(0 = first better, 1 = second, −1 = tie) — for the M' pairs that exist in PT's row space.
PT reads them with ``pickle.load``, so they are pickles: each a plain list of ints, written
opcode by opcode (:func:`int_list_pickle`: no class, no callable, so loading it runs no code).
These are the only pickles pplkit writes; everything
else is ``.npz`` (``np.load(..., allow_pickle=False)``) or ``.h5`` / ``.hdf5`` (plain h5py
datasets of the same names).
"""

from __future__ import annotations

import os
import re
import shutil
import struct
from pathlib import Path

import numpy as np

from pplkit.errors import PplkitError
from pplkit.export.config import ExportConfig
from pplkit.export.source import ExportResult, ExportSource, load_source
from pplkit.storage.atomic import atomic_output, claim_output
from pplkit.storage.paths import refuse_overlap

SUFFIXES = {".npz": "npz", ".h5": "hdf5", ".hdf5": "hdf5"}
PT_LABEL_FILES = re.compile(r"^(indices_num\d+|indices_2_num\d+|label_human)$")


def pt_rows(truncations: np.ndarray) -> np.ndarray:
    """(T,) int64: each flat step row's row in ``d4rl.qlearning_dataset``, −1 for the rows it drops.

    It keeps row i < T−1 unless ``timeouts[i]`` (= ``truncations[i]``); row T−1 is always dropped.
    """
    dropped = np.asarray(truncations, dtype=bool).copy()
    if dropped.size:
        dropped[-1] = True
    rows = np.cumsum(~dropped, dtype=np.int64) - 1
    rows[dropped] = -1
    return rows


def pt_arrays(src: ExportSource) -> dict[str, np.ndarray]:
    """The query arrays of :func:`export_pt` (table in the module docstring)."""
    lb, r = src.labels, src.rollouts
    if lb.n_pairs == 0:
        raise PplkitError(f"labels {src.labels_path} hold no pairs", "re-run pplkit label so the labels have pairs")
    obs = np.asarray(r.observations, dtype=np.float32)
    act = np.asarray(r.actions, dtype=np.float32)
    rew = np.asarray(r.rewards, dtype=np.float32)
    arrays: dict[str, np.ndarray] = {}
    timestep = np.broadcast_to(np.arange(1, src.length + 1, dtype=np.int32), (lb.n_pairs, src.length))
    in_pt = np.ones(lb.n_pairs, dtype=bool)
    pt_row = pt_rows(r.truncations)
    for suffix, segments in (("", lb.pair_a), ("_2", lb.pair_b)):
        rows = src.segment_rows(segments)
        arrays[f"observations{suffix}"] = obs[rows]
        arrays[f"actions{suffix}"] = act[rows]
        arrays[f"next_observations{suffix}"] = src.next_observations(rows).astype(np.float32)
        arrays[f"rewards{suffix}"] = rew[rows]
        expressible = np.all(pt_row[rows] >= 0, axis=1)
        arrays[f"start_indices{suffix}"] = np.where(expressible, pt_row[rows[:, 0]], -1).astype(np.int64)
        arrays[f"step_indices{suffix}"] = rows[:, 0].copy()
        in_pt &= expressible
    arrays["in_pt_rows"] = in_pt
    arrays["timestep_1"] = np.ascontiguousarray(timestep)
    arrays["timestep_2"] = np.ascontiguousarray(timestep)
    label = np.asarray(lb.label, dtype=np.float32)
    arrays["labels"] = np.stack([label, 1.0 - label], axis=1)
    return arrays


def pt_label_files(arrays: dict[str, np.ndarray]) -> dict[str, list[int]]:
    """PT's label layout for the pairs with PT rows: ``indices_num{M'}``, ``indices_2_num{M'}``, ``label_human``."""
    keep = np.asarray(arrays["in_pt_rows"], dtype=bool)
    first = np.asarray(arrays["labels"], dtype=np.float64)[keep, 0]  # ℓ: 1 a better, 0 b better, 0.5 tie
    human = np.where(first == 0.5, -1, np.where(first == 1.0, 0, 1)).astype(np.int64)
    m = int(keep.sum())
    return {
        f"indices_num{m}": [int(x) for x in arrays["start_indices"][keep]],
        f"indices_2_num{m}": [int(x) for x in arrays["start_indices_2"][keep]],
        "label_human": [int(x) for x in human],
    }


def int_list_pickle(values: list[int]) -> bytes:
    """The pickle (protocol 2) of a list of ints, written opcode by opcode.

    PROTO 2, EMPTY_LIST, then MARK, one BININT (4-byte little-endian signed) per value, APPENDS,
    STOP: no GLOBAL, REDUCE or BUILD opcode, so unpickling it creates a list of ints and runs no
    code. pplkit imports no pickle module (it never reads one); PT reads these with ``pickle.load``.
    """
    out = bytearray(b"\x80\x02]")
    if values:
        out += b"("
        for v in values:
            if not -(2**31) <= int(v) < 2**31:
                raise ValueError(f"{v} does not fit a BININT")
            out += b"J" + struct.pack("<i", int(v))
        out += b"e"
    return bytes(out + b".")


def default_label_dir(out: Path) -> Path:
    """``<OUT stem>_pt_labels`` beside OUT."""
    return out.with_name(out.stem + "_pt_labels")


def check_label_dir(folder: Path) -> None:
    """Refuse a ``folder`` that is a file, holds other files than PT's label files, or has no parent.

    PT reads the folder's three entries in sorted order, so nothing else may be in it.
    """
    if folder.exists():
        if not folder.is_dir():
            raise PplkitError(f"--label-dir {folder} is a file", "give a folder for PT's label files")
        other = [p.name for p in folder.iterdir() if not PT_LABEL_FILES.match(p.name)]
        if other:
            raise PplkitError(f"--label-dir {folder} holds other files ({', '.join(sorted(other)[:3])})",
                              "PT reads every file of that folder: give an empty or new folder")
    if not folder.parent.is_dir():
        raise PplkitError(f"folder {folder.parent} does not exist", "create it first")


def write_pt_label_dir(folder: Path, files: dict[str, list[int]]) -> None:
    """Write PT's three label files into ``folder`` (a temporary folder renamed into place)."""
    folder = Path(folder)
    check_label_dir(folder)
    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        for name, values in files.items():
            (tmp / name).write_bytes(int_list_pickle(values))
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    except OSError as exc:
        raise PplkitError(f"could not write {folder}: {exc.strerror or exc}", "check free disk space and permissions") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def export_pt(config: ExportConfig, labels: Path | str, out: Path | str, *, rollouts: Path | str | None = None,
              label_dir: Path | str | None = None) -> ExportResult:
    """Write the PT / Uni-RLHF arrays to ``out`` (``.npz``, or ``.h5``/``.hdf5``) atomically, and PT's
    label layout to ``label_dir`` (default :func:`default_label_dir`).

    ``config``: the export's options; this format has none of its own (the arrays are fixed by
    PT's reader), it takes the config so every exporter is called the same way."""
    out = Path(out)
    fmt = SUFFIXES.get(out.suffix.lower())
    if fmt is None:
        raise PplkitError(f"output {out} has suffix {out.suffix!r}", "name it .npz or .h5 (.hdf5)")
    label_dir = default_label_dir(out) if label_dir is None else Path(label_dir)
    check_label_dir(label_dir)
    inputs = {"the labels file it reads": labels, "the rollouts file it reads": rollouts}
    refuse_overlap({"--out": out}, inputs, into={"--label-dir": label_dir})
    with claim_output(out):  # a second export of the same file fails now, not after the work
        src = load_source(labels, rollouts)
        refuse_overlap({"--out": out}, {"the rollouts file the labels were made from": src.rollouts_path},
                       into={"--label-dir": label_dir})
        arrays = pt_arrays(src)
        files = pt_label_files(arrays)
        with atomic_output(out) as tmp:
            if fmt == "npz":
                with open(tmp, "wb") as handle:
                    np.savez(handle, **arrays)  # type: ignore[arg-type]  # stub: a **kwds key could be allow_pickle
            else:
                from pplkit.storage.h5 import h5_writer

                size_hint = sum(np.asarray(v).nbytes for v in arrays.values()) + (1 << 20)
                with h5_writer(tmp, out, size_hint) as f:
                    f.attrs["format"] = "preference-transformer"
                    f.attrs["label_convention"] = "labels[:, 0] = 1: first segment better; [0.5, 0.5]: tie"
                    f.attrs["row_space"] = ("start_indices: rows of d4rl.qlearning_dataset (the last step of each "
                                            "time-limited episode dropped), -1 where none; step_indices: flat steps")
                    for key, value in arrays.items():
                        f.create_dataset(key, data=value)
        write_pt_label_dir(label_dir, files)
    in_pt = int(np.sum(arrays["in_pt_rows"]))
    return ExportResult(out, "pt", src.labels.n_pairs, 2 * src.labels.n_pairs,
                        {"file_format": fmt, "keys": sorted(arrays), "label_dir": str(label_dir), "pt_pairs": in_pt,
                         "pairs_without_pt_rows": src.labels.n_pairs - in_pt, "segment_length": src.length})
