"""The human-labels file: people's answers to pairs of segments, as a standard pplkit labels file.

A human-labels file is a ``labels`` file (docs/SCHEMA.md) with the root attribute
``label_source = "human"`` and one extra group, ``answers/*``, with one row per answer:

* ``answers/segment_a``, ``answers/segment_b (N,) int64`` rows of ``segments/*`` shown as a / b;
* ``answers/choice (N,) str`` one of :data:`CHOICES`;
* ``answers/annotator``, ``answers/pair_key``, ``answers/source (N,) str``;
* ``answers/wall_time (N,) float64`` unix seconds (UTC), ``answers/response_seconds (N,)
  float64`` seconds from the pair on screen to the answer (NaN where unknown);
* ``answers/pair (N,) int64`` the row of ``pairs/*`` the answer made, ``-1`` for ``unsure``.

``pairs/*`` hold one row per answer that is not ``unsure`` (label 1 / 0 / 0.5 for ``a`` /
``b`` / ``equal``; ``probability`` = the label), so every consumer of labels files reads
people's labels as it reads scripted ones. The scores are the source labels file's score
models for the same segments (``scores_from``) or, without one, ``reward`` (the discounted
partial return Σ_t γ^t r_t) computed from the rollouts: that is the file's ``label_score``,
as it must name a stored score. Optional ``ranked_lists/*`` hold LiRE's ranked lists.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pplkit._version import __version__
from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.labels import ANSWER_ARRAYS, Labels, read_labels, write_labels
from pplkit.storage.rollouts import read_rollouts

CHOICES = ("a", "b", "equal", "unsure")
# pplkit's label convention: 1 = a preferred, 0 = b preferred, 0.5 = tie ("unsure" makes no label)
LABEL_OF_CHOICE = {"a": 1.0, "b": 0.0, "equal": 0.5}
SOURCES = ("human", "import:pt", "import:uni-rlhf", "import:csv", "ranked-list")
LABEL_SOURCE = "human"
DEFAULT_GAMMA = 0.99


@dataclasses.dataclass(frozen=True)
class Segment:
    """A clip of the rollouts file: ``length`` steps of episode ``episode`` from timestep ``start``."""

    episode: int  # row of episodes/*
    start: int  # first step within the episode
    length: int  # steps

    @property
    def key(self) -> str:
        """``"episode:start:length"``."""
        return f"{self.episode}:{self.start}:{self.length}"

    @classmethod
    def from_key(cls, key: str) -> Segment:
        """Inverse of :attr:`key`."""
        try:
            episode, start, length = (int(x) for x in key.split(":"))
        except ValueError as exc:
            raise PplkitError(f"segment key {key!r} is not 'episode:start:length'") from exc
        return cls(episode, start, length)


def pair_key(a: Segment, b: Segment) -> str:
    """The stable key of the pair (a, b): ``"episode:start:length|episode:start:length"``."""
    return f"{a.key}|{b.key}"


@dataclasses.dataclass(frozen=True)
class Answer:
    """One person's answer to one pair: which segment is better, who said so, when and how fast."""

    a: Segment
    b: Segment
    choice: str  # "a" (a better), "b", "equal", "unsure" (can't tell)
    annotator: str
    wall_time: float  # unix seconds (UTC) when answered; NaN if unknown (imports)
    response_seconds: float  # time from the pair being on screen to the answer; NaN if unknown
    pair_key: str  # stable key of the pair (pair_key(a, b), or the source labels file's pair row)
    source: str = "human"  # "human" (app), "import:pt", "import:uni-rlhf", "import:csv", "ranked-list"

    def to_json(self) -> dict[str, Any]:
        """A JSON object of the answer (NaN as ``null``): one line of the annotation journal."""
        d = dataclasses.asdict(self)
        d["a"], d["b"] = self.a.key, self.b.key
        for k in ("wall_time", "response_seconds"):
            d[k] = None if not math.isfinite(d[k]) else d[k]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Answer:
        """Inverse of :meth:`to_json`; raises :class:`PplkitError` for a malformed object."""
        try:
            answer = cls(Segment.from_key(str(d["a"])), Segment.from_key(str(d["b"])), str(d["choice"]), str(d["annotator"]),
                         float("nan") if d.get("wall_time") is None else float(d["wall_time"]),
                         float("nan") if d.get("response_seconds") is None else float(d["response_seconds"]),
                         str(d["pair_key"]), str(d.get("source", "human")))
        except (KeyError, TypeError, ValueError) as exc:
            raise PplkitError(f"malformed answer {d!r} ({exc})") from exc
        check_answer(answer)
        return answer


