"""The audit's scatter plots: each score model's segment scores against the ground truth, a panel per policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pplkit.storage.atomic import replace_via_temp

# A score whose largest |value| exceeds this many interquartile ranges is drawn on a symlog
# axis (policy-regret's KL term can dwarf everything else by 10^5).
HEAVY_TAIL = 50.0


def heavy_tailed(values: np.ndarray) -> bool:
    """Whether a linear axis would squash most of ``values`` into a line (max |x| ≫ IQR)."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size < 4:
        return False
    q1, q3 = np.quantile(values, [0.25, 0.75])
    spread = max(q3 - q1, 1e-12)
    return bool(np.max(np.abs(values)) > HEAVY_TAIL * spread)


def plot_audit(segments: pd.DataFrame, out: Path) -> list[Path]:
    """Write ``audit_<model>.png`` for every score column of ``segments`` (segments.csv's table)."""
    from matplotlib.figure import Figure

    paths = []
    policies = sorted(segments["policy"].unique())
    for column in [c for c in segments.columns if c.startswith("score:")]:
        model = column.split(":", 1)[1]
        fig = Figure(figsize=(4.0 * len(policies), 3.8), layout="constrained")
        axes = fig.subplots(1, len(policies), squeeze=False)[0]
        symlog = heavy_tailed(segments[column].to_numpy())
        for ax, policy in zip(axes, policies):
            rows = segments[segments["policy"] == policy]
            x, y = rows["truth"].to_numpy(), rows[column].to_numpy()
            ax.errorbar(x, y, xerr=2 * rows["truth_se"].to_numpy(), fmt="o", ms=3, alpha=0.6, elinewidth=0.6)
            if model in ("advantage", "advantage-td") and len(x):
                lo, hi = float(min(x.min(), y.min())), float(max(x.max(), y.max()))
                ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8, ls="--", label="score = truth")
                ax.legend(loc="upper left", fontsize=7)
            if symlog:
                ax.set_yscale("symlog", linthresh=max(1.0, float(np.quantile(np.abs(y), 0.5))) if len(y) else 1.0)
            ax.set_title(f"{policy} ({len(rows)} segments)", fontsize=9)
            ax.set_xlabel("ground truth G (Monte-Carlo, ±2 s.e.)")
            ax.set_ylabel(f"{model} score" + (" (symlog axis)" if symlog else ""))
        fig.suptitle(f"{model}: label score against Monte-Carlo ground truth")
        path = out / f"audit_{model}.png"
        with replace_via_temp(path) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
        paths.append(path)
    return paths


__all__ = ["heavy_tailed", "plot_audit"]
