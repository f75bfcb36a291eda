"""Verdicts: the method's predicted ordering checked against the report's own tables, one row per prediction.

Each row gives the statistic, its two-sided ``1 - alpha`` paired-t interval (the tables' 95 % at alpha = 0.05), the
bound (a profile field, ``verdicts``) and the test, and says ``holds``, ``fails``, ``undecided`` or ``not run``:

==============  ===========================================  ================================================
kind            holds when                                   fails when
==============  ===========================================  ================================================
positive        interval above 0                             interval below 0, or TOST: equivalent to 0
nonzero         interval excludes 0 (either side)            TOST: equivalent to 0
equivalent      TOST: equivalent to 0 within +-bound         interval entirely above +bound or below -bound
vanishes        TOST equivalent and interval not above 0     interval above 0, or entirely below -bound
not_positive    one-sided t: below +bound, interval not > 0  interval above 0
below           every rung: one-sided t: mean below bound    some rung's interval above the bound
none_above      every cell and pooled row has an interval,   some cell's or pooled row's interval above 0
                none above 0
==============  ===========================================  ================================================

TOST: two one-sided paired t-tests at alpha (the ``1 - 2 alpha`` interval inside +-bound), ``p_bound`` its p; for
``below``/``not_positive`` ``p_bound`` is the one-sided test against the bound. Anything else is ``undecided`` (the
interval is too wide to decide), as is a row with fewer than 2 pairs. A prediction whose table or cell is absent
from the plan, or has no complete pair yet, is ``not run``. ``holds`` for an equivalence with an interval that
excludes 0 says so in ``reason``: a small effect inside the bound, not a null; an undecided one names the sign
its interval shows. A TOST decision names the ``1 - 2 alpha`` interval it decided on (narrower than low..high).

Two rules on top of the table: a ``holds`` or ``fails`` whose scope (its protocol / world / schedule / env /
arm) has planned cells without a result becomes ``undecided`` (a verdict on part of the grid is not one on the
grid; the reason keeps what the complete pairs alone say and names the missing-cells file); and the fine-tuning
"no ttr effect after" row is judged only where that setting's gate holds (the method: with the gate at zero
"no conclusion about ttr can be drawn"), else ``undecided``, the estimate still shown.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict

import numpy as np
import pandas as pd

from analysis.act1 import HEADLINE, dose_slopes
from analysis.act3 import GROUP as ACT3_GROUP
from analysis.rules import (  # noqa: F401  (re-exported: the verdicts' vocabulary and rules)
    COLUMNS,
    EMPTY,
    FAILS,
    HOLDS,
    INCOMPLETE,
    NO_INTERVAL,
    NOT_DONE,
    NOT_RUN,
    TABLE_CONFIDENCE,
    UNDECIDED,
    Decide,
    Decision,
    Verdict,
    equivalent,
    nonzero,
    not_positive,
    positive,
    vanishes,
)
from analysis.stats import PairedInterval, at_confidence, interval_from_half_width, p_less, paired_t_interval
from analysis.tables import CONTRAST, POOLED, rung_contrast_table
from jobs.config import VerdictSpec
from jobs.names import PROTOCOLS, RUNGS


def _not_run(base: Verdict, reason: str) -> Verdict:
    return Verdict(**{**asdict(base), "verdict": NOT_RUN, "reason": reason})


class _Act:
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
            return _not_run(base, self.absent)
        verdict, p, reason = decide(iv, base.bound, self.spec.alpha)
        return self.complete(Verdict(**{**asdict(base), "estimate": iv.mean, "low": iv.low, "high": iv.high,
                                        "n": iv.n, "p_bound": p, "verdict": verdict, "reason": reason}), scope)


def _level(alpha: float) -> str:
    return f"{100 * (1 - alpha):g} %"


def _per_seed(rows: pd.DataFrame | None, group: list[str]) -> pd.DataFrame:
    """Rung values and F - F-blind per ``group + [seed]`` (the table builder, one pair per row)."""
    if rows is None or rows.empty:
        return pd.DataFrame(columns=[*group, "seed", *RUNGS, "delta", "half_width", "n"])
    table, _ = rung_contrast_table(rows, [*group, "seed"], "seed", RUNGS, CONTRAST)
    return table


def act3_verdicts(table: pd.DataFrame | None, rows: pd.DataFrame | None, spec: VerdictSpec,
                  missing: pd.DataFrame | None = None) -> list[Verdict]:
    """P1-P4 and the dose-response from the ``act3_probe`` table and its probe rows (per-seed statistics);
    ``missing`` the table's missing cells."""
    act = _Act("act3", table, spec, missing, "act3_probe")
    frac = spec.act3_bound_frac

    def bound(protocol: str, schedule: str) -> tuple[float, str]:
        causal = act.row(protocol=protocol, world="causal", schedule=schedule)
        target = float(causal["target"]) if causal is not None else math.nan
        return frac * abs(target), f"act3_bound_frac={frac:g} x causal target {target:.4g}"

    if rows is not None and not rows.empty:
        stage_ok = rows["stage"].isna() | (rows["stage"] == "probe") if "stage" in rows.columns else True
        rows = rows[stage_ok & (rows["metric"] == "peak_separation")]
    seeds = _per_seed(rows, ACT3_GROUP)
    level = _level(spec.alpha)
    out = []
    b, rule = bound("cutoff", "jitter50")
    out.append(act.verdict(Verdict("Act 3 P1: ttr helps under causal jitter", "cutoff / causal / jitter50",
                                   "delta(ttr) peak separation", f"paired t {level} interval > 0", b, rule),
                           act.interval(act.row(protocol="cutoff", world="causal", schedule="jitter50")), positive,
                           dict(protocol="cutoff", world="causal", schedule="jitter50")))
    for schedule in ("periodic", "jitter50"):
        b, rule = bound("cutoff", schedule)
        setting = f"cutoff / reveal / {schedule}"
        sub = seeds[(seeds["protocol"] == "cutoff") & (seeds["world"] == "reveal") & (seeds["schedule"] == schedule)]
        out.append(_below(act, Verdict("Act 3 P2a: no separation under reveal", setting,
                                       "peak separation (highest rung)", "one-sided t: every rung < bound", b, rule),
                          sub, spec.alpha, dict(protocol="cutoff", world="reveal", schedule=schedule)))
        out.append(act.verdict(Verdict("Act 3 P2b: no ttr effect under reveal", setting, "delta(ttr) peak separation",
                                       f"TOST +-bound, alpha={spec.alpha:g}", b, rule),
                               act.interval(act.row(protocol="cutoff", world="reveal", schedule=schedule)),
                               equivalent, dict(protocol="cutoff", world="reveal", schedule=schedule)))
    b, rule = bound("cutoff", "periodic")
    out.append(act.verdict(Verdict("Act 3 P3: no ttr effect when timing is inferable from phase",
                                   "cutoff / causal / periodic", "delta(ttr) peak separation",
                                   f"TOST +-bound, alpha={spec.alpha:g}", b, rule),
                           act.interval(act.row(protocol="cutoff", world="causal", schedule="periodic")), equivalent,
                           dict(protocol="cutoff", world="causal", schedule="periodic")))
    b, rule = bound("sensor_faithful", "jitter50")
    out.append(act.verdict(Verdict("Act 3 P4: the advantage vanishes sensor-faithful",
                                   "sensor_faithful / causal / jitter50", "delta(ttr) peak separation",
                                   f"not above 0 ({level}) and TOST +-bound", b, rule),
                           act.interval(act.row(protocol="sensor_faithful", world="causal", schedule="jitter50")),
                           vanishes, dict(protocol="sensor_faithful", world="causal", schedule="jitter50")))
    b, rule = bound("cutoff", "jitter50")
    causal = seeds[(seeds["protocol"] == "cutoff") & (seeds["world"] == "causal") & (seeds["n"] == 1)]
    by_schedule = {s: causal[causal["schedule"] == s].set_index("seed")["delta"] for s in ("jitter50", "periodic")}
    both = by_schedule["jitter50"].index.intersection(by_schedule["periodic"].index)
    iv = (at_confidence(paired_t_interval(by_schedule["jitter50"][both].to_numpy(float),
                                          by_schedule["periodic"][both].to_numpy(float)), 1.0 - spec.alpha)
          if len(both) else EMPTY)
    out.append(act.verdict(Verdict("Act 3 dose-response: more jitter, more ttr advantage",
                                   "cutoff / causal / jitter50 - periodic", "delta(ttr) difference, paired by seed",
                                   f"paired t {level} interval > 0", b, rule), iv, positive,
                           dict(protocol="cutoff", world="causal")))
    return out


