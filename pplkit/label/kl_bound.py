"""The floor on the log-std inside policy-regret's KL, and what it changed (docs/LABELS.md).

``policy-regret`` subtracts α Σ_k γ^k K_t, K_t the discounted future KL(β ‖ π*). Where the
oracle's log-std collapses (−6.5 on the demo's weaker policies' states) the closed-form KL
grows like (μ_β − μ*)² / (2σ*²) and one segment's KL part reaches −10⁷ nats: the score is a
KL contest. ``--kl-log-std-min b`` floors log σ of both Gaussians at b *inside the KL only*
(:func:`pplkit.label.critic.evaluate_kl_pair`); Q, V, V_soft and the sampled actions keep
the oracle's own log-std.

The KL pass gives the KL with and without the floor at once (the KL is per step and cheap
beside the critic), so the label stage reports, in ``provenance.scores.kl_log_std_min``, how
many KL steps the floor touched, how many segment scores and pair preferences it changed,
and how many labels differ from the labels without the floor (:func:`bound_report`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.label.critic_config import KL_LOG_STD_RANGE
from pplkit.label.preferences import LabelModelConfig, PairLabels, label_pairs
from pplkit.label.scores import SegmentScores
from pplkit.label.step_estimates import PassStats

# CPL's actor bounds its log-std to [−5, 2] (SB3's to [−20, 2]): the default floor.
DEFAULT_KL_LOG_STD_MIN = -5.0
APPLIES_TO = ("log-std of pi* and of beta inside KL(beta || pi*) of policy-regret: both Gaussians of the closed form "
              "(sac), pi*'s density in the Monte-Carlo KL of other kinds; never Q, V, V_soft or the sampled actions")
OFF_WORDS = ("none", "off")


def parse_kl_log_std_min(value: Any) -> float | None:
    """A floor as users write it: a number (or its text), or ``none``/``off`` for no floor."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text in OFF_WORDS:
            return None
        try:
            value = float(text)
        except ValueError:
            raise PplkitError(f"{value!r} is not a number or none", "pass a log-std such as -5, or none for no floor") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise PplkitError(f"{value!r} is not a number or none", "pass a log-std such as -5, or none for no floor")
    return float(value)


def describe(bound: float | None, used: bool) -> dict[str, Any]:
    """The provenance entry ``scores.kl_log_std_min`` before anything is counted."""
    lo, hi = KL_LOG_STD_RANGE
    return {"min": bound, "applies_to": APPLIES_TO, "used": used,
            "formula": "KL with log_std -> max(log_std, min)" if bound is not None else "no floor (the oracle's own log-std)",
            "range": [lo, hi]}


def bound_report(
    bound: float | None, results: dict[str, SegmentScores], label_score: str, pair_a: np.ndarray, pair_b: np.ndarray,
    labelled: PairLabels, teacher: LabelModelConfig, rng: np.random.Generator, stats: PassStats,
    myopic_weights: Any = None,
) -> dict[str, Any]:
    """``describe`` plus the counts of what the floor changed, against the KL without it.

    ``kl_steps`` / ``clamped_steps``: KL steps evaluated / those where the floor raised a
    log-std; ``segments_changed``: policy-regret scores that differ; ``pairs_reordered``: of the
    M0 candidate pairs, those whose sign of ΔS under policy-regret differs; ``labels_changed``
    (label score policy-regret only, else ``None``): candidate pairs whose outcome differs —
    labelled differently, or kept by one labelling and skipped by the other — when the label
    model runs again on the unfloored scores with the same draws (``rng`` = the label stream,
    fresh). ``candidate_pairs`` M0 and ``labels`` M for scale.
    """
    pr = results.get("policy-regret")
    out = describe(bound, pr is not None)
    if bound is None or pr is None or pr.unbounded is None:
        return out
    free = pr.unbounded
    out.update({"kl_steps": int(stats.kl_states), "clamped_steps": int(stats.kl_clamped_states),
                "segments": int(len(pr.values)), "segments_changed": int(np.count_nonzero(pr.values != free.values)),
                "candidate_pairs": int(len(pair_a)), "labels": int(np.count_nonzero(labelled.keep))})
    sign = np.sign(pr.values[pair_a] - pr.values[pair_b])
    sign_free = np.sign(free.values[pair_a] - free.values[pair_b])
    out["pairs_reordered"] = int(np.count_nonzero(sign != sign_free))
    out["labels_changed"] = None
    if label_score == "policy-regret":
        if free is pr:
            out["labels_changed"] = 0
        else:
            t = free.values if myopic_weights is None else free.reweighted(myopic_weights)
            other = label_pairs(free.values[pair_a], free.values[pair_b], teacher, rng, t[pair_a], t[pair_b])
            out["labels_changed"] = labels_differ(labelled, other)
    return out


def labels_differ(one: PairLabels, other: PairLabels) -> int:
    """Candidate pairs whose outcome differs between two labellings of the same candidates."""
    both = one.keep & other.keep
    a = np.full(len(one.keep), np.nan, dtype=np.float64)
    b = a.copy()
    a[one.keep] = one.label
    b[other.keep] = other.label
    return int(np.count_nonzero(one.keep != other.keep) + np.count_nonzero(both & (a != b)))


def summary_line(report: dict[str, Any] | None) -> str | None:
    """One line for ``pplkit label`` / ``pplkit info``: the floor and what it changed (``None`` if unused)."""
    if not report or not report.get("used"):
        return None
    if report.get("min") is None:
        return "none (the oracle's own log-std)"
    text = f"{report['min']:g}"
    if "clamped_steps" in report:
        text += f": {report['clamped_steps']:,} of {report['kl_steps']:,} KL steps floored"
        changed = report.get("labels_changed")
        if changed is not None:
            share = 100.0 * changed / max(report["candidate_pairs"], 1)
            text += f"; {changed:,} of {report['candidate_pairs']:,} labels differ from no floor ({share:.1f}%)"
        else:
            text += f"; {report['pairs_reordered']:,} of {report['candidate_pairs']:,} policy-regret pair orders differ"
    return text
