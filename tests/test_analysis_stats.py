"""Paired t-interval: hand-worked values, scipy cross-check, n=1, errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from analysis.stats import PairedInterval, paired_t_interval

T_975_2 = 4.302652729911275  # t_{0.975, 2}


def test_hand_worked_d_123() -> None:
    a = np.array([2.0, 4.0, 6.0])
    b = np.array([1.0, 2.0, 3.0])  # d = [1, 2, 3]
    pi = paired_t_interval(a, b)
    assert pi.n == 3
    assert pi.mean == pytest.approx(2.0)
    assert pi.sd == pytest.approx(1.0)
    assert pi.half_width == pytest.approx(T_975_2 / math.sqrt(3))
    assert pi.half_width == pytest.approx(2.484138, abs=1e-6)
    assert pi.low == pytest.approx(2.0 - pi.half_width)
    assert pi.high == pytest.approx(2.0 + pi.half_width)


def test_confidence_level_changes_quantile() -> None:
    pi = paired_t_interval([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], confidence=0.90)
    assert pi.half_width == pytest.approx(stats.t.ppf(0.95, 2) / math.sqrt(3))


@pytest.mark.parametrize("n", [2, 3, 9, 27])
def test_matches_scipy_ttest_rel(n: int) -> None:
    rng = np.random.default_rng(n)
    a = rng.normal(1.0, 2.0, n)
    b = a - rng.normal(0.3, 1.0, n)
    pi = paired_t_interval(a, b)
    ci = stats.ttest_rel(a, b).confidence_interval(0.95)
    assert pi.low == pytest.approx(ci.low, rel=1e-10)
    assert pi.high == pytest.approx(ci.high, rel=1e-10)
    assert pi.mean == pytest.approx(np.mean(a - b))


def test_single_pair_has_nan_half_width() -> None:
    pi = paired_t_interval([3.0], [1.0])
    assert pi.n == 1 and pi.mean == 2.0
    assert math.isnan(pi.half_width) and math.isnan(pi.sd)
    assert math.isnan(pi.low) and math.isnan(pi.high)


def test_zero_spread() -> None:
    pi = paired_t_interval([2.0, 3.0], [1.0, 2.0])
    assert pi.mean == 1.0 and pi.half_width == 0.0


def test_frozen() -> None:
    pi = paired_t_interval([1.0, 2.0], [0.0, 0.0])
    assert isinstance(pi, PairedInterval)
    with pytest.raises(dataclasses.FrozenInstanceError):
        pi.mean = 0.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("a", "b"),
    [([1.0, 2.0], [1.0]), ([1.0, math.nan], [0.0, 0.0]), ([1.0, 2.0], [0.0, math.nan]),
     ([], []), ([[1.0, 2.0]], [[0.0, 1.0]])],
)
def test_errors(a: list, b: list) -> None:
    with pytest.raises(ValueError):
        paired_t_interval(a, b)


def test_bad_confidence() -> None:
    with pytest.raises(ValueError):
        paired_t_interval([1.0, 2.0], [0.0, 0.0], confidence=1.0)


def test_t_functions_are_scipy_stats_t_to_the_last_bit() -> None:
    """analysis.stats evaluates Student's t through scipy.special (no scipy.stats import in a report):
    the same floats as scipy.stats.t's ppf / sf / cdf over every df and argument it can meet, edges included."""
    from analysis.stats import _t_cdf, _t_ppf, _t_sf
    dfs = [1, 2, 3, 5, 8, 26, 80, 161, 10**6]
    qs = [0.5, 0.8, 0.9, 0.95, 0.975, 0.995, 1 - 1e-12, 1.0]       # (1 + confidence) / 2 for confidence in [0, 1]
    xs = [-np.inf, -40.0, -3.2, -1e-3, 0.0, 0.7, 2.1, 9.0, np.inf]
    for df in dfs:
        assert [_t_ppf(q, df) for q in qs] == [float(stats.t.ppf(q, df)) for q in qs], df
        assert [_t_sf(x, df) for x in xs] == [float(stats.t.sf(x, df)) for x in xs], df
        assert [_t_cdf(x, df) for x in xs] == [float(stats.t.cdf(x, df)) for x in xs], df
    # by hand: with 2 degrees of freedom t_p = (2p - 1) * sqrt(2 / (4p(1 - p)))
    assert _t_ppf(0.975, 2) == pytest.approx(0.95 * math.sqrt(2 / (4 * 0.975 * 0.025)), rel=1e-13)


def test_report_imports_no_scipy_stats(tmp_path) -> None:
    """The analysis package (what `asyncwm report` imports) leaves scipy.stats out: about 0.65 s a process."""
    import subprocess
    import sys
    code = "import sys, analysis, analysis.act1, analysis.act2, analysis.act3, analysis.finetune; " \
           "print('scipy.stats' in sys.modules)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "False", p.stdout + p.stderr