def _below(act: _Act, base: Verdict, seeds: pd.DataFrame, alpha: float, scope: Mapping[str, str]) -> Verdict:
    """``below`` (see `_below_decided`), undecided while cells of ``scope`` lack results."""
    return act.complete(_below_decided(act, base, seeds, alpha), scope)


def _below_decided(act: _Act, base: Verdict, seeds: pd.DataFrame, alpha: float) -> Verdict:
    """``below``: every rung's mean separation over seeds shown below the bound (one-sided t at alpha)."""
    if act.table is None:
        return _not_run(base, act.absent)
    values = {r: seeds[r].dropna().to_numpy(float) for r in RUNGS}
    ivs = {r: at_confidence(paired_t_interval(v, np.zeros(len(v))), 1.0 - alpha) for r, v in values.items() if len(v)}
    if not ivs:
        return _not_run(base, NOT_DONE)
    top_rung, top = max(ivs.items(), key=lambda kv: kv[1].mean)
    fields = {"setting": f"{base.setting} (highest: {top_rung})", "estimate": top.mean, "low": top.low,
              "high": top.high, "n": top.n}
    if any(iv.n < 2 for iv in ivs.values()):
        return Verdict(**{**asdict(base), **fields, "verdict": UNDECIDED, "reason": NO_INTERVAL})
    if not math.isfinite(base.bound):
        return Verdict(**{**asdict(base), **fields, "verdict": UNDECIDED, "reason": "no causal target"})
    p = max(p_less(iv, base.bound) for iv in ivs.values())
    above = [r for r, iv in ivs.items() if iv.low > base.bound]
    if above:
        verdict, reason = FAILS, f"interval above the bound for {', '.join(above)}"
    elif p < alpha:
        verdict, reason = HOLDS, "every rung below the bound (one-sided t)"
    else:
        verdict, reason = UNDECIDED, "some rung's interval reaches past the bound"
    return Verdict(**{**asdict(base), **fields, "p_bound": p, "verdict": verdict, "reason": reason})


