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
import math
import time
from collections.abc import Callable, Iterable
from typing import Any, ClassVar

import numpy as np
import torch

from pplkit.distributions import (
    censored_gaussian_log_prob,
    censored_sample,
    gaussian_kl,
    squashed_log_prob,
    squashed_log_prob_of_noise,
    squashed_sample,
    uniform_log_prob,
)
from pplkit.errors import PplkitError
from pplkit.executor import Executor, Unit, unit_count
from pplkit.label.segments import Segments, covered_steps
from pplkit.label.truncation import DEFAULT_TAIL, check_tail, tail_rows, tail_values, window_of
from pplkit.record.policies import ActionScaler
from pplkit.threads import torch_threads

Q_REDUCTIONS = ("mean", "min")
# Random-stream ids under the user's seed (numpy SeedSequence([seed, stream, page])).
STREAM_VALUE_ACTIONS = 2
STREAM_KL = 3
# Steps per noise page: draws are generated page by page from a generator seeded by the page.
NOISE_PAGE_STEPS = 64
ProgressFn = Callable[[int, int], None]


# ---------------------------------------------------------------- discounted sums in O(T)


@dataclasses.dataclass(frozen=True)
class EpisodeLayout:
    """Flat per-step arrays cut into episodes: episode e is rows offset[e] : offset[e]+length[e].

    ``offset (E,) int64``, ``length (E,) int64``; ``start_of (T,)`` / ``end_of (T,)`` the first
    row and one past the last row of each step's episode.
    """

    offset: np.ndarray
    length: np.ndarray

    @classmethod
    def from_lengths(cls, lengths: Iterable[int]) -> EpisodeLayout:
        """Layout of consecutive episodes of the given lengths."""
        length = np.asarray(list(lengths) if not isinstance(lengths, np.ndarray) else lengths, dtype=np.int64)
        return cls(np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64) if length.size else length, length)

    @property
    def n_steps(self) -> int:
        """T."""
        return int(self.length.sum())

    @property
    def start_of(self) -> np.ndarray:
        """(T,) int64 first row of each step's episode."""
        return np.repeat(self.offset, self.length)

    @property
    def end_of(self) -> np.ndarray:
        """(T,) int64 one past the last row of each step's episode."""
        return np.repeat(self.offset + self.length, self.length)

    def suffix_sums(self, x: np.ndarray, q: float) -> np.ndarray:
        """R_t = Σ_{u=t}^{end−1} q^(u−t) x_u within each episode, (T,) float64; 0 ≤ q ≤ 1."""
        return _suffix_discounted_sums(np.asarray(x, dtype=np.float64), self.offset, self.length, float(q))

    def prefix_sums(self, x: np.ndarray, q: float) -> np.ndarray:
        """F_t = Σ_{u=start}^{t} q^(t−u) x_u within each episode, (T,) float64; 0 ≤ q ≤ 1."""
        x = np.asarray(x, dtype=np.float64)[::-1]
        lengths = self.length[::-1]
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if lengths.size else lengths
        return _suffix_discounted_sums(np.ascontiguousarray(x), offsets, lengths, float(q))[::-1]


