"""One annotator's session of ``pplkit annotate``: which pairs are asked, the crash-safe journal, resume, undo.

The questions come from a labels file (its segments and pairs) and never change during a
session: :func:`select_pairs` picks ``budget`` of its pairs with the query selection of
:mod:`pplkit.teacher.selection` (uniform, disagreement, entropy), seeded, so every annotator
of the same labels file with the same options is asked the same pairs in the same order.

Every answer is appended at once to the journal ``OUT.journal`` (JSON lines, flushed and
fsynced per line; docs/SCHEMA.md, "The annotation journal"): a killed server loses no given answer, and a restart
replays the journal and resumes at the next question. An undo is a line too. The journal is
the source of truth; the human-labels file ``OUT`` is rewritten from it, atomically, when the
answers pause (by :class:`OutputWriter`, in the background) and when the session ends. A torn
last line (a kill during the write) is dropped on replay.

Ranked-list mode (LiRE): the clips of the selected pairs, in order, are placed one by one
into a growing ranked list by binary insertion (:class:`RankedLists`): each question
compares the new clip (left) with the first clip of the middle group of the list so far;
"equal" joins that group, "can't tell" leaves the clip out. A list holds ``list_size``
clips, then a new one starts. The file stores the lists and the pairs they imply
(:func:`pplkit.label.ranked_lists.list_pairs`).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.human.answers import CHOICES, LABEL_OF_CHOICE, Answer, Segment, pair_key, write_human_labels
from pplkit.options import CheckedConfig, option
from pplkit.storage.images import Frames
from pplkit.storage.labels import Labels

SELECTIONS = ("uniform", "disagreement", "entropy")
JOURNAL_VERSION = 1
# Seed stream of uniform selection and of the ranked-list pair orientation.
STREAM_SELECT = 29


@dataclasses.dataclass(frozen=True)
class SessionConfig(CheckedConfig):
    """What a session asks (the same for every annotator given the same values).

    Attributes:
        select: which pairs of the labels file: ``uniform`` (seeded random), ``disagreement``
            (largest spread over the file's score models of P(a ≻ b)), ``entropy`` (largest
            mean binary entropy of P(a ≻ b)); see :func:`select_pairs`.
        budget: how many pairs are asked (ranked lists: how many comparisons); ``None`` = all.
        seed: seed of the uniform selection.
        ranked_lists: LiRE mode: place each clip into a ranked list by binary insertion.
        list_size: ranked lists: clips per list.
    """

    select: str = option("uniform", choices=SELECTIONS,
                         help="Which pairs to ask: uniform (seeded random), disagreement (the score models disagree "
                              "most), entropy (the most uncertain under the score models).")
    budget: int | None = option(None, low=1, help="Pairs to ask (ranked lists: comparisons); default: every pair.",
                                hint="pass e.g. --budget 100")
    seed: int = option(0, low=0, help="Seed of --select uniform (the same for every annotator).")
    ranked_lists: bool = option(False, help="Ranked-list mode (LiRE): place each new clip into a growing ranked list "
                                            "by binary insertion; stores the lists and the pairs they imply.")
    list_size: int = option(8, low=2, high=4096, help="Ranked lists: clips per list.", hint="pass e.g. --list-size 8")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- which pairs


def standardized_scores(labels: Labels) -> dict[str, np.ndarray]:
    """Each score model's segment scores divided by their standard deviation (1 where it is 0): unitless."""
    out = {}
    for name, s in sorted(labels.scores.items()):
        s = np.asarray(s, dtype=np.float64)
        finite = s[np.isfinite(s)]
        sd = float(np.std(finite)) if finite.size else 0.0
        out[name] = np.nan_to_num(s / (sd if sd > 0 else 1.0))
    return out


