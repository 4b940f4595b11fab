"""Discounted sums over the steps of recorded episodes, in O(T) for all segments at once.

Episodes lie back to back in the flat per-step arrays (:class:`EpisodeLayout`). A segment
score Σ_k γ^k x_{t0+k} is a difference of two suffix sums R_t = x_t + γ R_{t+1} taken within
the episode (:meth:`EpisodeLayout.suffix_sums`), so overlapping segments cost nothing extra;
:func:`window_sums` does the same for windows, and :func:`future_kl` the KL penalty
K_t = Σ_{l≥1} γ^l KL_{t+l} of ``policy-regret`` (docs/LABELS.md, "Score models").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable

import numpy as np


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
        K = K + tail_kl(layout, gamma, tail)
    return K


def tail_kl(layout: EpisodeLayout, gamma: float, tail: np.ndarray) -> np.ndarray:
    """γ^(T−t) C per step, (T,) float64: the part of K_t after the episode's last recorded step.

    ``tail (E,)`` is C per episode; :func:`future_kl` with ``tail`` is ``future_kl(kl) + tail_kl``.
    """
    t = np.arange(layout.n_steps)
    C = np.repeat(np.asarray(tail, dtype=np.float64), layout.length)
    return np.power(float(gamma), (layout.end_of - t).astype(np.float64)) * C
