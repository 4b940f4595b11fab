"""Label models: from the two scores of a pair to P(a ≻ b) and a label (B-Pref's scripted teacher).

pplkit's convention: ``label = 1`` means segment a is preferred, ``0`` b, ``0.5`` a tie;
``probability`` is P(a ≻ b) under the label model, corruptions included. With
ΔS = S_a − S_b of the label's score model:

* ``deterministic`` (CPL): label = 1 if ΔS > 0, 0 if ΔS < 0; P = label.
* ``bradley-terry``: P = sigmoid(ΔS / τ), the label a seeded Bernoulli(P) sample. One of three
  settings fixes τ: ``--temperature τ`` (larger = noisier, imitation's convention), ``--beta β``
  (B-Pref's rationality, P = sigmoid(β ΔS), τ = 1/β: larger = closer to deterministic), or the
  scale-free ``--bt-flip-rate q``: τ solved so that the mean over the labelled (kept, non-tie)
  pairs of min(P, 1 − P) = sigmoid(−|ΔS|/τ) — the probability that a label goes against the
  sign of ΔS — equals q (0 < q < 0.5). Scores of different tasks and score models differ by
  orders of magnitude, so a fixed τ gives near-deterministic labels on one and coin flips on
  another; q means the same everywhere. None given: τ = 1.

B-Pref's scripted-teacher corruptions (Lee et al. 2021, "B-Pref"; its ``get_label``),
applied in B-Pref's order:

1. skip (``--skip-threshold δ_skip``): a pair is dropped when max(S_a, S_b) ≤ δ_skip — the
   teacher skips queries where neither segment is good (B-Pref keeps ``max > δ_skip``).
2. myopic (``--myopic-gamma γ_m``): the teacher's sum weighs recent steps more. B-Pref scales
   step t of an L-step segment by γ_m^(L−1−t); with pplkit's discount that is
   S^my = Σ_k γ^k γ_m^(L−1−k) x_{t0+k} (x the model's per-step term; γ = 1 gives B-Pref's
   exactly). The deterministic / Bradley-Terry rule uses ΔS^my.
3. mistake (``--mistake-rate ε``): each label is flipped with probability ε (seeded), so
   P becomes (1 − ε) P + ε (1 − P).
4. equal / tie (``--tie-threshold δ``): |ΔS| ≤ δ on the un-weighted scores → label 0.5 and
   P = 0.5, overriding 1–3 like B-Pref's "equally preferable" teacher (B-Pref uses a strict
   ``<``; pplkit's ``≤`` makes δ = 0 CPL's rule 0.5·(S_a = S_b)). Ties are never flipped.

Thresholds are absolute, in score units (B-Pref sets them as a fraction of the mean segment
return; pass that product). Skip and tie are computed before myopic weighting, as in B-Pref.

The settings are one :class:`LabelModelConfig` (checked when built); :func:`label_pairs`
applies them, :func:`flip_probability` says how likely a label is to flip under the scores'
Monte-Carlo noise. Policy labels are :mod:`pplkit.label.policy_labels`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.options import CheckedConfig, option

LABEL_MODELS = ("deterministic", "bradley-terry")


def sigmoid(x: np.ndarray) -> np.ndarray:
    """1 / (1 + e^−x), float64, without overflow for large |x|."""
    x = np.asarray(x, dtype=np.float64)
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


@dataclasses.dataclass(frozen=True)
class LabelModelConfig(CheckedConfig):
    """A label model and its B-Pref corruptions: what turns a pair's two scores into a label.

    (B-Pref calls this its scripted *teacher*; pplkit's :mod:`pplkit.teacher` is the online
    teacher, configured by the whole :class:`pplkit.label.config.LabelConfig`.) Checked
    when built (:class:`pplkit.options.CheckedConfig`): the ranges below, then at most one
    Bradley-Terry setting, and only with ``bradley-terry``.

    Attributes:
        model: ``deterministic`` or ``bradley-terry``.
        temperature: τ of Bradley-Terry, P = sigmoid(ΔS / τ) (> 0).
        beta: B-Pref's β, P = sigmoid(β ΔS) (> 0), i.e. τ = 1/β.
        bt_flip_rate: q in (0, 0.5): τ solved so that the labels' mean sigmoid(−|ΔS|/τ) is q.
            At most one of ``temperature``, ``beta``, ``bt_flip_rate``; none: τ = 1.
        tie_threshold: |ΔS| ≤ δ → tie (0.5); ≥ 0.
        mistake_rate: ε, probability of flipping a label, in [0, 1].
        skip_threshold: drop pairs with max(S_a, S_b) ≤ δ_skip; ``None`` = off.
        myopic_gamma: γ_m in (0, 1]; ``None`` = off.
    """

    model: str = option("deterministic", choices=LABEL_MODELS, help="Label model: deterministic or bradley-terry.")
    temperature: float | None = option(None, positive=True, hint="pass τ > 0 in score units, e.g. 1.0 (P = sigmoid(ΔS/τ))",
                                       help="τ of Bradley-Terry.")
    beta: float | None = option(None, positive=True, hint="pass β > 0, e.g. 1.0 (P = sigmoid(β ΔS))",
                                help="B-Pref's rationality β.")
    bt_flip_rate: float | None = option(None, low=0, low_open=True, high=0.5, high_open=True,
                                        hint="pass the mean probability that a label goes against its scores, e.g. 0.1",
                                        help="Scale-free Bradley-Terry: the mean flip probability q.")
    tie_threshold: float = option(0.0, low=0, hint="pass 0 for exact ties only", help="|ΔS| ≤ this → tie.")
    mistake_rate: float = option(0.0, low=0, high=1, hint="pass a probability such as 0.1", help="B-Pref ε.")
    skip_threshold: float | None = option(None, hint="pass a score value, or leave it out", help="B-Pref skip threshold.")
    myopic_gamma: float | None = option(None, low=0, low_open=True, high=1, hint="pass e.g. 0.9, or leave it out",
                                        help="B-Pref myopic γ_m.")

    def check_rules(self) -> None:
        """At most one Bradley-Terry setting, and only with ``model = bradley-terry``."""
        given = [f"--{n.replace('_', '-')}" for n in ("temperature", "beta", "bt_flip_rate") if getattr(self, n) is not None]
        if len(given) > 1:
            raise PplkitError(f"{' and '.join(given)} both set the Bradley-Terry temperature", "give one of them")
        if given and self.model != "bradley-terry":
            raise PplkitError(f"{given[0]} only applies to --label bradley-terry (the label model is {self.model})",
                              f"add --label bradley-terry, or drop {given[0]}")

    @property
    def bt_parameter(self) -> tuple[str, float] | None:
        """Which setting fixes Bradley-Terry's τ and its value (``None`` for ``deterministic``)."""
        if self.model != "bradley-terry":
            return None
        for name in ("temperature", "beta", "bt_flip_rate"):
            if getattr(self, name) is not None:
                return name, float(getattr(self, name))
        return "temperature", 1.0

    def fixed_temperature(self) -> float | None:
        """τ where the setting fixes it (``temperature``, ``beta``, the default); ``None`` for the flip rate."""
        param = self.bt_parameter
        if param is None or param[0] == "bt_flip_rate":
            return None
        return param[1] if param[0] == "temperature" else 1.0 / param[1]

    def to_dict(self) -> dict[str, Any]:
        """Every parameter (for provenance)."""
        return dataclasses.asdict(self)