def act1_verdicts(table: pd.DataFrame | None, rows: pd.DataFrame | None, spec: VerdictSpec,
                  missing: pd.DataFrame | None = None) -> list[Verdict]:
    """Per protocol: the pooled delta(ttr) equivalent to 0 and the dose-response slope over schedules not positive."""
    act = _Act("act1", table, spec, missing, "act1_prediction")
    bound, rule = spec.act1_bound, f"act1_bound={spec.act1_bound:g} (slow-tier ZOH skill)"
    if rows is not None and not rows.empty:
        rows = rows[(rows["stage"] == "evaluate") & (rows["metric"] == HEADLINE["metric"])
                    & (rows["tier"] == HEADLINE["tier"])]
        rows = rows[rows["horizon"].astype(int) == HEADLINE["horizon"]]
    seeds = _per_seed(rows, ["protocol", "env", "schedule"])
    level = _level(spec.alpha)
    out = []
    for protocol in PROTOCOLS:
        out.append(act.verdict(Verdict("Act 1: no ttr effect (pooled)", f"{protocol} / pooled",
                                       "delta(ttr) slow-tier ZOH skill k=50", f"TOST +-bound, alpha={spec.alpha:g}",
                                       bound, rule),
                               act.interval(act.row(protocol=protocol, env=POOLED, schedule=POOLED)), equivalent,
                               {"protocol": protocol}))
        out.append(act.verdict(Verdict("Act 1: no dose-response", f"{protocol} / per (env, seed)",
                                       "slope of delta(ttr) over periodic -> jitter10 -> jitter50 (per jitter50)",
                                       f"not above 0 ({level}), one-sided t < +bound", bound, rule),
                               _slopes(seeds[seeds["protocol"] == protocol], spec.alpha), not_positive,
                               {"protocol": protocol}))
    return out


