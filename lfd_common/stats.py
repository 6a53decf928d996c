"""Success rates and their intervals: Wilson (episodes pooled) and a two-level bootstrap (seeds, episodes)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion k / n; (0, 1) for n = 0 (no trials)."""
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"k, n: expected 0 <= k <= n, got {k}, {n}")
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(success: np.ndarray, n_boot: int = 4000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the pooled rate under a two-level bootstrap of success [S, E]:
    draw S seeds with replacement, then E episodes with replacement within each drawn seed, so
    the spread between training seeds widens the interval (with one seed it is the episodes' alone)."""
    success = np.asarray(success, np.float64)
    if success.ndim != 2 or success.size == 0:
        raise ValueError(f"success: expected [S, E] with S, E >= 1, got shape {success.shape}")
    S, E = success.shape
    rng = np.random.default_rng(seed)
    rates = np.empty(n_boot)
    for b in range(0, n_boot, 500):
        m = min(500, n_boot - b)
        seeds = rng.integers(0, S, size=(m, S, 1))
        eps = rng.integers(0, E, size=(m, S, E))
        rates[b:b + m] = success[seeds, eps].mean(axis=(1, 2))
    a = (1 - level) / 2
    return float(np.quantile(rates, a)), float(np.quantile(rates, 1 - a))


def success_summary(success: np.ndarray) -> dict[str, Any]:
    """Pooled success rate over seeds and episodes with its 95% Wilson interval (episodes
    pooled), the 95% bootstrap interval over seeds and episodes (`bootstrap_interval`), and
    the rate per seed."""
    success = np.asarray(success, bool)
    if success.ndim == 1:
        success = success[None]
    k, n = int(success.sum()), int(success.size)
    lo, hi = wilson_interval(k, n)
    return {"rate": k / n, "ci95": [lo, hi], "ci95_seeds": list(bootstrap_interval(success)), "n_episodes": n,
            "per_seed": success.mean(axis=1).tolist()}