def select_pairs(labels: Labels, config: SessionConfig) -> np.ndarray:
    """Rows of ``pairs/*`` to ask, in asking order: ``(n,) int64`` with n = min(budget, M).

    ``uniform``: :func:`pplkit.teacher.selection.uniform` with ``seed``. ``disagreement`` and
    ``entropy`` treat the file's score models as B-Pref's ensemble: member e gives segment
    returns R_e = S_e / std(S_e) (each model in its own units, made comparable), P_e(a ≻ b) =
    sigmoid(R_e(a) − R_e(b)), and the pairs with the largest std over members of P_e
    (disagreement, two or more models) or mean binary entropy of P_e (entropy) come first.
    """
    from pplkit.label.preferences import sigmoid
    from pplkit.teacher import selection

    M = labels.n_pairs
    if M == 0:
        raise PplkitError("the labels file has no pairs to ask", "pass a labels file made by pplkit label")
    n = M if config.budget is None else min(int(config.budget), M)
    if config.select == "uniform":
        return selection.uniform(M, n, np.random.default_rng(np.random.SeedSequence([config.seed, STREAM_SELECT])))
    z = standardized_scores(labels)
    a, b = np.asarray(labels.pair_a), np.asarray(labels.pair_b)
    d = np.stack([z[k][a] - z[k][b] for k in z])  # (E, M)
    if config.select == "disagreement":
        if len(z) < 2:
            raise PplkitError(f"--select disagreement needs two or more score models; the labels file has {', '.join(z)}",
                              "use --select entropy or uniform, or a labels file with several --score models")
        return selection.top(np.std(sigmoid(d), axis=0), n)
    return selection.top(np.mean(selection.binary_entropy_of_logit(d), axis=0), n)


def segment_of(labels: Labels, row: int) -> Segment:
    """The :class:`Segment` of ``segments/*`` row ``row``."""
    return Segment(int(labels.segment_episode[row]), int(labels.segment_start[row]), int(labels.segment_length[row]))


# --------------------------------------------------------------------------- ranked lists