def _slopes(seeds: pd.DataFrame, alpha: float) -> PairedInterval:
    """Interval of the least-squares slopes of delta on `analysis.act1.JITTER`, one per (env, seed) with >= 2 schedules."""
    slopes = dose_slopes(seeds)
    if not len(slopes):
        return EMPTY
    return at_confidence(paired_t_interval(slopes, np.zeros(len(slopes))), 1.0 - alpha)


def act2_verdicts(table: pd.DataFrame | None, spec: VerdictSpec, missing: pd.DataFrame | None = None) -> list[Verdict]:
    """No cell or pooled row with delta(ttr) above 0, and the pooled delta(ttr) per schedule equivalent to 0."""
    act = _Act("act2", table, spec, missing, "act2_control")
    frac = spec.act2_bound_frac
    level = _level(spec.alpha)
    base = Verdict("Act 2: no cell where ttr helps", "every (env, schedule) and pooled schedule",
                   "delta(ttr) mean return (largest)", f"no cell's or pooled row's paired t {level} interval > 0",
                   math.nan, "")
    out = [act.complete(_none_above(act, base), {})]
    schedules = [] if table is None else [s for s in dict.fromkeys(table["schedule"])]
    for schedule in schedules or ["periodic", "jitter50"]:
        cells = table[(table["schedule"] == schedule) & (table["env"] != POOLED)] if table is not None else None
        ok = cells[cells["reference"].notna() & (cells["n"] > 0)] if cells is not None else None
        ref = (float(np.average(ok["reference"], weights=ok["n"])) if ok is not None and len(ok) else math.nan)
        out.append(act.verdict(Verdict("Act 2: no ttr effect (pooled)", f"pooled / {schedule}",
                                       "delta(ttr) mean return", f"TOST +-bound, alpha={spec.alpha:g}",
                                       frac * abs(ref), f"act2_bound_frac={frac:g} x reference return {ref:.4g}"),
                               act.interval(act.row(env=POOLED, schedule=schedule)), equivalent,
                               {"schedule": schedule}))
    return out


def _none_above(act: _Act, base: Verdict) -> Verdict:
    if act.table is None:
        return _not_run(base, act.absent)
    cells = act.table[act.table["n"] > 0]   # the pooled rows too: a pooled interval above 0 is ttr helping
    if cells.empty:
        return _not_run(base, NOT_DONE)
    ivs = {f"{r['env']} / {r['schedule']}": act.interval(r) for _, r in cells.iterrows()}
    n_cells = sum(1 for name in ivs if not name.startswith(f"{POOLED} /"))
    above = [k for k, iv in ivs.items() if iv.n >= 2 and iv.low > 0]
    # the row shown: the one that refutes it (the largest of those above 0), else the largest mean
    name, top = max(((k, ivs[k]) for k in above) if above else ivs.items(), key=lambda kv: kv[1].mean)
    fields = {"setting": f"{base.setting} ({'above 0' if above else 'largest'}: {name})", "estimate": top.mean,
              "low": top.low, "high": top.high, "n": top.n}
    lacking = [k for k, iv in ivs.items() if iv.n < 2]
    if above:
        verdict, reason = FAILS, f"interval above 0 in {', '.join(above)}"
    elif lacking:
        verdict, reason = UNDECIDED, f"{len(lacking)} of {len(ivs)} rows have fewer than 2 pairs"
    else:
        verdict, reason = HOLDS, f"no interval above 0 in {n_cells} cells and {len(ivs) - n_cells} pooled rows"
    return Verdict(**{**asdict(base), **fields, "verdict": verdict, "reason": reason})


