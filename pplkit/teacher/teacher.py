"""The online teacher: ``pplkit label``'s score and label models answering queries as they come.

:class:`Teacher` holds an oracle (loaded like ``pplkit label --oracle``: :func:`load_teacher`)
and a :class:`pplkit.label.config.LabelConfig` — the very options of ``pplkit label``: score
models, label model, Bradley-Terry temperature, ties, mistakes, skip, myopia, policy labels,
critic settings. :meth:`Teacher.label` lays a query out as in-memory rollouts
(:meth:`pplkit.teacher.queries.SegmentPairs.as_rollouts`) and runs
:func:`pplkit.label.labeller.label_segments`, the code path of ``pplkit label`` itself, so a
segment pair gets the numbers it would get offline (tests/test_teacher.py labels the same
segments both ways).

The options that sample segments (``segments``, ``segment_length``, ``pairing``,
``policies``) and the file options (``compression``) have no use here: the query is the pairs.

Seeds: query n of a teacher (n = 0, 1, …) runs under seed s_n, the first word of
``SeedSequence([config.seed, 7, n])``, unless :meth:`Teacher.label` is given ``seed``; inside
a query every draw uses pplkit label's streams under s_n. So two teachers of one config answer
one sequence of queries identically, and successive queries draw independently.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, overload

import numpy as np

from pplkit.envs import EnvDescription
from pplkit.errors import PplkitError
from pplkit.label.config import LabelConfig
from pplkit.label.labeller import LabelledPairs, label_segments
from pplkit.label.oracle_input import OracleLike, load_label_oracle, require_oracle
from pplkit.label.step_estimates import PassStats
from pplkit.storage.labels import PolicyLabels
from pplkit.teacher.queries import SegmentPairs

STREAM_QUERIES = 7
ORACLE_HINT = "pass an oracle, or use scores=('reward',)"


@dataclasses.dataclass
class TeacherAnswer:
    """The teacher's answer to M query pairs (a = side 0, b = side 1).

    Attributes:
        keep: (M,) bool, pairs answered (``False``: skipped by ``skip_threshold``).
        label: (M,) float32, 1 = a preferred, 0 = b preferred, 0.5 = tie; NaN where skipped.
        probability: (M,) float64, P(a ≻ b) of the label model (after mistakes); NaN where skipped.
        tie: (M,) bool, |ΔS| ≤ ``tie_threshold``.
        mistake: (M,) bool, labels flipped by ``mistake_rate``.
        score: (M, 2) float64, the label score of a and b (before myopic weighting).
        scores: every score model's (M, 2) values (and ``<label score>-myopic``).
        stderr: (M, 2) Monte-Carlo standard error of each segment's score, per model that has one.
        difference_stderr: (M,) sd of the label score's S_a − S_b (NaN where skipped); ``None``
            without Monte-Carlo noise (``reward``).
        flip_probability: (M,) Φ(−|ΔS| / sd), the chance the estimate ranks the pair against
            the exact score (NaN where skipped); ``None`` without Monte-Carlo noise.
        temperature: τ of Bradley-Terry (``None`` for ``deterministic``).
        seed: the seed the query ran under.
        policy_labels: per query segment 2i + side, with ``--policy-labels`` (else ``None``).
        stats: the critic pass (states, (s, a) evaluations, seconds).
    """

    keep: np.ndarray
    label: np.ndarray
    probability: np.ndarray
    tie: np.ndarray
    mistake: np.ndarray
    score: np.ndarray
    scores: dict[str, np.ndarray]
    stderr: dict[str, np.ndarray]
    difference_stderr: np.ndarray | None
    flip_probability: np.ndarray | None
    temperature: float | None
    seed: int
    policy_labels: PolicyLabels | None
    stats: PassStats

    @property
    def n_pairs(self) -> int:
        """M."""
        return int(len(self.keep))


@overload
def _spread(kept: np.ndarray, values: np.ndarray, dtype: Any, fill: Any) -> np.ndarray: ...
@overload
def _spread(kept: np.ndarray, values: None, dtype: Any, fill: Any) -> None: ...
@overload
def _spread(kept: np.ndarray, values: np.ndarray | None, dtype: Any, fill: Any) -> np.ndarray | None: ...
def _spread(kept: np.ndarray, values: np.ndarray | None, dtype: Any, fill: Any) -> np.ndarray | None:
    """Values of the kept pairs placed back among all M pairs (``fill`` elsewhere)."""
    if values is None:
        return None
    out = np.full(len(kept), fill, dtype=dtype)
    out[kept] = values
    return out


def _in_query_order(labels: PolicyLabels, segment_row: np.ndarray) -> PolicyLabels:
    """Policy labels of the layout's segments, re-ordered to query segments 2i + side."""
    return dataclasses.replace(labels, policy=labels.policy[segment_row], log_prob=labels.log_prob[segment_row],
                               dist_mean=labels.dist_mean[segment_row], dist_log_std=labels.dist_log_std[segment_row])


