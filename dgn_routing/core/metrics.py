"""Routing metrics per network and their mean with a 95% confidence interval."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .sim import SimStats

__all__ = ["Summary", "mean_ci", "network_metrics", "summarize", "t_quantile_975"]

# Two-sided 95% Student t quantiles for 1..30 degrees of freedom (standard table values).
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)


def t_quantile_975(df: int) -> float:
    """t_{0.975, df}; the normal 1.96 beyond the table (error < 2% from df = 31 on)."""
    if df < 1:
        return math.nan
    return _T975[df - 1] if df <= len(_T975) else 1.96


def mean_ci(values: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% CI over independent replicates (NaN half-width
    for a single replicate; NaN replicates, e.g. a network that delivered nothing, are left out)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    half = t_quantile_975(v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return float(v.mean()), half


def network_metrics(stats: SimStats) -> dict[str, np.ndarray]:
    """Per-network metrics over the counted steps (arrays of shape (B,))."""
    steps = max(stats.steps, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        delay = np.where(stats.delivered > 0, stats.delay_sum / stats.delivered, np.nan)
    return {
        "mean_delay": delay,
        "throughput": stats.delivered / steps,
        "link_utilisation": stats.load_sum / steps,
        "blocked_per_step": stats.blocked / steps,
        "reward_per_step": stats.reward_sum / steps,
    }


@dataclass
class Summary:
    """Means with 95% CI half-widths across the networks of a batch (the replicates)."""

    means: dict[str, float]
    ci95: dict[str, float]

    def as_dict(self) -> dict:
        out: dict = dict(self.means)
        out["ci95"] = {k: (None if math.isnan(v) else v) for k, v in self.ci95.items()}
        return out


def summarize(stats: SimStats) -> Summary:
    per_net = network_metrics(stats)
    means, ci = {}, {}
    for key, values in per_net.items():
        means[key], ci[key] = mean_ci(values)
    return Summary(means, ci)
