"""Act 2's verdicts from the ``act2_control`` table: the planner check per env, then per cell non-superiority, the
cells together, and per schedule the pooled equivalence on normalised returns.

- **Planner check** (per env): the learned planner's mean return, each of F-blind and F in each of the env's
  schedules, is shown above ``act2_planner_frac`` of the simulator reference planner's mean return: a one-sided
  t over the evaluation seeds' returns / reference (the reference taken as fixed; the row shows the deciding
  share). A point share is not enough: the CEM candidates are residuals around the SAC policy, so even a model
  that sees nothing scores near the policy's own return, and at smoke budgets (episodes of 6 steps, 1-2
  evaluation seeds) the point shares reach 0.8-0.96. A planner that does not control cannot show a model's effect on control, so every other row of that
  env (and every pooled row that includes it) is ``undecided: planner too weak``, the data's own verdict kept.
- **Non-superiority** (per env, schedule): delta(ttr) = F - F-blind mean return, the one-sided ``1 - alpha`` upper
  limit below +bound, bound = ``act2_bound_frac`` x that env's reference return (`analysis.rules.non_superior`);
  it fails when the interval lies entirely above +bound.
- **No cell where ttr helps**: every cell's non-superiority holds (an intersection-union test: each at alpha);
  fails when some cell's fails.
- **Pooled** (per schedule): returns normalised by each env's reference (delta / reference per evaluation seed),
  pooled over the (env, evaluation seed) pairs, TOST within +-``act2_bound_frac``. The pooled interval is computed
  exactly from the cells' summaries (n, mean, sd of the normalised differences: the pooled sum of squares), so
  envs of different reward scales weigh by their pairs, not by their returns.
"""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pandas as pd

from analysis.act2 import seed_means
from analysis.rules import (
    FAILS,
    HOLDS,
    NOT_DONE,
    NOT_RUN,
    UNDECIDED,
    Act,
    Verdict,
    equivalent,
    non_superior,
    not_run,
    with_power,
)
from analysis.stats import PairedInterval, at_confidence, p_greater, paired_t_interval
from analysis.tables import POOLED
from jobs.config import VerdictSpec

PLANNER = "Act 2 check: the learned planner controls"
CELL = "Act 2: ttr does not help (non-superiority)"
EVERY = "Act 2: no cell where ttr helps"
POOLED_ROW = "Act 2: no ttr effect (pooled, normalised)"
WEAK = "planner too weak"


