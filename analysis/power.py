"""Power of the verdicts' tests: the smallest effect a row's test detects with 80 % power (``mde``) and, for an
undecided row, the number of pairs at which its test would decide with 80 % power (``n_needed``).

Every verdict is a one-sample t-test on n paired differences (sd their ddof=1 spread), so power is a noncentral-t
tail: with the true mean ``mu``, ``nc = (mu - c) sqrt(n) / sd`` and ``df = n - 1``,

==============  ===================================================  ==========================================
test (`KINDS`)  decides on                                           power at true mean mu
==============  ===================================================  ==========================================
one_sided       one-sided t at alpha against a threshold c           ``P(T'(df, nc) > t_{1-alpha})``
                (not_positive, non-superiority, "every rung below")
interval        the two-sided 1 - alpha interval on one side of c    one_sided at alpha / 2
                (positive: interval above 0)
two_sided       the two-sided 1 - alpha interval excludes c          both tails at t_{1-alpha/2}
                (the fine-tuning gate: differs from 0)
tost            two one-sided tests at alpha inside c +- bound       ``P_low + P_high - 1`` (a lower bound, the
                (equivalence, vanishes, the two-sided                usual one; exact as sd / bound -> 0)
                sensitivity check)
==============  ===================================================  ==========================================

``mde``: for one_sided / interval / two_sided the true distance ``|mu - c|`` at which power is 0.8; for tost the
smallest equivalence bound the test establishes with power 0.8 when the true difference is exactly 0 (so
``P_low = P_high = 0.9``). These equal statsmodels' ``TTestPower().solve_power(nobs=n, alpha=..., power=...)``
times sd (alternative "larger" at alpha, alpha / 2, and 0.9 for tost; "two-sided" for two_sided; checked in
tests/test_analysis_power.py). ``n_needed``: the smallest n (pairs, in the row's own unit: a pooled row counts
every pooled pair) at which the row's test, with the observed sd and the observed mean taken as the truth, reaches
a decision with power 0.8: the verdict the data point to (`needed`). Only scipy.special is used (the report does
not import scipy.stats or statsmodels, see `analysis.stats`).
"""

from __future__ import annotations

import math

from scipy import special as _sp

POWER = 0.80                       # the power every mde / n_needed is stated at
N_MAX = 100_000                    # n_needed above this: NaN (not decidable at any practical n)
KINDS = ("one_sided", "interval", "two_sided", "tost")


def _crit(df: int, alpha: float) -> float:
    return float(_sp.stdtrit(df, 1.0 - alpha))


def power_one_sided(d: float, n: int, alpha: float) -> float:
    """Power of the one-sided t-test at ``alpha`` of n pairs when the true mean lies ``d`` sd beyond its threshold
    (``d`` > 0: on the side the test shows). NaN for n < 2."""
    if n < 2 or not math.isfinite(d):
        return math.nan
    return float(1.0 - _sp.nctdtr(n - 1, d * math.sqrt(n), _crit(n - 1, alpha)))


def power_two_sided(d: float, n: int, alpha: float) -> float:
    """Power of the two-sided t-test at ``alpha`` (rejecting on either side) when the true mean is ``d`` sd away."""
    if n < 2 or not math.isfinite(d):
        return math.nan
    c, nc = _crit(n - 1, alpha / 2.0), d * math.sqrt(n)
    lower = float(_sp.nctdtr(n - 1, nc, -c))   # the wrong-side tail; NaN where it underflows (df 1, large nc)
    return float(1.0 - _sp.nctdtr(n - 1, nc, c)) + (lower if math.isfinite(lower) else 0.0)


def power_tost(d: float, margin: float, n: int, alpha: float) -> float:
    """Lower bound ``P_low + P_high - 1`` (floored at 0) on the power of TOST at ``alpha`` with bounds ``+-margin``
    (sd units) when the true mean is ``d`` sd from the centre."""
    if n < 2 or not (math.isfinite(d) and math.isfinite(margin)):
        return math.nan
    return max(0.0, power_one_sided(margin + d, n, alpha) + power_one_sided(margin - d, n, alpha) - 1.0)


