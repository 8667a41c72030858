"""Quantiles of the chi-squared distribution for the graph tests (PCM, residual checks,
Sim(3) loop gates), without importing scipy.stats.

scipy.stats costs 0.5-1.5 s of CPU to import (1.56 s in a profile of the demo's map step at
load ~20): paid once by every process that runs PCM, the demo's session workers included.
scipy.stats' chi2.ppf (and median, its ppf at 0.5) is 2 gammaincinv(df / 2, p) and its isf
chdtri(df, q), after argument checks; these functions call the same scipy.special
functions, so they give the same values bit for bit (`tests/test_chi2.py`).
"""

from __future__ import annotations


def chi2_isf(q: float, df: float) -> float:
    """The value a chi2(df) variable exceeds with probability q (scipy.stats.chi2.isf)."""
    from scipy.special import chdtri

    return float(chdtri(df, q))


def chi2_ppf(p: float, df: float) -> float:
    """The p-quantile of chi2(df) (scipy.stats.chi2.ppf)."""
    from scipy.special import gammaincinv

    return float(2.0 * gammaincinv(df / 2.0, p))


def chi2_median(df: float) -> float:
    """The median of chi2(df) (scipy.stats.chi2.median)."""
    return chi2_ppf(0.5, df)


__all__ = ["chi2_isf", "chi2_median", "chi2_ppf"]
