"""Ranked lists (LiRE): segments placed one by one into a growing ranked list by binary insertion.

A ranked list is a sequence of *groups*, best first; the segments of a group are equally
good. A list of n segments in groups implies every pair between two groups (the one in the
better group preferred) and every pair inside a group (a tie): n(n − 1)/2 labelled pairs
from about n log₂ n comparisons, which is why a list gives more information per query
than separate pairs (Choi et al., 2024, "Listwise Reward Estimation").

* :func:`implied_pairs` — the (better, worse) pairs of a strict ranking;
* :func:`insert` — binary insertion of one item into a list of groups with a comparison
  function, counting the comparisons;
* :func:`scripted_lists` — ``pplkit label --ranked-lists Q``: Q lists built from segment
  scores with the label model as the comparison (the scripted equivalent of a person);
* :func:`list_pairs` — the pairs the lists imply, as arrays for ``pairs/*``.

The comparison ``compare(x, y)`` returns 1 (x better), 0 (y better) or 0.5 (equally good).
Insertion searches the groups by bisection: equal to a group's representative (its first
segment) joins that group; otherwise the search continues above or below it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from pplkit.errors import PplkitError
from pplkit.label.preferences import LabelModelConfig, sigmoid, solve_temperature

Compare = Callable[[int, int], float]
# Random-stream id of the scripted list comparisons and pair orientation (SeedSequence([seed, 8, list])).
STREAM_RANKED_LISTS = 8


def implied_pairs(ranked: Sequence[int]) -> list[tuple[int, int]]:
    """Every pair of a strict ranking ``ranked`` (best first) as (better, worse): n(n − 1)/2 pairs."""
    items = list(ranked)
    return [(items[i], items[j]) for i in range(len(items)) for j in range(i + 1, len(items))]


def insert(groups: list[list[int]], item: int, compare: Compare) -> int:
    """Place ``item`` into ``groups`` (best first, modified in place) by binary search; return the comparisons made.

    Each step compares ``item`` with the first member of the middle group: better → search
    the groups above, worse → below, equal → join that group. At most ⌈log₂(g + 1)⌉
    comparisons for g groups.
    """
    lo, hi = 0, len(groups)
    made = 0
    while lo < hi:
        mid = (lo + hi) // 2
        outcome = compare(item, groups[mid][0])
        made += 1
        if outcome == 0.5:
            groups[mid].append(item)
            return made
        if outcome > 0.5:
            hi = mid
        else:
            lo = mid + 1
    groups.insert(lo, [item])
    return made


def build_list(items: Iterable[int], compare: Compare) -> tuple[list[list[int]], int]:
    """A ranked list of ``items`` inserted in the given order; (groups best first, comparisons made)."""
    groups: list[list[int]] = []
    made = 0
    for item in items:
        made += insert(groups, int(item), compare)
    return groups, made


@dataclasses.dataclass
class RankedLists:
    """Q ranked lists over segment rows.

    ``groups[q]``: list q as groups of segment rows, best first; ``comparisons (Q,) int64`` the
    comparisons that built each; ``temperature`` the Bradley–Terry τ used (``None`` when
    deterministic).
    """

    groups: list[list[list[int]]]
    comparisons: np.ndarray
    temperature: float | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        """``ranked_lists/*`` of docs/SCHEMA.md: segment, rank (R,); offset, length, comparisons (Q,)."""
        segment, rank, length = [], [], []
        for groups in self.groups:
            n = 0
            for r, group in enumerate(groups):
                segment.extend(group)
                rank.extend([r] * len(group))
                n += len(group)
            length.append(n)
        length_a = np.asarray(length, dtype=np.int32)
        offset = (np.cumsum(length_a, dtype=np.int64) - length_a).astype(np.int64)
        return {"ranked_lists/segment": np.asarray(segment, dtype=np.int64),
                "ranked_lists/rank": np.asarray(rank, dtype=np.int32),
                "ranked_lists/offset": offset, "ranked_lists/length": length_a,
                "ranked_lists/comparisons": np.asarray(self.comparisons, dtype=np.int64)}


def split_into_lists(n_segments: int, n_lists: int) -> list[np.ndarray]:
    """Segment rows 0..K−1 cut into ``n_lists`` runs of (nearly) equal size (segments come in random order)."""
    if n_lists < 1:
        raise PplkitError(f"--ranked-lists {n_lists} must be at least 1", "pass e.g. --ranked-lists 10")
    if n_segments < 2 * n_lists:
        raise PplkitError(f"--ranked-lists {n_lists} needs two segments a list, but there are {n_segments}",
                          f"pass --segments {2 * n_lists} or more, or fewer lists")
    return [np.asarray(part, dtype=np.int64) for part in np.array_split(np.arange(n_segments), n_lists)]


def pair_total(parts: Sequence[np.ndarray]) -> int:
    """Pairs the lists imply: Σ n_q (n_q − 1) / 2."""
    return int(sum(len(p) * (len(p) - 1) // 2 for p in parts))


def scripted_lists(scores: np.ndarray, teacher_scores: np.ndarray, n_lists: int, teacher: LabelModelConfig, seed: int,
                   max_pairs: int) -> RankedLists:
    """``n_lists`` lists of the K segments of ``scores (K,)``, each built by binary insertion.

    The comparison is the label model on the pair: tie when |S_x − S_y| ≤ the tie threshold
    (raw scores), else ``deterministic`` prefers the larger ``teacher_scores`` (the myopic ones
    with ``--myopic-gamma``), ``bradley-terry`` draws x ≻ y with probability σ(ΔS/τ) (β given:
    σ(β ΔS)), and a mistake flips the answer with probability ε. Each comparison is a fresh
    draw of the seeded stream ``[seed, 8, q]`` of list q. ``--bt-flip-rate`` solves τ over the
    consecutive segment pairs (0, 1), (2, 3), … of each list. Refuses ``--skip-threshold``
    (a list has no skipped queries) and more than ``max_pairs`` implied pairs.
    """
    if teacher.skip_threshold is not None:
        raise PplkitError("--skip-threshold does not apply to --ranked-lists (every segment is placed in a list)",
                          "drop --skip-threshold")
    s = np.asarray(scores, dtype=np.float64)
    t = np.asarray(teacher_scores, dtype=np.float64)
    parts = split_into_lists(len(s), n_lists)
    total = pair_total(parts)
    if total > max_pairs:
        raise PplkitError(f"--ranked-lists {n_lists} over {len(s)} segments implies {total:,} pairs (limit {max_pairs:,})",
                          "pass more lists (shorter lists) or fewer --segments")
    tau = None
    if teacher.model == "bradley-terry":
        tau = teacher.fixed_temperature()
        if tau is None:
            assert teacher.bt_flip_rate is not None
            d = np.concatenate([t[p[1::2]] - t[p[0:len(p) - 1:2]] for p in parts])
            d = d[np.abs(d) > teacher.tie_threshold]
            tau = solve_temperature(np.abs(d), teacher.bt_flip_rate)
    groups, comparisons = [], []
    for q, part in enumerate(parts):
        rng = np.random.default_rng(np.random.SeedSequence([seed, STREAM_RANKED_LISTS, q]))

        def compare(x: int, y: int, rng: np.random.Generator = rng) -> float:
            u_sample, u_mistake = rng.random(2)
            if abs(s[x] - s[y]) <= teacher.tie_threshold:
                return 0.5
            delta = t[x] - t[y]
            if teacher.model == "deterministic":
                outcome = 1.0 if delta > 0 else (0.0 if delta < 0 else 0.5)
            else:
                p = float(sigmoid(teacher.beta * delta) if teacher.beta is not None else sigmoid(delta / tau))
                outcome = 1.0 if u_sample < p else 0.0
            if outcome != 0.5 and u_mistake < teacher.mistake_rate:
                outcome = 1.0 - outcome
            return outcome

        g, made = build_list(part, compare)
        groups.append(g)
        comparisons.append(made)
    return RankedLists(groups, np.asarray(comparisons, dtype=np.int64), tau)


def list_pairs(lists: RankedLists, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs the lists imply: ``a``, ``b (M,) int64`` segment rows and ``label (M,) float32``.

    Between groups the better segment is preferred (label 1 when it is ``a``), inside a group a
    tie (0.5). Which segment is ``a`` is a seeded coin per pair (stream ``[seed, 8, Q]``), so
    labels are balanced between 1 and 0 as in scripted pairs.
    """
    his, los, ties = [], [], []
    for groups in lists.groups:
        flat = np.asarray([x for g in groups for x in g], dtype=np.int64)
        rank = np.asarray([r for r, g in enumerate(groups) for _ in g], dtype=np.int64)
        i, j = np.triu_indices(len(flat), k=1)  # i before j in the list: i is better or equal
        his.append(flat[i])
        los.append(flat[j])
        ties.append(rank[i] == rank[j])
    hi = np.concatenate(his) if his else np.zeros(0, np.int64)
    lo = np.concatenate(los) if los else np.zeros(0, np.int64)
    tied = np.concatenate(ties) if ties else np.zeros(0, bool)
    rng = np.random.default_rng(np.random.SeedSequence([seed, STREAM_RANKED_LISTS, len(lists.groups)]))
    swap = rng.random(len(hi)) < 0.5
    a = np.where(swap, lo, hi)
    b = np.where(swap, hi, lo)
    label = np.where(tied, 0.5, np.where(swap, 0.0, 1.0)).astype(np.float32)
    return a, b, label


def expected_comparisons(n: int) -> float:
    """Σ_{k=1}^{n−1} ⌈log₂(k + 1)⌉: the most comparisons binary insertion of n distinct items takes."""
    return float(sum(math.ceil(math.log2(k + 1)) for k in range(1, n)))




def list_labels(lists: RankedLists, scores: np.ndarray, teacher_scores: np.ndarray, teacher: LabelModelConfig,
                seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``a``, ``b``, ``probability (M,) float64`` and ``label (M,) float32`` of the pairs the lists imply.

    ``probability`` is P(a ≻ b) under the label model for that pair's scores, as for scripted
    pairs (ΔS of ``teacher_scores``): 1 / 0 / ½ by the sign of ΔS for ``deterministic``, σ(ΔS/τ)
    for ``bradley-terry``, then mistakes (1 − ε) P + ε (1 − P); ½ for a tie in the list. Without
    mistakes and ties a deterministic list's label equals its probability.
    """
    a, b, label = list_pairs(lists, seed)
    t = np.asarray(teacher_scores, dtype=np.float64)
    delta = t[a] - t[b]
    if teacher.model == "deterministic":
        p = (delta > 0).astype(np.float64) + 0.5 * (delta == 0)
    else:
        p = sigmoid(teacher.beta * delta) if teacher.beta is not None else sigmoid(delta / lists.temperature)
    eps = teacher.mistake_rate
    probability = np.where(label == 0.5, 0.5, (1.0 - eps) * p + eps * (1.0 - p))
    return a, b, probability, label


__all__ = ["RankedLists", "build_list", "expected_comparisons", "implied_pairs", "insert", "list_labels", "list_pairs", "pair_total",
           "scripted_lists", "split_into_lists"]