def check_answer(answer: Answer) -> None:
    """Raise :class:`PplkitError` for an unknown choice or a segment of no length."""
    if answer.choice not in CHOICES:
        raise PplkitError(f"unknown choice {answer.choice!r} for pair {answer.pair_key!r}", f"use one of {', '.join(CHOICES)}")
    for seg in (answer.a, answer.b):
        if seg.length < 1 or seg.start < 0 or seg.episode < 0:
            raise PplkitError(f"segment {seg.key} of pair {answer.pair_key!r} is not a clip of steps",
                              "episode and start are rows from 0, length at least 1")


def _segment_table(answers: Sequence[Answer]) -> tuple[list[Segment], np.ndarray, np.ndarray]:
    """Distinct segments in first-seen order and each answer's rows of them (a, b)."""
    rows: dict[Segment, int] = {}
    for ans in answers:
        for seg in (ans.a, ans.b):
            rows.setdefault(seg, len(rows))
    seg_a = np.array([rows[x.a] for x in answers], dtype=np.int64)
    seg_b = np.array([rows[x.b] for x in answers], dtype=np.int64)
    return list(rows), seg_a, seg_b


def _check_inside(segments: list[Segment], episode_length: np.ndarray, rollouts: Path) -> None:
    E = len(episode_length)
    for seg in segments:
        if not 0 <= seg.episode < E:
            raise PplkitError(f"segment {seg.key}: episode {seg.episode} is not in {rollouts} ({E} episodes)",
                              "the labels refer to another rollouts file")
        if seg.start + seg.length > int(episode_length[seg.episode]):
            raise PplkitError(f"segment {seg.key}: steps {seg.start}..{seg.start + seg.length - 1} run past the end of "
                              f"episode {seg.episode} ({int(episode_length[seg.episode])} steps) of {rollouts}",
                              "the labels refer to another rollouts file or use another segment length")


def reward_scores(rewards: Any, step_index: np.ndarray, length: int, gamma: float = DEFAULT_GAMMA) -> np.ndarray:
    """``reward`` score of segments: S = Σ_{t<L} γ^t r_{step_index + t}; ``(K,) float64``.

    ``rewards (T,)`` may be an on-disk view: only the covered rows are read (sorted, once).
    """
    rows = np.asarray(step_index, dtype=np.int64)[:, None] + np.arange(length)
    needed = np.unique(rows)
    values = np.asarray(rewards[needed], dtype=np.float64) if needed.size else np.zeros(0)
    r = values[np.searchsorted(needed, rows)]
    return (r * gamma ** np.arange(length)).sum(axis=1)


