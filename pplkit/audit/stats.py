"""The audit's statistics: agreement rates with intervals, rank correlation, error trends, calibration.

Pure numpy/pandas functions of arrays, so each is checked against hand-computed values.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson's score interval for a binomial rate (95% at the default z); (nan, nan) for n = 0.

    Better than the normal approximation near 0 and 1 and for small n (Brown, Cai & DasGupta, 2001).
    """
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def agreement(correct: np.ndarray) -> dict[str, Any]:
    """``{"n", "agree", "rate", "ci95": [lo, hi]}`` of a boolean array (one entry per pair)."""
    correct = np.asarray(correct, bool)
    n, k = int(correct.size), int(correct.sum())
    lo, hi = wilson_interval(k, n)
    return {"n": n, "agree": k, "rate": k / n if n else math.nan, "ci95": [lo, hi]}


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's ρ (Pearson correlation of average ranks; ties share their mean rank); NaN below 3 points."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan
    return float(pd.Series(x).rank().corr(pd.Series(y).rank()))


def error_trend(error: np.ndarray, start: np.ndarray) -> dict[str, float]:
    """Mean and std of ``error (n,)`` and its least-squares slope against ``start (n,)``, per 100 steps."""
    error, start = np.asarray(error, np.float64), np.asarray(start, np.float64)
    out = {"n": int(error.size), "mean": float(error.mean()) if error.size else math.nan,
           "std": float(error.std(ddof=1)) if error.size > 1 else math.nan, "slope_per_100_steps": math.nan}
    if error.size >= 3 and np.ptp(start) > 0:
        slope = np.polyfit(start, error, 1)[0]
        out["slope_per_100_steps"] = float(100.0 * slope)
    return out


def calibration(abs_delta: np.ndarray, correct: np.ndarray, bins: int = 5) -> list[dict[str, Any]]:
    """Agreement with the truth as a function of the label score's |ΔS|, in quantile bins.

    Each bin: ``{"lo", "hi", "n", "rate", "ci95"}`` over the pairs whose |ΔS| lies in [lo, hi].
    What it offers: a confidence a label has *earned* (the audit's measured rate at its |ΔS|),
    beside the stored flip probability, which counts the Monte-Carlo noise of V only.
    """
    abs_delta, correct = np.asarray(abs_delta, np.float64), np.asarray(correct, bool)
    if abs_delta.size == 0:
        return []
    edges = np.unique(np.quantile(abs_delta, np.linspace(0.0, 1.0, bins + 1)))
    which = np.clip(np.searchsorted(edges, abs_delta, side="right") - 1, 0, max(len(edges) - 2, 0))
    rows = []
    for b in range(max(len(edges) - 1, 1)):
        sel = which == b
        a = agreement(correct[sel])
        rows.append({"lo": float(edges[b]), "hi": float(edges[min(b + 1, len(edges) - 1)]), "n": a["n"],
                     "rate": a["rate"], "ci95": a["ci95"]})
    return rows


def calibrated_confidence(curve: list[dict[str, Any]], abs_delta: float | np.ndarray) -> np.ndarray:
    """The audit's measured agreement rate at |ΔS| (the rate of the bin it falls in; ends extend)."""
    values = np.atleast_1d(np.asarray(abs_delta, np.float64))
    if not curve:
        return np.full(values.shape, math.nan)
    his = np.array([row["hi"] for row in curve])
    rates = np.array([row["rate"] for row in curve])
    return rates[np.clip(np.searchsorted(his, values, side="left"), 0, len(curve) - 1)]


__all__ = ["agreement", "calibrated_confidence", "calibration", "error_trend", "spearman", "wilson_interval"]