def power(kind: str, d: float, n: int, alpha: float, margin: float = math.nan) -> float:
    """Power of test ``kind`` (`KINDS`) at true distance ``d`` (sd units) from its threshold (tost: from the centre,
    with bounds ``+-margin`` sd)."""
    if kind == "one_sided":
        return power_one_sided(d, n, alpha)
    if kind == "interval":
        return power_one_sided(d, n, alpha / 2.0)
    if kind == "two_sided":
        return power_two_sided(abs(d), n, alpha)
    if kind == "tost":
        return power_tost(d, margin, n, alpha)
    raise ValueError(f"unknown test kind {kind!r}; one of {KINDS}")


def _solve(f, lo: float, hi: float, iters: int = 200) -> float:
    """The root of increasing ``f`` in [lo, hi] by bisection (to double precision)."""
    while f(hi) < 0:
        lo, hi = hi, 2.0 * hi
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def effect_size(kind: str, n: int, alpha: float, target: float = POWER) -> float:
    """The standardised effect (sd units) test ``kind`` detects with power ``target`` at n pairs (tost: the bound
    it establishes at a true difference of 0). NaN for n < 2."""
    if n < 2:
        return math.nan
    if kind == "tost":
        return _solve(lambda m: power_tost(0.0, m, n, alpha) - target, 0.0, 1.0)
    return _solve(lambda d: power(kind, d, n, alpha) - target, 0.0, 1.0)


def mde(kind: str, n: int, sd: float, alpha: float) -> float:
    """Smallest effect (the statistic's units) test ``kind`` detects with 80 % power at n pairs of spread ``sd``;
    NaN without a spread (n < 2, sd NaN), 0 for sd 0."""
    if n < 2 or not math.isfinite(sd):
        return math.nan
    return 0.0 if sd == 0.0 else effect_size(kind, n, alpha) * sd


def needed(kind: str, mean: float, sd: float, alpha: float, threshold: float = 0.0, margin: float = math.nan,
           side: str = "below", fail_at: float | None = None) -> float:
    """Pairs at which the test, with true mean ``mean`` and spread ``sd``, reaches the decision the data point to
    with 80 % power; NaN when no n up to `N_MAX` does (or the spread is unknown).

    one_sided (shows the mean ``side`` of ``threshold``): a mean on that side, that decision; else the failing one,
    the two-sided 1 - alpha interval entirely beyond ``fail_at`` (default ``threshold``; not_positive: 0).
    interval / two_sided: the interval (two_sided: either tail) away from ``threshold`` on the mean's side; a mean
    exactly at it, the equivalence route (tost with ``margin``). tost: ``|mean - threshold| < margin`` shown when
    the mean lies inside, else the interval entirely beyond the nearer bound."""
    if not (math.isfinite(mean) and math.isfinite(sd)) or sd <= 0.0:
        return math.nan
    dist = mean - threshold
    if kind == "one_sided":
        if (dist < 0) if side == "below" else (dist > 0):
            return _smallest_n(lambda n: power_one_sided(abs(dist) / sd, n, alpha))
        far = mean - (threshold if fail_at is None else fail_at)
        return math.nan if far == 0 else _smallest_n(lambda n: power_one_sided(abs(far) / sd, n, alpha / 2.0))
    if kind in ("interval", "two_sided") and dist != 0:
        return _smallest_n(lambda n: power(kind, abs(dist) / sd, n, alpha))
    if kind in ("interval", "two_sided", "tost"):
        if not math.isfinite(margin):
            return math.nan
        if abs(dist) < margin:
            return _smallest_n(lambda n: power_tost(dist / sd, margin / sd, n, alpha))
        if abs(dist) > margin:
            return _smallest_n(lambda n: power_one_sided((abs(dist) - margin) / sd, n, alpha / 2.0))
        return math.nan
    raise ValueError(f"unknown test kind {kind!r}; one of {KINDS}")


def _smallest_n(f) -> float:
    """Smallest integer n >= 2 with ``f(n) >= POWER`` (``f`` increasing in n), NaN beyond `N_MAX`."""
    lo, hi = 2, 2
    while f(hi) < POWER:
        lo, hi = hi, hi * 2
        if hi > N_MAX:
            return math.nan if f(N_MAX) < POWER else _bisect_n(f, lo, N_MAX)
    return float(hi) if hi == 2 else _bisect_n(f, lo, hi)


def _bisect_n(f, lo: int, hi: int) -> float:
    """``f(lo) < POWER <= f(hi)``: the smallest n in (lo, hi] reaching POWER."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if f(mid) >= POWER:
            hi = mid
        else:
            lo = mid
    return float(hi)
