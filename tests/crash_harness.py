"""Crash-safety harness: SIGKILL pplkit commands at seeded random moments, then check every file.

For one command kind (``record``, ``label``, ``export`` = ``export hdf5``, ``build``) the
harness prepares tiny Pendulum inputs once, runs the command uninterrupted as a subprocess
``python -m pplkit.cli.app …`` (the *reference*: its duration, the moments of its first and
last writes, and the content checksums of its outputs), then runs ``trials`` more subprocesses
and kills each with SIGKILL at a seeded random moment. A quarter of the kills are timed from
the process start (uniform over the reference's whole duration: imports, setup, work); the
rest from the first file or folder (not a lock) the process makes in its folder — a temp
file or journal —, uniform over the reference's writing window, so most kills land while
files are being written.

Half the trials start with a *previous* output at the final name (from another seed). After
each kill the harness checks:

* inputs are byte-identical, and a previous output is either byte-identical or a complete new
  file equal to the reference (nothing half-replaced);
* every file at a final (non-hidden) name is complete: ``.h5`` validates, ``.npz`` loads with
  ``allow_pickle=False``, ``.json`` parses; ``pplkit validate`` passes on every ``.h5``;
* the recovery run — ``--resume`` for record, a plain re-run for the others, in-process through
  the CLI — exits 0, reaches the reference's arrays (recomputed ``content_sha256``), resumes every
  journaled episode (record), and leaves no temp file, journal or lock behind.

``python -m tests.crash_harness`` prints a table of trials and failures per command and can
write the figures into docs/RELIABILITY.md (``--write-doc``); ``tests/test_crash_safety.py``
runs it with 20 trials per command.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import dataclasses
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tests.fixtures_recipe import write_recipe

REPO = Path(__file__).resolve().parents[1]
COMMANDS = ("record", "label", "export", "build")
START_ANCHOR_SHARE = 0.25  # share of kills timed from the process start (the rest from its first write)
WINDOW_SLACK = 1.15  # kill delays reach a little past the reference's end: some runs finish first
POLL_S = 0.003
RUN_TIMEOUT_S = 180.0
HIDDEN_LEFTOVERS = (".tmp-", ".parts", ".lock", ".pplkit-minari-tmp", ".old-")
DOC_START, DOC_END = "<!-- crash-figures:start -->", "<!-- crash-figures:end -->"
FUZZ_START, FUZZ_END = "<!-- fuzz-figures:start -->", "<!-- fuzz-figures:end -->"
FUZZ_TESTS = ("tests/test_fuzz_files.py", "tests/test_fuzz_cli.py")


def _write_crash_recipe(path: Path, seed: int, zoo: Path) -> None:
    """The build the harness kills (seed 3) and the one of its previous output (seed 4)."""
    write_recipe(path, "crash", seed=seed, zoo=zoo, description="Pendulum, two tiny checkpoints (crash-safety harness)",
                 record={"policies": ["0.2", "oracle"], "episodes": 10, "max_episode_steps": 200},
                 label={"scores": ["reward", "advantage"], "segments": 24})


# --------------------------------------------------------------------------- results


@dataclasses.dataclass
class TrialResult:
    """One killed run: when it was killed, what the kill hit, and every broken guarantee.

    ``phase``: ``before-write`` (nothing on disk changed yet), ``locked`` (the command held
    its output's lock but had written nothing yet), ``writing`` (a temp file or journal was
    present), ``replaced`` (an output had been renamed into place, no temp file present),
    ``finished`` (the process exited before the kill).
    """

    index: int
    previous: bool
    anchor: str
    delay_s: float
    killed_at_s: float
    phase: str = ""
    journaled: int = 0
    failures: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class TrialReport:
    """All trials of one command kind and the reference run they were compared with."""

    command: str
    trials: list[TrialResult]
    reference_seconds: float
    reference_first_write_s: float
    reference_last_write_s: float
    reference_sha256: dict[str, str]
    seconds: float
    seed: int

    @property
    def failures(self) -> int:
        """Trials with at least one broken guarantee."""
        return sum(1 for t in self.trials if t.failures)

    @property
    def phases(self) -> dict[str, int]:
        """How many kills hit each phase."""
        return dict(collections.Counter(t.phase for t in self.trials))

    def failure_lines(self) -> list[str]:
        """``trial N: what broke`` for every failure."""
        return [f"{self.command} trial {t.index}: {f}" for t in self.trials for f in t.failures]


# --------------------------------------------------------------------------- file checks


def _hidden(rel: Path) -> bool:
    return any(part.startswith(".") for part in rel.parts)


def snapshot(folder: Path) -> dict[str, str]:
    """sha256 of the bytes of every file under ``folder``, by relative path."""
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            out[str(path.relative_to(folder))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def content_digest(path: Path) -> str:
    """Checksum of a file's arrays, recomputed: ``content_sha256`` for .h5, the same idea for .npz."""
    from pplkit.storage.checksums import array_sha256, content_sha256
    from pplkit.storage.h5 import read_arrays

    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            return content_sha256({k: array_sha256(data[k]) for k in data.files})
    arrays, _ = read_arrays(path)
    return content_sha256({name: array_sha256(a) for name, a in arrays.items()})