def _planner(act: Act, env: str, cells: pd.DataFrame, seeds: pd.DataFrame | None, frac: float,
             alpha: float) -> Verdict:
    """The planner check of ``env``: per (schedule, rung F-blind / F) the evaluation seeds' mean returns divided by
    the env's reference return (``seeds``: `analysis.act2.seed_means` rows), each shown above ``frac`` by a
    one-sided t at ``alpha`` (its lower limit >= frac); fails when some share's one-sided upper limit lies below
    ``frac`` (shown too weak). The row shows the deciding share (the lowest lower limit)."""
    base = Verdict(PLANNER, f"{env} / every schedule", "mean return / reference return (the deciding rung)",
                   f"one-sided t: every F-blind and F share > act2_planner_frac, alpha={alpha:g}", frac,
                   f"act2_planner_frac={frac:g} x reference return")
    if act.table is None:
        return not_run(base, act.absent)
    mine = seeds[(seeds["env"] == env) & seeds["rung"].isin(["F-blind", "F"])] if seeds is not None else seeds
    if mine is None or mine.empty or not mine["value"].notna().any():   # no learned planner has run here
        return not_run(base, NOT_DONE)
    ref = float(cells["reference"].iloc[0]) if len(cells) else math.nan
    if not math.isfinite(ref):
        return Verdict(**{**asdict(base), "verdict": UNDECIDED, "reason": "no reference return for this env"})
    if ref <= 0:
        return Verdict(**{**asdict(base), "verdict": UNDECIDED,
                          "reason": f"reference return {ref:.4g} is not positive: no share can be stated"})
    ivs = {}
    for (schedule, rung), g in mine.dropna(subset=["value"]).groupby(["schedule", "rung"], sort=False):
        v = g["value"].to_numpy(float) / ref
        ivs[f"{schedule} {rung}"] = at_confidence(paired_t_interval(v, np.zeros(len(v))), 1.0 - alpha)
    if not ivs:
        return not_run(base, NOT_DONE)

    def lower(iv: PairedInterval) -> float:   # the one-sided 1 - alpha lower limit; -inf without a spread
        return at_confidence(iv, 1.0 - 2.0 * alpha).low if iv.n >= 2 and math.isfinite(iv.sd) else -math.inf

    where = min(ivs, key=lambda k: (lower(ivs[k]), ivs[k].mean))
    iv = ivs[where]
    upper = {k: at_confidence(v, 1.0 - 2.0 * alpha).high for k, v in ivs.items() if v.n >= 2 and math.isfinite(v.sd)}
    weak = [k for k, u in upper.items() if u < frac]
    if weak:
        where, iv = weak[0], ivs[weak[0]]
        verdict, reason = FAILS, (f"{WEAK}: {where} reaches {iv.mean:.3g} of the reference {ref:.4g}, its one-sided "
                                  f"upper limit {upper[where]:.3g} < act2_planner_frac {frac:g}")
    elif iv.n < 2:
        verdict, reason = UNDECIDED, (f"{where}: {iv.mean:.3g} of the reference {ref:.4g} from {iv.n} evaluation "
                                      "seed: a share cannot be shown above act2_planner_frac")
    elif lower(iv) >= frac:
        verdict, reason = HOLDS, (f"every learned planner shown above {frac:g} of the reference {ref:.4g} "
                                  f"(deciding: {where}, {iv.mean:.3g}, one-sided lower limit {lower(iv):.3g})")
    else:
        verdict, reason = UNDECIDED, (f"{where}: {iv.mean:.3g} of the reference {ref:.4g}, one-sided lower limit "
                                      f"{lower(iv):.3g} < act2_planner_frac {frac:g}: not shown to control")
    v = Verdict(**{**asdict(base), "setting": f"{env} / every schedule ({where})", "estimate": iv.mean,
                   "low": iv.low, "high": iv.high, "n": iv.n, "p_bound": p_greater(iv, frac), "verdict": verdict,
                   "reason": reason})
    v = with_power(v, iv.sd, {"kind": "one_sided", "threshold": frac, "side": "above"}, alpha)
    return act.complete(v, {"env": env})


def _gate(v: Verdict, checks: list[Verdict]) -> Verdict:
    """``v`` judged only where every env's planner check in ``checks`` holds."""
    bad = [c for c in checks if c.verdict != HOLDS]
    if not bad or v.verdict == NOT_RUN:
        return v
    c = bad[0]
    state = c.reason if c.verdict == FAILS else f"the planner check is {c.verdict} ({c.reason})"
    return Verdict(**{**asdict(v), "verdict": UNDECIDED,
                      "reason": f"not judged: {state} (the data alone: {v.verdict}, {v.reason})"})


def normalised_pool(cells: list[tuple[PairedInterval, float]]) -> PairedInterval:
    """The paired interval of every pair of ``cells`` [(cell interval, its env's reference)], each difference divided
    by its reference: n = sum n_i, mean = sum n_i m_i / n, sd from the pooled sum of squares
    ``sum (n_i - 1) s_i^2 + n_i (m_i - mean)^2`` (the same as pooling the per-pair values; a cell of 1 pair adds
    no within-cell spread). Returned at 95 % (`analysis.stats.PairedInterval`)."""
    used = [(iv, ref) for iv, ref in cells if iv.n > 0 and math.isfinite(iv.mean) and ref > 0]
    n = sum(iv.n for iv, _ in used)
    if n == 0:
        return PairedInterval(math.nan, math.nan, math.nan, math.nan, 0, math.nan)
    mean = sum(iv.n * iv.mean / ref for iv, ref in used) / n
    if n < 2 or any(iv.n >= 2 and not math.isfinite(iv.sd) for iv, _ in used):
        return PairedInterval(mean, math.nan, math.nan, math.nan, n, math.nan)
    ss = sum((iv.n - 1) * (iv.sd / ref) ** 2 if iv.n >= 2 else 0.0 for iv, ref in used)
    ss += sum(iv.n * (iv.mean / ref - mean) ** 2 for iv, ref in used)
    sd = math.sqrt(ss / (n - 1))
    base = PairedInterval(mean, 0.0, mean, mean, n, sd)
    return at_confidence(base, 0.95)


