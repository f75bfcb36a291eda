"""Paired t-intervals: mean ± t_{(1+c)/2, n-1} · sd / √n over paired differences."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import special as _sp


# Student-t quantile, survival function and CDF: the scipy.special functions that scipy.stats.t's
# ppf / sf / cdf evaluate (scipy/stats/_continuous_distns.py, t_gen), so the same floats
# (tests/test_analysis_stats.py compares them). Importing scipy.stats costs every `asyncwm report`
# process about 0.65 s, most of it scipy's processing of its distributions' docstrings. The
# quantile is only asked for at q = (1 + confidence) / 2 in [0.5, 1].
def _t_ppf(q: float, df: int) -> float:
    return float(_sp.stdtrit(df, q))


def _t_sf(x: float, df: int) -> float:
    return float(_sp.stdtr(df, -x))


def _t_cdf(x: float, df: int) -> float:
    return float(_sp.stdtr(df, x))


@dataclass(frozen=True)
class PairedInterval:
    """Two-sided t-interval for the mean of paired differences ``d = a - b``.

    ``sd`` uses ddof=1. With ``n == 1`` the spread is undefined: ``sd`` and ``half_width``
    (and so ``low``/``high``) are NaN while ``mean`` is the single difference.
    """

    mean: float
    half_width: float
    low: float
    high: float
    n: int
    sd: float


def paired_t_interval(a: ArrayLike, b: ArrayLike, confidence: float = 0.95) -> PairedInterval:
    """Paired two-sided t-interval of ``mean(a - b)``.

    Args:
        a, b: 1-D arrays of shape (n,), paired element-wise (same order).
        confidence: two-sided level in (0, 1); the quantile is t_{(1+c)/2, n-1}.

    Returns:
        :class:`PairedInterval`; ``half_width = t.ppf((1+c)/2, n-1) * sd / sqrt(n)``.
        For ``n == 1`` ``sd`` and ``half_width`` are NaN (no spread estimate).

    Raises:
        ValueError: inputs not 1-D, lengths differ, empty, contain NaN, or confidence
        outside (0, 1).
    """
    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    if x.ndim != 1 or y.ndim != 1:
        raise ValueError(f"paired_t_interval needs 1-D inputs, got shapes {x.shape} and {y.shape}")
    if x.shape != y.shape:
        raise ValueError(f"paired_t_interval: length mismatch {x.shape[0]} vs {y.shape[0]}")
    if x.size == 0:
        raise ValueError("paired_t_interval: no pairs")
    if np.isnan(x).any() or np.isnan(y).any():
        raise ValueError("paired_t_interval: inputs contain NaN")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    d = x - y
    n = int(d.size)
    mean = float(d.mean())
    if n == 1:
        nan = math.nan
        return PairedInterval(mean=mean, half_width=nan, low=nan, high=nan, n=1, sd=nan)
    sd = float(d.std(ddof=1))
    tq = _t_ppf((1.0 + confidence) / 2.0, n - 1)
    half = tq * sd / math.sqrt(n)
    return PairedInterval(mean=mean, half_width=half, low=mean - half, high=mean + half, n=n, sd=sd)


def interval_from_half_width(mean: float, half_width: float, n: int, confidence: float = 0.95) -> PairedInterval:
    """The :class:`PairedInterval` a table row reports (``mean``, its ``confidence`` half-width, ``n`` pairs), with
    ``sd`` recovered as ``half_width * sqrt(n) / t_{(1+c)/2, n-1}``; NaN spread for ``n < 2`` or a NaN half-width."""
    n = int(n)
    if n < 2 or not math.isfinite(half_width):
        nan = math.nan
        return PairedInterval(mean=float(mean), half_width=nan, low=nan, high=nan, n=n, sd=nan)
    sd = float(half_width) * math.sqrt(n) / _t_ppf((1.0 + confidence) / 2.0, n - 1)
    return PairedInterval(mean=float(mean), half_width=float(half_width), low=mean - half_width,
                          high=mean + half_width, n=n, sd=sd)


def at_confidence(iv: PairedInterval, confidence: float) -> PairedInterval:
    """``iv`` with its half-width at another two-sided ``confidence`` (same mean, sd and n)."""
    if iv.n < 2 or not math.isfinite(iv.sd):
        return iv
    half = _t_ppf((1.0 + confidence) / 2.0, iv.n - 1) * iv.sd / math.sqrt(iv.n)
    return PairedInterval(mean=iv.mean, half_width=half, low=iv.mean - half, high=iv.mean + half, n=iv.n, sd=iv.sd)


def p_greater(iv: PairedInterval, threshold: float = 0.0) -> float:
    """One-sided paired-t p-value of H0 ``mean <= threshold`` (small: the mean is above ``threshold``).

    With ``sd == 0`` it is 0 or 1; NaN for ``n < 2``."""
    if iv.n < 2 or not math.isfinite(iv.sd):
        return math.nan
    if iv.sd == 0.0:
        return 0.0 if iv.mean > threshold else 1.0
    t = (iv.mean - threshold) / (iv.sd / math.sqrt(iv.n))
    return _t_sf(t, iv.n - 1)


def p_less(iv: PairedInterval, threshold: float = 0.0) -> float:
    """One-sided paired-t p-value of H0 ``mean >= threshold`` (small: the mean is below ``threshold``)."""
    if iv.n < 2 or not math.isfinite(iv.sd):
        return math.nan
    if iv.sd == 0.0:
        return 0.0 if iv.mean < threshold else 1.0
    t = (iv.mean - threshold) / (iv.sd / math.sqrt(iv.n))
    return _t_cdf(t, iv.n - 1)


def tost(iv: PairedInterval, low: float, high: float) -> float:
    """Two one-sided paired t-tests (TOST) of equivalence: the p-value ``max(p(mean > low), p(mean < high))``.

    Equivalence to the interval ``(low, high)`` is shown at level alpha when the p-value is below alpha, which is
    the same as the ``1 - 2 alpha`` two-sided interval lying inside ``(low, high)``. Equals statsmodels'
    ``ttost_paired(a, b, low, high)[0]``. NaN for ``n < 2``."""
    return max(p_greater(iv, low), p_less(iv, high))


def tost_paired(a: ArrayLike, b: ArrayLike, low: float, high: float) -> float:
    """:func:`tost` of the paired differences ``a - b`` (1-D, same length)."""
    return tost(paired_t_interval(a, b), low, high)