def solve_temperature(abs_delta: np.ndarray, rate: float) -> float:
    """τ > 0 with mean(sigmoid(−|ΔS|/τ)) = ``rate`` over ``abs_delta (n,)`` = |ΔS| ≥ 0.

    The mean rises monotonically from (share of ΔS = 0)/2 at τ → 0 to 1/2 at τ → ∞, so a
    bisection on log τ finds the unique root (to ~1e-12 relative). Raises :class:`PplkitError`
    when no pair is labelled or ``rate`` is out of that range. (:func:`label_pairs` passes the
    non-tie pairs, |ΔS| > δ ≥ 0, so there the range is all of (0, 1/2).)
    """
    d = np.abs(np.asarray(abs_delta, dtype=np.float64))
    if d.size == 0:
        raise PplkitError("--bt-flip-rate needs labelled pairs, but every pair is skipped or a tie", "lower --tie-threshold")
    floor = 0.5 * float(np.mean(d == 0))
    if rate <= floor:
        raise PplkitError(f"--bt-flip-rate {rate} is unattainable: {100 * floor * 2:.1f}% of the pairs have ΔS = 0, "
                          f"which alone give a mean of {floor:.3g}", f"pass a rate above {floor:.3g}")
    positive = d[d > 0]
    scale = float(np.median(positive))

    def mean_flip(log_tau: float) -> float:
        return float(np.mean(sigmoid(-d / math.exp(log_tau))))

    lo, hi = math.log(scale) - 10.0, math.log(scale) + 10.0
    while mean_flip(lo) > rate:
        lo -= 10.0
    while mean_flip(hi) < rate:
        hi += 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mean_flip(mid) < rate:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13:
            break
    return math.exp(0.5 * (lo + hi))


