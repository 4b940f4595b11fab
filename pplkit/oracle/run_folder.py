"""The run folder of ``pplkit oracle train``: its files, ``run.json``, and the checks made before a run writes.

Layout (see :mod:`pplkit.oracle.train`): ``run.json`` (config, progress, the pointer to the
last resume checkpoint), ``zoo.json``, ``evals.jsonl``, ``checkpoints/`` and ``resume/``
(:data:`RUN_OUTPUTS`). :func:`read_run` reads and checks ``run.json``; :func:`check_folder`
refuses a folder that is not a run (``--resume``) or holds other things; :func:`clean_folder`
removes what a run writes (``--force``); :func:`drop_partial_line` cuts the half JSON line a
kill leaves in ``evals.jsonl``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import shutil
from pathlib import Path
from typing import Any

from pplkit.errors import PplkitError
from pplkit.options import option, options_from_mapping
from pplkit.oracle.zoo import ZOO_FILE
from pplkit.storage.atomic import atomic_output
from pplkit.storage.paths import refuse_overlap

RUN_FILE = "run.json"
EVALS_FILE = "evals.jsonl"
RUN_OUTPUTS = (RUN_FILE, ZOO_FILE, EVALS_FILE, "checkpoints", "resume")  # what a run writes in its folder (files, then folders)
RUN_FORMAT = 1


def utc_now() -> str:
    """The time now, UTC, as run.json and zoo.json write it."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def is_run_folder(folder: Path) -> bool:
    """True where ``folder`` holds a training run of pplkit oracle train."""
    return (Path(folder) / RUN_FILE).is_file()


def read_run(folder: Path) -> dict[str, Any]:
    """Read ``folder/run.json``; raises PplkitError when the folder is not a run."""
    folder = Path(folder)
    path = folder / RUN_FILE
    if not path.is_file():
        raise PplkitError(
            f"{folder} is not a training run (no {RUN_FILE})",
            "--resume needs the --out folder of an earlier pplkit oracle train",
        )
    try:
        data = json.loads(path.read_text(), parse_constant=_no_constant)
        if not isinstance(data, dict) or data.get("format") != RUN_FORMAT or not isinstance(data.get("config"), dict):
            raise ValueError("unknown format")
        pointer = data.get("resume")
        if pointer is not None and not isinstance(pointer, dict):
            raise TypeError("resume must be an object or null")
        numbers = {k: data.get(k) for k in ("steps_done", "attempt")}
        numbers["resume_step"] = pointer.get("step") if pointer else None
        options_from_mapping(RunNumbers, numbers, str(path))
    except (ValueError, TypeError, AttributeError) as exc:
        raise PplkitError(f"{path} is malformed ({exc})", "start the run over with --force") from exc
    return data


@dataclasses.dataclass(frozen=True)
class RunNumbers:
    """The counters of run.json, with their ranges (its ``config`` is a :class:`TrainConfig`, checked by that schema)."""

    steps_done: int = option(0, low=0, help="Environment steps the run has done.")
    attempt: int = option(0, low=0, help="How many times the run was resumed.")
    resume_step: int | None = option(None, low=0, help="The step of the resume checkpoint.")


def _no_constant(word: str) -> Any:
    raise ValueError(f"{word} is not a finite number")


def check_folder(out: Path, resume: bool, force: bool) -> None:
    """Refuse folders that are not runs (``resume``) or hold other things; writes nothing."""
    if resume:
        read_run(out)  # raises when not a run
        return
    if out.exists() and not out.is_dir():
        raise PplkitError(f"--out {out} is a file", "give a folder for the run")
    if out.is_dir() and any(out.iterdir()) and not force:
        if is_run_folder(out):
            raise PplkitError(f"{out} already holds a training run", "pass --resume to continue it or --force to start over")
        raise PplkitError(f"--out {out} is a non-empty folder that is not a training run", "choose an empty or new folder, or pass --force")


def check_train_output(out: Path | str, config_file: Path | str | None) -> None:
    """Refuse an ``--out`` run folder that is or lies inside the ``--config`` file, or whose run files would replace it."""
    out = Path(out)
    refuse_overlap({"--out": [out / name for name in RUN_OUTPUTS]}, {"the --config file": config_file}, into={"--out": out})


def clean_folder(out: Path) -> None:
    """``--force``: remove what a run writes, and nothing else."""
    for name in RUN_OUTPUTS[:3]:
        (out / name).unlink(missing_ok=True)
    for name in RUN_OUTPUTS[3:]:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


def drop_partial_line(path: Path) -> None:
    """A kill in the middle of an append leaves half a JSON line: cut it before appending more."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)
