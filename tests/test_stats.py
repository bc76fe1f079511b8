"""idf.stats.paired_ratio against hand computation and exhaustive resampling."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from scipy import stats

from idf.errors import IdfError
from idf.stats import paired_ratio


def test_halving_every_seed_is_a_2x_speedup_with_a_degenerate_interval():
    base = {s: 100.0 + 10 * s for s in range(8)}
    other = {s: v / 2 for s, v in base.items()}
    st = paired_ratio(base, other)
    assert st["seeds"] == 8 and st["wins"] == 8 and st["losses"] == 0
    assert st["speedup"] == pytest.approx(2.0) and st["speedup_ci95"] == pytest.approx([2.0, 2.0])
    assert st["mean_diff"] == pytest.approx(-np.mean(list(base.values())) / 2)


def test_statistics_match_hand_computation_and_the_exact_bootstrap_range():
    base = {0: 100.0, 1: 200.0, 2: 300.0, 9: 50.0}  # seed 9 not in other; seed 5 not in base
    other = {0: 110.0, 1: 150.0, 2: 310.0, 5: 1.0}
    st = paired_ratio(base, other, seed=3)
    diff = np.array([10.0, -50.0, 10.0])
    half = stats.t.ppf(0.975, 2) * diff.std(ddof=1) / math.sqrt(3)
    assert st["seeds"] == 3 and (st["wins"], st["losses"]) == (1, 2)
    assert st["mean_diff"] == pytest.approx(diff.mean())
    assert st["diff_ci95"] == pytest.approx([diff.mean() - half, diff.mean() + half])
    assert st["speedup"] == pytest.approx(600.0 / 570.0)
    # every resample of the 3 seeds, enumerated: the interval lies within their ratios and its
    # ends near their 2.5 / 97.5 % quantiles
    x, y = np.array([100.0, 200.0, 300.0]), np.array([110.0, 150.0, 310.0])
    exact = np.array([x[list(i)].mean() / y[list(i)].mean() for i in itertools.product(range(3), repeat=3)])
    lo, hi = st["speedup_ci95"]
    assert exact.min() - 1e-12 <= lo <= st["speedup"] <= hi <= exact.max() + 1e-12
    assert np.mean(exact < lo) <= 0.025 + 1 / 27 and np.mean(exact > hi) <= 0.025 + 1 / 27


def test_too_few_seeds_and_bad_values():
    assert paired_ratio({0: 1.0}, {1: 1.0})["seeds"] == 0 and paired_ratio({0: 1.0}, {1: 1.0})["speedup"] is None
    one = paired_ratio({0: 4.0}, {0: 2.0})
    assert one["speedup"] == 2.0 and one["speedup_ci95"] == [None, None] and one["diff_ci95"] == [None, None]
    json.dumps(one, allow_nan=False)  # plain JSON
    with pytest.raises(IdfError, match="finite"):
        paired_ratio({0: 1.0, 1: float("nan")}, {0: 1.0, 1: 2.0})