class Teacher:
    """Answers preference queries with ``pplkit label``'s score and label models.

    Args:
        config: the options of ``pplkit label`` (checked when it was built).
        oracle: what ``pplkit label --oracle`` loads (:func:`pplkit.oracle.zoo_models.load_oracle`,
            or :class:`pplkit.label.ModelOracle` around an in-memory SB3 SAC);
            ``None`` for ``--score reward`` alone.
        env: the environment the queries come from (``None``: the oracle's, if it knows it).
        observation_space / action_space: the query's spaces (``None``: the oracle's, else
            unbounded / [−1, 1] boxes).
    """

    def __init__(self, config: LabelConfig, oracle: OracleLike | None = None, *, env: EnvDescription | None = None,
                 observation_space: Any = None, action_space: Any = None) -> None:
        self.config = config
        self.oracle = oracle if require_oracle(config, oracle, ORACLE_HINT) else None
        model = getattr(self.oracle, "model", None)
        self.env = env or getattr(self.oracle, "env", None)
        self.observation_space = observation_space if observation_space is not None else getattr(model, "observation_space", None)
        self.action_space = action_space if action_space is not None else getattr(model, "action_space", None)
        self.queries = 0

    def next_seed(self) -> int:
        """The seed of the next query (and count it)."""
        seed = int(np.random.SeedSequence([self.config.seed, STREAM_QUERIES, self.queries]).generate_state(1)[0])
        self.queries += 1
        return seed

    def answer(self, pairs: SegmentPairs, seed: int | None = None) -> tuple[TeacherAnswer, LabelledPairs]:
        """:meth:`label` and the label stage's own outcome (:class:`LabelledPairs`, per segment row)."""
        seed = self.next_seed() if seed is None else int(seed)
        if seed < 0:
            raise PplkitError(f"seed {seed} is negative", "pass a seed ≥ 0")
        config = dataclasses.replace(self.config, seed=seed)
        q = pairs.as_rollouts(self.observation_space, self.action_space, self.env)
        done = label_segments(config, q.rollouts, q.segments, q.pair_a, q.pair_b, self.oracle, noise_keys=q.noise_keys)
        keep = done.labelled.keep
        side = lambda v: q.per_pair(np.asarray(v, dtype=np.float64))  # noqa: E731
        label_score = config.chosen_label_score
        sd = None if done.variance is None else np.sqrt(done.variance)
        answer = TeacherAnswer(
            keep=keep, label=_spread(keep, done.labelled.label, np.float32, np.nan),
            probability=_spread(keep, done.labelled.probability, np.float64, np.nan),
            tie=_spread(keep, done.labelled.tie, bool, False), mistake=_spread(keep, done.labelled.flipped, bool, False),
            score=side(done.results[label_score].values), scores={n: side(v) for n, v in done.scores.items()},
            stderr={n: side(v) for n, v in done.stderr.items()}, difference_stderr=_spread(keep, sd, np.float64, np.nan),
            flip_probability=_spread(keep, done.flip, np.float64, np.nan), temperature=done.labelled.temperature,
            seed=seed, policy_labels=None if done.policy_labels is None else _in_query_order(done.policy_labels, q.segment_row),
            stats=done.stats,
        )
        return answer, done

    def label(self, pairs: SegmentPairs, seed: int | None = None) -> TeacherAnswer:
        """Label M segment pairs: labels, scores, standard errors and flip probabilities.

        ``seed`` fixes the query's draws (default: the teacher's next seed, module doc).
        """
        return self.answer(pairs, seed)[0]


def load_teacher(config: LabelConfig, oracle: str | Path | None = None, oracle_policy: str = "oracle") -> Teacher:
    """A :class:`Teacher` with the oracle loaded as ``pplkit label --oracle`` does (zoo folder,
    zoo.json or checkpoint zip; entry ``oracle_policy``); ``None`` for reward-only configs."""
    return Teacher(config, load_label_oracle(config, oracle, oracle_policy, ORACLE_HINT))
