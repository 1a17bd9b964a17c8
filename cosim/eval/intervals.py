"""95 % confidence intervals of the crash tables: Wilson's for a count, a stratified percentile bootstrap
for a mean over seeds.  NumPy only; deterministic (a fixed RNG seed), so a table rebuilt from the same
records is the same file.

Wilson score interval of a binomial proportion p̂ = k / n at normal quantile z (z = 1.96 for 95 %):

    centre = (p̂ + z²/2n) / (1 + z²/n),   half = z / (1 + z²/n) * sqrt(p̂(1 - p̂)/n + z²/4n²)

It stays inside [0, 1] and is not degenerate at k = 0 or k = n (0 of 10: [0, 0.278]), which is why a
table of few episodes uses it for the pooled failure count rather than the normal (Wald) interval.

Stratified bootstrap of the mean over seeds (rliable's idea, Agarwal et al. 2021, applied to episodes):
each replicate resamples every seed's episodes with replacement, within that seed, takes each seed's
mean and averages the seeds; the interval is the 2.5th and 97.5th percentile of the replicates.  It
keeps the seed structure (every replicate has every seed) and so shows the episode noise of the
table's mean-over-seeds number; with few seeds it says nothing of the seed-to-seed spread beyond them
(the std column does), and a cell whose episodes all agree gets a zero-width interval (Wilson's does
not).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z95 = 1.959963984540054
"""Standard normal 97.5th percentile: the z of a two-sided 95 % interval."""
BOOTSTRAP_REPLICATES = 2000
BOOTSTRAP_SEED = 0
"""RNG seed of the bootstrap: fixed, so tables are deterministic."""


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lower, upper) of the proportion k / n, as fractions in [0, 1]."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n, n > 0 (k={k}, n={n})")
    p, z2 = k / n, z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n))
    # At k = 0 / k = n the bound is exactly 0 / 1; clip rounding.
    return (0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half))


def bootstrap_mean_over_seeds(per_seed: Sequence[Sequence[float]], level: float = 0.95,
                              replicates: int = BOOTSTRAP_REPLICATES, seed: int = BOOTSTRAP_SEED
                              ) -> tuple[float, float]:
    """Percentile bootstrap interval (lower, upper) of the mean over seeds of each seed's episode mean;
    per_seed: one sequence of per-episode values per seed (in a fixed order: the RNG draws seed by
    seed), resampled within each seed (stratified)."""
    groups = [np.asarray(v, dtype=float) for v in per_seed if len(v)]
    if not groups:
        raise ValueError("bootstrap_mean_over_seeds: no episodes")
    rng = np.random.default_rng(seed)
    total = np.zeros(replicates)
    for v in groups:
        total += v[rng.integers(0, len(v), size=(replicates, len(v)))].mean(axis=1)
    means = total / len(groups)
    tail = 100.0 * (1.0 - level) / 2
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)
