"""The teacher where online PbRL code plugs one in: imitation's gatherer, B-Pref's ``get_label``.

* :func:`imitation_gatherer` — an ``imitation.algorithms.preference_comparisons.PreferenceGatherer``
  (imitation 1.0): called with a sequence of (fragment 1, fragment 2) ``TrajectoryWithRew``
  pairs, it returns (b,) float32, the preference for fragment 1 (pplkit's label: 1, 0 or 0.5
  for a tie; or P(1 ≻ 2) with ``probabilities=True``, imitation's ``sample=False``). A fragment
  of L actions has L + 1 observations; the segment is the first L (s_t, a_t) and its rewards.
  imitation is imported when the gatherer is built, never by pplkit itself.
* :func:`bpref_get_label` — a callable with B-Pref's ``RewardModel.get_label`` contract:
  ``get_label(sa_t_1, sa_t_2, r_t_1, r_t_2)``, segments (B, L, ds + da) of concatenated
  state and action and rewards (B, L, 1), returns ``(sa_t_1, sa_t_2, r_t_1, r_t_2, labels)``
  with the skipped pairs dropped and ``labels (B', 1)`` int: 1 = the *second* segment is
  preferred, 0 = the first, −1 = equally preferable; every pair skipped → ``(None, None,
  None, None, [])``.

Both take an optional ``behaviour`` policy (:class:`pplkit.record.policies.BehaviourPolicy`,
e.g. ``make_policy("sac", agent)``) whose distribution is read at the segments' states for
``policy-regret`` (:meth:`pplkit.teacher.queries.SegmentPairs.with_behaviour`). Neither library
passes step ids, so the Monte-Carlo draws are keyed by the query's rows, fresh per query.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.record.policies import BehaviourPolicy
from pplkit.teacher.queries import SegmentPairs
from pplkit.teacher.teacher import Teacher, TeacherAnswer

BPREF_SECOND = 1
BPREF_FIRST = 0
BPREF_EQUAL = -1


def _query(pairs: SegmentPairs, behaviour: BehaviourPolicy | None) -> SegmentPairs:
    return pairs.with_behaviour(behaviour) if behaviour is not None else pairs


def fragment_pairs_to_segments(fragment_pairs: Sequence[Any]) -> SegmentPairs:
    """imitation's (fragment 1, fragment 2) pairs as :class:`SegmentPairs` (side 0 = fragment 1)."""
    if len(fragment_pairs) == 0:
        raise PplkitError("no fragment pairs to label", "pass at least one pair")
    lengths = {len(f.acts) for pair in fragment_pairs for f in pair}
    if len(lengths) != 1:
        raise PplkitError(f"fragments of different lengths {sorted(lengths)}", "use one fragment length per query")
    obs, acts, rews = [], [], []
    for pair in fragment_pairs:
        if len(pair) != 2:
            raise PplkitError(f"a fragment pair has {len(pair)} fragments", "pass (fragment 1, fragment 2) pairs")
        for f in pair:
            o = np.asarray(f.obs)
            if o.dtype == object or o.ndim != 2:
                raise PplkitError(f"fragment observations of shape {o.shape} are not flat vectors", "use Box observations")
        obs.append([np.asarray(f.obs, np.float32)[:-1] for f in pair])
        acts.append([np.asarray(f.acts, np.float32).reshape(len(f.acts), -1) for f in pair])
        rews.append([np.asarray(f.rews, np.float32) for f in pair])
    return SegmentPairs(observations=np.asarray(obs), actions=np.asarray(acts), rewards=np.asarray(rews))


@functools.cache
def _gatherer_class() -> type:
    from imitation.algorithms.preference_comparisons import PreferenceGatherer

    class PplkitGatherer(PreferenceGatherer):
        """imitation's ``PreferenceGatherer`` answered by a :class:`pplkit.teacher.Teacher`."""

        def __init__(self, teacher: Teacher, behaviour: BehaviourPolicy | None = None, probabilities: bool = False,
                     custom_logger: Any = None) -> None:
            super().__init__(custom_logger=custom_logger)
            self.teacher = teacher
            self.behaviour = behaviour
            self.probabilities = probabilities
            self.last_answer: TeacherAnswer | None = None

        def __call__(self, fragment_pairs: Sequence[Any]) -> np.ndarray:
            answer = self.teacher.label(_query(fragment_pairs_to_segments(fragment_pairs), self.behaviour))
            self.last_answer = answer
            self.logger.record("pplkit_ties", float(answer.tie.mean()))
            if answer.flip_probability is not None:
                self.logger.record("pplkit_flip_probability", float(np.mean(answer.flip_probability)))
            values = answer.probability if self.probabilities else answer.label
            return np.asarray(values, dtype=np.float32)

    return PplkitGatherer


