"""Act 1's verdicts: its instrument check (the latched HalfCheetah control) first, then the pooled "no ttr effect"
and the dose-response, judged only where the check holds for that protocol.

The check, per protocol: "ttr helps where the dynamics depend on refresh timing", delta(ttr) = F - F-blind of the
latched control's slow-tier ZOH skill at k=50 (its pooled row), paired t interval over seeds above 0 (`positive`).
Judged per protocol because the rollout protocol is part of the instrument: a model that shows the latch's timing
under cutoff rollouts says nothing about whether sensor-faithful rollouts (where the arriving measurement already
reveals a refresh, Act 3's P4) leave a ttr effect to see, so each protocol's null needs its own protocol's check.
A check that does not hold (fails, undecided, no result, or not in the plan) leaves that protocol's Act 1 nulls
``undecided``, the estimate and the data's own verdict kept in the reason: a null of an instrument not shown able
to see an effect is not a validated null.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pandas as pd

from analysis.act1 import HEADLINE, dose_slopes, ordinary
from analysis.act1_control import control_row
from analysis.rules import (
    EMPTY,
    HOLDS,
    NOT_RUN,
    UNDECIDED,
    Act,
    Verdict,
    equivalent,
    level_text,
    not_positive,
    per_seed,
    positive,
)
from analysis.stats import PairedInterval, at_confidence, paired_t_interval
from analysis.tables import POOLED
from jobs.config import VerdictSpec
from jobs.names import PROTOCOLS

CONTROL = "Act 1 check: ttr helps where the dynamics depend on refresh timing"
CONTROL_ABSENT = "the latched control is not in this plan"


def control_verdicts(table: pd.DataFrame | None, spec: VerdictSpec, missing: pd.DataFrame | None = None
                     ) -> dict[str, Verdict]:
    """{protocol: the latched control's verdict} (``positive`` on its pooled delta(ttr)); ``table`` None or empty
    with nothing missing: the control is not planned (``not run``)."""
    planned = table is not None and (not table.empty or (missing is not None and len(missing)))
    act = Act("act1 latched control", table if planned else None, spec, missing, "act1_latched")
    level = level_text(spec.alpha)
    envs = [str(e) for e in dict.fromkeys(table["env"]) if e != POOLED] if planned else []
    env = "+".join(envs) or "HalfCheetah-v4"   # the env where nothing names one
    out = {}
    for protocol in PROTOCOLS:
        base = Verdict(CONTROL, f"{protocol} / {env} latched / pooled",
                       f"delta(ttr) slow-tier ZOH skill k=50 (latched {env})",
                       f"paired t {level} interval > 0; TOST +-bound", spec.act1_bound,
                       f"act1_bound={spec.act1_bound:g} (slow-tier ZOH skill)")
        v = act.verdict(base, act.interval(control_row(table, protocol)), positive, {"protocol": protocol})
        if not planned:
            v = Verdict(**{**asdict(v), "reason": CONTROL_ABSENT})
        out[protocol] = v
    return out


def gated(v: Verdict, check: Verdict | None, what: str = "Act 1's instrument check (the latched control)") -> Verdict:
    """``v`` judged only where ``check`` holds; else undecided, the estimate and the data's own verdict kept."""
    if check is None or check.verdict == HOLDS or v.verdict == NOT_RUN:
        return v
    state = (CONTROL_ABSENT if check.reason == CONTROL_ABSENT else
             f"{what} {'has no result yet' if check.verdict == NOT_RUN else check.verdict}"
             f" ({check.reason.split(';')[0]})")
    return Verdict(**{**asdict(v), "verdict": UNDECIDED,
                      "reason": f"not judged: {state}, so this null cannot be told from an insensitive instrument "
                                f"(the data alone: {v.verdict}, {v.reason})"})


def act1_verdicts(table: pd.DataFrame | None, rows: pd.DataFrame | None, spec: VerdictSpec,
                  missing: pd.DataFrame | None = None, checks: dict[str, Verdict] | None = None) -> list[Verdict]:
    """Per protocol: the pooled delta(ttr) equivalent to 0 and the dose-response slope over schedules not positive,
    each judged only where ``checks[protocol]`` (`control_verdicts`) holds (None: ungated, for callers that judge
    the data alone)."""
    act = Act("act1", table, spec, missing, "act1_prediction")
    bound, rule = spec.act1_bound, f"act1_bound={spec.act1_bound:g} (slow-tier ZOH skill)"
    rows = ordinary(rows)
    if rows is not None and not rows.empty:
        rows = rows[(rows["stage"] == "evaluate") & (rows["metric"] == HEADLINE["metric"])
                    & (rows["tier"] == HEADLINE["tier"])]
        rows = rows[rows["horizon"].astype(int) == HEADLINE["horizon"]]
    seeds = per_seed(rows, ["protocol", "env", "schedule"])
    level = level_text(spec.alpha)
    out = []
    for protocol in PROTOCOLS:
        check = None if checks is None else checks.get(protocol)
        pooled = act.verdict(Verdict("Act 1: no ttr effect (pooled)", f"{protocol} / pooled",
                                     "delta(ttr) slow-tier ZOH skill k=50", f"TOST +-bound, alpha={spec.alpha:g}",
                                     bound, rule),
                             act.interval(act.row(protocol=protocol, env=POOLED, schedule=POOLED)), equivalent,
                             {"protocol": protocol})
        dose = act.verdict(Verdict("Act 1: no dose-response", f"{protocol} / per (env, seed)",
                                   "slope of delta(ttr) over the schedules run (dose periodic 0, jitter10 0.2, jitter50 1)",
                                   f"not above 0 ({level}), one-sided t < +bound", bound, rule),
                           _slopes(seeds[seeds["protocol"] == protocol], spec.alpha), not_positive,
                           {"protocol": protocol})
        out += [gated(pooled, check), gated(dose, check)]
    return out


def _slopes(seeds: pd.DataFrame, alpha: float) -> PairedInterval:
    """Interval of the least-squares slopes of delta on `analysis.act1.JITTER`, one per (env, seed) with >= 2 schedules."""
    slopes = dose_slopes(seeds)
    if not len(slopes):
        return EMPTY
    return at_confidence(paired_t_interval(slopes, np.zeros(len(slopes))), 1.0 - alpha)