def completeness_problem(path: Path) -> str | None:
    """Why the file at a final name is not a complete file (``None`` if it is)."""
    from pplkit.storage.validate import validate_file

    try:
        if path.suffix == ".h5":
            report = validate_file(path)
            return None if report.ok else f"{path.name} does not validate: {report.problems[0]}"
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                for key in data.files:
                    data[key]
            return None
        if path.suffix == ".json":
            json.loads(path.read_text())
            return None
        if path.suffix == ".yaml":  # the CPL config fragment: complete when its last key is there
            lines = path.read_text().splitlines()
            return None if lines and lines[-1].startswith("  mode: ") else f"{path.name} is cut short"
        if path.suffix == ".zip":
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
            return None if bad is None else f"{path.name}: damaged member {bad}"
    except Exception as exc:  # noqa: BLE001 - any failure to read is the finding
        return f"{path.name} cannot be read: {type(exc).__name__}: {exc}"
    return None


def final_files(folder: Path) -> list[Path]:
    """Files at final names (no hidden component) under ``folder``."""
    return [p for p in sorted(folder.rglob("*")) if p.is_file() and not _hidden(p.relative_to(folder))]


def leftovers(folder: Path) -> list[str]:
    """Temp files, journals, locks and half datasets under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if any(m in p.name for m in HIDDEN_LEFTOVERS))


# --------------------------------------------------------------------------- workloads


@dataclasses.dataclass(frozen=True)
class Workload:
    """A command to kill: how to lay out a trial folder, its argv, and what it writes.

    ``outputs`` are compared with the reference's arrays; ``replaceable`` are other files the
    command may rewrite (they must stay byte-identical or be complete); ``resume`` is added to
    the argv of the recovery run.
    """

    kind: str
    setup: Callable[[Path, Path, bool], None]
    argv: Callable[[Path, Path], list[str]]
    outputs: tuple[str, ...]
    replaceable: tuple[str, ...] = ()
    resume: tuple[str, ...] = ()


def _copy(src: Path, dst: Path) -> None:
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)


def _record_argv(t: Path, base: Path, seed: int = 1) -> list[str]:
    # The zoo is shared (base/zoo): checkpoint paths are stored in the policy table, so the
    # arrays equal the reference's only when the zoo is at the same path.
    return ["record", "--zoo", str(base / "zoo"), "--policies", "0.2,0.5", "--episodes", "20", "--max-episode-steps", "200",
            "--num-envs", "2", "--seed", str(seed), "--out", str(t / "rollouts.h5")]


def _label_argv(t: Path, base: Path, seed: int = 2) -> list[str]:
    return ["label", str(t / "rollouts.h5"), "--score", "reward", "--segments", "60", "--segment-length", "16",
            "--policy-labels", "true", "--seed", str(seed), "--out", str(t / "labels.h5")]


def _export_argv(t: Path, base: Path) -> list[str]:
    return ["export", "hdf5", str(t / "labels.h5"), str(t / "dataset.h5"), "--rollouts", str(t / "rollouts.h5")]


def _build_argv(t: Path, base: Path) -> list[str]:
    return ["build", str(t / "crash.toml"), "--out", str(t / "out")]


def prepare_base(base: Path) -> Path:
    """Inputs shared by all trials (made once, in-process): a zoo, rollouts, labels, previous outputs."""
    from typer.testing import CliRunner

    from pplkit.cli.app import app
    from tests.fixtures_zoo import make_zoo

    if (base / "ready").is_file():
        return base
    base.mkdir(parents=True, exist_ok=True)
    make_zoo(base / "zoo", "Pendulum-v1", milestones=(0.2, 0.5))
    runner = CliRunner()

    def cli(argv: list[str]) -> None:
        result = runner.invoke(app, argv)
        if result.exit_code != 0:
            raise RuntimeError(f"harness setup `pplkit {' '.join(argv)}` failed: {result.output[-2000:]}")

    # Inputs of label/export: random + oracle episodes (the export then takes its reference scores
    # from them and never runs the env), and labels on them.
    cli(["record", "--zoo", str(base / "zoo"), "--policies", "random,oracle", "--episodes", "4", "--max-episode-steps", "120",
         "--num-envs", "2", "--seed", "0", "--out", str(base / "rollouts.h5")])
    cli(_label_argv(base, base))
    # Previous outputs at the final names, from other seeds.
    prev = base / "prev"
    prev.mkdir()
    cli(_record_argv(prev, base, seed=7))
    shutil.copy2(base / "rollouts.h5", prev / "src-rollouts.h5")
    cli(["label", str(prev / "src-rollouts.h5"), "--score", "reward", "--segments", "30", "--segment-length", "8",
         "--seed", "9", "--out", str(prev / "labels.h5")])
    cli(["export", "hdf5", str(prev / "labels.h5"), str(prev / "dataset.h5"), "--rollouts", str(prev / "src-rollouts.h5")])
    build_prev = base / "build-prev"
    build_prev.mkdir()
    _write_crash_recipe(build_prev / "crash.toml", seed=4, zoo=base / "zoo")
    cli(_build_argv(build_prev, base))
    (base / "ready").write_text("ok\n")
    return base


def _setup_record(t: Path, base: Path, previous: bool) -> None:
    if previous:
        _copy(base / "prev" / "rollouts.h5", t / "rollouts.h5")


def _setup_label(t: Path, base: Path, previous: bool) -> None:
    _copy(base / "rollouts.h5", t / "rollouts.h5")
    if previous:
        _copy(base / "prev" / "labels.h5", t / "labels.h5")


def _setup_export(t: Path, base: Path, previous: bool) -> None:
    _copy(base / "rollouts.h5", t / "rollouts.h5")
    _copy(base / "labels.h5", t / "labels.h5")
    if previous:
        _copy(base / "prev" / "dataset.h5", t / "dataset.h5")


def _setup_build(t: Path, base: Path, previous: bool) -> None:
    _write_crash_recipe(t / "crash.toml", seed=3, zoo=base / "zoo")
    if previous:
        _copy(base / "build-prev" / "out", t / "out")


WORKLOADS: dict[str, Workload] = {
    "record": Workload("record", _setup_record, _record_argv, ("rollouts.h5",), resume=("--resume",)),
    "label": Workload("label", _setup_label, _label_argv, ("labels.h5",)),
    "export": Workload("export", _setup_export, _export_argv, ("dataset.h5",)),
    "build": Workload("build", _setup_build, _build_argv,
                      ("out/rollouts.h5", "out/labels.h5", "out/dataset.h5", "out/dataset.cpl.npz"),
                      # the CPL config names the npz by absolute path: rewritten for this folder
                      replaceable=("out/build.json", "out/dataset.cpl.yaml")),
}


# --------------------------------------------------------------------------- running and killing


def _env() -> dict[str, str]:
    env = {**os.environ, "COLUMNS": "120", "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    env.pop("PPLKIT_DEBUG", None)
    return env


def _launch(argv: list[str], cwd: Path, log: Path) -> subprocess.Popen:
    with open(log, "wb") as handle:
        return subprocess.Popen([sys.executable, "-m", "pplkit.cli.app", *argv], cwd=cwd, env=_env(),
                                stdout=subprocess.DEVNULL, stderr=handle, start_new_session=True)


def _entries(folder: Path) -> set[str]:
    found = set()
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            found.add(os.path.join(root, name))
    return found


def _has_written(folder: Path, before: set[str]) -> bool:
    """Whether a file or folder other than a lock appeared under ``folder`` (a lock alone writes nothing)."""
    return any(not name.endswith(".lock") for name in _entries(folder) - before)


def _wait_first_write(proc: subprocess.Popen, folder: Path, before: set[str], t0: float) -> float | None:
    """Seconds from ``t0`` until the process writes under ``folder``; ``None`` if it exits first."""
    while proc.poll() is None:
        if _has_written(folder, before):
            return time.perf_counter() - t0
        if time.perf_counter() - t0 > RUN_TIMEOUT_S:
            return None
        time.sleep(POLL_S)
    return None


def _signature(folder: Path) -> frozenset[tuple[str, int, int]]:
    out = set()
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = os.path.join(root, name)
            try:
                st = os.stat(path)
            except FileNotFoundError:
                continue
            out.add((path, st.st_size, st.st_mtime_ns))
    return frozenset(out)


def reference_run(work: Workload, base: Path, folder: Path) -> tuple[float, float, float, dict[str, str]]:
    """Run the command uninterrupted: (seconds, first write, last write — both from the start —, digests).

    The writing window is from the first new file or folder other than a lock (a command
    may claim its output long before it writes) to the last change of any entry
    (interpreter shutdown after that is not part of it).
    """
    folder.mkdir(parents=True)
    work.setup(folder, base, False)
    initial = _signature(folder)
    log = folder.parent / f"{folder.name}.log"
    t0 = time.perf_counter()
    proc = _launch(work.argv(folder, base), folder, log)
    first = last = None
    seen = initial
    entries = _entries(folder)
    while proc.poll() is None and time.perf_counter() - t0 < RUN_TIMEOUT_S:
        now = _signature(folder)
        if now != seen:
            last = time.perf_counter() - t0
            seen = now
            if first is None and _has_written(folder, entries):
                first = last
        time.sleep(POLL_S)
    rc = proc.wait(RUN_TIMEOUT_S)
    total = time.perf_counter() - t0
    if rc != 0:
        raise RuntimeError(f"reference run of {work.kind} failed (exit {rc}): {log.read_text()[-2000:]}")
    if _signature(folder) != seen:  # changes in the last poll interval
        last = total
        first = total if first is None else first
    digests = {name: content_digest(folder / name) for name in work.outputs}
    return total, first if first is not None else total, last if last is not None else total, digests


def _kill_phase(trial: TrialResult, work: Workload, base: Path, folder: Path) -> dict[str, Any]:
    """Lay out the trial folder, start the command, SIGKILL it at the trial's moment (thread-safe)."""
    folder.mkdir(parents=True)
    work.setup(folder, base, trial.previous)
    before_files = snapshot(folder)
    before_entries = _entries(folder)
    log = folder.parent / f"{folder.name}.log"
    t0 = time.perf_counter()
    proc = _launch(work.argv(folder, base), folder, log)
    exited_rc = None
    if trial.anchor == "first-write":
        first = _wait_first_write(proc, folder, before_entries, t0)
        start = time.perf_counter() if first is not None else None
    else:
        start = t0
    if start is not None:
        deadline = start + trial.delay_s
        while proc.poll() is None and time.perf_counter() < deadline:
            time.sleep(min(POLL_S, max(0.0, deadline - time.perf_counter())))
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    else:
        exited_rc = proc.returncode
    trial.killed_at_s = time.perf_counter() - t0
    return {"before": before_files, "exited_rc": exited_rc, "log": log}


