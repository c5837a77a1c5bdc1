"""The intervals every experiment table reports: a mean with its 95 % Student t interval, the same over the held-out
episodes' means (frames of one episode are not independent), a paired difference per seed and across seeds, and the
Wilson interval of a success rate.

The t quantile is Student's for the sample's own degrees of freedom (scipy.stats.t.ppf), at every size: 24 held-out
episodes have 23 degrees of freedom (t = 2.069, not the normal 1.96), 2 seeds have 1 (t = 12.706).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats

CONFIDENCE = 0.95


def t_quantile(dof: int, confidence: float = CONFIDENCE) -> float:
    """The two-sided Student t quantile for ``dof`` degrees of freedom (t_{0.975, dof} at 95 %)."""
    if dof < 1:
        raise ValueError(f"a t interval needs at least two values (degrees of freedom {dof})")
    return float(stats.t.ppf(0.5 + confidence / 2, dof))


def t_interval(values, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Mean of ``values`` and the half-width of its two-sided t interval (two values at least)."""
    v = np.asarray(values, float).reshape(-1)
    if len(v) < 2:
        raise ValueError(f"a t interval needs at least two values, got {len(v)}")
    return float(v.mean()), t_quantile(len(v) - 1, confidence) * float(v.std(ddof=1)) / math.sqrt(len(v))


def per_episode_interval(values, episodes, include=None, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """A per-frame quantity averaged over each episode's included frames, then over the episodes, with a t interval
    across the episodes (the episode is the unit of independence). values, episodes, include: (frames,)."""
    values, episodes = np.asarray(values, float).reshape(-1), np.asarray(episodes).reshape(-1)
    include = np.ones(len(values), bool) if include is None else np.asarray(include, bool).reshape(-1)
    if not len(values) == len(episodes) == len(include):
        raise ValueError(f"per-frame arrays of different lengths: values {len(values)}, episodes {len(episodes)}, "
                         f"include {len(include)}")
    return t_interval([values[include & (episodes == e)].mean() for e in np.unique(episodes[include])], confidence)


def across_seeds(per_seed: Mapping[int, tuple[float, float]]) -> tuple[float, float] | None:
    """The mean of per-seed means with a t interval across seeds (the seed is the unit a training question is
    about); None with one seed (no spread to measure)."""
    means = [m for m, _ in per_seed.values()]
    return t_interval(means) if len(means) > 1 else None


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (sane at 0 and n, unlike the normal approximation)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def format_interval(values: Sequence[float], digits: int = 4, signed: bool = False) -> str:
    """"m ± h" for two values or more, "m" for one, "–" for none (a table cell)."""
    v = np.asarray(values, float).reshape(-1)
    sign = "+" if signed else ""
    if len(v) < 2:
        return f"{v.mean():{sign}.{digits}f}" if len(v) else "–"
    m, h = t_interval(v)
    return f"{m:{sign}.{digits}f} ± {h:.{digits}f}"