def finetune_verdicts(table: pd.DataFrame | None, spec: VerdictSpec, missing: pd.DataFrame | None = None) -> list[Verdict]:
    """Per protocol and arm (slow-tier ZOH skill, pooled envs): the gate away from 0 (the method: it "asks
    whether the intervention did anything at all", so a gate below 0 passes it too) and delta(ttr) after
    fine-tuning (``dttr_after``, pooled over schedules, where the table has it; else per schedule) equivalent
    to 0, judged only where the gate holds (the method: with the gate at zero "no conclusion about ttr can
    be drawn"; the estimate is still shown)."""
    act = _Act("finetune", table, spec, missing)
    bound, rule = spec.act1_bound, f"act1_bound={spec.act1_bound:g} (slow-tier ZOH skill)"
    level = _level(spec.alpha)
    cols = [] if table is None else [c for c in table.columns
                                     if f"{c}_half_width" in table.columns and f"{c}_n" in table.columns]
    gates = [c for c in cols if c == "gate" or c.startswith("gate_")] or ["gate"]
    after = (["dttr_after"] if "dttr_after" in cols else
             [c for c in cols if c.startswith("dttr_") and c != "dttr_before"] or ["dttr_after"])
    arms = list(dict.fromkeys(table["arm"])) if table is not None and "arm" in table.columns else [None]
    out = []
    for protocol in PROTOCOLS:
        for arm in arms or [None]:
            row = act.row(metric="zoh_skill", protocol=protocol, env=POOLED, **({"arm": arm} if arm else {}))
            setting = f"{protocol} / {arm + ' / ' if arm else ''}pooled"
            scope = {"metric": "zoh_skill", "protocol": protocol, **({"arm": arm} if arm else {})}
            # the gate is made of this arm's cells and teacher forcing's: a missing one of either counts
            gate_scope = {**scope, **({"arm": (arm, "teacher_forced")} if arm else {})}
            gate_rows = {col: act.verdict(Verdict(f"fine-tuning: the arms differ ({col})", setting,
                                                  f"{col}: {arm or 'aligned'} - teacher_forced, ZOH skill",
                                                  f"paired t {level} excludes 0; TOST +-bound", bound, rule),
                                          act.interval(row, col), nonzero, gate_scope) for col in gates}
            out += gate_rows.values()
            for col in after:
                v = act.verdict(Verdict(f"fine-tuning: no ttr effect after ({col})", setting,
                                        f"{col}: F - F-blind after fine-tuning, ZOH skill",
                                        f"TOST +-bound, alpha={spec.alpha:g}, where the gate holds", bound, rule),
                                act.interval(row, col), equivalent, scope)
                # its own schedule's gate where the table has per-schedule gates (gate_jitter50 for
                # dttr_jitter50), else every gate
                own = f"gate_{col[len('dttr_'):]}"
                unpassed = [g for c, g in gate_rows.items() if g.verdict != HOLDS and (own not in gate_rows or c == own)]
                if unpassed and v.verdict != NOT_RUN:
                    g = unpassed[0]
                    v = Verdict(**{**asdict(v), "verdict": UNDECIDED,
                                   "reason": f"not judged: the gate {'fails' if g.verdict == FAILS else 'is ' + g.verdict}"
                                             f" ({g.prediction.split('(')[-1].rstrip(')')}), so no conclusion about "
                                             f"ttr can be drawn from these arms (the data alone: {v.verdict}, "
                                             f"{v.reason})"})
                out.append(v)
    return out


def verdicts_table(tables: Mapping[str, pd.DataFrame], rows: Mapping[str, pd.DataFrame],
                   spec: VerdictSpec, missing: Mapping[str, pd.DataFrame] | None = None) -> pd.DataFrame:
    """Every verdict, in prediction order. ``tables``: the report's built tables by name (an absent one: its study is
    not planned); ``rows``: the result rows of ``act1`` and ``act3`` for the per-seed statistics; ``missing``: each
    table's missing cells by the same name (a verdict whose scope lacks some is undecided)."""
    missing = missing or {}
    verdicts = [*act3_verdicts(tables.get("act3_probe"), rows.get("act3"), spec, missing.get("act3_probe")),
                *act1_verdicts(tables.get("act1_prediction"), rows.get("act1"), spec, missing.get("act1_prediction")),
                *act2_verdicts(tables.get("act2_control"), spec, missing.get("act2_control")),
                *finetune_verdicts(tables.get("finetune"), spec, missing.get("finetune"))]
    frame = pd.DataFrame([asdict(v) for v in verdicts], columns=COLUMNS)
    frame["n"] = frame["n"].astype("int64")
    return frame