def _check_after_kill(trial: TrialResult, work: Workload, folder: Path, reference: dict[str, str], state: dict[str, Any]) -> None:
    before: dict[str, str] = state["before"]
    fail = trial.failures.append
    if state["exited_rc"] not in (None, 0):
        fail(f"the command failed on its own (exit {state['exited_rc']}): {state['log'].read_text()[-300:]}")
    now = snapshot(folder)
    targets = set(work.outputs) | set(work.replaceable)
    changed = False
    for rel, digest in before.items():
        path = folder / rel
        if rel in targets:
            if now.get(rel) == digest:
                continue
            changed = True
            if rel not in now:
                fail(f"previous output {rel} vanished")
                continue
            problem = completeness_problem(path)
            if problem:
                fail(f"previous output {rel} was replaced by a half file: {problem}")
            elif rel in reference and content_digest(path) != reference[rel]:
                fail(f"{rel} was replaced by a file whose arrays differ from the reference")
        elif now.get(rel) != digest:
            fail(f"input {rel} changed or vanished")
    for rel in sorted(set(now) - set(before)):
        if _hidden(Path(rel)):
            continue
        changed = True
        problem = completeness_problem(folder / rel)
        if problem:
            fail(f"half file at a final name: {problem}")
        elif rel in reference and content_digest(folder / rel) != reference[rel]:
            fail(f"{rel} appeared with arrays that differ from the reference")
    # Only a journal with its manifest can be resumed: a kill while a finished journal is being
    # removed (manifest first, see Journal.remove) leaves chunks the next run rightly drops,
    # next to an output file that is already complete.
    journal = [p for p in folder.rglob(".*.parts") if p.is_dir() and (p / "manifest.json").exists()]
    trial.journaled = sum(len(list(j.glob("p*-e*.npz"))) for j in journal)
    left = leftovers(folder)
    if state["exited_rc"] is not None:
        trial.phase = "finished"
    elif any(not name.endswith(".lock") for name in left):
        trial.phase = "writing"
    elif changed:
        trial.phase = "replaced"
    elif left:
        trial.phase = "locked"
    else:
        trial.phase = "before-write"


