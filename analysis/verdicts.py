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
non_superior    one-sided t: upper limit below +bound         interval entirely above +bound
below           every rung: one-sided t: mean below bound    some rung's interval above the bound
==============  ===========================================  ================================================

TOST: two one-sided paired t-tests at alpha (the ``1 - 2 alpha`` interval inside +-bound), ``p_bound`` its p; for
``below``/``not_positive`` ``p_bound`` is the one-sided test against the bound. Anything else is ``undecided`` (the
interval is too wide to decide), as is a row with fewer than 2 pairs. A prediction whose table or cell is absent
from the plan, or has no complete pair yet, is ``not run``. ``holds`` for an equivalence with an interval that
excludes 0 says so in ``reason``: a small effect inside the bound, not a null; an undecided one names the sign
its interval shows. A TOST decision names the ``1 - 2 alpha`` interval it decided on (narrower than low..high).

Rules on top of the table. Each study's "no effect" rows are judged only where its own instrument check holds,
else ``undecided`` with the check's state, the estimate and the data's own verdict kept in the reason (docs/METHOD.md):
Act 3's rows on its sensitivity check (`analysis.verdicts_act3`: every rung within the target +- a share of it,
two-sided, off P4's cell); Act 1's pooled and dose-response rows on the latched HalfCheetah control of the same
protocol (`analysis.verdicts_act1`); Act 2's rows on the planner check of their envs (`analysis.verdicts_act2`);
the fine-tuning "no ttr effect after" row on its gate (the method: with the gate at zero "no conclusion about ttr
can be drawn") and on Act 1's check of that protocol. A ``holds`` or ``fails`` whose scope (its protocol / world /
schedule / env / arm) has planned cells without a result becomes ``undecided`` (a verdict on part of the grid is
not one on the grid; the reason keeps what the complete pairs alone say and names the missing-cells file).

Every row states ``mde`` (the smallest effect its test detects with 80 % power at its n and observed sd) and, when
undecided, ``n_needed`` (the pairs at which it would decide): `analysis.power`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict

import pandas as pd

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
    decided_power,
    equivalent,
    level_text,
    non_superior,
    nonzero,
    not_positive,
    not_run,
    per_seed,
    positive,
    vanishes,
    with_power,
)
from analysis.tables import POOLED
from analysis.verdicts_act1 import CONTROL, act1_verdicts, control_verdicts, gated  # noqa: F401  (re-exported)
from analysis.verdicts_act2 import CELL, EVERY, PLANNER, POOLED_ROW, act2_verdicts  # noqa: F401  (re-exported)
from analysis.verdicts_act3 import SENSITIVITY, act3_verdicts  # noqa: F401  (re-exported)
from jobs.config import VerdictSpec
from jobs.names import PROTOCOLS


def finetune_verdicts(table: pd.DataFrame | None, spec: VerdictSpec, missing: pd.DataFrame | None = None,
                      checks: Mapping[str, Verdict] | None = None) -> list[Verdict]:
    """Per protocol and arm (slow-tier ZOH skill, pooled envs): the gate away from 0 (the method: it "asks
    whether the intervention did anything at all", so a gate below 0 passes it too) and delta(ttr) after
    fine-tuning (``dttr_after``, pooled over schedules, where the table has it; else per schedule) equivalent
    to 0, judged only where the gate holds (the method: with the gate at zero "no conclusion about ttr can
    be drawn"; the estimate is still shown) and where Act 1's instrument check of that protocol holds (``checks``,
    `analysis.verdicts_act1.control_verdicts`: the arms start from Act 1's checkpoints and are scored by its
    metric, so a null there needs the same instrument to have seen an effect; None: not gated). The gate's
    equivalence bound is ``finetune_gate_bound`` (below the paper's gate effect), the after rows' ``act1_bound``."""
    act = Act("finetune", table, spec, missing)
    bound, rule = spec.act1_bound, f"act1_bound={spec.act1_bound:g} (slow-tier ZOH skill)"
    gate_bound, gate_rule = spec.finetune_gate_bound, f"finetune_gate_bound={spec.finetune_gate_bound:g} " \
                                                      "(slow-tier ZOH skill; paper's gate effect ~0.004)"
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
                                                  f"paired t {level} excludes 0 (two-sided); TOST +-bound",
                                                  gate_bound, gate_rule),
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
                out.append(gated(v, None if checks is None else checks.get(protocol)))
    return out


def verdicts_table(tables: Mapping[str, pd.DataFrame], rows: Mapping[str, pd.DataFrame],
                   spec: VerdictSpec, missing: Mapping[str, pd.DataFrame] | None = None) -> pd.DataFrame:
    """Every verdict, in prediction order. ``tables``: the report's built tables by name (an absent one: its study is
    not planned); ``rows``: the result rows of ``act1``, ``act2`` (control stage) and ``act3`` for the per-seed
    statistics; ``missing``: each
    table's missing cells by the same name (a verdict whose scope lacks some is undecided)."""
    missing = missing or {}
    checks = control_verdicts(tables.get("act1_latched"), spec, missing.get("act1_latched"))
    act1_planned = tables.get("act1_prediction") is not None
    verdicts = [*act3_verdicts(tables.get("act3_probe"), rows.get("act3"), spec, missing.get("act3_probe")),
                *(checks.values() if act1_planned else []),
                *act1_verdicts(tables.get("act1_prediction"), rows.get("act1"), spec, missing.get("act1_prediction"),
                               checks),
                *act2_verdicts(tables.get("act2_control"), spec, missing.get("act2_control"), rows.get("act2")),
                *finetune_verdicts(tables.get("finetune"), spec, missing.get("finetune"), checks)]
    frame = decided_power(pd.DataFrame([asdict(v) for v in verdicts], columns=COLUMNS))
    frame["n"] = frame["n"].astype("int64")
    frame["n_needed"] = frame["n_needed"].astype("Int64")   # a count of pairs; <NA> where no n decides or not needed
    return frame