def _scores_from_labels(source: Labels, segments: list[Segment]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Each score model (and standard error) of ``source`` at ``segments``; raises if one is not there."""
    index = {(int(e), int(s), int(n)): i for i, (e, s, n) in
             enumerate(zip(source.segment_episode, source.segment_start, source.segment_length))}
    missing = [seg.key for seg in segments if (seg.episode, seg.start, seg.length) not in index]
    if missing:
        raise PplkitError(f"segment {missing[0]} (and {len(missing) - 1} more) is not a segment of the source labels",
                          "answer pairs of that labels file, or write without scores_from")
    rows = np.array([index[(seg.episode, seg.start, seg.length)] for seg in segments], dtype=np.int64)
    scores = {k: np.asarray(v, dtype=np.float64)[rows] for k, v in source.scores.items()}
    stderr = {k: np.asarray(v, dtype=np.float64)[rows] for k, v in source.scores_stderr.items()}
    return scores, stderr


def answer_arrays(answers: Sequence[Answer], seg_a: np.ndarray, seg_b: np.ndarray, pair_row: np.ndarray) -> dict[str, np.ndarray]:
    """The ``answers/*`` arrays of ``answers`` (segment rows and pair rows given)."""
    return {
        "answers/segment_a": seg_a,
        "answers/segment_b": seg_b,
        "answers/choice": np.array([x.choice for x in answers], dtype=object),
        "answers/annotator": np.array([x.annotator for x in answers], dtype=object),
        "answers/wall_time": np.array([x.wall_time for x in answers], dtype=np.float64),
        "answers/response_seconds": np.array([x.response_seconds for x in answers], dtype=np.float64),
        "answers/pair_key": np.array([x.pair_key for x in answers], dtype=object),
        "answers/source": np.array([x.source for x in answers], dtype=object),
        "answers/pair": pair_row,
    }


def ranked_list_arrays(lists: Sequence[Sequence[Sequence[Segment]]], segments: list[Segment],
                       comparisons: Sequence[int] | None = None) -> dict[str, np.ndarray]:
    """``ranked_lists/*`` of ``lists`` (each a list of groups, best first; a group's segments equally good).

    ``comparisons``: the questions that built each list (``ranked_lists/comparisons``), where known.
    """
    rows = {seg: i for i, seg in enumerate(segments)}
    flat = [rows[s] for lst in lists for group in lst for s in group]
    rank = [r for lst in lists for r, group in enumerate(lst) for _ in group]
    length = np.array([sum(len(g) for g in lst) for lst in lists], dtype=np.int32)
    offset = (np.cumsum(length, dtype=np.int64) - length).astype(np.int64)
    arrays: dict[str, np.ndarray] = {"ranked_lists/segment": np.array(flat, dtype=np.int64),
                                     "ranked_lists/rank": np.array(rank, dtype=np.int32),
                                     "ranked_lists/offset": offset, "ranked_lists/length": length}
    if comparisons is not None:
        if len(comparisons) != len(lists):
            raise ValueError(f"{len(comparisons)} comparison counts for {len(lists)} ranked lists")
        arrays["ranked_lists/comparisons"] = np.asarray(comparisons, dtype=np.int64)
    return arrays


def build_human_labels(rollouts: Path, answers: Sequence[Answer], *, provenance: dict[str, Any],
                       scores_from: Labels | None = None, gamma: float = DEFAULT_GAMMA,
                       ranked_lists: Sequence[Sequence[Sequence[Segment]]] = (),
                       pairs: Sequence[tuple[Segment, Segment, float]] | None = None,
                       probability: np.ndarray | None = None, list_comparisons: Sequence[int] | None = None) -> Labels:
    """The :class:`Labels` of :func:`write_human_labels` (nothing written).

    ``ranked_lists``: lists of groups of segments, best first (a group: equally good), and
    ``list_comparisons`` the questions that built each.
    ``pairs``: instead of one ``pairs/*`` row per answer that is not ``unsure``, these rows
    ``(a, b, label)`` (an aggregate's, a ranked list's implied pairs); ``answers/pair`` then
    points at the row of the answer's pair (either orientation), else ``-1``; ``probability``:
    their P(a ≻ b) (default: the label).
    """
    rollouts = Path(rollouts)
    if not answers and not pairs:
        raise PplkitError("there are no answers to write", "answer at least one pair")
    for ans in answers:
        check_answer(ans)
    all_answers = list(answers)
    segments, seg_a, seg_b = _segment_table(all_answers + [Answer(a, b, "equal", "", math.nan, math.nan, "") for a, b, _ in
                                                           (pairs or ())])
    seg_a, seg_b = seg_a[:len(all_answers)], seg_b[:len(all_answers)]
    lengths = {seg.length for seg in segments}
    if len(lengths) > 1:
        raise PplkitError(f"the answered segments have different lengths {sorted(lengths)}",
                          "a labels file holds segments of one length: write one file per length")
    length = lengths.pop()
    r = read_rollouts(rollouts, lazy=True)
    try:
        _check_inside(segments, np.asarray(r.episode_length), rollouts)
        episode = np.array([s.episode for s in segments], dtype=np.int32)
        start = np.array([s.start for s in segments], dtype=np.int32)
        step_index = np.asarray(r.episode_offset, dtype=np.int64)[episode] + start
        if scores_from is not None:
            scores, stderr = _scores_from_labels(scores_from, segments)
            label_score = scores_from.label_score
            score_note = {"models": sorted(scores), "label_score": label_score,
                          "source": "copied from the labels file the pairs came from",
                          "labels": scores_from.provenance.get("scores", {})}
        else:
            scores = {"reward": reward_scores(r.rewards, step_index, length, gamma)}
            stderr = {}
            label_score = "reward"
            score_note = {"models": ["reward"], "label_score": "reward", "gamma": gamma,
                          "source": "reward (discounted partial return) computed from the rollouts"}
        rollouts_entry = {"path": str(rollouts), "content_sha256": str(r.attrs.get("content_sha256", "")),
                          "env_id": r.env.env_id, "n_steps": r.n_steps, "n_episodes": r.n_episodes}
        policies = list(r.policies)
        segment_policy = np.asarray(r.episode_policy, dtype=np.int32)[episode]
    finally:
        r.close()

    if pairs is None:
        keep = np.array([x.choice != "unsure" for x in all_answers], dtype=bool)
        pair_a, pair_b = seg_a[keep], seg_b[keep]
        label = np.array([LABEL_OF_CHOICE[x.choice] for x in all_answers if x.choice != "unsure"], dtype=np.float32)
        pair_row = np.where(keep, np.cumsum(keep) - 1, -1).astype(np.int64)
    else:
        rows = {seg: i for i, seg in enumerate(segments)}
        pair_a = np.array([rows[a] for a, _, _ in pairs], dtype=np.int64)
        pair_b = np.array([rows[b] for _, b, _ in pairs], dtype=np.int64)
        label = np.array([v for _, _, v in pairs], dtype=np.float32)
        where = {(int(x), int(y)): i for i, (x, y) in enumerate(zip(pair_a, pair_b))}
        pair_row = np.array([where.get((int(x), int(y)), where.get((int(y), int(x)), -1)) if ans.choice != "unsure" else -1
                             for x, y, ans in zip(seg_a, seg_b, all_answers)], dtype=np.int64)
    if np.any(pair_a == pair_b):
        raise PplkitError("an answer compares a segment with itself", "pairs need two different segments")
    s = scores[label_score]
    choices = [x.choice for x in all_answers]
    human = answer_arrays(all_answers, seg_a, seg_b, pair_row)
    if ranked_lists:
        human.update(ranked_list_arrays(ranked_lists, segments, list_comparisons))
    record = {
        "pplkit_version": __version__,
        "rollouts": rollouts_entry,
        "oracle": None,
        "segments": {"count": len(segments), "length": length, "sampling": "the segments people answered about"},
        "scores": score_note,
        "label": {"model": "human", "convention": "1 = a preferred, 0 = b preferred, 0.5 = equal; probability = label",
                  "unsure": "kept in answers/* only (answers/pair = -1)"},
        "human": {"answers": len(all_answers), "annotators": sorted({x.annotator for x in all_answers}),
                  "sources": sorted({x.source for x in all_answers}),
                  "choices": {c: choices.count(c) for c in CHOICES}, "ranked_lists": len(ranked_lists)},
    }
    record.update({k: v for k, v in provenance.items() if k != "rollouts"})
    return Labels(
        segment_episode=episode, segment_start=start, segment_length=np.full(len(segments), length, dtype=np.int32),
        segment_step_index=step_index, segment_policy=segment_policy, scores=scores, scores_stderr=stderr,
        pair_a=pair_a, pair_b=pair_b, score_a=s[pair_a], score_b=s[pair_b],
        probability=label.astype(np.float64) if probability is None else np.asarray(probability, dtype=np.float64),
        label=label, policies=policies, label_score=label_score, length=length, provenance=record,
        attrs={"label_source": LABEL_SOURCE}, human=human,
    )


def write_human_labels(out: Path, rollouts: Path, answers: Sequence[Answer], *, provenance: dict[str, Any],
                       scores_from: Labels | None = None, gamma: float = DEFAULT_GAMMA,
                       ranked_lists: Sequence[Sequence[Sequence[Segment]]] = (),
                       pairs: Sequence[tuple[Segment, Segment, float]] | None = None,
                       probability: np.ndarray | None = None, list_comparisons: Sequence[int] | None = None,
                       command: str | None = None) -> None:
    """Write ``answers`` (about clips of ``rollouts``) to the human-labels file ``out``, atomically.

    A standard labels file (see the module docstring); ``provenance`` is merged into the
    file's provenance (its ``rollouts`` entry is the writer's: path and content checksum).
    Raises :class:`PplkitError` for segments outside the rollouts, mixed segment lengths,
    unknown choices. ``scores_from``/``ranked_lists``/``pairs``/``probability``: see :func:`build_human_labels`.
    """
    labels = build_human_labels(rollouts, answers, provenance=provenance, scores_from=scores_from, gamma=gamma,
                                ranked_lists=ranked_lists, pairs=pairs, probability=probability,
                                list_comparisons=list_comparisons)
    write_labels(out, labels, command=command)


def answers_of_labels(labels: Labels, path: Path | str = "<memory>") -> list[Answer]:
    """The answers of a labels object holding ``answers/*``; raises :class:`DatasetFileError` if it has none."""
    h = labels.human
    if "answers/choice" not in h:
        raise DatasetFileError(f"{path} holds no human answers (no answers/* arrays)",
                               "pass a file written by pplkit annotate, pplkit import-labels or pplkit aggregate")
    missing = [n for n in ANSWER_ARRAYS if n not in h]
    if missing:
        raise DatasetFileError(f"{path} lacks {missing[0]}", "the file is damaged; run pplkit validate")
    segs = [Segment(int(e), int(s), int(n)) for e, s, n in
            zip(labels.segment_episode, labels.segment_start, labels.segment_length)]
    out = []
    for i in range(len(h["answers/choice"])):
        out.append(Answer(segs[int(h["answers/segment_a"][i])], segs[int(h["answers/segment_b"][i])],
                          str(h["answers/choice"][i]), str(h["answers/annotator"][i]), float(h["answers/wall_time"][i]),
                          float(h["answers/response_seconds"][i]), str(h["answers/pair_key"][i]),
                          str(h["answers/source"][i])))
    return out


def ranked_lists_of_labels(labels: Labels) -> list[list[list[Segment]]]:
    """The ranked lists of a labels object as groups of segments, best first; ``[]`` where it has none."""
    h = labels.human
    if "ranked_lists/segment" not in h:
        return []
    segs = [Segment(int(e), int(s), int(n)) for e, s, n in
            zip(labels.segment_episode, labels.segment_start, labels.segment_length)]
    rows = np.asarray(h["ranked_lists/segment"], dtype=np.int64)
    rank = np.asarray(h.get("ranked_lists/rank", np.arange(len(rows))), dtype=np.int64)
    out: list[list[list[Segment]]] = []
    for o, n in zip(h["ranked_lists/offset"], h["ranked_lists/length"]):
        groups: list[list[Segment]] = []
        last = None
        for i in range(int(o), int(o) + int(n)):
            if last is None or rank[i] != last:
                groups.append([])
                last = rank[i]
            groups[-1].append(segs[int(rows[i])])
        out.append(groups)
    return out


def read_human_labels(path: Path) -> tuple[list[Answer], dict[str, Any]]:
    """The answers of a human-labels file and its root metadata.

    The metadata holds every root attribute (``label_source``, ``label_score`` …) with
    ``provenance`` parsed (a dict), plus ``ranked_lists`` (each list: groups of :class:`Segment`,
    best first). Raises :class:`DatasetFileError` for a file that is not one.
    """
    labels = read_labels(path)
    answers = answers_of_labels(labels, path)
    meta = {k: v for k, v in labels.attrs.items()}
    meta["provenance"] = labels.provenance
    meta["ranked_lists"] = ranked_lists_of_labels(labels)
    return answers, meta


def dumps_answer(answer: Answer) -> str:
    """One JSON line of the annotation journal."""
    return json.dumps(answer.to_json(), sort_keys=True, allow_nan=False)


__all__ = ["CHOICES", "LABEL_OF_CHOICE", "LABEL_SOURCE", "SOURCES", "Answer", "Segment", "answers_of_labels",
           "build_human_labels", "check_answer", "dumps_answer", "pair_key", "ranked_lists_of_labels",
           "read_human_labels", "reward_scores", "write_human_labels"]
