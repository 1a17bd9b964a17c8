"""cosim.eval.intervals: Wilson's interval against published values, the stratified bootstrap's properties."""

from __future__ import annotations

import pytest

from cosim.eval.intervals import bootstrap_mean_over_seeds, wilson


@pytest.mark.parametrize("k, n, lo, hi", [
    # Wilson score intervals, z = 1.96 (as statsmodels' proportion_confint(method="wilson") gives them).
    (0, 10, 0.0, 0.277533), (5, 10, 0.236593, 0.763407), (10, 10, 0.722467, 1.0),
    (1, 3, 0.061492, 0.792340), (40, 45, 0.765, 0.952)])
def test_wilson_known_values(k, n, lo, hi):
    assert wilson(k, n) == pytest.approx((lo, hi), abs=1e-3 if n == 45 else 1e-6)


def test_wilson_is_symmetric_and_rejects_bad_counts():
    lo, hi = wilson(3, 17)
    assert wilson(14, 17) == pytest.approx((1 - hi, 1 - lo))
    for k, n in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError):
            wilson(k, n)


def test_bootstrap_is_deterministic_brackets_the_mean_and_keeps_seeds_apart():
    per_seed = [[1, 0, 0, 0, 1], [0, 0, 0, 0, 1], [1, 1, 0, 1, 0]]
    lo, hi = bootstrap_mean_over_seeds(per_seed)
    assert (lo, hi) == bootstrap_mean_over_seeds(per_seed)  # fixed RNG seed: the same table every time
    mean = sum(sum(v) / len(v) for v in per_seed) / 3
    assert lo < mean < hi and 0 <= lo and hi <= 1
    # Stratified: a seed whose episodes all agree adds no width, and all-equal cells have none.
    assert bootstrap_mean_over_seeds([[0, 0, 0], [1, 1, 1]]) == (0.5, 0.5)
    assert bootstrap_mean_over_seeds([[0] * 9]) == (0.0, 0.0)
    with pytest.raises(ValueError):
        bootstrap_mean_over_seeds([[], []])
