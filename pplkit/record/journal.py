"""Crash-safe journal of a recording (or rendering) in progress: ``.OUT.parts/`` next to the output file.

A recording appends each completed episode to the journal as one small ``.npz`` file,
written to a temporary name and renamed, so a kill (SIGKILL included) leaves every finished
episode whole and never a half one. The journal's ``manifest.json`` holds the fingerprint of
the recording's arguments; ``--resume`` continues only a journal with the same fingerprint.
Episodes are keyed by (policy row, episode index within that policy): writing the same key
twice replaces the file, so nothing can be recorded twice. When the recording is complete
the caller assembles the output file atomically and removes the journal.

A chunk that cannot be read (a power loss can leave a renamed but empty file) is dropped
and re-recorded; a process kill cannot produce one. Chunks without a manifest (left by a kill
while a finished journal was being removed) are dropped too: nothing says which recording
they belong to.

``pplkit render`` journals its units the same way (:mod:`pplkit.render.rollouts`): one chunk
per unit of episodes, keyed ``(0, unit index)``, compressed (frames compress several times);
``activity`` and ``items`` only change the wording of the messages.
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.storage.atomic import TEMP_MARK, output_lock, replace_via_temp

MANIFEST = "manifest.json"
JOURNAL_FORMAT = 1
_CHUNK = re.compile(r"^p(\d{3,})-e(\d{7,})\.npz$")


def journal_dir(out: Path | str) -> Path:
    """The journal folder of output ``out``: ``<folder>/.<name>.parts``."""
    out = Path(out)
    return out.parent / f".{out.name}.parts"


def _chunk_name(policy: int, episode: int) -> str:
    return f"p{policy:03d}-e{episode:07d}.npz"


def _diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [k for k in keys if old.get(k) != new.get(k)]


def _savez_fast(handle: Any, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` at zlib level 1: a few times faster than its level 6, nearly as small for frames."""
    import zipfile

    with zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for key, value in arrays.items():
            with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


