"""Label models: from the two scores of a pair to P(a ≻ b) and a label; and policy labels.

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

Policy labels (PPL) per segment: ``true`` — the recorded policy row, per-step log-probs and
distribution parameters; ``pseudo`` — PPL-deterministic: every logged action treated as
coming from a deterministic policy, log-prob 0 and parameters NaN; ``noisy`` — the true labels
with seeded N(0, σ²) noise added to the log-probs. The noise is a property of the recorded
step, drawn once per step: step row t gets σ ε_t with ε_t from :class:`pplkit.label.step_noise.StepNoise`
(stream :data:`STREAM_POLICY_LABEL_NOISE`, pages of steps seeded ``[seed, 6, page]``), so two
overlapping segments that share a step carry the same noisy log-prob there.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch

from pplkit.errors import PplkitError
from pplkit.label.segments import Segments
from pplkit.label.step_noise import StepNoise
from pplkit.storage.labels import POLICY_LABEL_MODES, PolicyLabels
from pplkit.storage.views import gather

LABEL_MODELS = ("deterministic", "bradley-terry")
# Random-stream id of the policy-label noise under the user's seed (SeedSequence([seed, 6, page])).
STREAM_POLICY_LABEL_NOISE = 6


def sigmoid(x: np.ndarray) -> np.ndarray:
    """1 / (1 + e^−x), float64, without overflow for large |x|."""
    x = np.asarray(x, dtype=np.float64)
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    """A label model and its B-Pref corruptions.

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

    model: str = "deterministic"
    temperature: float | None = None
    beta: float | None = None
    bt_flip_rate: float | None = None
    tie_threshold: float = 0.0
    mistake_rate: float = 0.0
    skip_threshold: float | None = None
    myopic_gamma: float | None = None

    def check(self) -> None:
        """Raise :class:`PplkitError` for a setting out of range."""
        if self.model not in LABEL_MODELS:
            raise PplkitError(f"unknown label model {self.model!r}", f"use one of {', '.join(LABEL_MODELS)}")
        given = [f"--{n.replace('_', '-')}" for n in ("temperature", "beta", "bt_flip_rate") if getattr(self, n) is not None]
        if len(given) > 1:
            raise PplkitError(f"{' and '.join(given)} both set the Bradley-Terry temperature", "give one of them")
        if given and self.model != "bradley-terry":
            raise PplkitError(f"{given[0]} only applies to --label bradley-terry (the label model is {self.model})",
                              f"add --label bradley-terry, or drop {given[0]}")
        if self.temperature is not None and not (math.isfinite(self.temperature) and self.temperature > 0):
            raise PplkitError(f"--temperature {self.temperature} must be a positive number",
                              "pass τ > 0 in score units, e.g. 1.0 (P = sigmoid(ΔS/τ))")
        if self.beta is not None and not (math.isfinite(self.beta) and self.beta > 0):
            raise PplkitError(f"--beta {self.beta} must be a positive number", "pass β > 0, e.g. 1.0 (P = sigmoid(β ΔS))")
        if self.bt_flip_rate is not None and not (0.0 < self.bt_flip_rate < 0.5):
            raise PplkitError(f"--bt-flip-rate {self.bt_flip_rate} is outside (0, 0.5)",
                              "pass the mean probability that a label goes against its scores, e.g. 0.1")
        if not (math.isfinite(self.tie_threshold) and self.tie_threshold >= 0):
            raise PplkitError(f"--tie-threshold {self.tie_threshold} must be ≥ 0", "pass 0 for exact ties only")
        if not (0.0 <= self.mistake_rate <= 1.0):
            raise PplkitError(f"--mistake-rate {self.mistake_rate} is outside [0, 1]", "pass a probability such as 0.1")
        if self.skip_threshold is not None and not math.isfinite(self.skip_threshold):
            raise PplkitError(f"--skip-threshold {self.skip_threshold} is not finite", "pass a score value, or leave it out")
        if self.myopic_gamma is not None and not (0.0 < self.myopic_gamma <= 1.0):
            raise PplkitError(f"--myopic-gamma {self.myopic_gamma} is outside (0, 1]", "pass e.g. 0.9, or leave it out")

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
    score_a: np.ndarray, score_b: np.ndarray, teacher: TeacherConfig, rng: np.random.Generator,
    teacher_a: np.ndarray | None = None, teacher_b: np.ndarray | None = None,
) -> PairLabels:
    """Label pairs from their scores (B-Pref's order: skip, rule on the myopic scores, mistakes, ties).

    ``score_a``/``score_b (M0,)`` are the label score model's values; ``teacher_a``/``teacher_b``
    the myopic-weighted ones (default: the same). ``rng`` draws, for every candidate pair, one
    uniform for the Bernoulli sample and one for the mistake, so a pair's labels do not
    depend on which other pairs were skipped.
    """
    teacher.check()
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
    delta = np.asarray(delta, dtype=np.float64)
    sd = np.sqrt(np.maximum(np.asarray(variance, dtype=np.float64), 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(sd > 0, -np.abs(delta) / np.where(sd > 0, sd, 1.0), -np.inf)
    return torch.special.ndtr(torch.from_numpy(z)).numpy()


def policy_label_noise(seed: int, rows: np.ndarray) -> np.ndarray:
    """ε_t ~ N(0, 1) of the recorded step rows ``rows`` (any shape), float64 of that shape.

    A pure function of (seed, step row): the same step gets the same ε in every segment and
    whatever else is drawn (:class:`pplkit.label.step_noise.StepNoise`, stream 6).
    """
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        return np.zeros(rows.shape, dtype=np.float64)
    steps, inverse = np.unique(rows, return_inverse=True)
    eps = StepNoise(seed, STREAM_POLICY_LABEL_NOISE, 1, 1).draw(steps)[:, 0, 0].numpy().astype(np.float64)
    return eps[inverse.reshape(rows.shape)]


def make_policy_labels(
    rollouts: Any, segments: Segments, mode: str, noise_sigma: float | None = None, seed: int | None = None,
    noise_keys: np.ndarray | None = None,
) -> PolicyLabels:
    """Per-segment policy labels: policy row, log-probs (K, L) and distribution params (K, L, A).

    ``true``/``noisy`` need recorded log-probs (not NaN) at every step of every segment;
    ``noisy`` adds σ ε_t per recorded step t, ε from :func:`policy_label_noise` under ``seed``
    (drawn for step ``noise_keys[t]`` when given, as :class:`pplkit.label.step_noise.StepNoise`).
    """
    if mode not in POLICY_LABEL_MODES:
        raise PplkitError(f"unknown --policy-labels mode {mode!r}", f"use one of {', '.join(POLICY_LABEL_MODES)}")
    if mode == "noisy":
        if noise_sigma is None or not (math.isfinite(noise_sigma) and noise_sigma > 0):
            raise PplkitError(
                f"--policy-labels noisy needs --policy-label-noise σ > 0 (got {noise_sigma})",
                "pass e.g. --policy-label-noise 0.1 (PPL uses 0.1 and 0.3)",
            )
        if seed is None:
            raise ValueError("noisy policy labels need a seed")
    elif noise_sigma is not None:
        raise PplkitError(
            f"--policy-label-noise only applies to --policy-labels noisy (mode is {mode})",
            "drop --policy-label-noise, or use --policy-labels noisy",
        )
    rows = segments.step_rows()  # (K, L)
    K, L = rows.shape
    act_dim = rollouts.actions.shape[1]
    policy = segments.policy.astype(np.int32)
    if mode == "pseudo":
        nan = np.full((K, L, act_dim), np.nan, dtype=np.float32)
        return PolicyLabels(
            policy=policy,
            log_prob=np.zeros((K, L), dtype=np.float32),
            dist_mean=nan,
            dist_log_std=nan.copy(),
            mode="pseudo",
        )
    log_prob = gather(rollouts.log_prob, rows, np.float32)
    missing = ~np.isfinite(log_prob).all(axis=1)
    if missing.any():
        bad = sorted({rollouts.policies[int(p)].id for p in policy[missing]})
        kinds = sorted({rollouts.policies[int(p)].kind for p in policy[missing]})
        raise PplkitError(
            f"--policy-labels {mode} needs recorded log-probs, but {int(missing.sum())} segment(s) of policy "
            f"{', '.join(map(repr, bad))} ({'/'.join(kinds)}) have none (NaN)",
            "use --policy-labels pseudo for data without log-probs, or leave those policies out with --policy-shares",
        )
    dist_mean = gather(rollouts.dist_mean, rows, np.float32)  # only the segments' rows of an on-disk array
    dist_log_std = gather(rollouts.dist_log_std, rows, np.float32)
    if mode == "true":
        return PolicyLabels(policy=policy, log_prob=log_prob, dist_mean=dist_mean, dist_log_std=dist_log_std, mode="true")
    assert seed is not None and noise_sigma is not None
    keyed = rows if noise_keys is None else np.asarray(noise_keys, dtype=np.int64)[rows]
    noisy = (log_prob.astype(np.float64) + noise_sigma * policy_label_noise(seed, keyed)).astype(np.float32)
    return PolicyLabels(policy=policy, log_prob=noisy, dist_mean=dist_mean, dist_log_std=dist_log_std, mode="noisy",
                        noise_sigma=float(noise_sigma), seed=seed)
