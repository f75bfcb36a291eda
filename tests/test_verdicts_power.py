"""The power of every verdict row (`analysis.power`): mde and n_needed against statsmodels' power functions, the
TOST approximation against a simulation, and the verdicts table's columns (mde on every row with a spread,
n_needed on undecided rows only)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from statsmodels.stats.power import TTestPower

from analysis import power as P
from analysis import verdicts as V
from analysis.act1 import prediction_table
from analysis.stats import paired_t_interval
from jobs.config import VerdictSpec

SPEC = VerdictSpec(alpha=0.05, act3_bound_frac=0.10, act1_bound=0.01, act2_bound_frac=0.10, act2_planner_frac=0.5,
                   act3_check_frac=0.30, finetune_gate_bound=0.002)
# each test kind as statsmodels' TTestPower states it: (alternative, alpha as a multiple of the row's, power)
STATSMODELS = {"one_sided": ("larger", 1.0, 0.8), "interval": ("larger", 0.5, 0.8),
               "two_sided": ("two-sided", 1.0, 0.8), "tost": ("larger", 1.0, 0.9)}


@pytest.mark.parametrize("kind", P.KINDS)
@pytest.mark.parametrize("n", [2, 3, 5, 9, 27])
@pytest.mark.parametrize("alpha", [0.05, 0.10])
def test_mde_matches_statsmodels(kind: str, n: int, alpha: float) -> None:
    """mde / sd is the effect size TTestPower solves for (tost: each one-sided test at power 0.9, so that their
    joint power at a true 0 is >= 1 - 0.1 - 0.1 = 0.8)."""
    alt, scale, pw = STATSMODELS[kind]
    if (kind, n) == ("two_sided", 2):   # statsmodels' two-sided solver does not converge at df 1 (its power at its
        alt, scale = "larger", 0.5      # answer is 0.48); the wrong-side tail is < 1e-6 there: the one-sided alpha/2
    want = TTestPower().solve_power(effect_size=None, nobs=n, alpha=alpha * scale, power=pw, alternative=alt)
    assert P.mde(kind, n, 0.5, alpha) == pytest.approx(0.5 * want, rel=1e-5)
    at = P.power_tost(0.0, want, n, alpha) if kind == "tost" else P.power(kind, want, n, alpha)
    assert at == pytest.approx(0.8, abs=1e-5)
    assert math.isnan(P.mde(kind, 1, 0.5, alpha)) and P.mde(kind, n, 0.0, alpha) == 0.0


@pytest.mark.parametrize("d, n", [(0.3, 5), (1.0, 3), (0.8, 12), (2.5, 2)])
def test_power_functions_match_statsmodels(d: float, n: int) -> None:
    tp = TTestPower()
    assert P.power_one_sided(d, n, 0.05) == pytest.approx(tp.power(d, n, 0.05, alternative="larger"), rel=1e-9)
    assert P.power_two_sided(d, n, 0.05) == pytest.approx(tp.power(d, n, 0.05, alternative="two-sided"), rel=1e-9)
    assert P.power("interval", d, n, 0.05) == pytest.approx(tp.power(d, n, 0.025, alternative="larger"), rel=1e-9)


def test_tost_power_at_its_mde_is_at_least_80_percent_by_simulation() -> None:
    """20 000 draws of n = 9 differences of sd 1 and true mean 0: TOST at alpha 0.05 with bound mde('tost') shows
    equivalence in 80 % of them (the approximation is a lower bound, nearly tight here: the two one-sided
    failures hardly overlap), to 3 standard errors, and not far more (<= 86 %)."""
    n, alpha, rng = 9, 0.05, np.random.default_rng(7)
    margin = P.mde("tost", n, 1.0, alpha)
    x = rng.normal(0.0, 1.0, size=(20_000, n))
    m, se = x.mean(axis=1), x.std(axis=1, ddof=1) / math.sqrt(n)
    t = stats.t.ppf(1 - alpha, n - 1)
    shown = ((m - t * se) > -margin) & ((m + t * se) < margin)
    assert 0.80 - 3 * math.sqrt(0.8 * 0.2 / 20_000) <= shown.mean() <= 0.86   # within 3 standard errors


@pytest.mark.parametrize("d", [0.3, 0.6, 1.2])
def test_n_needed_is_the_smallest_n_statsmodels_gives_80_percent(d: float) -> None:
    """A one-sided row with its mean d sd below the bound: n_needed = ceil of TTestPower's nobs at power 0.8, and
    the test at n_needed - 1 has less than 80 %. A two-sided (gate) row the same with "two-sided"."""
    for kind, alt, extra in (("one_sided", "larger", {"threshold": 1.0, "side": "below"}),
                             ("two_sided", "two-sided", {})):
        mean = 1.0 - d if kind == "one_sided" else d
        n = P.needed(kind, mean, 1.0, 0.05, **extra)
        want = TTestPower().solve_power(effect_size=d, nobs=None, alpha=0.05, power=0.8, alternative=alt)
        assert n == math.ceil(want) or (n == 2 and want < 2)
        assert TTestPower().power(d, n, 0.05, alternative=alt) >= 0.8
        if n > 2:
            assert TTestPower().power(d, n - 1, 0.05, alternative=alt) < 0.8


def test_n_needed_routes_and_limits() -> None:
    """tost: a mean inside the bound is decided by equivalence (more pairs as the mean nears the bound); a mean
    outside by the interval beyond the bound; exactly at the bound, never (NaN). No spread: NaN."""
    inside = [P.needed("tost", m, 1.0, 0.05, margin=1.0) for m in (0.0, 0.3, 0.6)]
    assert inside == sorted(inside) and inside[0] == math.ceil(
        TTestPower().solve_power(effect_size=1.0, nobs=None, alpha=0.05, power=0.9, alternative="larger"))
    beyond = P.needed("tost", 1.5, 1.0, 0.05, margin=1.0)
    assert beyond == math.ceil(TTestPower().solve_power(effect_size=0.5, nobs=None, alpha=0.025, power=0.8,
                                                        alternative="larger"))
    assert math.isnan(P.needed("tost", 1.0, 1.0, 0.05, margin=1.0))
    assert math.isnan(P.needed("one_sided", 0.1, math.nan, 0.05, threshold=1.0))
    # not_positive with its mean above the bound: decided by the interval above 0 (fail_at 0)
    over = P.needed("one_sided", 0.5, 1.0, 0.05, threshold=0.2, side="below", fail_at=0.0)
    assert over == math.ceil(TTestPower().solve_power(effect_size=0.5, nobs=None, alpha=0.025, power=0.8,
                                                      alternative="larger"))


def test_the_verdicts_table_states_mde_on_every_row_and_n_needed_on_undecided_ones() -> None:
    """Act 1 pooled rows: cutoff equivalent (holds: mde stated, no n_needed), sensor_faithful a spread too wide to
    decide (undecided: n_needed from the observed mean and sd); the mde is TOST's at n = 18 and the row's sd."""
    rng = np.random.default_rng(3)
    rows = []
    for protocol, noise in (("cutoff", 0.001), ("sensor_faithful", 0.03)):
        for env in ("Ant-v4", "Walker2d-v4"):
            for schedule in ("periodic", "jitter10", "jitter50"):
                for seed in range(3):
                    d = rng.normal(0.0, noise)
                    for rung, value in (("A-ZOH", 0.5), ("F-blind", 0.6), ("F", 0.6 + d)):
                        rows.append({"stage": "evaluate", "protocol": protocol, "env": env, "schedule": schedule,
                                     "seed": seed, "rung": rung, "metric": "zoh_skill", "tier": "slow",
                                     "horizon": 50, "value": value})
    rows = pd.DataFrame(rows)
    table, _ = prediction_table(rows)
    out = {v.setting: v for v in V.act1_verdicts(table, rows, SPEC) if v.prediction.startswith("Act 1: no ttr")}
    frame = V.decided_power(pd.DataFrame([V.asdict(v) for v in out.values()]))
    for setting, v in out.items():
        f = rows[(rows["protocol"] == setting.split(" / ")[0]) & (rows["rung"] != "A-ZOH")]
        wide = f.pivot_table(index=["env", "schedule", "seed"], columns="rung", values="value")
        sd = paired_t_interval(wide["F"].to_numpy(), wide["F-blind"].to_numpy()).sd
        want = TTestPower().solve_power(effect_size=None, nobs=18, alpha=0.05, power=0.9, alternative="larger") * sd
        assert v.mde == pytest.approx(want, rel=1e-5)
    cutoff, sf = frame.set_index("setting").loc["cutoff / pooled"], frame.set_index("setting").loc[
        "sensor_faithful / pooled"]
    assert cutoff["verdict"] == "holds" and math.isnan(cutoff["n_needed"])
    assert sf["verdict"] == "undecided" and sf["n_needed"] > 18
    v = out["sensor_faithful / pooled"]
    sd = (v.high - v.estimate) / stats.t.ppf(0.975, 17) * math.sqrt(18)   # the row's interval is at 95 %
    assert sf["n_needed"] == P.needed("tost", v.estimate, sd, 0.05, margin=0.01)
