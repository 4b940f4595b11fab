"""``pplkit validate``: check a file against schema v1 and name every problem found.

The checks the loader makes too (presence, dtype and size of the arrays, a dataset file's
references) are :mod:`pplkit.storage.file_checks`'s, shared with :mod:`pplkit.loader`.

Checks, in order: it opens as a safe pplkit file; root attributes; every array's presence,
dtype, shape and declared size; consistent dimensions across arrays; each array's SHA-256
against its ``sha256`` attribute and the file's ``content_sha256``; offsets and references
(episodes tile the steps, pairs point at segments, segments lie inside their episodes).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.checksums import array_sha256, content_sha256
from pplkit.storage.file_checks import array_problem, dataset_references, missing_arrays
from pplkit.storage.integrity import NAN_ALLOWED, nonfinite_problem  # noqa: F401 - the shared rule, re-exported
from pplkit.storage.safe_open import list_arrays, open_h5, read_attr
from pplkit.storage.schema import (
    FILE_KINDS,
    LABEL_KINDS,
    STEP_KINDS,
    required_root_attrs,
    resolve_dims,
    spec_for,
)


@dataclasses.dataclass
class ValidationReport:
    """Outcome of :func:`validate_file`: the file kind (if known), problems, arrays checked."""

    path: str
    kind: str | None
    problems: list[str]
    arrays_checked: int

    @property
    def ok(self) -> bool:
        """True when no problem was found."""
        return not self.problems


def _read_dataset(ds: Any, is_str: bool) -> np.ndarray:
    data = ds[()]
    if is_str:
        return np.array([x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in np.ravel(data)], dtype=object).reshape(ds.shape)
    return np.asarray(data)


def validate_file(path: Path | str) -> ValidationReport:
    """Validate ``path``; never raises for a bad file (problems are returned)."""
    path = Path(path)
    problems: list[str] = []
    kind: str | None = None
    arrays: dict[str, np.ndarray] = {}
    attrs: dict[str, Any] = {}
    group_attrs: dict[str, dict[str, Any]] = {}
    # Checksum problems don't stop the structural and semantic checks: every problem is named.
    integrity: list[str] = []
    try:
        with open_h5(path) as f:
            kind = read_attr(f, "kind")
            if kind not in FILE_KINDS:
                problems.append(f"attribute kind: unknown file kind {kind!r}")
                return ValidationReport(str(path), kind, problems, 0)
            attrs = {k: read_attr(f, k) for k in f.attrs.keys()}
            for key in required_root_attrs(kind):
                if key not in attrs:
                    problems.append(f"attribute {key}: missing")
            for key in ("env_description", "observation_space", "action_space", "provenance", "render", "rollouts"):
                if key in attrs:
                    try:
                        json.loads(attrs[key])
                    except (TypeError, ValueError):
                        problems.append(f"attribute {key}: not valid JSON")
            if "policy_labels" in f:
                group_attrs["policy_labels"] = {k: read_attr(f["policy_labels"], k) for k in f["policy_labels"].attrs.keys()}
            datasets = list_arrays(f)
            problems.extend(missing_arrays(datasets, kind))
            checksums: dict[str, str] = {}
            for name, ds in datasets.items():
                spec = spec_for(name)
                if spec is None or kind not in spec.kinds:
                    problems.append(f"array {name}: not part of a schema-v1 {kind} file")
                    continue
                is_str = spec.dtype == "str"
                try:
                    bad_array = array_problem(ds, name, spec)
                    if bad_array is not None:
                        problems.append(bad_array)
                        continue
                    data = _read_dataset(ds, is_str)
                except DatasetFileError as exc:
                    problems.append(exc.what)
                    continue
                except Exception as exc:  # noqa: BLE001 - truncated or damaged storage
                    problems.append(f"array {name}: cannot be read ({type(exc).__name__}: {exc}); the file is truncated or damaged")
                    continue
                arrays[name] = data
                bad = nonfinite_problem(name, data)
                if bad is not None:
                    problems.append(bad)
                digest = array_sha256(data)
                checksums[name] = digest
                stored = read_attr(ds, "sha256")
                if stored is None:
                    integrity.append(f"array {name}: no sha256 attribute")
                elif stored != digest:
                    integrity.append(f"array {name}: checksum mismatch (stored {str(stored)[:12]}…, computed {digest[:12]}…); "
                                     "its data changed after writing")
            if not problems and attrs.get("content_sha256") != content_sha256(checksums):
                integrity.append("attribute content_sha256: does not match the arrays "
                                 "(an array or its sha256 attribute was changed, added, removed or renamed)")
    except DatasetFileError as exc:
        problems.append(exc.message)
        return ValidationReport(str(path), kind, problems + integrity, 0)
    except Exception as exc:  # noqa: BLE001
        problems.append(f"{path} cannot be read ({type(exc).__name__}: {exc})")
        return ValidationReport(str(path), kind, problems + integrity, len(arrays))

    _, dim_problems = resolve_dims({n: a.shape for n, a in arrays.items()})
    problems.extend(dim_problems)
    if not problems:
        problems.extend(_semantic_problems(kind, arrays, attrs, group_attrs, path))
    return ValidationReport(str(path), kind, integrity + problems, len(arrays))


def _semantic_problems(kind: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any],
                       group_attrs: dict[str, dict[str, Any]], path: Path) -> list[str]:
    from pplkit.storage.images import Frames, check_frames
    from pplkit.storage.labels import Labels, check_labels
    from pplkit.storage.rollouts import Rollouts, check_rollouts

    problems: list[str] = []
    try:
        frames = Frames.from_arrays(arrays, attrs, path)
        if frames is not None:
            n_steps = arrays["steps/observations"].shape[0] if "steps/observations" in arrays else None
            problems.extend(check_frames(frames, n_steps))
        if kind in STEP_KINDS:
            rollouts = Rollouts.from_arrays(arrays, attrs, path)
            problems.extend(check_rollouts(rollouts))
        if kind in LABEL_KINDS:
            labels = Labels.from_arrays(arrays, attrs, group_attrs, path)
            problems.extend(check_labels(labels))
        if kind == "dataset" and not problems:
            problems.extend(dataset_references(arrays, {n: tuple(a.shape) for n, a in arrays.items()},
                                               int(attrs.get("segment_length") or 0)))
        if kind == "dataset" and not problems and frames is not None:
            problems.extend(_frames_cover_segments(frames, arrays))
    except PplkitError as exc:
        problems.append(exc.message)
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        problems.append(f"tables are inconsistent ({type(exc).__name__}: {exc})")
    return problems


def _frames_cover_segments(frames: Any, arrays: dict[str, np.ndarray]) -> list[str]:
    """A dataset's frames show every step of every segment (what its batches' images need)."""
    from pplkit.storage.images import segment_frame_rows

    length = arrays["segments/length"]
    if not len(length):
        return []
    rows = segment_frame_rows(frames.step_index, arrays["segments/step_index"], int(length[0]))
    bad = np.flatnonzero(rows < 0)
    if bad.size:
        return [f"frames/step_index: {bad.size} of {len(rows)} segments have steps without frames "
                f"(first: segment {int(bad[0])})"]
    return []