@dataclasses.dataclass
class PairLabels:
    """Outcome of :func:`label_pairs` for M0 candidate pairs.

    ``keep (M0,) bool`` pairs not skipped; over the M kept pairs: ``probability (M,) float64``
    P(a ≻ b), ``label (M,) float32``, ``tie (M,) bool``, ``flipped (M,) bool`` (mistakes);
    ``temperature`` the τ Bradley-Terry used (``None`` for ``deterministic``).
    """

    keep: np.ndarray
    probability: np.ndarray
    label: np.ndarray
    tie: np.ndarray
    flipped: np.ndarray
    temperature: float | None = None


def label_pairs(
    score_a: np.ndarray, score_b: np.ndarray, teacher: LabelModelConfig, rng: np.random.Generator,
    teacher_a: np.ndarray | None = None, teacher_b: np.ndarray | None = None,
) -> PairLabels:
    """Label pairs from their scores (B-Pref's order: skip, rule on the myopic scores, mistakes, ties).

    ``score_a``/``score_b (M0,)`` are the label score model's values; ``teacher_a``/``teacher_b``
    the myopic-weighted ones (default: the same). ``rng`` draws, for every candidate pair, one
    uniform for the Bernoulli sample and one for the mistake, so a pair's labels do not
    depend on which other pairs were skipped.
    """
    score_a = np.asarray(score_a, dtype=np.float64)
    score_b = np.asarray(score_b, dtype=np.float64)
    teacher_a = score_a if teacher_a is None else np.asarray(teacher_a, dtype=np.float64)
    teacher_b = score_b if teacher_b is None else np.asarray(teacher_b, dtype=np.float64)
    m0 = len(score_a)
    u_sample = rng.random(m0)
    u_mistake = rng.random(m0)
    keep = np.ones(m0, dtype=bool)
    if teacher.skip_threshold is not None:
        keep = np.maximum(score_a, score_b) > teacher.skip_threshold
    delta = teacher_a[keep] - teacher_b[keep]
    tie = np.abs(score_a[keep] - score_b[keep]) <= teacher.tie_threshold
    tau = None
    if teacher.model == "deterministic":
        probability = (delta > 0).astype(np.float64) + 0.5 * (delta == 0)
        label = probability.copy()
    else:
        tau = teacher.fixed_temperature()
        if tau is None:
            assert teacher.bt_flip_rate is not None
            tau = solve_temperature(np.abs(delta[~tie]), teacher.bt_flip_rate)
        # β multiplies (B-Pref's own arithmetic, bit for bit); τ divides.
        probability = sigmoid(teacher.beta * delta) if teacher.beta is not None else sigmoid(delta / tau)
        label = (u_sample[keep] < probability).astype(np.float64)
    flipped = u_mistake[keep] < teacher.mistake_rate
    label = np.where(flipped, 1.0 - label, label)
    eps = teacher.mistake_rate
    probability = (1.0 - eps) * probability + eps * (1.0 - probability)
    label = np.where(tie, 0.5, label)
    probability = np.where(tie, 0.5, probability)
    return PairLabels(keep, probability, label.astype(np.float32), tie, flipped & ~tie, tau)


def flip_probability(delta: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """P(sign of the true ΔS differs from the estimate), normal approximation: Φ(−|ΔS| / sd).

    ``delta (M,)`` estimated S_a − S_b, ``variance (M,)`` its Monte-Carlo variance. Zero noise
    gives 0; ΔS = 0 with noise gives 0.5.
    """
    import torch  # here, not at the top: LabelConfig (built at `pplkit label --help`) needs this module without torch

    delta = np.asarray(delta, dtype=np.float64)
    sd = np.sqrt(np.maximum(np.asarray(variance, dtype=np.float64), 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(sd > 0, -np.abs(delta) / np.where(sd > 0, sd, 1.0), -np.inf)
    return torch.special.ndtr(torch.from_numpy(z)).numpy()
