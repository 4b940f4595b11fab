"""Score models: how good a segment is, higher = more preferred (docs/LABELS.md, "Score models").

A segment σ = (s_t, a_t), t = t0 … t0+L−1, lies inside one recorded episode. The oracle is
an SB3 SAC with twin critics Q1, Q2, actor π* and entropy coefficient α; γ is the discount.
Q(s, a) is the mean of the twin critics (``q_reduce="mean"``) or their minimum (``"min"``).

* ``reward`` (scripted teacher, B-Pref / imitation)::

      S = Σ_{k=0}^{L−1} γ^k r_{t0+k}

* ``advantage`` (CPL's regret model)::

      S = Σ_k γ^k [Q(s_t, a_t) − V(s_t)],   V(s) = (1/N) Σ_i Q(s, a_i),  a_i ~ π*(·|s)

  No entropy term: V is the plain mean of Q over N sampled actions, as in CPL's script.

* ``advantage-td`` (the telescoped form of CPL's released labels)::

      S = Σ_{k=0}^{L−2} γ^k r_{t0+k} + γ^(L−1) V(s_{t0+L−1}) − V(s_{t0})

  = Σ_{k<L−1} γ^k [r_t + γ V(s_{t+1}) − V(s_t)]; V only at the first and last step.

* ``policy-regret`` (PPL: the regret of the behaviour policy β that produced the segment)::

      S = Σ_k γ^k [A*(s_t, a_t) − α K_t]
      A*(s, a) = Q(s, a) − V_soft(s),   V_soft(s) = (1/N) Σ_i [Q(s, a_i) − α log π*(a_i|s)]
      K_t = γ (KL_{t+1} + K_{t+1}) = Σ_{l≥1} γ^l KL(β(·|s_{t+l}) ‖ π*(·|s_{t+l}))

  In max-entropy RL Q^β(s,a) − V*(s) = A*(s,a) − α E[Σ_{l≥1} γ^l KL_{t+l}] for *soft* values,
  hence V_soft here where CPL's ``advantage`` has the plain V. The expectation is estimated on
  the recorded future of the same episode by a reverse cumulative sum (O(T)).

  KL(β ‖ π*) per behaviour kind: ``sac`` — both are tanh-squashed diagonal Gaussians, and KL is
  invariant under the same bijection, so it equals the closed-form KL of the pre-tanh Gaussians
  N(μ_β, σ_β²) (the stored ``steps/dist_mean``, ``steps/dist_log_std``) and N(μ*, σ*²) (the
  oracle's actor at s). ``gaussian-noise`` — a seeded Monte-Carlo estimate with M samples
  a_j = clip(c + σ_n ε_j, −1, 1): (1/M) Σ_j [log β(a_j) − log π*(a_j)], log β the censored
  density the recorder stores (Gaussian density inside (−1, 1), log Φ mass at a clipped bound)
  and log π* SB3's clamped squashed-Gaussian log-density. A mass point against a density has
  no finite KL; this is the finite surrogate that treats the mass as a density, the same
  convention as the stored log-probs that PPL's loss uses. ``random`` — Monte-Carlo with
  a_j ~ U([−1, 1]^A): (1/M) Σ_j [−A log 2 − log π*(a_j)] (uniform on the policy's unit
  square; KL is invariant under the affine map to env units). ``deterministic`` has no
  density, so ``policy-regret`` refuses segments from such policies. All of this happens in
  the policy's [−1, 1] action units (SB3's convention; :mod:`pplkit.record.policies`).

  Truncation tail (:mod:`pplkit.label.truncation`): the recorded future ends at the episode's last
  step T−1, so K_t = Σ_{l=1}^{T−1−t} γ^l KL_{t+l} + γ^(T−t) C with C the discounted KL after
  the end. After a *termination* C = 0 (no future). After a truncation the default
  (``bootstrap``) is C = max(0, KL̄_W) / (1 − γ), KL̄_W the mean KL of the episode's last W
  steps (W = round(1/(1−γ)) unless set); ``zero`` drops it (C = 0), which under-estimates the
  penalty by α γ^(T−t) C, most for segments ending at the time limit.

  Parts (:data:`POLICY_REGRET_PARTS`, ``SegmentScores.parts``): S = Σγ^k[Q − V] − αΣγ^k Ĥ
  − αΣγ^k K^rec − αΣγ^k γ^(T−t) C (advantage, entropy, recorded-future KL, tail), each its own
  window sum, adding up to S to float rounding. With a log-std floor in the KL
  (``CriticConfig.kl_log_std_min``, :mod:`pplkit.label.kl_bound`) ``SegmentScores.unbounded``
  holds the score without it, from the same pass.

* ``mc-advantage`` (Monte-Carlo ground truth; :mod:`pplkit.label.monte_carlo`)::

      S = Σ_{k<L} γ^k r_{t0+k} + γ^L V̂(s_L) − V̂(s_0),
      V̂(s) = (1/K) Σ_j [Σ_{t<H} γ^t r_t + γ^H V_critic(s_H)]   (K rollouts of π* from the restored s)

  The telescoped true advantage sum Σ_k γ^k A(s_k, a_k) under deterministic dynamics, s_L the
  state after the segment's last step; the critic enters only through γ^H. Its noise is
  that of the two values: Var S = Var V̂(s_0) + γ^(2L) Var V̂(s_L), Var V̂ = s²/K, values at
  different states independent (their rollouts' noise is keyed by state).

Per-step quantities (Q, V, V_soft, KL) depend on the step, not the segment: they are computed
once per distinct recorded step that segments need, batched through torch under
``inference_mode``, and segment scores come from discounted suffix sums (O(T)), so
overlapping segments cost nothing extra. On a cluster (:mod:`pplkit.build.ray_executor`) the pass
is cut into chunks of whole batches, so every batch, and hence every float, is the one of
the pass in one process.

Monte-Carlo standard errors. V and V_soft are means of N samples; their variance is the
sample variance of Q(s, a_i) (resp. Q − α log π*) over the N actions divided by N. Each step
draws its own actions, so the estimates at different steps are independent: the variance
of a score is the discount-squared-weighted sum Σ_k γ^(2k) Var_t (its square root is
``scores_stderr/<model>``), and for advantage-td γ^(2(L−1)) Var_last + Var_first. The same
step inside two overlapping segments carries the *same* error, so a pair's difference has
Var(S_a − S_b) = Var_a + Var_b − 2 Cov_ab with Cov over the shared steps (exact here).
Critic approximation error, and the Monte-Carlo error of the KL of non-``sac`` kinds, are
not included. Random draws are keyed by step (:class:`StepNoise`), so a step gets the same
sampled actions whatever the batching, and any per-segment recomputation gives the same
numbers.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from pplkit.errors import PplkitError
from pplkit.executor import Executor
from pplkit.label.critic_config import CriticConfig
from pplkit.label.discounting import EpisodeLayout, WindowWeights, future_kl, tail_kl, window_sums
from pplkit.label.segments import Segments, covered_steps
from pplkit.label.step_estimates import PassStats, ProgressFn, StepEstimates
from pplkit.label.truncation import DEFAULT_TAIL, tail_rows, tail_values, window_of

if TYPE_CHECKING:
    from pplkit.label.monte_carlo import MonteCarloConfig, MonteCarloValues

# The parts of a policy-regret score, in the order they add up (``score_parts/policy-regret.<part>``):
# Σγ^k [Q − V], −α Σγ^k Ĥ, −α Σγ^k K^rec (recorded future), −α Σγ^k γ^(T−t) C (truncation tail).
POLICY_REGRET_PARTS = ("advantage", "entropy", "kl", "kl_tail")


@dataclasses.dataclass
class SegmentScores:
    """Scores of K segments under one model: ``values (K,)`` and ``stderr (K,)`` (or ``None``).

    ``parts``: the score's additive parts by name, (K,) each, summing to ``values`` to float
    rounding (``None`` for models not split); ``unbounded``: policy-regret without the KL's
    log-std floor (``None`` without a floor).
    """

    name: str
    values: np.ndarray
    stderr: np.ndarray | None
    segments: Segments
    layout: EpisodeLayout
    parts: dict[str, np.ndarray] | None = dataclasses.field(default=None, kw_only=True)
    unbounded: SegmentScores | None = dataclasses.field(default=None, kw_only=True)

    def difference_variance(self, a: np.ndarray, b: np.ndarray, weights: WindowWeights | None = None) -> np.ndarray | None:
        """Var(S_a − S_b) of each pair under the Monte-Carlo noise, (M,); ``None`` if no noise model."""
        return None

    def reweighted(self, weights: WindowWeights) -> np.ndarray:
        """Scores with other per-step weights (B-Pref's myopic teacher), (K,)."""
        raise PplkitError(f"score model {self.name!r} is not a per-step sum", "use --myopic-gamma with reward, advantage or policy-regret")


@dataclasses.dataclass
class PerStepScores(SegmentScores):
    """S = Σ_k w_k x_{t0+k} of per-step terms ``terms (T,)``, noise variance ``term_var (T,)``."""

    terms: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    term_var: np.ndarray | None = None
    weights: WindowWeights = dataclasses.field(default_factory=lambda: WindowWeights(0.0, 0.0))

    def reweighted(self, weights: WindowWeights) -> np.ndarray:
        """Σ_k w_k x_{t0+k} with the given weights."""
        seg = self.segments
        return window_sums(self.terms, self.layout, seg.step_index, seg.length, weights.log_w0, weights.log_q)

    def difference_variance(self, a: np.ndarray, b: np.ndarray, weights: WindowWeights | None = None) -> np.ndarray | None:
        """Var_a + Var_b − 2 Cov_ab, the covariance summed over the steps the two windows share."""
        if self.term_var is None:
            return None
        w = weights or self.weights
        seg = self.segments
        L = seg.length
        sq = w.squared()
        var = window_sums(self.term_var, self.layout, seg.step_index, L, sq.log_w0, sq.log_q)
        sa, sb = seg.step_index[a], seg.step_index[b]
        o = np.maximum(sa, sb)
        e = np.minimum(sa, sb) + L
        shared = (seg.episode[a] == seg.episode[b]) & (o < e)
        cov = np.zeros(len(a), dtype=np.float64)
        if shared.any():
            os_, es, as_, bs = o[shared], e[shared], sa[shared], sb[shared]
            # w^a_t w^b_t = exp(2 log_w0 + ((t−sa) + (t−sb)) log_q): a window from o with ratio q².
            log_w0 = 2 * w.log_w0 + (2 * os_ - as_ - bs) * w.log_q
            cov[shared] = window_sums(self.term_var, self.layout, os_, es - os_, log_w0, 2 * w.log_q)
        return np.maximum(var[a] + var[b] - 2 * cov, 0.0)


@dataclasses.dataclass
class EndpointScores(SegmentScores):
    """advantage-td: noise only from V̂ at the first and last step, variances ``v_var (T,)``."""

    v_var: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    gamma: float = 0.99

    def difference_variance(self, a: np.ndarray, b: np.ndarray, weights: WindowWeights | None = None) -> np.ndarray | None:
        """Var_a + Var_b − 2 Cov_ab; segments share noise where one's last step is the other's first."""
        seg = self.segments
        L = seg.length
        if L == 1:  # S ≡ 0
            return np.zeros(len(a))
        g = self.gamma ** (L - 1)
        first = seg.step_index
        last = first + L - 1
        var = g * g * self.v_var[last] + self.v_var[first]
        fa, fb = first[a], first[b]
        same_ep = seg.episode[a] == seg.episode[b]
        # S has +g·V(last) and −V(first): a shared step contributes (+g)(−1) Var to Cov.
        cov = np.where(same_ep & (fa == fb + L - 1), -g * self.v_var[fa], 0.0)
        cov += np.where(same_ep & (fb == fa + L - 1), -g * self.v_var[fb], 0.0)
        return np.maximum(var[a] + var[b] - 2 * cov, 0.0)


@dataclasses.dataclass
class StateValueScores(SegmentScores):
    """mc-advantage: noise only from V̂ at each segment's two states.

    ``first``/``last (K,)``: index of each segment's s_0 and s_L among the distinct states;
    ``state_var (n,)``: Var V̂ of each state (0 after a termination); ``gamma_L``: γ^L;
    ``run``: what the Monte-Carlo pass did (provenance ``scores.mc_advantage``).
    """

    first: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    last: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    state_var: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    gamma_L: float = 1.0
    run: dict[str, Any] = dataclasses.field(default_factory=dict)

    def difference_variance(self, a: np.ndarray, b: np.ndarray, weights: WindowWeights | None = None) -> np.ndarray | None:
        """Var_a + Var_b − 2 Cov_ab; two segments share noise only through a state both read.

        S = P + g V̂(s_L) − V̂(s_0) with g = γ^L: a state that is s_i of a and s_j of b adds
        c_i c_j Var V̂ to Cov_ab (c_0 = −1, c_L = g): −g Var where one's s_L is the other's s_0,
        Var or g² Var where both read it in the same place (a segment paired with itself).
        """
        g = self.gamma_L
        ends = ((self.first, -1.0), (self.last, g))
        var = self.state_var[self.first] + g * g * self.state_var[self.last]
        cov = np.zeros(len(a), dtype=np.float64)
        for ia, ca in ends:
            for ib, cb in ends:
                sa, sb = ia[a], ib[b]
                cov += np.where(sa == sb, ca * cb * self.state_var[sa], 0.0)
        return np.maximum(var[a] + var[b] - 2 * cov, 0.0)


@dataclasses.dataclass
class ScoreContext:
    """Everything a score model reads: rewards, layout, segments, oracle estimates, γ, α.

    ``terminated (E,) bool`` (``None``: no episode terminated), ``truncation_tail`` and
    ``tail_window``: the KL tail after each episode's end (:mod:`pplkit.label.truncation`);
    ``monte_carlo``: the values at the segments' states (mc-advantage).
    """

    rewards: np.ndarray
    layout: EpisodeLayout
    segments: Segments
    gamma: float
    estimates: StepEstimates | None = None
    alpha: float = 0.0
    terminated: np.ndarray | None = None
    truncation_tail: str = DEFAULT_TAIL
    tail_window: int | None = None
    monte_carlo: MonteCarloValues | None = None


class ScoreModel(abc.ABC):
    """One named score model (docs/LABELS.md, "Score models"); subclasses say which per-step work they need."""

    name: ClassVar[str]
    uses_critic: ClassVar[bool] = True
    uses_rollouts: ClassVar[bool] = False  # Monte-Carlo rollouts from restored simulator states

    def value_steps(self, segments: Segments, n_steps: int) -> np.ndarray | None:
        """(T,) bool: steps needing Q, V and V_soft (``None`` if none)."""
        return None

    def kl_steps(self, segments: Segments, layout: EpisodeLayout, open_end: np.ndarray | None = None,
                 window: int | None = None) -> np.ndarray | None:
        """(T,) bool: steps needing KL(β ‖ π*) (``None`` if none); ``open_end (E,)``/``window``: the tail's."""
        return None

    @abc.abstractmethod
    def compute(self, ctx: ScoreContext) -> SegmentScores:
        """Scores of ``ctx.segments``."""

    @staticmethod
    def _check_covered(mask: np.ndarray, needed: np.ndarray, what: str) -> None:
        if not np.all(mask[needed]):
            raise RuntimeError(f"{what} missing at steps a segment needs")  # a bug, not user input


def _per_step(ctx: ScoreContext, name: str, terms: np.ndarray, term_var: np.ndarray | None) -> PerStepScores:
    seg = ctx.segments
    w = WindowWeights.discounted(ctx.gamma)
    values = window_sums(terms, ctx.layout, seg.step_index, seg.length, w.log_w0, w.log_q)
    stderr = None
    if term_var is not None:
        sq = w.squared()
        stderr = np.sqrt(np.maximum(window_sums(term_var, ctx.layout, seg.step_index, seg.length, sq.log_w0, sq.log_q), 0.0))
    return PerStepScores(name, values, stderr, seg, ctx.layout, terms=terms, term_var=term_var, weights=w)


class RewardScore(ScoreModel):
    """``reward``: S = Σ_k γ^k r_{t0+k} (no oracle)."""

    name = "reward"
    uses_critic = False

    def compute(self, ctx: ScoreContext) -> SegmentScores:
        return _per_step(ctx, self.name, np.asarray(ctx.rewards, dtype=np.float64), None)


class AdvantageScore(ScoreModel):
    """``advantage`` (CPL): S = Σ_k γ^k [Q(s_t, a_t) − V(s_t)], V = mean of Q over N actions of π*."""

    name = "advantage"

    def value_steps(self, segments: Segments, n_steps: int) -> np.ndarray:
        return covered_steps(segments, n_steps)

    def compute(self, ctx: ScoreContext) -> SegmentScores:
        est = ctx.estimates
        assert est is not None
        self._check_covered(est.has_value, ctx.segments.step_rows(), "Q/V")
        return _per_step(ctx, self.name, est.q - est.v, est.v_var)


class AdvantageTDScore(ScoreModel):
    """``advantage-td``: S = Σ_{k<L−1} γ^k r_{t0+k} + γ^(L−1) V(s_{t0+L−1}) − V(s_{t0})."""

    name = "advantage-td"

    def value_steps(self, segments: Segments, n_steps: int) -> np.ndarray:
        mask = np.zeros(n_steps, dtype=bool)
        mask[segments.step_index] = True
        mask[segments.step_index + segments.length - 1] = True
        return mask

    def compute(self, ctx: ScoreContext) -> SegmentScores:
        est = ctx.estimates
        assert est is not None
        seg = ctx.segments
        L = seg.length
        first, last = seg.step_index, seg.step_index + L - 1
        self._check_covered(est.has_value, np.concatenate([first, last]), "V")
        w = WindowWeights.discounted(ctx.gamma)
        rewards = np.asarray(ctx.rewards, dtype=np.float64)
        reward_part = window_sums(rewards, ctx.layout, first, L - 1, w.log_w0, w.log_q) if L > 1 else np.zeros(len(first))
        g = ctx.gamma ** (L - 1)
        values = reward_part + g * est.v[last] - est.v[first]
        stderr = np.zeros(len(first)) if L == 1 else np.sqrt(g * g * est.v_var[last] + est.v_var[first])
        return EndpointScores(self.name, values, stderr, seg, ctx.layout, v_var=est.v_var, gamma=ctx.gamma)


class PolicyRegretScore(ScoreModel):
    """``policy-regret`` (PPL): S = Σ_k γ^k [Q(s_t,a_t) − V_soft(s_t) − α K_t], K from recorded KL."""

    name = "policy-regret"

    def value_steps(self, segments: Segments, n_steps: int) -> np.ndarray:
        return covered_steps(segments, n_steps)

    def kl_steps(self, segments: Segments, layout: EpisodeLayout, open_end: np.ndarray | None = None,
                 window: int | None = None) -> np.ndarray:
        """Every step after the first segment start of each episode, to the episode's end; and, in
        episodes with a segment and an open end (``open_end (E,)``), the tail's last ``window`` steps."""
        T = layout.n_steps
        first_start = np.full(len(layout.length), np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(first_start, segments.episode.astype(np.int64), segments.step_index)
        has = first_start < np.iinfo(np.int64).max
        delta = np.zeros(T + 1, dtype=np.int64)
        np.add.at(delta, first_start[has] + 1, 1)
        np.add.at(delta, (layout.offset + layout.length)[has], -1)
        mask = np.cumsum(delta[:-1]) > 0
        if window is not None and open_end is not None:
            mask |= tail_rows(layout.offset, layout.length, np.asarray(open_end, dtype=bool) & has, window)
        return mask

    def compute(self, ctx: ScoreContext) -> SegmentScores:
        est = ctx.estimates
        assert est is not None
        self._check_covered(est.has_value, ctx.segments.step_rows(), "Q/V_soft")
        kl = np.where(est.has_kl, est.kl, 0.0)
        tail = self._tail(ctx, kl)
        K = future_kl(kl, ctx.layout, ctx.gamma, tail)
        terms = est.q - est.v_soft - ctx.alpha * K
        out = _per_step(ctx, self.name, terms, est.v_soft_var)
        # The parts: advantage term − αĤ − αK, K = K^rec + γ^(T−t) C (docs/LABELS.md).
        step_parts = {
            "advantage": est.q - est.v,
            "entropy": est.v - est.v_soft,
            "kl": -ctx.alpha * future_kl(kl, ctx.layout, ctx.gamma, None),
            "kl_tail": -ctx.alpha * (tail_kl(ctx.layout, ctx.gamma, tail) if tail is not None else np.zeros_like(kl)),
        }
        out.parts = {n: _window(ctx, step_parts[n]) for n in POLICY_REGRET_PARTS}
        if est.kl_unbounded is not None:
            free = np.where(est.has_kl, est.kl_unbounded, 0.0)
            if est.kl_clamped is not None and not est.kl_clamped.any():
                out.unbounded = out  # the floor touched no step: the same floats
            else:
                K_free = future_kl(free, ctx.layout, ctx.gamma, self._tail(ctx, free))
                out.unbounded = _per_step(ctx, self.name, est.q - est.v_soft - ctx.alpha * K_free, est.v_soft_var)
        return out

    def _tail(self, ctx: ScoreContext, kl: np.ndarray) -> np.ndarray | None:
        """C per episode from the per-step ``kl`` (``None`` for the ``zero`` tail)."""
        if ctx.truncation_tail == "zero":
            return None
        est = ctx.estimates
        assert est is not None
        open_end = _open_end(ctx)
        window = window_of(ctx.truncation_tail, ctx.tail_window, ctx.gamma)
        needed = self.kl_steps(ctx.segments, ctx.layout, open_end, window)
        self._check_covered(est.has_kl, np.nonzero(needed)[0], "KL")
        return tail_values(kl, ctx.layout.offset, ctx.layout.length, open_end, ctx.gamma, ctx.truncation_tail, window)


class MonteCarloAdvantageScore(ScoreModel):
    """``mc-advantage``: S = Σ_{k<L} γ^k r_{t0+k} + γ^L V̂(s_L) − V̂(s_0), V̂ from K rollouts of π* (no per-step pass)."""

    name = "mc-advantage"
    uses_rollouts = True

    def compute(self, ctx: ScoreContext) -> SegmentScores:
        mc = ctx.monte_carlo
        assert mc is not None
        seg = ctx.segments
        L = seg.length
        if len(mc.states.first) != seg.n_segments:
            raise RuntimeError("Monte-Carlo values of other segments")  # a bug, not user input
        rewards = np.asarray(ctx.rewards, dtype=np.float64)[seg.step_rows().reshape(-1)].reshape(seg.n_segments, L)
        partial = (rewards * ctx.gamma ** np.arange(L)[None, :]).sum(axis=1)
        g = ctx.gamma ** L
        v, var = mc.values.v_hard, mc.values.var_hard
        f, la = mc.states.first, mc.states.last
        values = partial + g * v[la] - v[f]
        stderr = np.sqrt(var[f] + g ** 2 * var[la])
        return StateValueScores(self.name, values, stderr, seg, ctx.layout, first=f, last=la, state_var=var, gamma_L=g,
                                run=monte_carlo_record(mc))


def monte_carlo_record(mc: MonteCarloValues) -> dict[str, Any]:
    """Provenance of a Monte-Carlo pass (``scores.mc_advantage``): settings, seed stream, cost."""
    from pplkit.label.monte_carlo import STREAM_ROLLOUTS

    s = mc.settings
    return {
        "rollouts": s.rollouts, "horizon": s.horizon, "seed": s.seed,
        "stream": [s.seed, STREAM_ROLLOUTS, "state key", "rollout"], "bootstrap_samples": s.bootstrap_samples,
        "bootstrap": "γ^H × the critic's V (mean of the twin critics) at the last state, 0 after a termination",
        "time_limit": "ignored: rollouts run H steps past any state", "envs_in_lockstep": s.envs,
        "states": int(len(mc.states.keys)), "states_terminal": int(mc.states.zero.sum()), "units": mc.units,
        "env_steps": mc.env_steps, "env_steps_bound": mc.env_steps_bound,
        "restore_max_abs_error": mc.values.restore_error, "restore_checked": mc.values.restore_checked,
    }


def _window(ctx: ScoreContext, x: np.ndarray) -> np.ndarray:
    """Σ_k γ^k x_{t0+k} of each segment of ``ctx``, (K,)."""
    w = WindowWeights.discounted(ctx.gamma)
    return window_sums(x, ctx.layout, ctx.segments.step_index, ctx.segments.length, w.log_w0, w.log_q)


def _open_end(ctx: ScoreContext) -> np.ndarray:
    """(E,) bool: episodes that did not terminate (all of them where the context has no flags)."""
    if ctx.terminated is None:
        return np.ones(len(ctx.layout.length), dtype=bool)
    return ~np.asarray(ctx.terminated, dtype=bool)


SCORE_MODELS: dict[str, type[ScoreModel]] = {
    cls.name: cls for cls in (RewardScore, AdvantageScore, AdvantageTDScore, PolicyRegretScore, MonteCarloAdvantageScore)
}


def parse_score_models(items: Iterable[str] | None) -> tuple[str, ...]:
    """Score model names from repeated / comma-separated ``--score`` values, in order, no repeats."""
    names: list[str] = []
    for item in items or ():
        for name in str(item).split(","):
            name = name.strip()
            if not name:
                continue
            if name not in SCORE_MODELS:
                raise PplkitError(f"unknown score model {name!r}", f"use one of {', '.join(SCORE_MODELS)}")
            if name not in names:
                names.append(name)
    return tuple(names)


def check_oracle_spaces(model: Any, rollouts: Any) -> None:
    """Raise unless the oracle's observation and action spaces match the rollouts'."""
    obs_shape = tuple(getattr(model.observation_space, "shape", ()) or ())
    if obs_shape != tuple(rollouts.observations.shape[1:]):
        raise PplkitError(
            f"the oracle expects observations of shape {obs_shape}, the rollouts have {tuple(rollouts.observations.shape[1:])}",
            "label with the oracle of the environment the rollouts were recorded on",
        )
    o_space, r_space = model.action_space, rollouts.action_space
    same = (
        getattr(o_space, "shape", None) == getattr(r_space, "shape", None)
        and np.allclose(np.asarray(o_space.low, np.float64), np.asarray(r_space.low, np.float64))
        and np.allclose(np.asarray(o_space.high, np.float64), np.asarray(r_space.high, np.float64))
    )
    if not same:
        raise PplkitError(
            f"the oracle's action space {o_space} differs from the rollouts' {r_space}",
            "label with the oracle of the environment the rollouts were recorded on",
        )
    if getattr(model.actor, "use_sde", False):
        raise PplkitError("the oracle uses gSDE exploration", "use a SAC oracle trained with use_sde=False")


def check_densities(rollouts: Any, segments: Segments) -> None:
    """Raise before any critic work if a segment comes from a policy without a density (policy-regret)."""
    for row in np.unique(segments.policy):
        p = rollouts.policies[int(row)]
        if p.kind not in ("sac", "gaussian-noise", "scripted", "random"):
            raise PplkitError(
                f"policy-regret needs KL(β ‖ π*), but segments come from policy {p.id!r}, which is {p.kind} (no density)",
                "label them with --score advantage, or leave that policy out with --policy-shares",
            )


def compute_scores(
    names: Iterable[str], rollouts: Any, segments: Segments, *, model: Any = None, alpha: float = 0.0,
    config: CriticConfig = CriticConfig(), progress: ProgressFn | None = None, executor: Executor | None = None,
    noise_keys: np.ndarray | None = None, monte_carlo: MonteCarloConfig | None = None,
    mc_progress: ProgressFn | None = None,
) -> tuple[dict[str, SegmentScores], PassStats]:
    """Scores of ``segments`` under each named model, sharing one per-step critic pass.

    The steps any model needs are united first, so each distinct step is evaluated once;
    ``executor`` runs that pass as units (:func:`estimate_steps`). ``noise_keys (T,)``: the
    step ids keying the Monte-Carlo draws (:func:`estimate_steps`).

    ``mc-advantage`` rolls π* out from the segments' two states each (each distinct state
    once, one unit per episode, on ``executor`` when given): ``monte_carlo`` says how
    (default: K = 8, H = 400, ``config.seed``, N = ``config.value_samples`` for the
    bootstrap); ``mc_progress(env_steps_done, env_steps_total)`` follows it (default:
    ``progress``). Every refusal (no simulator states, an actor not runnable in numpy, too
    many env steps, an oracle of other spaces, a behaviour policy without a density for
    policy-regret) comes before the critic pass. ``config`` was checked when built
    (:class:`CriticConfig`); policy-regret's ``bootstrap`` tail needs γ < 1, which
    :class:`pplkit.label.config.LabelConfig` refuses otherwise (here γ = 1 raises ``ValueError``).
    """
    models = [SCORE_MODELS[n]() for n in names]
    layout = EpisodeLayout(np.asarray(rollouts.episode_offset, np.int64), np.asarray(rollouts.episode_length, np.int64))
    T = rollouts.n_steps
    terminated = np.asarray(rollouts.episode_terminated, dtype=bool)
    estimates = None
    mc_values = None
    stats = PassStats()
    if any(m.uses_critic for m in models):
        if model is None:
            needing = [m.name for m in models if m.uses_critic]
            raise PplkitError(f"score model(s) {', '.join(needing)} need an oracle", "pass --oracle ZOO_DIR_OR_ZIP, or use --score reward")
        check_oracle_spaces(model, rollouts)
        if any(isinstance(m, PolicyRegretScore) for m in models):
            check_densities(rollouts, segments)
        plan = None
        if any(m.uses_rollouts for m in models):
            from pplkit.label.monte_carlo import MonteCarloConfig, plan_values

            settings = monte_carlo or MonteCarloConfig(seed=config.seed, bootstrap_samples=config.value_samples)
            plan = plan_values(rollouts, model, alpha, segments.step_index, segments.length, config.gamma, settings)
        value_mask = np.zeros(T, dtype=bool)
        kl_mask = np.zeros(T, dtype=bool)
        open_end = ~terminated
        window = window_of(config.truncation_tail, config.tail_window, config.gamma) if 0 < config.gamma < 1 else None
        for m in models:
            vs = m.value_steps(segments, T)
            if vs is not None:
                value_mask |= vs
            ks = m.kl_steps(segments, layout, open_end, window)
            if ks is not None:
                kl_mask |= ks
        if value_mask.any() or kl_mask.any():
            # the pass runs on torch: imported here, so that the score models' table (read by
            # LabelConfig at `pplkit label --help`) imports no torch
            from pplkit.label.critic_pass import estimate_steps

            estimates = estimate_steps(model, alpha, rollouts, value_mask, kl_mask, config, progress, executor, noise_keys)
            stats = estimates.stats
        if plan is not None:
            from pplkit.label.monte_carlo import Critic, run_values

            mc_values = run_values(plan, Critic(model, float(alpha)), executor=executor,
                                   progress=mc_progress if mc_progress is not None else progress)
            stats.mc_states, stats.mc_env_steps = len(plan.states.keys), mc_values.env_steps
            stats.mc_seconds = mc_values.seconds
    ctx = ScoreContext(np.asarray(rollouts.rewards, dtype=np.float64), layout, segments, config.gamma, estimates, float(alpha),
                       terminated, config.truncation_tail, config.tail_window, mc_values)
    results = {m.name: m.compute(ctx) for m in models}
    return results, stats