class RankedLists:
    """LiRE's lists built by binary insertion from a sequence of outcomes (segment rows throughout).

    :meth:`question` is the comparison to ask (new clip, list clip) or ``None`` when done;
    :meth:`answer` applies an outcome: 1 (new clip better), 0 (worse), 0.5 (equal: joins the
    group), ``None`` (can't tell: the clip is left out). The same insertion as
    :func:`pplkit.label.ranked_lists.insert`, one answer at a time.
    """

    def __init__(self, clips: list[int], list_size: int, budget: int | None) -> None:
        self.clips, self.list_size, self.budget = list(clips), int(list_size), budget
        self.finished: list[list[list[int]]] = []
        self.groups: list[list[int]] = []
        self.comparisons: list[int] = []  # per list (finished ones, then the current one)
        self.next_clip = 0
        self.asked = 0
        self.item: int | None = None
        self.lo = self.hi = 0
        self._next_item()

    def _next_item(self) -> None:
        self.item = None
        while self.next_clip < len(self.clips) and (self.budget is None or self.asked < self.budget):
            if sum(len(g) for g in self.groups) >= self.list_size:
                self.finished.append(self.groups)
                self.groups = []
            clip = self.clips[self.next_clip]
            self.next_clip += 1
            if not self.groups:
                self.groups = [[clip]]
                self.comparisons.append(0)
                continue
            self.item, self.lo, self.hi = clip, 0, len(self.groups)
            return

    def question(self) -> tuple[int, int] | None:
        """(new clip, the clip it is compared with), or ``None`` when every clip is placed or the budget spent."""
        if self.item is None:
            return None
        return self.item, self.groups[(self.lo + self.hi) // 2][0]

    def answer(self, outcome: float | None) -> None:
        """Apply the answer to :meth:`question`."""
        assert self.item is not None
        self.asked += 1
        self.comparisons[-1] += 1
        mid = (self.lo + self.hi) // 2
        if outcome is None:
            self._next_item()
            return
        if outcome == 0.5:
            self.groups[mid].append(self.item)
            self._next_item()
            return
        if outcome > 0.5:
            self.hi = mid
        else:
            self.lo = mid + 1
        if self.lo >= self.hi:
            self.groups.insert(self.lo, [self.item])
            self._next_item()

    def lists(self) -> list[list[list[int]]]:
        """Every list so far (the one being built included), as groups best first."""
        return [*self.finished, *([self.groups] if self.groups else [])]

    def after(self, outcome: float | None) -> RankedLists:
        """A copy of the lists after answering :meth:`question` with ``outcome`` (this one unchanged)."""
        probe = copy.deepcopy(self)
        probe.answer(outcome)
        return probe

    def possible_next(self) -> list[int]:
        """Clips the next question may show after either answer (what the page prefetches)."""
        if self.item is None:
            return []
        return [clip for outcome in (1.0, 0.0) for clip in (self.after(outcome).question() or ())]


# --------------------------------------------------------------------------- the journal


def journal_path(out: Path) -> Path:
    """The journal of the human-labels file ``out``: ``OUT.journal`` beside it."""
    out = Path(out)
    return out.with_name(out.name + ".journal")


class Journal:
    """Append-only JSON lines, each flushed and fsynced before :meth:`append` returns."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - held for the session

    def append(self, record: dict[str, Any]) -> None:
        """Write one record as a line, durably."""
        self._file.write(json.dumps(record, sort_keys=True, allow_nan=False) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


def read_journal(path: Path) -> list[dict[str, Any]]:
    """The records of a journal; a torn last line (no newline: a kill during its write) is cut off the file.

    Raises :class:`PplkitError` for a damaged complete line.
    """
    path = Path(path)
    data = path.read_bytes()
    *complete, torn = data.split(b"\n")
    records = []
    for i, line in enumerate(complete):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            rec = None
        if not isinstance(rec, dict):
            raise PplkitError(f"{path}: line {i + 1} is damaged", "restore the journal or start a new --out")
        records.append(rec)
    if torn:
        with open(path, "r+b") as f:
            f.truncate(len(data) - len(torn))
            os.fsync(f.fileno())
    return records


# --------------------------------------------------------------------------- the session


@dataclasses.dataclass
class Question:
    """What the page shows next: answer number ``n`` (0-based) of ``total``, segment rows ``a`` (left), ``b``."""

    n: int
    total: int | None
    a: int
    b: int
    pair_row: int  # row of the labels file's pairs/* (-1 in ranked-list mode)


class Session:
    """One annotator answering the questions of one labels file; thread-safe.

    ``labels``/``frames``: the source labels and the images of their rollouts (checked to
    cover every segment asked); ``rollouts``: the rollouts file (for the output's
    reference); ``out``: the human-labels file, written beside its journal.
    """

    def __init__(self, labels: Labels, labels_path: Path, frames: Frames, rollouts: Path, annotator: str, out: Path,
                 config: SessionConfig, *, source: dict[str, Any] | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        if not annotator.strip():
            raise PplkitError("--annotator is empty", "pass a name or id, e.g. --annotator alice")
        self.labels, self.labels_path, self.frames, self.rollouts = labels, Path(labels_path), frames, Path(rollouts)
        self.annotator, self.out, self.config, self.clock = annotator, Path(out), config, clock
        self.lock = threading.RLock()
        self.rows = select_pairs(labels, config)
        self._check_frames()
        self.header = {
            "kind": "session", "version": JOURNAL_VERSION, "annotator": annotator, "labels": str(labels_path),
            "labels_sha256": str(labels.attrs.get("content_sha256", "")), "config": config.to_dict(),
            **(source or {}),
        }
        self.answers: list[Answer] = []
        self.journal_file = journal_path(self.out)
        if self.out.exists() and not self.journal_file.exists():  # never overwrite answers this session cannot replay
            raise PplkitError(f"{self.out} exists and has no journal {self.journal_file} to resume from",
                              "pass another --out (one file per annotator), or move that file away")
        self.resumed = self._replay()
        self.journal = Journal(self.journal_file)
        if not self.resumed and not self._journal_had_header:
            self.journal.append({**self.header, "created_utc": self.clock()})
        self.version = 0  # bumped by every change (the output writer's cue)

    # -- setup
    def _check_frames(self) -> None:
        lb = self.labels
        segs = np.unique(np.concatenate([lb.pair_a[self.rows], lb.pair_b[self.rows]]))
        steps = np.asarray(lb.segment_step_index)[segs][:, None] + np.arange(lb.length)
        if not self.frames.covers(steps):
            raise PplkitError(f"the images file lacks frames of steps the {len(segs)} segments asked cover",
                              "render every step (pplkit render ROLLOUTS), or the labels' segments (--labels LABELS)")

    def _replay(self) -> bool:
        self._journal_had_header = False
        if not self.journal_file.exists():
            return False
        records = read_journal(self.journal_file)
        if not records:
            return False
        head = records[0]
        if head.get("kind") != "session":
            raise PplkitError(f"{self.journal_file} does not start with a session record", "start a new --out")
        self._journal_had_header = True
        for key in ("annotator", "labels_sha256", "config"):
            if head.get(key) != self.header.get(key):
                raise PplkitError(f"{self.journal_file} is the journal of another session ({key} "
                                  f"{head.get(key)!r}, now {self.header.get(key)!r})",
                                  "pass the same labels, --annotator and options to resume, or another --out "
                                  "(one file per annotator)")
        for rec in records[1:]:
            if rec.get("kind") == "answer" and rec.get("n") == len(self.answers):
                self.answers.append(Answer.from_json(rec))
            elif rec.get("kind") == "undo" and rec.get("n") == len(self.answers) - 1 and self.answers:
                self.answers.pop()
            else:
                raise PplkitError(f"{self.journal_file}: record {rec!r} does not follow the ones before it",
                                  "the journal is damaged: start a new --out")
        return True

    # -- state
    def _ranked(self) -> RankedLists:
        """The ranked lists after replaying every answer."""
        lb = self.labels
        clips: list[int] = []
        seen = set()
        for r in self.rows:
            for s in (int(lb.pair_a[r]), int(lb.pair_b[r])):
                if s not in seen:
                    seen.add(s)
                    clips.append(s)
        state = RankedLists(clips, self.config.list_size, self.config.budget)
        rows = {segment_of(lb, i): i for i in range(lb.n_segments)}
        for ans in self.answers:
            q = state.question()
            assert q is not None and (rows[ans.a], rows[ans.b]) == q, "the journal does not replay"
            state.answer(LABEL_OF_CHOICE.get(ans.choice))
        return state

    def question(self) -> Question | None:
        """The next question, ``None`` when every one is answered."""
        with self.lock:
            n = len(self.answers)
            if self.config.ranked_lists:
                q = self._ranked().question()
                return None if q is None else Question(n, self.config.budget, q[0], q[1], -1)
            if n >= len(self.rows):
                return None
            r = int(self.rows[n])
            return Question(n, len(self.rows), int(self.labels.pair_a[r]), int(self.labels.pair_b[r]), r)

    def upcoming(self, count: int = 2) -> list[int]:
        """Segment rows the next questions may show (after the current one): what the page prefetches."""
        with self.lock:
            if self.config.ranked_lists:
                return self._ranked().possible_next()
            n = len(self.answers)
            rows = self.rows[n + 1:n + 1 + count]
            return [int(x) for r in rows for x in (self.labels.pair_a[r], self.labels.pair_b[r])]

    def next_questions(self) -> dict[str, dict[str, int] | None]:
        """The question after each choice of the current one (``None``: that answer ends the session).

        The page shows it the moment the key is pressed and the server's reply confirms it
        (pairs: the same for every choice; ranked lists: the insertion's next comparison).
        """
        with self.lock:
            n = len(self.answers)
            if self.config.ranked_lists:
                state = self._ranked()
                if state.question() is None:
                    return {}
                nxt = {c: state.after(LABEL_OF_CHOICE.get(c)).question() for c in CHOICES}
                return {c: None if q is None else {"n": n + 1, "a": q[0], "b": q[1]} for c, q in nxt.items()}
            if n >= len(self.rows):
                return {}
            if n + 1 >= len(self.rows):
                return dict.fromkeys(CHOICES)
            r = int(self.rows[n + 1])
            q = {"n": n + 1, "a": int(self.labels.pair_a[r]), "b": int(self.labels.pair_b[r])}
            return dict.fromkeys(CHOICES, q)

    def state(self) -> dict[str, Any]:
        """The page's view: progress, the question, the question after each choice, what to prefetch."""
        with self.lock:
            q = self.question()
            return {
                "next": self.next_questions(),
                "answered": len(self.answers),
                "total": (len(self.rows) if not self.config.ranked_lists else self.config.budget),
                "done": q is None,
                "question": None if q is None else {"n": q.n, "a": q.a, "b": q.b, "pair_row": q.pair_row},
                "upcoming": self.upcoming(),
                "last": None if not self.answers else {"n": len(self.answers) - 1, "choice": self.answers[-1].choice},
                "ranked_lists": self.config.ranked_lists,
            }

    # -- changes
    def answer(self, n: int, choice: str, response_seconds: float) -> bool:
        """Record the answer to question ``n``; ``False`` (nothing done) if ``n`` is not the current question."""
        with self.lock:
            q = self.question()
            if q is None or q.n != n:
                return False
            lb = self.labels
            a, b = segment_of(lb, q.a), segment_of(lb, q.b)
            ans = Answer(a, b, choice, self.annotator, float(self.clock()), float(response_seconds), pair_key(a, b),
                         "ranked-list" if self.config.ranked_lists else "human")
            rec = {"kind": "answer", "n": n, **ans.to_json()}
            Answer.from_json(rec)  # the checks of a replay, before the line is written
            self.journal.append(rec)
            self.answers.append(ans)
            self.version += 1
            return True

    def undo(self, n: int) -> bool:
        """Take back answer ``n`` (the last one); ``False`` if it is not the last."""
        with self.lock:
            if not self.answers or n != len(self.answers) - 1:
                return False
            self.journal.append({"kind": "undo", "n": n, "wall_time": float(self.clock())})
            self.answers.pop()
            self.version += 1
            return True

    # -- the output file
    def write_output(self) -> bool:
        """(Re)write ``out`` from the answers so far, atomically; ``False`` (and no file) when there is none."""
        with self.lock:
            answers = list(self.answers)
            ranked = self._ranked() if self.config.ranked_lists else None
        if not answers:  # every answer taken back: no file (this session's journal made the one there)
            self.out.unlink(missing_ok=True)
            return False
        provenance = {"human": {"annotator": self.annotator, "labels": {"path": str(self.labels_path),
                                                                        "content_sha256": self.header["labels_sha256"]},
                                "journal": str(self.journal_file), "session": self.config.to_dict(),
                                "app": "pplkit annotate"}}
        lb = self.labels
        if ranked is None:
            if all(x.choice == "unsure" for x in answers):
                pairs: list[tuple[Segment, Segment, float]] | None = []
            else:
                pairs = None
            write_human_labels(self.out, self.rollouts, answers, provenance=provenance, scores_from=lb, pairs=pairs)
            return True
        from pplkit.label.ranked_lists import RankedLists as ListRows
        from pplkit.label.ranked_lists import list_pairs

        lists = ranked.lists()
        a, b, label = list_pairs(ListRows(lists, np.zeros(len(lists), dtype=np.int64)), self.config.seed)
        implied = [(segment_of(lb, int(x)), segment_of(lb, int(y)), float(v)) for x, y, v in zip(a, b, label)]
        groups = [[[segment_of(lb, s) for s in g] for g in lst] for lst in lists]
        comparisons = ranked.comparisons[:len(lists)]
        provenance["human"]["ranked_lists"] = {"lists": len(lists), "list_size": self.config.list_size,
                                               "implied_pairs": len(implied),
                                               "pairs": "every pair of two clips of one list (pplkit.label.ranked_lists"
                                                        ".list_pairs: better one preferred, a tie within a group)"}
        write_human_labels(self.out, self.rollouts, answers, provenance=provenance, scores_from=lb, ranked_lists=groups,
                           list_comparisons=comparisons, pairs=implied)
        return True

    def close(self) -> None:
        self.journal.close()


class OutputWriter:
    """Rewrites a session's output file in a background thread once answers pause (coalesced).

    A rewrite (about 0.2 s of work for a small file) waits until no answer came for
    ``quiet_s`` seconds, or ``max_delay_s`` after the first unwritten one, so it never runs
    while a person answers quickly; the journal holds every answer meanwhile.
    """

    def __init__(self, session: Session, on_error: Callable[[BaseException], None] | None = None, *,
                 quiet_s: float = 1.0, max_delay_s: float = 30.0) -> None:
        self.session, self.on_error = session, on_error
        self.quiet_s, self.max_delay_s = quiet_s, max_delay_s
        self._wake = threading.Event()
        self._stop = False
        self.written_version = -1
        self.errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, name="pplkit-annotate-writer", daemon=True)
        self._thread.start()

    def poke(self) -> None:
        """Ask for a rewrite (after an answer or undo)."""
        self._wake.set()

    def _write_once(self) -> None:
        version = self.session.version
        if version == self.written_version:
            return
        try:
            self.session.write_output()
            self.written_version = version
        except Exception as exc:  # noqa: BLE001 - reported, the journal still has every answer
            self.errors.append(exc)
            if self.on_error is not None:
                self.on_error(exc)

    def _run(self) -> None:
        while not self._stop:
            self._wake.wait()
            first = time.monotonic()
            while not self._stop:  # wait for a pause in the answers
                self._wake.clear()
                left = self.max_delay_s - (time.monotonic() - first)
                if left <= 0 or not self._wake.wait(min(self.quiet_s, left)):
                    break
            if not self._stop:
                self._write_once()

    def close(self) -> None:
        """Stop the thread and write what is not written yet."""
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=30)
        self._write_once()


