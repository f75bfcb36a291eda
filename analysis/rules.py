"""The decision rules of the verdicts (`analysis.verdicts`): one function per kind of prediction, each
taking a paired interval, the bound and alpha and answering (verdict, p_bound, reason); and `Act`, the
verdict rows of one report table (its rows, its missing cells, the rule that a verdict on part of its grid
is undecided).

See `analysis.verdicts` for the table of what each kind needs to hold or fail.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from analysis import power
from analysis.stats import PairedInterval, at_confidence, interval_from_half_width, p_less, tost
from analysis.tables import CONTRAST, POOLED, rung_contrast_table
from jobs.config import VerdictSpec
from jobs.names import RUNGS

HOLDS, FAILS, UNDECIDED, NOT_RUN = "holds", "fails", "undecided", "not run"
TABLE_CONFIDENCE = 0.95                                      # the half-widths the report's tables print
COLUMNS = ["prediction", "setting", "verdict", "estimate", "low", "high", "n", "bound", "statistic", "bound_rule",
           "test", "p_bound", "mde", "n_needed", "reason"]   # the verdict right after what it is about: readable
# without scrolling; mde / n_needed: `analysis.power` (the smallest effect the row's test detects with 80 % power at
# its n and sd; for an undecided row, the pairs at which it would decide)
NO_INTERVAL = "fewer than 2 pairs: no interval"
NOT_DONE = "no complete pairs (cell not planned, or not run yet)"
INCOMPLETE = "planned cells of its scope have no result"   # a verdict waiting for them (`_Act.complete`)
EMPTY = PairedInterval(mean=math.nan, half_width=math.nan, low=math.nan, high=math.nan, n=0, sd=math.nan)


@dataclass(frozen=True)
class Verdict:
    prediction: str
    setting: str
    statistic: str
    test: str
    bound: float
    bound_rule: str
    estimate: float = math.nan
    low: float = math.nan
    high: float = math.nan
    n: int = 0
    p_bound: float = math.nan
    verdict: str = NOT_RUN
    reason: str = ""
    mde: float = math.nan
    n_needed: float = math.nan


Decision = tuple[str, float, str]      # (verdict, p_bound, reason)
Decide = Callable[[PairedInterval, float, float], Decision]


def _undecidable(iv: PairedInterval, bound: float) -> Decision | None:
    if iv.n == 0:
        return NOT_RUN, math.nan, NOT_DONE
    if iv.n < 2 or not math.isfinite(iv.low):
        return UNDECIDED, math.nan, NO_INTERVAL
    if not math.isfinite(bound):
        return UNDECIDED, math.nan, "no bound (the bound's reference value is absent)"
    return None


def _tost_interval(iv: PairedInterval, alpha: float) -> str:
    """The interval TOST at ``alpha`` decides on (1 - 2 alpha, narrower than the printed low..high)."""
    tight = at_confidence(iv, 1.0 - 2.0 * alpha)
    return f"its {100 * (1 - 2 * alpha):g} % interval {tight.low:.4g}..{tight.high:.4g}"


def _sign(iv: PairedInterval) -> str:
    """For an undecided equivalence: an interval that excludes 0 still shows an effect of that sign."""
    if iv.low > 0:
        return "interval above 0 (an effect of that sign) but reaching past +bound: its size is undecided"
    if iv.high < 0:
        return "interval below 0 (an effect of that sign) but reaching past -bound: its size is undecided"
    return "interval reaches past +-bound"


def positive(iv: PairedInterval, bound: float, alpha: float) -> Decision:
    """Prediction ``mean > 0``."""
    if (early := _undecidable(iv, bound)) is not None:
        return early
    p = tost(iv, -bound, bound)
    if iv.low > 0:
        return HOLDS, p, "interval above 0" + (", but inside +-bound (a small effect)" if p < alpha else "")
    if iv.high < 0:
        return FAILS, p, "interval below 0"
    if p < alpha:
        return FAILS, p, f"equivalent to 0 within +-bound (TOST: {_tost_interval(iv, alpha)})"
    return UNDECIDED, p, "interval contains 0 and reaches past +-bound"


def nonzero(iv: PairedInterval, bound: float, alpha: float) -> Decision:
    """Prediction ``mean != 0``: the intervention did something, either way (the fine-tuning gate)."""
    if (early := _undecidable(iv, bound)) is not None:
        return early
    p = tost(iv, -bound, bound)
    if iv.low > 0 or iv.high < 0:
        return HOLDS, p, f"interval {'above' if iv.low > 0 else 'below'} 0" + (
            ", but inside +-bound (a small effect)" if p < alpha else "")
    if p < alpha:
        return FAILS, p, f"equivalent to 0 within +-bound (TOST: {_tost_interval(iv, alpha)}): the arms cannot be " \
            "told apart"
    return UNDECIDED, p, "interval contains 0 and reaches past +-bound"


def equivalent(iv: PairedInterval, bound: float, alpha: float) -> Decision:
    """Prediction ``|mean| < bound`` (no effect that matters)."""
    if (early := _undecidable(iv, bound)) is not None:
        return early
    p = tost(iv, -bound, bound)
    if p < alpha:
        small = iv.low > 0 or iv.high < 0
        return HOLDS, p, f"equivalent to 0 within +-bound (TOST: {_tost_interval(iv, alpha)})" + (
            "; the interval excludes 0: a small nonzero effect inside the bound, not a null" if small else "")
    if iv.low > bound or iv.high < -bound:
        return FAILS, p, "interval entirely beyond " + ("+bound" if iv.low > bound else "-bound")
    return UNDECIDED, p, _sign(iv)


def vanishes(iv: PairedInterval, bound: float, alpha: float) -> Decision:
    """Prediction ``mean`` not above 0 and ``|mean| < bound`` (an advantage disappears)."""
    if (early := _undecidable(iv, bound)) is not None:
        return early
    p = tost(iv, -bound, bound)
    if iv.low > 0:
        return FAILS, p, "interval above 0: an advantage remains"
    if p < alpha:
        return HOLDS, p, f"not above 0 and equivalent to 0 within +-bound (TOST: {_tost_interval(iv, alpha)})" + (
            "; the interval is below 0 (inside the bound)" if iv.high < 0 else "")
    if iv.high < -bound:
        return FAILS, p, "interval entirely below -bound"
    return UNDECIDED, p, "interval reaches past +-bound"


def not_positive(iv: PairedInterval, bound: float, alpha: float) -> Decision:
    """Prediction ``mean <= 0``: refuted by an interval above 0, supported by a mean shown below +bound."""
    if (early := _undecidable(iv, bound)) is not None:
        return early
    p = p_less(iv, bound)
    upper = f"its one-sided {level_text(alpha)} upper limit {at_confidence(iv, 1.0 - 2.0 * alpha).high:.4g}"
    if iv.low > 0:
        return FAILS, p, "interval above 0"
    if p < alpha:
        return HOLDS, p, f"below +bound (one-sided t: {upper}) and the interval is not above 0"
    return UNDECIDED, p, f"interval reaches past +bound ({upper})"


def non_superior(iv: PairedInterval, bound: float, alpha: float) -> Decision:
    """Prediction ``mean < +bound`` (ttr does not help by as much as the bound): the one-sided ``1 - alpha`` upper
    limit below +bound holds it; the two-sided interval entirely above +bound fails it (ttr helps by more)."""
    if (early := _undecidable(iv, bound)) is not None:
        return early
    p = p_less(iv, bound)
    upper = f"its one-sided {level_text(alpha)} upper limit {at_confidence(iv, 1.0 - 2.0 * alpha).high:.4g}"
    if p < alpha:
        return HOLDS, p, f"below +bound (non-superiority: {upper})" + (
            "; the interval is above 0: a small advantage inside the bound" if iv.low > 0 else "")
    if iv.low > bound:
        return FAILS, p, "interval entirely above +bound: ttr helps by more than the bound"
    return UNDECIDED, p, f"interval reaches past +bound ({upper})"


#: the power calculation of each decision rule (`analysis.power`): (test kind, its options from the bound)
POWER_OF: dict[Callable, Callable[[float], dict]] = {
    positive: lambda b: {"kind": "interval", "margin": b},
    nonzero: lambda b: {"kind": "two_sided", "margin": b},
    equivalent: lambda b: {"kind": "tost", "margin": b},
    vanishes: lambda b: {"kind": "tost", "margin": b},
    not_positive: lambda b: {"kind": "one_sided", "threshold": b, "side": "below", "fail_at": 0.0},
    non_superior: lambda b: {"kind": "one_sided", "threshold": b, "side": "below"},
}


def with_power(v: Verdict, sd: float, opts: Mapping, alpha: float, centre: float = 0.0) -> Verdict:
    """``v`` with its ``mde`` (`analysis.power.mde` of its test at n = ``v.n`` and ``sd``) and, when undecided,
    ``n_needed`` (`analysis.power.needed` at the observed mean and sd; kept when a gate later makes a decided row
    undecided, see `decided_power`). ``opts``: the test's kind and
    `analysis.power.needed` options (threshold relative to ``centre``: a tost around a target passes the target)."""
    kind = opts["kind"]
    mde = power.mde(kind, v.n, sd, alpha)
    n_needed = math.nan
    if v.n >= 2:
        extra = {k: val for k, val in opts.items() if k != "kind"}
        if "threshold" not in extra:
            extra["threshold"] = centre
        n_needed = power.needed(kind, v.estimate, sd, alpha, **extra)
    return Verdict(**{**asdict(v), "mde": mde, "n_needed": n_needed})


def decided_power(frame: pd.DataFrame) -> pd.DataFrame:
    """The verdicts table with ``n_needed`` only on undecided rows (a decided or not-run row needs no more pairs)."""
    out = frame.copy()
    out.loc[out["verdict"] != UNDECIDED, "n_needed"] = math.nan
    return out


def not_run(base: Verdict, reason: str) -> Verdict:
    return Verdict(**{**asdict(base), "verdict": NOT_RUN, "reason": reason})


class Act:
    """Verdict rows of one table: ``table`` None means its study is not in the plan."""

    def __init__(self, name: str, table: pd.DataFrame | None, spec: VerdictSpec, missing: pd.DataFrame | None = None,
                 table_name: str | None = None):
        self.name, self.table, self.spec, self.table_name = name, table, spec, table_name or name
        self.missing = missing if missing is not None else pd.DataFrame()

    def gaps(self, scope: Mapping[str, str | tuple[str, ...]]) -> int:
        """Planned cells without a result inside ``scope`` ({column: value, or a tuple of values}; a missing row
        with no value in a scope column, e.g. a reference run that serves every schedule, is inside it)."""
        if self.missing.empty:
            return 0
        mask = np.ones(len(self.missing), dtype=bool)
        for col, value in scope.items():
            if col in self.missing.columns and value != POOLED:
                column, values = self.missing[col], value if isinstance(value, tuple) else (value,)
                mask &= (column.isna() | column.astype(object).isin(values)).to_numpy()
        return int(mask.sum())

    def complete(self, v: Verdict, scope: Mapping[str, str]) -> Verdict:
        """``v``, undecided when planned cells of its scope have no result: a verdict on part of the grid is
        not one on the grid (what the complete pairs alone say stays in the reason)."""
        k = self.gaps(scope)
        if not k or v.verdict == NOT_RUN:
            return v
        where = f"tables/{self.table_name}_missing.csv"
        if v.verdict in (HOLDS, FAILS):
            reason = f"{k} {INCOMPLETE} ({where}); on the complete pairs alone it " \
                     f"{v.verdict}: {v.reason}"
            return Verdict(**{**asdict(v), "verdict": UNDECIDED, "reason": reason})
        return Verdict(**{**asdict(v), "reason": f"{v.reason}; {k} {INCOMPLETE} ({where})"})

    def row(self, **keys: str) -> pd.Series | None:
        if self.table is None or self.table.empty:
            return None
        mask = np.ones(len(self.table), dtype=bool)
        for col, value in keys.items():
            mask &= (self.table[col] == value).to_numpy()
        hits = self.table[mask]
        return hits.iloc[0] if len(hits) else None

    def interval(self, row: pd.Series | None, col: str = "delta") -> PairedInterval:
        if row is None:
            return EMPTY
        hw = "half_width" if col == "delta" else f"{col}_half_width"
        n = "n" if col == "delta" else f"{col}_n"
        iv = interval_from_half_width(float(row[col]), float(row[hw]), int(row[n]), TABLE_CONFIDENCE)
        return at_confidence(iv, 1.0 - self.spec.alpha)

    @property
    def absent(self) -> str:
        return f"{self.name} is not in this plan"

    def verdict(self, base: Verdict, iv: PairedInterval, decide: Decide, scope: Mapping[str, str]) -> Verdict:
        if self.table is None:
            return not_run(base, self.absent)
        verdict, p, reason = decide(iv, base.bound, self.spec.alpha)
        v = self.complete(Verdict(**{**asdict(base), "estimate": iv.mean, "low": iv.low, "high": iv.high,
                                     "n": iv.n, "p_bound": p, "verdict": verdict, "reason": reason}), scope)
        return with_power(v, iv.sd, POWER_OF[decide](base.bound), self.spec.alpha)


def level_text(alpha: float) -> str:
    return f"{100 * (1 - alpha):g} %"


def per_seed(rows: pd.DataFrame | None, group: list[str]) -> pd.DataFrame:
    """Rung values and F - F-blind per ``group + [seed]`` (the table builder, one pair per row)."""
    if rows is None or rows.empty:
        return pd.DataFrame(columns=[*group, "seed", *RUNGS, "delta", "half_width", "n"])
    table, _ = rung_contrast_table(rows, [*group, "seed"], "seed", RUNGS, CONTRAST)
    return table
