"""``pplkit aggregate``: several annotators' human-labels files → one file with one labelled row per pair.

Answers are grouped by pair, whatever side each annotator saw a segment on: the pair's
orientation is that of its first answer, and an answer given the other way round has its
choice mirrored (a ↔ b). "Can't tell" answers are no votes. Per pair, with votes n_a, n_b,
n_eq (n = their sum):

* ``majority`` — the plurality of a / b / equal; a tie for the most votes → equal (0.5);
  ``probability`` = P̂(a ≻ b) = (n_a + n_eq / 2) / n.
* ``dawid-skene`` — Dawid & Skene's (1979) EM with two classes (a better, b better) and a
  2×3 confusion matrix per annotator over the answers (a, b, equal): the posterior
  P(a ≻ b | answers) is ``probability``; the label is 1 / 0 where it is above / below 0.5,
  else 0.5. Initialised from the majority's P̂, add-0.5 smoothing, 100 iterations at most.

Every answer is kept in ``answers/*`` (``answers/pair`` = the row of its pair); pairs with
only "can't tell" answers have no row.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pplkit.errors import PplkitError
from pplkit.human.answers import Answer, Segment, answers_of_labels, write_human_labels
from pplkit.storage.labels import Labels, read_labels
from pplkit.storage.paths import refuse_overlap

METHODS = ("majority", "dawid-skene")
VOTES = ("a", "b", "equal")
MIRROR = {"a": "b", "b": "a", "equal": "equal", "unsure": "unsure"}


@dataclasses.dataclass
class PairVotes:
    """The votes on one pair (a, b): ``counts`` of a / b / equal, and each vote with its annotator."""

    a: Segment
    b: Segment
    votes: list[tuple[str, str]]  # (annotator, choice in a/b/equal), oriented as (a, b)

    def counts(self) -> dict[str, int]:
        return {c: sum(1 for _, v in self.votes if v == c) for c in VOTES}


@dataclasses.dataclass
class AggregateResult:
    """What :func:`aggregate_files` wrote."""

    out: Path
    annotators: list[str]
    n_answers: int
    n_pairs: int
    counts: dict[str, int]


def group_votes(answers: Sequence[Answer]) -> list[PairVotes]:
    """The votes of ``answers`` per pair (first-seen order; "can't tell" is no vote)."""
    groups: dict[frozenset[Segment], PairVotes] = {}
    for ans in answers:
        key = frozenset((ans.a, ans.b))
        pv = groups.setdefault(key, PairVotes(ans.a, ans.b, []))
        if ans.choice == "unsure":
            continue
        choice = ans.choice if ans.a == pv.a else MIRROR[ans.choice]
        pv.votes.append((ans.annotator, choice))
    return [pv for pv in groups.values() if pv.votes]


def majority(pairs: Sequence[PairVotes]) -> tuple[np.ndarray, np.ndarray]:
    """Labels (1 / 0 / 0.5) and P̂(a ≻ b) of each pair by plurality vote."""
    label, prob = np.zeros(len(pairs), np.float32), np.zeros(len(pairs))
    for i, pv in enumerate(pairs):
        c = pv.counts()
        top = max(c.values())
        winners = [k for k in VOTES if c[k] == top]
        label[i] = {"a": 1.0, "b": 0.0, "equal": 0.5}[winners[0]] if len(winners) == 1 else 0.5
        prob[i] = (c["a"] + 0.5 * c["equal"]) / sum(c.values())
    return label, prob


def dawid_skene(pairs: Sequence[PairVotes], iterations: int = 100, tol: float = 1e-9) -> np.ndarray:
    """Posterior P(a ≻ b) of each pair under Dawid–Skene with classes {a better, b better}."""
    annotators = sorted({who for pv in pairs for who, _ in pv.votes})
    col = {c: j for j, c in enumerate(VOTES)}
    ann = {a: j for j, a in enumerate(annotators)}
    # votes as (pair, annotator, answer) rows
    rows = np.array([(i, ann[who], col[v]) for i, pv in enumerate(pairs) for who, v in pv.votes], dtype=np.int64)
    _, p_hat = majority(pairs)
    t = np.stack([p_hat, 1.0 - p_hat], axis=1)  # (M, 2): P(class k) per pair, k = 0 (a better), 1 (b better)
    for _ in range(iterations):
        conf = np.full((len(annotators), 2, 3), 0.5)  # add-0.5 smoothing
        # why the ignore below: numpy stub takes no slice inside an index tuple
        np.add.at(conf, (rows[:, 1], slice(None), rows[:, 2]), t[rows[:, 0]])  # type: ignore[arg-type]
        conf /= conf.sum(axis=2, keepdims=True)
        prior = (t.sum(axis=0) + 0.5) / (len(pairs) + 1.0)
        log_t = np.tile(np.log(prior), (len(pairs), 1))
        np.add.at(log_t, rows[:, 0], np.log(conf[rows[:, 1], :, rows[:, 2]]))
        new = np.exp(log_t - log_t.max(axis=1, keepdims=True))
        new /= new.sum(axis=1, keepdims=True)
        done = np.max(np.abs(new - t)) < tol
        t = new
        if done:
            break
    return t[:, 0]


def _merged_scores(labels: Sequence[Labels]) -> Labels:
    """One labels object holding every segment of ``labels`` with the score models all of them have."""
    first = labels[0]
    models = set(first.scores)
    for lb in labels[1:]:
        models &= set(lb.scores)
    if first.label_score not in models:
        raise PplkitError("the files' scores do not share their label score model",
                          "aggregate files made from the same labels file")
    seen: dict[tuple[int, int, int], tuple[int, int]] = {}
    for f, lb in enumerate(labels):
        for i, key in enumerate(zip(lb.segment_episode.tolist(), lb.segment_start.tolist(), lb.segment_length.tolist())):
            seen.setdefault(key, (f, i))
    keys = list(seen)
    scores = {m: np.array([labels[f].scores[m][i] for f, i in seen.values()], dtype=np.float64) for m in sorted(models)}
    return dataclasses.replace(
        first, segment_episode=np.array([k[0] for k in keys], np.int32), segment_start=np.array([k[1] for k in keys], np.int32),
        segment_length=np.array([k[2] for k in keys], np.int32), scores=scores, scores_stderr={})


def aggregate_files(paths: Sequence[Path], out: Path, *, method: str = "majority") -> AggregateResult:
    """Read the human-labels ``paths`` (of one rollouts file), aggregate per pair, write ``out``."""
    if method not in METHODS:
        raise PplkitError(f"unknown aggregation {method!r}", f"use one of {', '.join(METHODS)}")
    if not paths:
        raise PplkitError("no files to aggregate", "pass one or more human-labels files")
    labels = [read_labels(p) for p in paths]
    answers: list[Answer] = []
    for p, lb in zip(paths, labels):
        answers += answers_of_labels(lb, p)
    shas = {str((lb.provenance.get("rollouts") or {}).get("content_sha256", "")) for lb in labels}
    if len(shas) > 1:
        raise PplkitError(f"the files refer to {len(shas)} different rollouts files", "aggregate answers about one rollouts file")
    rollouts = Path(str(labels[0].provenance["rollouts"]["path"]))
    pairs = group_votes(answers)
    if not pairs:
        raise PplkitError("every answer is \"can't tell\": there is no vote to aggregate")
    label, prob = majority(pairs)
    if method == "dawid-skene":
        prob = dawid_skene(pairs)
        label = np.where(prob > 0.5, 1.0, np.where(prob < 0.5, 0.0, 0.5)).astype(np.float32)
    rows = [(pv.a, pv.b, float(v)) for pv, v in zip(pairs, label)]
    provenance = {"aggregate": {"method": method, "files": [{"path": str(p), "content_sha256": str(lb.attrs.get("content_sha256", ""))}
                                                            for p, lb in zip(paths, labels)],
                                "probability": "vote share (a + equal/2) / votes" if method == "majority"
                                else "Dawid-Skene posterior P(a better)"}}
    refuse_overlap({"--out": out}, {"the human-labels files": list(paths), "the rollouts file": rollouts})
    write_human_labels(out, rollouts, answers, provenance=provenance, scores_from=_merged_scores(labels), pairs=rows,
                       probability=prob)
    counts = {"a": int(np.sum(label == 1.0)), "b": int(np.sum(label == 0.0)), "equal": int(np.sum(label == 0.5))}
    return AggregateResult(Path(out), sorted({a.annotator for a in answers}), len(answers), len(rows), counts)


__all__ = ["METHODS", "AggregateResult", "PairVotes", "aggregate_files", "dawid_skene", "group_votes", "majority"]