class Journal:
    """The journal folder of one recording (open it with :meth:`open`).

    Attributes:
        folder: the ``.OUT.parts`` folder.
        manifest: the fingerprint of the recording's arguments (JSON-able dict).
    """

    def __init__(self, folder: Path, manifest: dict[str, Any]) -> None:
        self.folder = folder
        self.manifest = manifest

    @classmethod
    @contextlib.contextmanager
    def open(cls, out: Path | str, manifest: dict[str, Any], *, resume: bool, activity: str = "recording",
             items: str = "episodes") -> Iterator[Journal]:
        """Create (or, with ``resume``, reopen) the journal of ``out``, locked for this process.

        Raises :class:`PplkitError` when a journal exists without ``resume`` (it would be
        lost), or when ``resume`` meets a journal of a run with other arguments. ``activity``
        (``recording``, ``rendering``) and ``items`` (what a chunk holds) word the messages.
        """
        folder = journal_dir(out)
        manifest = json.loads(json.dumps(manifest, sort_keys=True))  # canonical JSON types
        try:
            folder.mkdir(exist_ok=True)
        except OSError as exc:
            raise PplkitError(f"cannot create the journal {folder}: {exc.strerror or exc}",
                              "check that the folder of --out is writable and the disk is not full") from exc
        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(output_lock(folder / MANIFEST))
            except PplkitError as exc:
                raise PplkitError(f"another pplkit process is {activity} {out}",
                                  "wait for it to finish or choose another --out") from exc
            path = folder / MANIFEST
            journal = cls(folder, manifest)
            if path.exists():
                try:
                    old = json.loads(path.read_text())
                except (OSError, ValueError):
                    old = None
                if old is not None and not resume:
                    n = len(journal.completed())
                    raise PplkitError(
                        f"{folder} holds an interrupted {activity} of {out} ({n} {items} done)",
                        "pass --resume to continue it, or delete that folder to start over",
                    )
                if old is not None and old != manifest:
                    changed = _diff(old.get("args", {}), manifest.get("args", {})) or ["format"]
                    raise PplkitError(
                        f"--resume: the journal {folder} was {'recorded' if activity == 'recording' else 'written'} "
                        f"with different arguments ({', '.join(changed)})",
                        "rerun with the arguments of the interrupted run, or delete the journal to start over",
                    )
                if old is None:
                    # Chunks whose manifest is unreadable cannot be matched to these arguments.
                    for chunk in journal.completed().values():
                        chunk.unlink()
                    journal._write_manifest()
            else:
                # Chunks without a manifest (a kill while an old journal was being removed)
                # cannot be matched to these arguments: never resume from them.
                for chunk in journal.completed().values():
                    chunk.unlink()
                journal._write_manifest()
            journal.remove_temps()
            yield journal

    def _write_manifest(self) -> None:
        try:
            with replace_via_temp(self.folder / MANIFEST, durable=False) as tmp:
                tmp.write_text(json.dumps(self.manifest, indent=2, sort_keys=True) + "\n")
        except OSError as exc:
            raise PplkitError(f"cannot write the journal manifest in {self.folder}: {exc.strerror or exc}",
                              "check free disk space and the folder's permissions") from exc

    def remove_temps(self) -> None:
        """Drop half-written chunks left by a killed process."""
        for entry in self.folder.iterdir():
            if entry.name.startswith(".") and TEMP_MARK in entry.name:
                with contextlib.suppress(OSError):
                    entry.unlink()

    def completed(self) -> dict[tuple[int, int], Path]:
        """Journaled episodes by (policy row, episode index)."""
        done: dict[tuple[int, int], Path] = {}
        for entry in self.folder.iterdir():
            m = _CHUNK.match(entry.name)
            if m:
                done[(int(m.group(1)), int(m.group(2)))] = entry
        return done

    def chunk_path(self, policy: int, episode: int) -> Path:
        """The chunk file of episode ``episode`` of policy row ``policy`` (whether or not it exists)."""
        return self.folder / _chunk_name(policy, episode)

    def append(self, policy: int, episode: int, arrays: dict[str, np.ndarray], *, compressed: bool = False) -> Path:
        """Write one completed episode's arrays atomically (temp name, then rename); ``compressed``: deflated (level 1)."""
        final = self.chunk_path(policy, episode)
        try:
            # No fsync: a chunk a power loss empties is dropped on load and re-recorded.
            with replace_via_temp(final, durable=False) as tmp, open(tmp, "wb") as handle:
                if compressed:
                    _savez_fast(handle, arrays)
                else:
                    # why the ignore below: numpy's stub checks each **arrays value against allow_pickle: bool too
                    np.savez(handle, **arrays)  # type: ignore[arg-type]
        except OSError as exc:
            raise PplkitError(
                f"could not write episode {episode} of policy row {policy} to the journal {self.folder}: {exc.strerror or exc}",
                "free disk space (or fix the folder's permissions), then rerun with --resume: finished episodes are kept",
            ) from exc
        return final

    def load(self, path: Path, expected: dict[str, tuple[tuple[int, ...] | None, str]]) -> dict[str, np.ndarray] | None:
        """A chunk's arrays, or ``None`` (and the chunk removed) if it is unreadable or malformed.

        ``expected`` maps each key to (shape or ``None`` for any, dtype name); a leading -1 in a
        shape matches any length.
        """
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except Exception:  # noqa: BLE001 - a damaged zip raises assorted types
            arrays = None
        if arrays is not None:
            for key, (shape, dtype) in expected.items():
                a = arrays.get(key)
                if a is None or a.dtype != np.dtype(dtype):
                    arrays = None
                    break
                if shape is not None and (len(shape) != a.ndim or any(s not in (-1, n) for s, n in zip(shape, a.shape))):
                    arrays = None
                    break
        if arrays is None:
            with contextlib.suppress(OSError):
                path.unlink()
        return arrays

    def remove(self) -> None:
        """Delete the journal (after the output file is safely in place).

        The manifest goes first: a kill during the removal leaves chunks that no manifest
        vouches for, which the next :meth:`open` drops instead of resuming from them.
        """
        with contextlib.suppress(OSError):
            (self.folder / MANIFEST).unlink()
        shutil.rmtree(self.folder, ignore_errors=True)