def act2_verdicts(table: pd.DataFrame | None, spec: VerdictSpec, missing: pd.DataFrame | None = None,
                  rows: pd.DataFrame | None = None) -> list[Verdict]:
    """The planner checks, the per-cell non-superiority rows, "no cell where ttr helps" and the pooled normalised
    equivalence per schedule (module docstring). ``rows``: the control stage's result rows (per-episode
    ``return``), which the planner check reads per evaluation seed; without them every env's check is not run
    and so no row is judged."""
    act = Act("act2", table, spec, missing, "act2_control")
    frac, alpha = spec.act2_bound_frac, spec.alpha
    cells = table[(table["env"] != POOLED)] if table is not None else pd.DataFrame(columns=["env", "schedule"])
    envs = list(dict.fromkeys(cells["env"]))
    schedules = list(dict.fromkeys(cells["schedule"])) or ["periodic", "jitter50"]
    seeds = seed_means(rows, "control", ["env", "schedule", "rung"]) if rows is not None and not rows.empty else None
    checks = {env: _planner(act, env, cells[cells["env"] == env], seeds, spec.act2_planner_frac, alpha)
              for env in envs}
    per_cell: list[Verdict] = []
    for _, r in cells.iterrows():
        env, schedule, ref = r["env"], r["schedule"], float(r["reference"])
        base = Verdict(CELL, f"{env} / {schedule}", "delta(ttr) mean return",
                       f"one-sided {100 * (1 - alpha):g} % upper limit < +bound", frac * abs(ref),
                       f"act2_bound_frac={frac:g} x reference return {ref:.4g}")
        per_cell.append(_gate(act.verdict(base, act.interval(r), non_superior, {"env": env, "schedule": schedule}),
                              [checks[env]]))
    out = [*checks.values(), *per_cell, act.complete(_every(per_cell, act), {})]
    for schedule in schedules:
        sub = cells[cells["schedule"] == schedule]
        iv = normalised_pool([(act.interval(r), float(r["reference"])) for _, r in sub.iterrows()])
        iv = at_confidence(iv, 1.0 - alpha)
        base = Verdict(POOLED_ROW, f"pooled / {schedule}", "delta(ttr) mean return / env's reference return",
                       f"TOST +-bound, alpha={alpha:g}", frac, f"act2_bound_frac={frac:g} (normalised returns)")
        v = act.verdict(base, iv, equivalent, {"schedule": schedule})
        out.append(_gate(v, [checks[e] for e in dict.fromkeys(sub["env"])]))
    return out


def _every(rows: list[Verdict], act: Act) -> Verdict:
    """Every cell's non-superiority holds; the row shows the cell that decides (a failing one, else the undecided
    one with the largest n_needed, else the largest estimate relative to its bound)."""
    base = Verdict(EVERY, "every (env, schedule)", "delta(ttr) mean return (the deciding cell)",
                   "every cell's non-superiority holds (intersection-union)", math.nan, "each cell's own bound")
    if act.table is None:
        return not_run(base, act.absent)
    judged = [v for v in rows if v.verdict != NOT_RUN]
    if not judged:
        return not_run(base, NOT_DONE)
    failing = [v for v in judged if v.verdict == FAILS]
    open_ = [v for v in judged if v.verdict == UNDECIDED]
    if failing:
        top, verdict, reason = failing[0], FAILS, f"{len(failing)} cell(s) fail: {', '.join(v.setting for v in failing)}"
    elif open_:
        top = max(open_, key=lambda v: v.n_needed if math.isfinite(v.n_needed) else math.inf)
        verdict, reason = UNDECIDED, f"{len(open_)} of {len(judged)} cells undecided (first: {open_[0].reason})"
    else:
        top = max(judged, key=lambda v: v.estimate / v.bound if v.bound else v.estimate)
        verdict, reason = HOLDS, f"non-superiority holds in all {len(judged)} cells"
    keep = {k: getattr(top, k) for k in ("estimate", "low", "high", "n", "bound", "p_bound", "mde", "n_needed")}
    return Verdict(**{**asdict(base), **keep, "setting": f"{base.setting} (deciding: {top.setting})",
                      "verdict": verdict, "reason": reason})