def _suffix_discounted_sums(x: np.ndarray, offsets: np.ndarray, lengths: np.ndarray, q: float) -> np.ndarray:
    """Blocked reverse discounted cumsum, O(T), numerically stable for any episode length.

    The textbook vectorisation Σ_u q^u x_u / q^t under- and overflows for long episodes, so:
    split each episode into blocks of B steps; inside a block weight by q^col (col < B,
    no underflow), take reversed cumsums, rescale by q^−col; then carry R from the next block
    start, whose values are the same problem one level up with discount q^B.
    """
    n = len(x)
    if n == 0 or q == 0.0 or lengths.max() <= 1:
        return x.copy()
    if not 0.0 < q <= 1.0:
        raise ValueError(f"discount {q} outside (0, 1]")
    groups = len(lengths)
    # B: no q^B underflow (≥ 1e-150) and padding ≤ n (B ≤ mean length).
    cap = 1024 if q == 1.0 else max(2, int(150 * math.log(10) / -math.log(q)))
    B = int(max(2, min(int(lengths.max()), cap, math.ceil(n / groups))))
    pos = np.arange(n, dtype=np.int64) - np.repeat(offsets, lengths)
    n_blocks = -(-lengths // B)
    block_offset = np.concatenate([[0], np.cumsum(n_blocks)[:-1]]).astype(np.int64)
    local_block = pos // B
    col = pos % B
    block = np.repeat(block_offset, lengths) + local_block
    powers = q ** np.arange(B + 1, dtype=np.float64)
    grid = np.zeros((int(n_blocks.sum()), B), dtype=np.float64)
    grid[block, col] = x * powers[col]
    suffix = np.cumsum(grid[:, ::-1], axis=1)[:, ::-1]
    local = suffix[block, col] / powers[col]
    if n_blocks.max() <= 1:
        return local
    at_block_start = _suffix_discounted_sums(suffix[:, 0].copy(), block_offset, n_blocks, q**B)
    has_next = local_block + 1 < np.repeat(n_blocks, lengths)
    carry = np.where(has_next, at_block_start[np.minimum(block + 1, len(at_block_start) - 1)], 0.0)
    return local + powers[B - col] * carry


@dataclasses.dataclass(frozen=True)
class WindowWeights:
    """Per-step weights of a window: w_k = exp(log_w0 + k·log_q), k = 0 … n−1.

    The plain discounted score is ``(0, log γ)``; B-Pref's myopic teacher times the discount is
    ``((L−1) log γ_m, log γ − log γ_m)``, i.e. w_k = γ^k γ_m^(L−1−k).
    """

    log_w0: float
    log_q: float

    @classmethod
    def discounted(cls, gamma: float) -> WindowWeights:
        """w_k = γ^k."""
        return cls(0.0, math.log(gamma))

    @classmethod
    def myopic(cls, gamma: float, myopic_gamma: float, length: int) -> WindowWeights:
        """w_k = γ^k · γ_m^(L−1−k) (B-Pref: the last step weighs 1, earlier ones γ_m per step back)."""
        return cls((length - 1) * math.log(myopic_gamma), math.log(gamma) - math.log(myopic_gamma))

    def squared(self) -> WindowWeights:
        """Weights w_k² (for variances)."""
        return WindowWeights(2 * self.log_w0, 2 * self.log_q)


def window_sums(x: np.ndarray, layout: EpisodeLayout, first: np.ndarray, n: np.ndarray | int,
                log_w0: np.ndarray | float, log_q: float) -> np.ndarray:
    """Σ_{k<n} exp(log_w0 + k log_q) x_{first+k} per window, (W,) float64, in O(T + W).

    Windows must lie inside one episode. With log_q ≤ 0 it is R_first − q^n R_{first+n} of the
    suffix sums R (no cancellation: both terms have the window's scale); with log_q > 0 the
    mirror image on prefix sums, anchored at the window's last (heaviest) step.
    """
    first = np.asarray(first, dtype=np.int64)
    n = np.broadcast_to(np.asarray(n, dtype=np.int64), first.shape)
    log_w0 = np.broadcast_to(np.asarray(log_w0, dtype=np.float64), first.shape)
    T = len(x)
    if log_q <= 0:
        q = math.exp(log_q)
        R = np.append(layout.suffix_sums(x, q), 0.0)
        end = first + n
        after = np.where(end >= layout.end_of[first], T, end)
        return np.exp(log_w0) * (R[first] - q ** n.astype(np.float64) * R[after])
    q = math.exp(-log_q)
    F = np.append(layout.prefix_sums(x, q), 0.0)
    last = first + n - 1
    before = np.where(first <= layout.start_of[first], T, first - 1)
    return np.exp(log_w0 + (n - 1) * log_q) * (F[last] - q ** n.astype(np.float64) * F[before])


# ---------------------------------------------------------------- seeded draws keyed by step


class StepNoise:
    """Random draws for recorded steps, a pure function of (seed, stream, step row).

    Rows are grouped in pages of :data:`NOISE_PAGE_STEPS`; page p is drawn from its own
    ``torch.Generator`` seeded by ``SeedSequence([seed, stream, p])`` (never torch's global
    RNG). So step t gets the same ``(samples, act_dim)`` draws however steps are batched,
    deduplicated or repeated — the per-step pass and a per-segment recomputation agree.
    """

    def __init__(self, seed: int, stream: int, samples: int, act_dim: int, distribution: str = "normal",
                 keys: np.ndarray | None = None) -> None:
        if distribution not in ("normal", "uniform"):
            raise ValueError(f"unknown distribution {distribution!r}")
        self.seed, self.stream, self.samples, self.act_dim = int(seed), int(stream), int(samples), int(act_dim)
        self.distribution = distribution
        # keys (T,) int64 ≥ 0: step row t draws as step keys[t] (a teacher's query keyed by the
        # steps' ids elsewhere); None: as itself.
        self.keys = None if keys is None else np.asarray(keys, dtype=np.int64)
        self._cache: dict[int, torch.Tensor] = {}

    def _page(self, page: int) -> torch.Tensor:
        cached = self._cache.get(page)
        if cached is not None:
            return cached
        state = np.random.SeedSequence([self.seed, self.stream, page]).generate_state(1, dtype=np.uint64)[0]
        gen = torch.Generator().manual_seed(int(state))
        shape = (NOISE_PAGE_STEPS, self.samples, self.act_dim)
        draw = torch.randn(shape, generator=gen) if self.distribution == "normal" else torch.rand(shape, generator=gen)
        if len(self._cache) >= 4:  # batches walk the steps in order: a few pages suffice
            self._cache.pop(next(iter(self._cache)))
        self._cache[page] = draw
        return draw

    def draw(self, steps: np.ndarray) -> torch.Tensor:
        """Draws for step rows ``steps (n,)``: (n, samples, act_dim) float32 (of ``keys[steps]`` when keyed)."""
        steps = np.asarray(steps, dtype=np.int64)
        if self.keys is not None:
            steps = self.keys[steps]
        pages, inverse = np.unique(steps // NOISE_PAGE_STEPS, return_inverse=True)
        stacked = torch.cat([self._page(int(p)) for p in pages]) if len(pages) > 1 else self._page(int(pages[0]))
        rows = torch.from_numpy(inverse.reshape(-1) * NOISE_PAGE_STEPS + steps % NOISE_PAGE_STEPS)
        return stacked[rows]


# ---------------------------------------------------------------- per-step oracle quantities


def check_gamma(gamma: float) -> None:
    """Raise :class:`PplkitError` unless the discount γ lies in (0, 1]."""
    if not (math.isfinite(gamma) and 0.0 < gamma <= 1.0):
        raise PplkitError(f"--gamma {gamma} is outside (0, 1]", "pass a discount such as 0.99")


@dataclasses.dataclass(frozen=True)
class CriticConfig:
    """Settings of the per-step critic pass.

    Attributes:
        gamma: discount γ in (0, 1].
        value_samples: N actions drawn from π*(·|s) per state for V and V_soft (≥ 2).
        q_reduce: ``mean`` or ``min`` over the twin critics.
        kl_samples: M Monte-Carlo samples for the KL of non-``sac`` behaviour kinds (≥ 1).
        batch_size: (state, action) pairs per critic forward pass.
        seed: seed of the action draws (streams :data:`STREAM_VALUE_ACTIONS`, :data:`STREAM_KL`).
        truncation_tail: ``bootstrap`` or ``zero``, the KL after a truncated episode's end
            (:mod:`pplkit.label.truncation`; policy-regret only).
        tail_window: W of ``bootstrap`` in steps; ``None`` = round(1/(1 − γ)).
    """

    gamma: float = 0.99
    value_samples: int = 64
    q_reduce: str = "mean"
    kl_samples: int = 64
    batch_size: int = 65536
    seed: int = 0
    truncation_tail: str = DEFAULT_TAIL
    tail_window: int | None = None

    def check(self) -> None:
        """Raise :class:`PplkitError` for a setting out of range."""
        check_gamma(self.gamma)
        if self.value_samples < 2:
            raise PplkitError(
                f"--value-samples {self.value_samples} is below 2",
                "V needs N ≥ 2 sampled actions (its standard error needs two); CPL uses 64",
            )
        if self.q_reduce not in Q_REDUCTIONS:
            raise PplkitError(f"unknown --q-reduce {self.q_reduce!r}", f"use one of {', '.join(Q_REDUCTIONS)}")
        if self.kl_samples < 1:
            raise PplkitError(f"kl_samples {self.kl_samples} is below 1", "pass a positive number of samples")
        if self.batch_size < 1:
            raise PplkitError(f"--batch-size {self.batch_size} is below 1", "pass e.g. 65536 (state, action) pairs")
        if self.seed < 0:
            raise PplkitError(f"--seed {self.seed} is negative", "pass a seed ≥ 0")


@dataclasses.dataclass
class PassStats:
    """What the critic pass did: distinct states, (state, action) critic evaluations, seconds."""

    value_states: int = 0
    critic_pairs: int = 0
    kl_states: int = 0
    critic_seconds: float = 0.0
    kl_seconds: float = 0.0


@dataclasses.dataclass
class StepEstimates:
    """Per-step oracle quantities, (T,) float64; 0 where ``has_value`` / ``has_kl`` is false.

    ``q`` = Q(s_t, a_t) of the recorded action; ``v``/``v_var`` = V(s_t) and the variance of
    that N-sample mean; ``v_soft``/``v_soft_var`` likewise for V_soft; ``kl`` = KL(β ‖ π*)(s_t).
    """

    q: np.ndarray
    v: np.ndarray
    v_var: np.ndarray
    v_soft: np.ndarray
    v_soft_var: np.ndarray
    kl: np.ndarray
    has_value: np.ndarray
    has_kl: np.ndarray
    stats: PassStats


def value_batch_states(config: CriticConfig) -> int:
    """States per batch of :func:`evaluate_values`: ``batch_size`` pairs over N + 1 actions each."""
    return max(1, config.batch_size // (config.value_samples + 1))


def kl_batch_states(config: CriticConfig) -> int:
    """States per batch of :func:`evaluate_kl`: ``batch_size`` pairs over M + 1 samples each."""
    return max(1, config.batch_size // (config.kl_samples + 1))


class Workspace:
    """Flat float buffers reused from batch to batch, so big intermediates are allocated once per pass.

    Why: a critic batch of the default 65,536 (state, action) pairs has (65,536, 256) float32
    hidden layers, 64 MiB each. glibc's ``malloc`` serves blocks above its mmap threshold
    (at most 32 MiB) by ``mmap`` and returns them by ``munmap`` on free, so every batch got
    fresh pages from the kernel: one page fault (and a kernel-zeroed 4 KiB page) per 4 KiB,
    about one fault per (state, action) pair — a third of the pass's CPU time was system
    time. Writing the layers into the same buffers (``out=``) runs the same kernels on the
    same shapes, so the numbers are bit-identical; only the page faults go.

    ``get(slot, rows, cols)`` is a contiguous ``(rows, cols)`` view at the start of the slot's
    buffer (grown when too small; its old content is never read: every use overwrites it).
    """

    def __init__(self) -> None:
        self._buffers: dict[int, torch.Tensor] = {}

    def get(self, slot: int, rows: int, cols: int, dtype: torch.dtype) -> torch.Tensor:
        """A ``(rows, cols)`` tensor of ``dtype`` on the buffer of ``slot`` (content undefined)."""
        n = rows * cols
        buf = self._buffers.get(slot)
        if buf is None or buf.dtype != dtype or buf.numel() < n:
            buf = torch.empty(n, dtype=dtype)
            self._buffers[slot] = buf
        return buf[:n].view(rows, cols)

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffers."""
        return sum(b.numel() * b.element_size() for b in self._buffers.values())


def _rest_of_mlp(q_net: torch.nn.Sequential, hidden: torch.Tensor, work: Workspace | None = None,
                 slot: int = 0) -> torch.Tensor:
    """Layers 1… of an SB3 critic MLP; ReLUs in place on our own intermediate (saves a copy).

    With ``work``, every plain ``Linear`` but the last writes into a workspace buffer
    (``torch.addmm(b, x, Wᵀ, out=…)``, what ``Linear`` computes, on the same shapes), alternating
    between two slots other than ``slot``, the one ``hidden`` lives in; the last layer's small
    output is a fresh tensor, so the twin critics' outputs never share a buffer.
    """
    layers = list(q_net)[1:]
    for i, layer in enumerate(layers):
        if type(layer) is torch.nn.ReLU:
            hidden = hidden.relu_()
        elif work is not None and type(layer) is torch.nn.Linear and i < len(layers) - 1:
            slot = 2 if slot == 1 else 1
            out = work.get(slot, hidden.shape[0], layer.out_features, hidden.dtype)
            if layer.bias is not None:
                hidden = torch.addmm(layer.bias, hidden, layer.weight.T, out=out)
            else:
                hidden = torch.mm(hidden, layer.weight.T, out=out)
        else:
            hidden = layer(hidden)
            slot = -1
    return hidden


class CriticOnActions:
    """Q of M actions per state: ``(obs (B, D), actions (B, M, A)) → (B, M)``, twin critics reduced.

    Same numbers as ``model.critic(obs repeated M times, actions)`` (SB3's ``ContinuousCritic``:
    features, concat with the action, one MLP per critic), but the per-state work is done
    once per state, not M times: the features, and the state part of each critic's first
    layer W [f; a] + b = (W_f f + b) + W_a a (an exact split of the same affine map; float32
    rounding differs by ~1e-7). Critics of another structure are called as they are.

    The (B·M, H) hidden layers go into a :class:`Workspace` that lives as long as this object
    (one pass of :func:`evaluate_values`), so batch after batch reuses the same memory instead
    of asking the kernel for fresh pages (see :class:`Workspace`); with autograd on (a caller
    outside ``inference_mode``/``no_grad``) it allocates as a plain forward does.
    """

    def __init__(self, model: Any, q_reduce: str) -> None:
        self.critic = model.critic
        self.q_reduce = q_reduce
        self.work = Workspace()
        c = self.critic
        self.split = (hasattr(c, "q_networks") and hasattr(c, "extract_features") and hasattr(c, "features_extractor")
                      and type(c).forward.__qualname__ == "ContinuousCritic.forward")

    def _reduce(self, qs: torch.Tensor) -> torch.Tensor:
        return qs.mean(dim=1) if self.q_reduce == "mean" else qs.min(dim=1).values

    def __call__(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        B, M, A = actions.shape
        flat_a = actions.reshape(B * M, A)
        if not self.split:
            o = obs[:, None, :].expand(B, M, obs.shape[1]).reshape(B * M, obs.shape[1])
            return self._reduce(torch.cat(self.critic(o, flat_a), dim=1)).reshape(B, M)
        work = None if torch.is_grad_enabled() else self.work  # out= does not take part in autograd
        features = self.critic.extract_features(obs, self.critic.features_extractor)  # (B, F)
        F = features.shape[1]
        outs = []
        for q_net in self.critic.q_networks:
            first = q_net[0] if isinstance(q_net, torch.nn.Sequential) and len(q_net) > 0 else None
            if isinstance(first, torch.nn.Linear) and first.in_features == F + A:
                w = first.weight
                per_state = features @ w[:, :F].T  # (B, H): once per state
                if first.bias is not None:
                    per_state = per_state + first.bias
                w_a = w[:, F:].T
                if work is None:
                    hidden = flat_a @ w_a
                else:
                    hidden = torch.mm(flat_a, w_a, out=work.get(0, B * M, w.shape[0], flat_a.dtype))
                hidden = hidden.view(B, M, -1).add_(per_state[:, None, :]).view(B * M, -1)
                outs.append(_rest_of_mlp(q_net, hidden, work, 0))
            else:
                f = features[:, None, :].expand(B, M, F).reshape(B * M, F)
                outs.append(q_net(torch.cat([f, flat_a], dim=1)))
        return self._reduce(torch.cat(outs, dim=1)).reshape(B, M)


def evaluate_values(
    model: Any, alpha: float, obs: np.ndarray, unit_actions: np.ndarray, steps: np.ndarray, config: CriticConfig,
    progress: ProgressFn | None = None, noise: StepNoise | None = None, noise_keys: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """Q(s,a_t), V, Var V̂, V_soft, Var V̂_soft at ``steps (n,)``: five (n,) float64 arrays.

    ``obs (T, obs_dim)`` float32, ``unit_actions (T, act_dim)`` recorded actions in [−1, 1]
    units. Per state one actor forward gives μ*, log σ*; N actions a_i = tanh(μ* + σ* ε_i) with
    ε from :class:`StepNoise`; log π*(a_i|s) = Σ log N(μ*+σ*ε_i; μ*, σ*) − Σ log(1 − a_i² + 1e-6)
    (SB3's ``log_prob_from_params``); then the critics on the N+1 actions (the recorded one
    first) through :class:`CriticOnActions`. ``noise_keys (T,)``: the ids that key each row's
    draws (:class:`StepNoise`; default the row).
    """
    steps = np.asarray(steps, dtype=np.int64)
    n = len(steps)
    N = config.value_samples
    act_dim = unit_actions.shape[1]
    noise = noise or StepNoise(config.seed, STREAM_VALUE_ACTIONS, N, act_dim, keys=noise_keys)
    out = np.zeros((5, n), dtype=np.float64)
    per_batch = value_batch_states(config)
    critic = CriticOnActions(model, config.q_reduce)
    with torch.inference_mode():
        for lo in range(0, n, per_batch):
            idx = steps[lo:lo + per_batch]
            B = len(idx)
            o = torch.from_numpy(np.ascontiguousarray(obs[idx], dtype=np.float32))
            taken = torch.from_numpy(np.ascontiguousarray(unit_actions[idx], dtype=np.float32))
            mean, log_std, _ = model.actor.get_action_dist_params(o)
            eps = noise.draw(idx)  # (B, N, A)
            a = squashed_sample(mean[:, None, :], log_std[:, None, :], eps)  # (B, N, A)
            log_pi = squashed_log_prob_of_noise(eps, log_std[:, None, :], a)  # (B, N)
            acts = torch.cat([taken[:, None, :], a], dim=1)  # (B, N+1, A), the recorded action first
            q = critic(o, acts).double()  # (B, N+1)
            q_samples = q[:, 1:]
            soft = q_samples - float(alpha) * log_pi.double()
            out[0, lo:lo + B] = q[:, 0].numpy()
            out[1, lo:lo + B] = q_samples.mean(dim=1).numpy()
            out[2, lo:lo + B] = q_samples.var(dim=1).numpy() / N
            out[3, lo:lo + B] = soft.mean(dim=1).numpy()
            out[4, lo:lo + B] = soft.var(dim=1).numpy() / N
            if progress is not None:
                progress(lo + B, n)
    return tuple(out)


def _oracle_log_prob_flat(mean: torch.Tensor, log_std: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """SB3's log π*(a|s) for a (B, M, A) of actions at (B, A) params → (B, M) float64."""
    B, M, A = a.shape
    lp = squashed_log_prob(
        mean[:, None, :].expand(B, M, A).reshape(B * M, A), log_std[:, None, :].expand(B, M, A).reshape(B * M, A),
        a.reshape(B * M, A),
    )
    return lp.reshape(B, M).double()


def evaluate_kl(
    model: Any, rollouts: Any, steps: np.ndarray, config: CriticConfig, noise: StepNoise | None = None,
    noise_keys: np.ndarray | None = None,
) -> np.ndarray:
    """KL(β(·|s_t) ‖ π*(·|s_t)) at ``steps (n,)``, (n,) float64 — closed form or Monte-Carlo by kind.

    ``sac``: :func:`gaussian_kl` of the stored pre-tanh params vs the oracle's. ``gaussian-noise``
    (and ``scripted``, the same censored Gaussian around the expert) and ``random``: the seeded
    estimates of the module doc. ``deterministic``: PplkitError. ``noise_keys (T,)``: the ids
    that key each row's Monte-Carlo draws (default the row).
    """
    steps = np.asarray(steps, dtype=np.int64)
    kinds = np.array([p.kind for p in rollouts.policies], dtype=object)
    act_dim = rollouts.actions.shape[1]
    M = config.kl_samples
    normal = noise or StepNoise(config.seed, STREAM_KL, M, act_dim, "normal", keys=noise_keys)
    uniform = StepNoise(config.seed, STREAM_KL + 100, M, act_dim, "uniform", keys=noise_keys)
    out = np.zeros(len(steps), dtype=np.float64)
    per_batch = kl_batch_states(config)
    step_policy = np.asarray(rollouts.policy, dtype=np.int64)
    with torch.inference_mode():
        for lo in range(0, len(steps), per_batch):
            idx = steps[lo:lo + per_batch]
            o = torch.from_numpy(np.ascontiguousarray(rollouts.observations[idx], dtype=np.float32))
            mean, log_std, _ = model.actor.get_action_dist_params(o)
            pol = step_policy[idx]
            for row in np.unique(pol):
                sel = np.nonzero(pol == row)[0]
                kind = kinds[row]
                rows = idx[sel]
                m, ls = mean[sel], log_std[sel]
                if kind == "sac":
                    out[lo + sel] = gaussian_kl(rollouts.dist_mean[rows], rollouts.dist_log_std[rows], m.numpy(), ls.numpy())
                elif kind in ("gaussian-noise", "scripted"):  # censored Gaussians around the stored centre
                    centre = torch.from_numpy(np.ascontiguousarray(rollouts.dist_mean[rows], dtype=np.float32))
                    p = rollouts.policies[row]
                    sigma = p.noise_sigma if np.isfinite(p.noise_sigma) else float(np.exp(np.mean(rollouts.dist_log_std[rows])))
                    a = censored_sample(centre[:, None, :], sigma, normal.draw(rows))  # (n, M, A)
                    n_rows = len(rows)
                    log_beta = censored_gaussian_log_prob(
                        centre[:, None, :].expand(n_rows, M, act_dim).reshape(-1, act_dim).numpy(), sigma,
                        a.reshape(-1, act_dim).numpy(),
                    ).reshape(n_rows, M)
                    out[lo + sel] = (log_beta - _oracle_log_prob_flat(m, ls, a).numpy()).mean(axis=1)
                elif kind == "random":
                    a = 2.0 * uniform.draw(rows) - 1.0
                    log_beta = uniform_log_prob(act_dim)
                    out[lo + sel] = (log_beta - _oracle_log_prob_flat(m, ls, a).numpy()).mean(axis=1)
                else:
                    raise PplkitError(
                        f"policy-regret needs KL(β ‖ π*), but policy {rollouts.policies[row].id!r} is {kind} (no density)",
                        "label its segments with --score advantage, or leave it out with --policies",
                    )
    return out


def future_kl(kl: np.ndarray, layout: EpisodeLayout, gamma: float, tail: np.ndarray | None = None) -> np.ndarray:
    """K_t = γ (KL_{t+1} + K_{t+1}) = Σ_{l≥1} γ^l KL_{t+l} within each episode, (T,) float64.

    ``tail (E,)`` is C, the discounted KL after each episode's last recorded step
    (:func:`pplkit.label.truncation.tail_values`): K_{T−1} = γ C, and K_t gains γ^(T−t) C.
    ``None`` means C = 0 (K at the last recorded step is 0).
    """
    R = layout.suffix_sums(kl, gamma)  # R_t = KL_t + γ R_{t+1}
    nxt = np.append(R[1:], 0.0)
    end_of = layout.end_of
    t = np.arange(len(kl))
    last = t + 1 >= end_of
    K = np.where(last, 0.0, gamma * nxt)
    if tail is not None:
        C = np.repeat(np.asarray(tail, dtype=np.float64), layout.length)
        K = K + np.power(float(gamma), (end_of - t).astype(np.float64)) * C
    return K


def estimate_steps(
    model: Any, alpha: float, rollouts: Any, value_steps: np.ndarray | None, kl_steps: np.ndarray | None,
    config: CriticConfig, progress: ProgressFn | None = None, executor: Executor | None = None,
    noise_keys: np.ndarray | None = None,
) -> StepEstimates:
    """Run the per-step passes: values at the ``value_steps (T,) bool`` mask, KL at ``kl_steps``.

    With ``executor`` each pass runs as its units, chunks of whole batches
    (:func:`critic_chunks`): the same numbers. ``noise_keys (T,) int64``: the step ids that key
    the random draws (:class:`StepNoise`; ``None``: the rows themselves); not with ``executor``.
    """
    if executor is not None and noise_keys is not None:
        raise ValueError("noise_keys are not passed to executor units")
    T = rollouts.n_steps
    zeros = lambda: np.zeros(T, dtype=np.float64)  # noqa: E731
    est = StepEstimates(zeros(), zeros(), zeros(), zeros(), zeros(), zeros(), np.zeros(T, bool), np.zeros(T, bool), PassStats())
    scaler = ActionScaler(rollouts.action_space)
    shared = None if executor is None else (executor.share(model), executor.share(rollouts))  # once for both passes
    if value_steps is not None and value_steps.any():
        rows = np.nonzero(value_steps)[0]
        t0 = time.perf_counter()
        unit_actions = scaler.scale(rollouts.actions)
        if executor is None:
            q, v, v_var, vs, vs_var = evaluate_values(model, alpha, rollouts.observations, unit_actions, rows, config, progress,
                                                      noise_keys=noise_keys)
        else:
            q, v, v_var, vs, vs_var = _values_on(executor, shared, alpha, unit_actions, rows, config, progress)
        for name, values in (("q", q), ("v", v), ("v_var", v_var), ("v_soft", vs), ("v_soft_var", vs_var)):
            getattr(est, name)[rows] = values
        est.has_value[rows] = True
        est.stats.value_states = len(rows)
        est.stats.critic_pairs = len(rows) * (config.value_samples + 1)
        est.stats.critic_seconds = time.perf_counter() - t0
    if kl_steps is not None and kl_steps.any():
        rows = np.nonzero(kl_steps)[0]
        t0 = time.perf_counter()
        est.kl[rows] = (evaluate_kl(model, rollouts, rows, config, noise_keys=noise_keys) if executor is None
                        else _kl_on(executor, shared, rows, config))
        est.has_kl[rows] = True
        est.stats.kl_states = len(rows)
        est.stats.kl_seconds = time.perf_counter() - t0
    return est


# ---------------------------------------------------------------- the per-step passes as units


def critic_chunks(n: int, per_batch: int, units: int) -> list[tuple[int, int]]:
    """Row ranges ``[lo, hi)`` cutting ``n`` rows into about ``units`` runs of whole batches.

    Each chunk starts on a batch boundary of the whole pass, so the batches that
    :func:`evaluate_values` / :func:`evaluate_kl` form inside a chunk are exactly the whole
    pass's batches, and their floats (which depend on a batch's make-up) are the same.
    """
    batches = -(-n // per_batch)
    size = per_batch * -(-batches // max(1, units))
    return [(lo, min(n, lo + size)) for lo in range(0, n, size)]


def values_unit(threads: int, model: Any, alpha: float, rollouts: Any, unit_actions: np.ndarray, steps: np.ndarray,
                config: CriticConfig) -> np.ndarray:
    """:func:`evaluate_values` at ``steps`` as one (5, n) array, on ``threads`` torch threads (one unit)."""
    with torch_threads(threads):
        return np.stack(evaluate_values(model, alpha, rollouts.observations, unit_actions, steps, config))


def kl_unit(threads: int, model: Any, rollouts: Any, steps: np.ndarray, config: CriticConfig) -> np.ndarray:
    """:func:`evaluate_kl` at ``steps``, (n,), on ``threads`` torch threads (one unit)."""
    with torch_threads(threads):
        return evaluate_kl(model, rollouts, steps, config)


def _values_on(executor: Executor, shared: tuple[Any, Any], alpha: float, unit_actions: np.ndarray, rows: np.ndarray,
               config: CriticConfig, progress: ProgressFn | None) -> np.ndarray:
    """The value pass at ``rows`` as units of ``executor``: (5, n), the numbers of :func:`evaluate_values`.

    ``shared`` = the shared (model, rollouts). Units use this process's torch thread count
    (and occupy that many CPUs): a matrix product's rounding can depend on it.
    """
    threads = torch.get_num_threads()
    chunks = critic_chunks(len(rows), value_batch_states(config), unit_count(executor))
    model, rollouts = shared
    args = (model, float(alpha), rollouts, executor.share(unit_actions))
    units = [Unit(f"critic values of steps {lo}-{hi - 1} of {len(rows)}", values_unit, (threads, *args, rows[lo:hi], config),
                  cpus=threads) for lo, hi in chunks]
    out = np.zeros((5, len(rows)), dtype=np.float64)
    done = [0]

    def keep(i: int, values: np.ndarray) -> None:
        lo, hi = chunks[i]
        out[:, lo:hi] = values
        done[0] += hi - lo
        if progress is not None:
            progress(done[0], len(rows))

    executor.run(units, on_result=keep)
    return out


def _kl_on(executor: Executor, shared: tuple[Any, Any], rows: np.ndarray, config: CriticConfig) -> np.ndarray:
    """The KL pass at ``rows`` as units of ``executor``: the numbers of :func:`evaluate_kl`."""
    threads = torch.get_num_threads()
    chunks = critic_chunks(len(rows), kl_batch_states(config), unit_count(executor))
    units = [Unit(f"critic KL of steps {lo}-{hi - 1} of {len(rows)}", kl_unit, (threads, *shared, rows[lo:hi], config),
                  cpus=threads) for lo, hi in chunks]
    return np.concatenate(executor.run(units)) if units else np.zeros(0, dtype=np.float64)


# ---------------------------------------------------------------- segment scores


@dataclasses.dataclass
class SegmentScores:
    """Scores of K segments under one model: ``values (K,)`` and ``stderr (K,)`` (or ``None``)."""

    name: str
    values: np.ndarray
    stderr: np.ndarray | None
    segments: Segments
    layout: EpisodeLayout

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
class ScoreContext:
    """Everything a score model reads: rewards, layout, segments, oracle estimates, γ, α.

    ``terminated (E,) bool`` (``None``: no episode terminated), ``truncation_tail`` and
    ``tail_window``: the KL tail after each episode's end (:mod:`pplkit.label.truncation`).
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


class ScoreModel(abc.ABC):
    """One named score model (docs/LABELS.md, "Score models"); subclasses say which per-step work they need."""

    name: ClassVar[str]
    uses_critic: ClassVar[bool] = True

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
        tail = None
        if ctx.truncation_tail != "zero":
            open_end = _open_end(ctx)
            window = window_of(ctx.truncation_tail, ctx.tail_window, ctx.gamma)
            needed = self.kl_steps(ctx.segments, ctx.layout, open_end, window)
            self._check_covered(est.has_kl, np.nonzero(needed)[0], "KL")
            tail = tail_values(kl, ctx.layout.offset, ctx.layout.length, open_end, ctx.gamma, ctx.truncation_tail, window)
        K = future_kl(kl, ctx.layout, ctx.gamma, tail)
        terms = est.q - est.v_soft - ctx.alpha * K
        return _per_step(ctx, self.name, terms, est.v_soft_var)


def _open_end(ctx: ScoreContext) -> np.ndarray:
    """(E,) bool: episodes that did not terminate (all of them where the context has no flags)."""
    if ctx.terminated is None:
        return np.ones(len(ctx.layout.length), dtype=bool)
    return ~np.asarray(ctx.terminated, dtype=bool)


SCORE_MODELS: dict[str, type[ScoreModel]] = {
    cls.name: cls for cls in (RewardScore, AdvantageScore, AdvantageTDScore, PolicyRegretScore)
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
                "label them with --score advantage, or leave that policy out with --policies",
            )


def compute_scores(
    names: Iterable[str], rollouts: Any, segments: Segments, *, model: Any = None, alpha: float = 0.0,
    config: CriticConfig = CriticConfig(), progress: ProgressFn | None = None, executor: Executor | None = None,
    noise_keys: np.ndarray | None = None,
) -> tuple[dict[str, SegmentScores], PassStats]:
    """Scores of ``segments`` under each named model, sharing one per-step critic pass.

    The steps any model needs are united first, so each distinct step is evaluated once;
    ``executor`` runs that pass as units (:func:`estimate_steps`). ``noise_keys (T,)``: the
    step ids keying the Monte-Carlo draws (:func:`estimate_steps`).
    """
    models = [SCORE_MODELS[n]() for n in names]
    layout = EpisodeLayout(np.asarray(rollouts.episode_offset, np.int64), np.asarray(rollouts.episode_length, np.int64))
    T = rollouts.n_steps
    terminated = np.asarray(rollouts.episode_terminated, dtype=bool)
    estimates = None
    if any(m.uses_critic for m in models):
        if model is None:
            needing = [m.name for m in models if m.uses_critic]
            raise PplkitError(f"score model(s) {', '.join(needing)} need an oracle", "pass --oracle ZOO_DIR_OR_ZIP, or use --score reward")
        config.check()
        check_oracle_spaces(model, rollouts)
        if any(isinstance(m, PolicyRegretScore) for m in models):
            check_tail(config.truncation_tail, config.tail_window, config.gamma)
            check_densities(rollouts, segments)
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
        estimates = estimate_steps(model, alpha, rollouts, value_mask, kl_mask, config, progress, executor, noise_keys)
    elif not (math.isfinite(config.gamma) and 0.0 < config.gamma <= 1.0):
        raise PplkitError(f"--gamma {config.gamma} is outside (0, 1]", "pass a discount such as 0.99")
    ctx = ScoreContext(np.asarray(rollouts.rewards, dtype=np.float64), layout, segments, config.gamma, estimates, float(alpha),
                       terminated, config.truncation_tail, config.tail_window)
    results = {m.name: m.compute(ctx) for m in models}
    return results, (estimates.stats if estimates is not None else PassStats())
