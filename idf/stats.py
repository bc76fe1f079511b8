"""Paired comparisons of two controllers run on the same seeds (experiments and pilots)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from idf.errors import ValidationError


def paired_ratio(base: Mapping[int, float], other: Mapping[int, float], *, resamples: int = 10_000,
                 seed: int = 0) -> dict:
    """Compare ``other`` against ``base`` over the keys (seeds) both have, e.g. iterations to goal.

    Returns ``seeds``; ``mean_diff`` (other − base) with its 95 % Student-t interval ``diff_ci95``;
    ``speedup`` = mean(base) / mean(other) (> 1: other needs less) with a 95 % percentile bootstrap
    interval ``speedup_ci95`` (``resamples`` resamples of the seeds); ``wins`` (other below base)
    and ``losses``. With no seed in common ``mean_diff`` and ``speedup`` are None, with fewer than
    two the intervals are (None, None): the result is plain JSON (no NaN).
    """
    from scipy import stats

    seeds = sorted(set(base) & set(other))
    x = np.array([base[s] for s in seeds], dtype=float)
    y = np.array([other[s] for s in seeds], dtype=float)
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValidationError("paired_ratio: every value must be finite")
    n = len(seeds)
    out = {"seeds": n, "mean_diff": None, "diff_ci95": [None, None], "speedup": None,
           "speedup_ci95": [None, None], "wins": 0, "losses": 0}
    if n == 0:
        return out
    diff = y - x
    out |= {"mean_diff": float(diff.mean()), "speedup": float(x.mean() / y.mean()),
            "wins": int((diff < 0).sum()), "losses": int((diff > 0).sum())}
    if n > 1:
        half = float(stats.t.ppf(0.975, n - 1) * diff.std(ddof=1) / np.sqrt(n))
        idx = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
        ratios = x[idx].mean(1) / y[idx].mean(1)
        out["diff_ci95"] = [out["mean_diff"] - half, out["mean_diff"] + half]
        out["speedup_ci95"] = [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))]
    return out