def _recover(trial: TrialResult, work: Workload, folder: Path, base: Path, reference: dict[str, str], before: dict[str, str],
             shared: dict[str, str]) -> None:
    """``pplkit validate`` on what exists, then the recovery run, then the final checks (main thread)."""
    from typer.testing import CliRunner

    from pplkit.cli.app import app

    runner = CliRunner()
    fail = trial.failures.append
    h5 = [str(p) for p in final_files(folder) if p.suffix == ".h5"]
    if h5:
        result = runner.invoke(app, ["validate", *h5])
        if result.exit_code != 0:
            fail(f"pplkit validate failed after the kill: {result.output.strip()[-300:]}")
    result = runner.invoke(app, [*work.argv(folder, base), *work.resume])
    if result.exit_code != 0:
        fail(f"recovery run exited {result.exit_code}: {result.output.strip()[-400:]}")
        return
    if work.kind == "record":
        text = " ".join(result.output.split())
        match = re.search(r"(\d+) episodes resumed from the journal", text)
        resumed = int(match.group(1)) if match else 0
        if resumed != trial.journaled:
            fail(f"--resume recovered {resumed} episodes, the journal held {trial.journaled}")
    for rel, digest in reference.items():
        path = folder / rel
        if not path.is_file():
            fail(f"{rel} missing after the recovery run")
        elif content_digest(path) != digest:
            fail(f"{rel}: arrays differ from the uninterrupted reference run")
    for path in final_files(folder):
        problem = completeness_problem(path)
        if problem:
            fail(f"after recovery: {problem}")
    left = leftovers(folder)
    if left:
        fail(f"left behind after recovery: {', '.join(left)}")
    now = snapshot(folder)
    targets = set(work.outputs) | set(work.replaceable)
    for rel, digest in before.items():
        if rel not in targets and not _hidden(Path(rel)) and now.get(rel) != digest:
            fail(f"input {rel} changed during recovery")
    if snapshot(base / "zoo") != shared:
        fail("the shared policy zoo changed")


