"""Act 2's verdicts from the ``act2_control`` table: the planner check per env, then per cell non-superiority, the
cells together, and per schedule the pooled equivalence on normalised returns.

- **Planner check** (per env): the learned planner's mean return, each of F-blind and F in each of the env's
  schedules, reaches ``act2_planner_frac`` of the simulator reference planner's (the row shows the smallest
  share). A planner that does not control cannot show a model's effect on control, so every other row of that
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

import pandas as pd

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
)
from analysis.stats import PairedInterval, at_confidence
from analysis.tables import POOLED
from jobs.config import VerdictSpec

PLANNER = "Act 2 check: the learned planner controls"
CELL = "Act 2: ttr does not help (non-superiority)"
EVERY = "Act 2: no cell where ttr helps"
POOLED_ROW = "Act 2: no ttr effect (pooled, normalised)"
WEAK = "planner too weak"


def _planner(act: Act, env: str, cells: pd.DataFrame, frac: float) -> Verdict:
    base = Verdict(PLANNER, f"{env} / every schedule", "smallest mean return / reference return (F-blind, F)",
                   "every share >= act2_planner_frac", frac, f"act2_planner_frac={frac:g}")
    if act.table is None:
        return not_run(base, act.absent)
    ref = float(cells["reference"].iloc[0]) if len(cells) else math.nan
    shares = [(f"{r['schedule']} {rung}", float(r[rung]) / ref) for _, r in cells.iterrows()
              for rung in ("F-blind", "F") if math.isfinite(float(r[rung]))] if ref > 0 else []
    if not math.isfinite(ref):
        return Verdict(**{**asdict(base), "verdict": NOT_RUN if not len(cells) else UNDECIDED,
                          "reason": "no reference return for this env"})
    if ref <= 0:
        return Verdict(**{**asdict(base), "verdict": UNDECIDED,
                          "reason": f"reference return {ref:.4g} is not positive: no share can be stated"})
    if not shares:
        return not_run(base, NOT_DONE)
    where, low = min(shares, key=lambda kv: kv[1])
    verdict = HOLDS if low >= frac else FAILS
    reason = (f"every learned planner reaches >= {frac:g} of the reference {ref:.4g} (smallest: {where}, {low:.3g})"
              if verdict == HOLDS else f"{WEAK}: {where} reaches {low:.3g} of the reference {ref:.4g} "
                                       f"(< act2_planner_frac {frac:g})")
    return act.complete(Verdict(**{**asdict(base), "setting": f"{env} / every schedule ({where})", "estimate": low,
                                   "n": len(shares), "verdict": verdict, "reason": reason}), {"env": env})


def _gate(v: Verdict, checks: list[Verdict]) -> Verdict:
    """``v`` judged only where every env's planner check in ``checks`` holds."""
    bad = [c for c in checks if c.verdict != HOLDS]
    if not bad or v.verdict == NOT_RUN:
        return v
    c = bad[0]
    state = f"{WEAK} ({c.reason})" if c.verdict == FAILS else f"the planner check is {c.verdict} ({c.reason})"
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


def act2_verdicts(table: pd.DataFrame | None, spec: VerdictSpec, missing: pd.DataFrame | None = None) -> list[Verdict]:
    """The planner checks, the per-cell non-superiority rows, "no cell where ttr helps" and the pooled normalised
    equivalence per schedule (module docstring)."""
    act = Act("act2", table, spec, missing, "act2_control")
    frac, alpha = spec.act2_bound_frac, spec.alpha
    cells = table[(table["env"] != POOLED)] if table is not None else pd.DataFrame(columns=["env", "schedule"])
    envs = list(dict.fromkeys(cells["env"]))
    schedules = list(dict.fromkeys(cells["schedule"])) or ["periodic", "jitter50"]
    checks = {env: _planner(act, env, cells[cells["env"] == env], spec.act2_planner_frac) for env in envs}
    rows: list[Verdict] = []
    for _, r in cells.iterrows():
        env, schedule, ref = r["env"], r["schedule"], float(r["reference"])
        base = Verdict(CELL, f"{env} / {schedule}", "delta(ttr) mean return",
                       f"one-sided {100 * (1 - alpha):g} % upper limit < +bound", frac * abs(ref),
                       f"act2_bound_frac={frac:g} x reference return {ref:.4g}")
        rows.append(_gate(act.verdict(base, act.interval(r), non_superior, {"env": env, "schedule": schedule}),
                          [checks[env]]))
    out = [*checks.values(), *rows, act.complete(_every(rows, act), {})]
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