def response_seconds_of(value: Any) -> float:
    """A response time from the page: finite seconds in [0, 1 day], else NaN (unknown)."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return math.nan
    return x if math.isfinite(x) and 0 <= x <= 86400 else math.nan




def resolve_rollouts(labels: Labels, labels_path: Path, frames: Frames, rollouts: Path | None) -> Path:
    """The rollouts file of ``labels`` (``rollouts`` if given, else the labels' provenance path, else the images').

    Raises :class:`PplkitError` when it is missing or its checksum is not the one the labels
    and the images were made from.
    """
    from pplkit.storage.h5 import open_h5, read_attr

    entry = labels.provenance.get("rollouts") or {}
    expected = str(entry.get("content_sha256") or "")
    candidates = [Path(rollouts)] if rollouts is not None else [
        p for p in (entry.get("path"), frames.rollouts.get("path")) if p]
    if rollouts is None:  # a relative path in the provenance is relative to the labels file's folder
        candidates = [c if Path(c).is_absolute() or Path(c).exists() else Path(labels_path).parent / c for c in candidates]
    found = next((Path(c) for c in candidates if Path(c).is_file()), None)
    if found is None:
        raise PplkitError(f"the rollouts file of {labels_path} is not at {candidates[0] if candidates else '(no path)'}",
                          "pass --rollouts ROLLOUTS.h5 (the file the labels were made from)")
    with open_h5(found, kinds=("rollouts", "dataset")) as f:
        actual = str(read_attr(f, "content_sha256") or "")
    images_sha = str(frames.rollouts.get("content_sha256") or "")
    if expected and actual != expected:
        raise PplkitError(f"{found} is not the rollouts file {labels_path} was made from (checksum {actual[:12]}…, "
                          f"the labels say {expected[:12]}…)", "pass the right --rollouts")
    if images_sha and actual != images_sha:
        raise PplkitError(f"the images file was rendered from another rollouts file than {found} "
                          f"(checksum {images_sha[:12]}…, this one {actual[:12]}…)",
                          "render the labels' rollouts: pplkit render ROLLOUTS --out IMAGES")
    return found


def open_session(labels_path: Path, images_path: Path, annotator: str, out: Path, config: SessionConfig, *,
                 rollouts: Path | None = None) -> Session:
    """Read the labels and images, find their rollouts, and open (or resume) the session of ``out``."""
    from pplkit.storage.images import read_images
    from pplkit.storage.labels import read_labels

    labels_path, images_path, out = Path(labels_path), Path(images_path), Path(out)
    labels = read_labels(labels_path)
    frames = read_images(images_path)
    found = resolve_rollouts(labels, labels_path, frames, rollouts)
    source = {"images": str(images_path)}
    return Session(labels, labels_path, frames, found, annotator, out, config, source=source)


__all__ = ["SELECTIONS", "Journal", "OutputWriter", "Question", "RankedLists", "Session", "SessionConfig", "journal_path",
           "open_session", "read_journal", "resolve_rollouts", "response_seconds_of", "segment_of", "select_pairs",
           "standardized_scores"]