def plan_trials(trials: int, seed: int, window_start: float, window_write: float, command: str = "") -> list[TrialResult]:
    """The seeded schedule: previous output or not, anchor, and kill delay of every trial."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(command.encode())]))
    out = []
    for i in range(trials):
        anchor = "start" if rng.random() < START_ANCHOR_SHARE else "first-write"
        span = window_start if anchor == "start" else window_write
        out.append(TrialResult(index=i, previous=bool(i % 2), anchor=anchor,
                               delay_s=float(rng.random() * WINDOW_SLACK * span), killed_at_s=float("nan")))
    return out


def run_trials(command_kind: str, trials: int, seed: int, workdir: Path | str, *, parallel: int = 2,
               progress: Callable[[TrialResult], None] | None = None) -> TrialReport:
    """Kill ``command_kind`` (record | label | export | build) ``trials`` times; check and recover each.

    ``parallel`` killed processes run at once (the checks and recovery runs are sequential, in
    this process). Returns the :class:`TrialReport`; ``report.failures`` must be 0.
    """
    if command_kind not in WORKLOADS:
        raise ValueError(f"unknown command kind {command_kind!r}; use one of {', '.join(COMMANDS)}")
    t_begin = time.perf_counter()
    workdir = Path(workdir)
    work = WORKLOADS[command_kind]
    base = prepare_base(workdir / "base")
    runs = workdir / command_kind
    if runs.exists():
        shutil.rmtree(runs)
    runs.mkdir(parents=True)
    ref_total, ref_first, ref_last, reference = reference_run(work, base, runs / "reference")
    shared = snapshot(base / "zoo")
    schedule = plan_trials(trials, seed, ref_total, max(ref_last - ref_first, 0.02), command_kind)
    folders = {t.index: runs / f"trial-{t.index:03d}" for t in schedule}
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, parallel)) as pool:
        futures = [pool.submit(_kill_phase, t, work, base, folders[t.index]) for t in schedule]
        for trial, future in zip(schedule, futures):
            try:
                state = future.result()
            except Exception as exc:  # noqa: BLE001 - a harness error is a failed trial, not a crash
                trial.failures.append(f"harness error: {type(exc).__name__}: {exc}")
                continue
            _check_after_kill(trial, work, folders[trial.index], reference, state)
            _recover(trial, work, folders[trial.index], base, reference, state["before"], shared)
            if not trial.failures:  # keep the folder and log of a failed trial for inspection
                shutil.rmtree(folders[trial.index], ignore_errors=True)
                state["log"].unlink(missing_ok=True)
            if progress is not None:
                progress(trial)
    return TrialReport(command_kind, schedule, ref_total, ref_first, ref_last, reference, time.perf_counter() - t_begin, seed)


# --------------------------------------------------------------------------- figures


def figures_table(reports: list[TrialReport]) -> str:
    """The Markdown table of docs/RELIABILITY.md."""
    lines = ["| command | trials | failures | kills mid-write | after a rename | lock held, nothing written | before first write "
             "| finished first | reference run (s) | harness (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in reports:
        p = r.phases
        lines.append(f"| `{r.command}` | {len(r.trials)} | {r.failures} | {p.get('writing', 0)} | {p.get('replaced', 0)} | "
                     f"{p.get('locked', 0)} | {p.get('before-write', 0)} | {p.get('finished', 0)} | "
                     f"{r.reference_seconds:.1f} | {r.seconds:.0f} |")
    total = sum(len(r.trials) for r in reports)
    lines.append(f"| **all** | **{total}** | **{sum(r.failures for r in reports)}** | | | | | | | |")
    return "\n".join(lines)


def write_doc(path: Path, block: str, start: str = DOC_START, end: str = DOC_END) -> None:
    """Replace the text between the markers ``start`` and ``end`` of ``path`` with ``block``."""
    text = path.read_text()
    if start not in text or end not in text:
        raise SystemExit(f"{path} has no {start} … {end} markers")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{start}\n{block}\n{end}{tail}")


def run_fuzz() -> tuple[dict[str, int], int]:
    """Run the fuzz test files in a pytest subprocess; return (cases per test, pytest's exit code)."""
    from tests.reliability_figures import FIGURES_ENV, read_cases

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "figures.jsonl"
        rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *FUZZ_TESTS], cwd=REPO,
                             env={**_env(), FIGURES_ENV: str(log)})
        return (read_cases(log) if log.is_file() else {}), rc


