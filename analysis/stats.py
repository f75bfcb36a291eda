"""Paired t-intervals: mean ± t_{(1+c)/2, n-1} · sd / √n over paired differences."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats as _st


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
    tq = float(_st.t.ppf((1.0 + confidence) / 2.0, n - 1))
    half = tq * sd / math.sqrt(n)
    return PairedInterval(mean=mean, half_width=half, low=mean - half, high=mean + half, n=n, sd=sd)