def imitation_gatherer(teacher: Teacher, behaviour: BehaviourPolicy | None = None, *, probabilities: bool = False,
                       custom_logger: Any = None) -> Any:
    """An imitation ``PreferenceGatherer`` for ``PreferenceComparisons(preference_gatherer=…)``.

    imitation stores one answer per fragment pair, so a teacher that skips pairs is refused.
    Raises :class:`PplkitError` when imitation is not installed.
    """
    if teacher.config.skip_threshold is not None:
        raise PplkitError("imitation's gatherer must answer every pair, but the teacher skips some",
                          "drop skip_threshold for imitation (B-Pref's get_label drops skipped pairs)")
    try:
        cls = _gatherer_class()
    except ImportError as exc:
        raise PplkitError(f"imitation is not installed ({exc})", "pip install --no-deps imitation==1.0.1 tqdm") from exc
    return cls(teacher, behaviour, probabilities, custom_logger)


def bpref_labels(answer: TeacherAnswer) -> np.ndarray:
    """B-Pref's labels of the answered pairs, (B', 1) int64: 1 second preferred, 0 first, −1 equal.

    A tie is −1. Exactly equal label-rule scores outside a tie (pplkit's 0.5) are 0, as B-Pref's
    rational rule ``1 * (S₁ < S₂)`` has them.
    """
    label = answer.label[answer.keep]
    out = np.where(answer.tie[answer.keep], BPREF_EQUAL, np.where(label >= 0.5, BPREF_FIRST, BPREF_SECOND))
    return out.astype(np.int64).reshape(-1, 1)


class BPrefGetLabel:
    """B-Pref's ``get_label`` answered by a :class:`pplkit.teacher.Teacher` (see :func:`bpref_get_label`).

    ``last_answer`` holds the last :class:`TeacherAnswer` (``None`` before the first call).
    """

    def __init__(self, teacher: Teacher, obs_dim: int, behaviour: BehaviourPolicy | None = None) -> None:
        self.teacher = teacher
        self.ds = int(obs_dim)
        self.behaviour = behaviour
        self.last_answer: TeacherAnswer | None = None

    def __call__(self, sa_t_1: np.ndarray, sa_t_2: np.ndarray, r_t_1: np.ndarray, r_t_2: np.ndarray) -> tuple[Any, ...]:
        ds = self.ds
        sa1, sa2 = np.asarray(sa_t_1), np.asarray(sa_t_2)
        if sa1.ndim != 3 or sa1.shape != sa2.shape or not 0 < ds < sa1.shape[2]:
            raise PplkitError(f"segments of shapes {sa1.shape} and {sa2.shape} are not (B, L, {ds} + act_dim)",
                              "pass B-Pref's (batch, segment, state + action) arrays")
        B, L, _ = sa1.shape
        rewards = np.stack([np.asarray(r_t_1, np.float32).reshape(B, L), np.asarray(r_t_2, np.float32).reshape(B, L)], 1)
        pairs = SegmentPairs(observations=np.stack([sa1[..., :ds], sa2[..., :ds]], 1).astype(np.float32),
                             actions=np.stack([sa1[..., ds:], sa2[..., ds:]], 1).astype(np.float32), rewards=rewards)
        answer = self.teacher.label(_query(pairs, self.behaviour))
        self.last_answer = answer
        keep = answer.keep
        if not keep.any():
            return None, None, None, None, []
        return sa_t_1[keep], sa_t_2[keep], r_t_1[keep], r_t_2[keep], bpref_labels(answer)


def bpref_get_label(teacher: Teacher, obs_dim: int, behaviour: BehaviourPolicy | None = None) -> BPrefGetLabel:
    """A callable with B-Pref's ``get_label`` contract (module doc); ``obs_dim`` = B-Pref's ``ds``.

    Assign it over a B-Pref ``RewardModel``'s method (``reward_model.get_label = …``) to make
    pplkit the teacher. ``get_label.last_answer`` holds the last :class:`TeacherAnswer`.
    """
    return BPrefGetLabel(teacher, obs_dim, behaviour)
