"""Policy labels (PPL): which behaviour policy produced each segment and how likely its actions were.

Per segment, ``--policy-labels MODE``: ``true`` — the recorded policy row, per-step log-probs and
distribution parameters; ``pseudo`` — PPL-deterministic: every logged action treated as
coming from a deterministic policy, log-prob 0 and parameters NaN; ``noisy`` — the true labels
with seeded N(0, σ²) noise added to the log-probs. The noise is a property of the recorded
step, drawn once per step: step row t gets σ ε_t with ε_t from :class:`pplkit.label.step_noise.StepNoise`
(stream :data:`STREAM_POLICY_LABEL_NOISE`, pages of steps seeded ``[seed, 6, page]``), so two
overlapping segments that share a step carry the same noisy log-prob there.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.label.segments import Segments
from pplkit.label.step_noise import StepNoise
from pplkit.storage.labels import POLICY_LABEL_MODES, PolicyLabels
from pplkit.storage.views import gather

# Random-stream id of the policy-label noise under the user's seed (SeedSequence([seed, 6, page])).
STREAM_POLICY_LABEL_NOISE = 6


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