def fuzz_table(cases: dict[str, int], rc: int) -> str:
    """The Markdown table of fuzz cases per test."""
    lines = ["| fuzz test | cases | outcome |", "|---|---|---|"]
    for name, n in sorted(cases.items()):
        lines.append(f"| `{name}` | {n} | {'passed' if rc == 0 else 'see pytest output'} |")
    lines.append(f"| **all** | **{sum(cases.values())}** | **{'0 failures' if rc == 0 else 'FAILED'}** |")
    return "\n".join(lines)


def _print_reports(reports: list[TrialReport]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="crash safety: SIGKILL at seeded random moments")
    for col in ("command", "trials", "failures", "mid-write", "after rename", "locked", "before write", "finished",
                "reference s", "harness s"):
        table.add_column(col, justify="left" if col == "command" else "right")
    for r in reports:
        p = r.phases
        table.add_row(r.command, str(len(r.trials)), str(r.failures), str(p.get("writing", 0)), str(p.get("replaced", 0)),
                      str(p.get("locked", 0)), str(p.get("before-write", 0)), str(p.get("finished", 0)),
                      f"{r.reference_seconds:.1f}", f"{r.seconds:.0f}")
    console = Console(width=max(120, shutil.get_terminal_size().columns))
    console.print(table)
    for r in reports:
        for line in r.failure_lines():
            console.print(f"[red]{line}[/]")


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.crash_harness [--commands …] [--trials N] [--seed S] [--write-doc docs/RELIABILITY.md]``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commands", default=",".join(COMMANDS), help="comma-separated: record,label,export,build")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--parallel", type=int, default=2)
    parser.add_argument("--workdir", type=Path, default=None, help="default: a fresh temporary folder")
    parser.add_argument("--write-doc", type=Path, default=None, help="write the figures into this Markdown file")
    parser.add_argument("--fuzz", action="store_true", help="also run the fuzz tests and report their case counts")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="pplkit-crash-"))
    reports = []
    for kind in [c.strip() for c in args.commands.split(",") if c.strip()]:
        reports.append(run_trials(kind, args.trials, args.seed, workdir, parallel=args.parallel,
                                  progress=lambda t, k=kind: print(f"{k} trial {t.index}: {t.phase} after {t.killed_at_s:.2f} s"
                                                                 f"{' FAILED' if t.failures else ''}", flush=True)))
    if reports:
        _print_reports(reports)
    stamp = time.strftime("%Y-%m-%d")
    if args.write_doc is not None and reports:
        block = (f"Last run {stamp}, seed {args.seed}, `python -m tests.crash_harness --trials {args.trials} --seed {args.seed}` "
                 f"on {os.cpu_count()} CPU cores:\n\n{figures_table(reports)}")
        write_doc(args.write_doc, block)
    fuzz_rc = 0
    if args.fuzz:
        cases, fuzz_rc = run_fuzz()
        print(fuzz_table(cases, fuzz_rc))
        if args.write_doc is not None:
            block = f"Last run {stamp}, `python -m tests.crash_harness --commands '' --fuzz`:\n\n{fuzz_table(cases, fuzz_rc)}"
            write_doc(args.write_doc, block, FUZZ_START, FUZZ_END)
    if args.workdir is None and not any(r.failures for r in reports):
        shutil.rmtree(workdir, ignore_errors=True)
    return 1 if any(r.failures for r in reports) or fuzz_rc else 0


if __name__ == "__main__":
    sys.exit(main())
