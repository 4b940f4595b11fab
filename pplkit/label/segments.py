"""Segments and pairs: which windows of the recorded episodes get compared.

A *segment* is a window of ``L`` consecutive steps ``t0 … t0+L−1`` inside one recorded
episode; a window never crosses an episode end, so an episode of length ``T_e`` has
``max(T_e − L + 1, 0)`` valid windows. :func:`sample_segments` draws ``K`` distinct windows
uniformly over all valid windows (without replacement, so every window is equally likely and
no segment repeats), optionally split between named behaviour policies in given shares
(PPL's heterogeneous mixes, e.g. the 20% and 50% checkpoints half and half).
:func:`make_pairs` pairs them: ``dense`` = all K(K−1)/2 pairs, ``sparse`` = K//2 disjoint
pairs ``(i, i + K//2)`` (CPL's sparse layout; segments come in random order, so this is a
random perfect matching).

All randomness comes from the ``numpy.random.Generator`` the caller passes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from pplkit.errors import PplkitError

PAIRINGS = ("dense", "sparse")
# A dense pairing of K segments has K(K−1)/2 pairs; beyond this the pair arrays alone take
# gigabytes. PPL's dense sets are ~2,500 segments (3.1 M pairs).
MAX_DENSE_PAIRS = 25_000_000
SHARE_TOLERANCE = 1e-6


@dataclasses.dataclass(frozen=True)
class Segments:
    """``K`` windows of ``length`` steps.

    Attributes:
        episode: (K,) int32, episode row of each segment.
        start: (K,) int32, timestep of the first step within its episode.
        step_index: (K,) int64, flat row of the first step in ``steps/*`` (offset + start).
        policy: (K,) int32, behaviour policy row of the segment's episode.
        length: L, steps per segment.
    """

    episode: np.ndarray
    start: np.ndarray
    step_index: np.ndarray
    policy: np.ndarray
    length: int

    @property
    def n_segments(self) -> int:
        """Number of segments K."""
        return int(len(self.episode))

    def step_rows(self) -> np.ndarray:
        """(K, L) int64 flat rows of every step of every segment."""
        return self.step_index[:, None] + np.arange(self.length, dtype=np.int64)[None, :]


def count_windows(episode_length: np.ndarray, length: int) -> np.ndarray:
    """Valid windows of ``length`` steps per episode: (E,) int64, max(T_e − L + 1, 0)."""
    return np.maximum(np.asarray(episode_length, dtype=np.int64) - int(length) + 1, 0)


def parse_policy_shares(text: str | None) -> dict[str, float] | None:
    """Parse ``--policy-shares ID=share,ID=share`` into ``{id: share}``; ``None``/empty → ``None``.

    Shares must be positive numbers summing to 1 (within 1e-6); ids must not repeat.
    """
    if text is None or not text.strip():
        return None
    shares: dict[str, float] = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        policy_id, sep, value = item.rpartition("=")
        if not sep or not policy_id.strip():
            raise PplkitError(f"--policy-shares item {item!r} is not ID=share", "write e.g. --policy-shares sac-sr0.20=0.5,sac-sr0.50=0.5")
        policy_id = policy_id.strip()
        try:
            share = float(value)
        except ValueError as exc:
            raise PplkitError(
                f"--policy-shares share {value!r} of {policy_id!r} is not a number", "write shares as fractions, e.g. 0.5"
            ) from exc
        if not np.isfinite(share) or share <= 0:
            raise PplkitError(f"--policy-shares share of {policy_id!r} is {value}", "shares must be positive fractions summing to 1")
        if policy_id in shares:
            raise PplkitError(f"--policy-shares names {policy_id!r} twice", "list each policy once")
        shares[policy_id] = share
    if not shares:
        return None
    check_shares(shares)
    return shares


def policy_shares(value: str | Mapping[str, Any] | None) -> dict[str, float] | None:
    """Policy shares from the command line's ``ID=share,…`` or a recipe's table ``{id = share}``."""
    if value is None or isinstance(value, str):
        return parse_policy_shares(value)
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise PplkitError(f"policy shares {value!r} are not a table of policy id = share", 'write e.g. { "0.2" = 0.5, "0.5" = 0.5 }')
    shares: dict[str, float] = {}
    for key, share in value.items():
        if isinstance(share, bool) or not isinstance(share, (int, float)):
            raise PplkitError(f"policy share {share!r} of {key!r} is not a number", "write shares as fractions, e.g. 0.5")
        shares[key] = float(share)
    if not shares:
        return None
    check_shares(shares)
    return shares


def check_shares(shares: Mapping[str, float]) -> None:
    """Raise unless the shares are positive and sum to 1 (within :data:`SHARE_TOLERANCE`)."""
    total = float(sum(shares.values()))
    if any(not np.isfinite(s) or s <= 0 for s in shares.values()):
        raise PplkitError(f"policy shares {dict(shares)} must all be positive", "e.g. --policy-shares a=0.5,b=0.5")
    if abs(total - 1.0) > SHARE_TOLERANCE:
        raise PplkitError(f"policy shares sum to {total:g}, not 1", "make the --policy-shares shares add up to 1, e.g. a=0.5,b=0.5")


def split_counts(total: int, shares: Mapping[str, float]) -> dict[str, int]:
    """Split ``total`` segments by ``shares`` with largest remainders: counts sum to ``total`` exactly."""
    ids = list(shares)
    raw = np.array([shares[i] * total for i in ids], dtype=np.float64)
    counts = np.floor(raw).astype(np.int64)
    remainder = int(total - counts.sum())
    # Ties in the remainder go to the policy listed first (stable sort): deterministic.
    order = np.argsort(-(raw - counts), kind="stable")
    counts[order[:remainder]] += 1
    return {i: int(c) for i, c in zip(ids, counts)}


def _draw_windows(windows: np.ndarray, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` distinct windows, uniform over all ``windows.sum()`` windows: (episode, start)."""
    cumulative = np.cumsum(windows)
    chosen = rng.choice(int(cumulative[-1]), size=count, replace=False)
    episode = np.searchsorted(cumulative, chosen, side="right")
    start = chosen - (cumulative[episode] - windows[episode])
    return episode.astype(np.int64), start.astype(np.int64)


def sample_segments(
    episode_offset: np.ndarray,
    episode_length: np.ndarray,
    episode_policy: np.ndarray,
    policy_ids: list[str],
    n_segments: int,
    length: int,
    rng: np.random.Generator,
    shares: Mapping[str, float] | None = None,
) -> Segments:
    """Draw ``n_segments`` distinct windows of ``length`` steps, uniform over the valid windows.

    Without ``shares`` the windows of all episodes form one pool. With ``shares`` ({policy id:
    fraction}, summing to 1) policy p gets round(share·K) segments (largest remainders) drawn
    uniformly from its own episodes' windows, and the K segments are shuffled together.
    Raises :class:`PplkitError` when L is longer than every episode, a policy is unknown or has
    no episode of at least L steps, or K exceeds the windows available.
    """
    length = int(length)
    if length < 1:
        raise PplkitError(f"segment length {length} must be at least 1", "pass --segment-length ≥ 1 (CPL/PPL use 64)")
    if n_segments < 1:
        raise PplkitError(f"number of segments {n_segments} must be at least 1", "pass --segments ≥ 1")
    lengths = np.asarray(episode_length, dtype=np.int64)
    policy = np.asarray(episode_policy, dtype=np.int64)
    windows = count_windows(lengths, length)
    if not windows.any():
        longest = int(lengths.max()) if lengths.size else 0
        raise PplkitError(
            f"segment length {length} is longer than every episode (the longest has {longest} steps)",
            f"pass --segment-length {max(longest, 1)} or less, or record longer episodes",
        )
    if shares is None:
        total = int(windows.sum())
        if n_segments > total:
            raise PplkitError(
                f"asked for {n_segments} segments but the rollouts have only {total} distinct windows of {length} steps",
                f"pass --segments {total} or fewer, a shorter --segment-length, or record more episodes",
            )
        episode, start = _draw_windows(windows, n_segments, rng)
    else:
        check_shares(shares)
        unknown = [p for p in shares if p not in policy_ids]
        if unknown:
            raise PplkitError(
                f"--policy-shares names {unknown[0]!r}, which is not in these rollouts",
                f"known policies: {', '.join(policy_ids)}",
            )
        counts = split_counts(n_segments, shares)
        episodes, starts = [], []
        for policy_id, count in counts.items():
            row = policy_ids.index(policy_id)
            mask = policy == row
            own = np.where(mask, windows, 0)
            available = int(own.sum())
            if available == 0:
                n_eps = int(mask.sum())
                raise PplkitError(
                    f"policy {policy_id!r} has no episode of at least {length} steps ({n_eps} episode(s) recorded)",
                    "record longer episodes for it, pass a shorter --segment-length, or leave it out of --policy-shares",
                )
            if count > available:
                raise PplkitError(
                    f"policy {policy_id!r} should give {count} segments but has only {available} distinct windows of {length} steps",
                    "pass fewer --segments, a smaller share, or record more episodes of it",
                )
            if count == 0:
                continue
            e, s = _draw_windows(own, count, rng)
            episodes.append(e)
            starts.append(s)
        order = rng.permutation(n_segments)
        episode = np.concatenate(episodes)[order]
        start = np.concatenate(starts)[order]
    offsets = np.asarray(episode_offset, dtype=np.int64)
    return Segments(
        episode=episode.astype(np.int32),
        start=start.astype(np.int32),
        step_index=(offsets[episode] + start).astype(np.int64),
        policy=policy[episode].astype(np.int32),
        length=length,
    )


def pair_count(n_segments: int, pairing: str) -> int:
    """Pairs a pairing makes of ``n_segments``: K(K−1)/2 (dense) or K//2 (sparse)."""
    if pairing == "dense":
        return n_segments * (n_segments - 1) // 2
    if pairing == "sparse":
        return n_segments // 2
    raise PplkitError(f"unknown pairing {pairing!r}", f"use one of {', '.join(PAIRINGS)}")


def make_pairs(n_segments: int, pairing: str) -> tuple[np.ndarray, np.ndarray]:
    """Segment rows ``(a, b)`` of every pair, (M,) int64 each.

    ``dense``: all i < j in row-major order. ``sparse``: (i, i + K//2) for i < K//2 (an odd
    last segment stays unpaired). Segments are sampled in random order, so both are unbiased.
    """
    m = pair_count(n_segments, pairing)
    if m == 0:
        raise PplkitError(f"{n_segments} segment(s) make no pair", "pass --segments 2 or more")
    if pairing == "dense":
        if m > MAX_DENSE_PAIRS:
            raise PplkitError(
                f"dense pairing of {n_segments} segments makes {m:,} pairs (limit {MAX_DENSE_PAIRS:,})",
                "use fewer --segments (PPL's dense sets use ~2,500) or --pairing sparse",
            )
        a, b = np.triu_indices(n_segments, k=1)
        return a.astype(np.int64), b.astype(np.int64)
    half = n_segments // 2
    a = np.arange(half, dtype=np.int64)
    return a, a + half


def covered_steps(segments: Segments, n_steps: int) -> np.ndarray:
    """(T,) bool: the steps that at least one segment covers (difference array, O(T + K))."""
    delta = np.zeros(n_steps + 1, dtype=np.int64)
    np.add.at(delta, segments.step_index, 1)
    np.add.at(delta, segments.step_index + segments.length, -1)
    return np.cumsum(delta[:-1]) > 0
