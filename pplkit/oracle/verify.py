"""Check a zoo's checkpoints against zoo.json without loading (unpickling) any of them.

SB3 checkpoint zips hold pickled Python objects, which pplkit never unpickles (it reads
their tensors and plain JSON only, :mod:`pplkit.oracle.checkpoint`). It loads a zoo
checkpoint only after its SHA-256 equals the one in zoo.json
(:meth:`pplkit.oracle.zoo.Zoo.checkpoint_path`), so the weights are the ones the zoo
vouches for; :func:`verify_checkpoints` makes the same check for every entry and reports
it, for ``pplkit oracle show``. It only hashes bytes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pplkit.errors import PplkitError
from pplkit.oracle.zoo import ZOO_FILE, ZooEntry, load_zoo, path_in_zoo
from pplkit.storage.checksums import file_sha256


@dataclasses.dataclass(frozen=True)
class CheckpointCheck:
    """One checkpoint: its zoo entry (``None`` for a bare zip), file, and both checksums.

    ``status`` is ``ok`` (sha256 matches zoo.json), ``mismatch``, ``missing`` or
    ``unverified`` (a bare zip: there is no zoo.json to compare with).
    """

    entry: ZooEntry | None
    path: Path
    expected_sha256: str
    actual_sha256: str
    size_bytes: int
    status: str

    @property
    def ok(self) -> bool:
        """True when the file matches zoo.json."""
        return self.status == "ok"


def check_entry(folder: Path, entry: ZooEntry) -> CheckpointCheck:
    """Hash the checkpoint of ``entry`` (relative to the zoo ``folder``) and compare with zoo.json.

    A path that leaves the zoo folder raises :class:`PplkitError` before anything is opened.
    """
    path = path_in_zoo(folder, entry.path)
    if not path.is_file():
        return CheckpointCheck(entry, path, entry.sha256, "", 0, "missing")
    actual = file_sha256(path)
    return CheckpointCheck(entry, path, entry.sha256, actual, path.stat().st_size, "ok" if actual == entry.sha256 else "mismatch")


def verify_checkpoints(source: Path | str, keys: list[str] | None = None) -> list[CheckpointCheck]:
    """Checks of the zoo entries ``keys`` (ids or aliases; default all) of a zoo folder or zoo.json.

    A bare ``.zip`` gives one ``unverified`` check with its sha256. Nothing is unpickled.
    """
    source = Path(source)
    if not source.exists():
        raise PplkitError(f"{source} does not exist", "pass a zoo folder, its zoo.json, or a checkpoint .zip")
    if source.is_file() and source.name != ZOO_FILE:
        if keys:
            raise PplkitError(f"--policy needs a zoo, and {source} is a bare checkpoint", "pass the zoo folder instead")
        return [CheckpointCheck(None, source.resolve(), "", file_sha256(source), source.stat().st_size, "unverified")]
    zoo = load_zoo(source)
    entries = [zoo.get(k) for k in keys] if keys else list(zoo.entries)
    if not entries:
        raise PplkitError(f"zoo {zoo.folder} has no policies yet", "wait for the first milestone or the end of training")
    return [check_entry(zoo.folder, e) for e in entries]


def raise_for_bad(checks: list[CheckpointCheck]) -> None:
    """Raise :class:`PplkitError` naming the first checkpoint that is missing or does not match zoo.json."""
    for c in checks:
        policy = f" of policy {c.entry.id!r}" if c.entry is not None else ""
        if c.status == "missing":
            raise PplkitError(f"checkpoint {c.path}{policy} is missing", "restore the zoo folder")
        if c.status == "mismatch":
            raise PplkitError(
                f"checkpoint {c.path}{policy} has sha256 {c.actual_sha256}, zoo.json says {c.expected_sha256}",
                "the file changed after training; restore it from a trusted copy or re-run pplkit oracle train",
            )
