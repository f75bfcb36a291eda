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

Three rules on top of the table (the third in `analysis.verdicts_act3`): Act 3's rows are judged only where its
sensitivity check holds (every rung reproduces the worlds' separation under sensor-faithful rollouts, where the
measurement shows the latch), else ``undecided``; a ``holds`` or ``fails`` whose scope (its protocol / world / schedule / env /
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
    Act,
    Decide,
    Decision,
    Verdict,
    equivalent,
    level_text,
    nonzero,
    not_positive,
    not_run,
    per_seed,
    positive,
    vanishes,
)
from analysis.stats import PairedInterval, at_confidence, paired_t_interval
from analysis.tables import POOLED
from analysis.verdicts_act3 import SENSITIVITY, act3_verdicts  # noqa: F401  (re-exported)
from jobs.config import VerdictSpec
from jobs.names import PROTOCOLS


def act1_verdicts(table: pd.DataFrame | None, rows: pd.DataFrame | None, spec: VerdictSpec,
                  missing: pd.DataFrame | None = None) -> list[Verdict]:
    """Per protocol: the pooled delta(ttr) equivalent to 0 and the dose-response slope over schedules not positive."""
    act = Act("act1", table, spec, missing, "act1_prediction")
    bound, rule = spec.act1_bound, f"act1_bound={spec.act1_bound:g} (slow-tier ZOH skill)"
    if rows is not None and not rows.empty:
        rows = rows[(rows["stage"] == "evaluate") & (rows["metric"] == HEADLINE["metric"])
                    & (rows["tier"] == HEADLINE["tier"])]
        rows = rows[rows["horizon"].astype(int) == HEADLINE["horizon"]]
    seeds = per_seed(rows, ["protocol", "env", "schedule"])
    level = level_text(spec.alpha)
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
    act = Act("act2", table, spec, missing, "act2_control")
    frac = spec.act2_bound_frac
    level = level_text(spec.alpha)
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


def _none_above(act: Act, base: Verdict) -> Verdict:
    if act.table is None:
        return not_run(base, act.absent)
    cells = act.table[act.table["n"] > 0]   # the pooled rows too: a pooled interval above 0 is ttr helping
    if cells.empty:
        return not_run(base, NOT_DONE)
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
    act = Act("finetune", table, spec, missing)
    bound, rule = spec.act1_bound, f"act1_bound={spec.act1_bound:g} (slow-tier ZOH skill)"
    level = level_text(spec.alpha)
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
