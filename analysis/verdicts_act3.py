"""Act 3's verdicts: the sensitivity check, P1-P4 and the dose-response from the ``act3_probe`` table.

The sensitivity check comes first: under sensor-faithful rollouts of the causal world with the periodic schedule
(`CHECK_CELL`), where the arriving measurement shows the latch and its timing is inferable from phase besides,
every rung must reproduce the worlds' separation: each rung's error (peak separation - true target, per seed) by
TOST within +-``act3_check_frac`` x target, so a model that overshoots the target fails as well as one that
undershoots. It runs off P4's cell (sensor_faithful / causal / jitter50): there it would share P4's trained models
and data, and passing it would nearly imply P4 (every rung near the target leaves F - F-blind near 0); the
periodic cell has its own trainings. The bound 0.30 is one the published result clears with margin (the paper's F
sensor-faithful is about 84 % of its target, 16 % off). The method calls Act 3 the positive control because "no effect found" cannot otherwise be told
from an insensitive model or metric; a model that cannot separate the worlds even there makes every other
Act 3 row trivially "no separation" or "no effect", so those rows are judged only where the check holds
(else undecided, the data's own verdict kept in the reason).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict

import numpy as np
import pandas as pd

from analysis.act3 import GROUP as ACT3_GROUP
from analysis.rules import (
    EMPTY,
    FAILS,
    HOLDS,
    NO_INTERVAL,
    NOT_DONE,
    NOT_RUN,
    POWER_OF,
    UNDECIDED,
    Act,
    Verdict,
    equivalent,
    level_text,
    not_run,
    per_seed,
    positive,
    vanishes,
    with_power,
)
from analysis.stats import PairedInterval, at_confidence, p_greater, p_less, paired_t_interval
from jobs.config import VerdictSpec
from jobs.names import RUNGS


def act3_verdicts(table: pd.DataFrame | None, rows: pd.DataFrame | None, spec: VerdictSpec,
                  missing: pd.DataFrame | None = None) -> list[Verdict]:
    """P1-P4 and the dose-response from the ``act3_probe`` table and its probe rows (per-seed statistics);
    ``missing`` the table's missing cells."""
    act = Act("act3", table, spec, missing, "act3_probe")
    frac = spec.act3_bound_frac

    def bound(protocol: str, schedule: str) -> tuple[float, str]:
        causal = act.row(protocol=protocol, world="causal", schedule=schedule)
        target = float(causal["target"]) if causal is not None else math.nan
        return frac * abs(target), f"act3_bound_frac={frac:g} x causal target {target:.4g}"

    raw = rows
    if rows is not None and not rows.empty:
        stage_ok = rows["stage"].isna() | (rows["stage"] == "probe") if "stage" in rows.columns else True
        raw = rows[stage_ok]
        rows = raw[raw["metric"] == "peak_separation"]
    seeds = per_seed(rows, ACT3_GROUP)
    level = level_text(spec.alpha)
    scope = dict(CHECK_CELL)
    check = _tracks(act, raw, spec, scope)
    out = []
    b, rule = bound("cutoff", "jitter50")
    out.append(act.verdict(Verdict("Act 3 P1: ttr helps under causal jitter", "cutoff / causal / jitter50",
                                   "delta(ttr) peak separation", f"paired t {level} interval > 0; TOST +-bound",
                                   b, rule),
                           act.interval(act.row(protocol="cutoff", world="causal", schedule="jitter50")), positive,
                           dict(protocol="cutoff", world="causal", schedule="jitter50")))
    for schedule in ("periodic", "jitter50"):
        b, rule = bound("cutoff", schedule)
        setting = f"cutoff / reveal / {schedule}"
        sub = seeds[(seeds["protocol"] == "cutoff") & (seeds["world"] == "reveal") & (seeds["schedule"] == schedule)]
        out.append(_below(act, Verdict("Act 3 P2a: no separation under reveal", setting,
                                       "peak separation (the deciding rung)", "one-sided t: every rung < bound", b,
                                       rule),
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
                                   f"paired t {level} interval > 0; TOST +-bound", b, rule), iv, positive,
                           dict(protocol="cutoff", world="causal")))
    pending = act.gaps(scope) > 0   # the check's cell is planned but has no result yet
    return [check, *(_gated_by(check, v, pending) for v in out)]


def _below(act: Act, base: Verdict, seeds: pd.DataFrame, alpha: float, scope: Mapping[str, str]) -> Verdict:
    """``below`` (see `_rungs_beyond`), undecided while cells of ``scope`` lack results."""
    return act.complete(_rungs_beyond(act, base, seeds, alpha, below=True), scope)


def _rungs_beyond(act: Act, base: Verdict, seeds: pd.DataFrame, alpha: float, below: bool) -> Verdict:
    """Every rung's mean over seeds shown below (``below``) or above ``base.bound`` by a one-sided t at alpha.

    The row shows the rung that decides, the one least clearly on the right side of the bound (the largest p,
    which is ``p_bound``); it fails when some rung's interval lies entirely on the wrong side (named in the
    reason)."""
    if act.table is None:
        return not_run(base, act.absent)
    values = {r: seeds[r].dropna().to_numpy(float) for r in RUNGS}
    ivs = {r: at_confidence(paired_t_interval(v, np.zeros(len(v))), 1.0 - alpha) for r, v in values.items() if len(v)}
    if not ivs:
        return not_run(base, NOT_DONE)
    side, wrong = ("below", "above") if below else ("above", "below")

    def shown(rung: str, iv: PairedInterval) -> dict:
        return {"setting": f"{base.setting} (rung {rung})", "estimate": iv.mean, "low": iv.low, "high": iv.high,
                "n": iv.n}

    if any(iv.n < 2 for iv in ivs.values()):
        rung, iv = min(ivs.items(), key=lambda kv: kv[1].n)
        return Verdict(**{**asdict(base), **shown(rung, iv), "verdict": UNDECIDED, "reason": NO_INTERVAL})
    if not math.isfinite(base.bound):
        rung, iv = next(iter(ivs.items()))
        return Verdict(**{**asdict(base), **shown(rung, iv), "verdict": UNDECIDED, "reason": "no causal target"})
    p = {r: p_less(iv, base.bound) if below else p_greater(iv, base.bound) for r, iv in ivs.items()}
    beyond = [r for r, iv in ivs.items() if (iv.low > base.bound if below else iv.high < base.bound)]
    level = level_text(alpha)
    rung = max(p, key=p.get)
    if beyond:
        verdict, reason = FAILS, f"interval {wrong} the bound for {', '.join(beyond)}"
    else:
        one_sided = at_confidence(ivs[rung], 1.0 - 2.0 * alpha)   # its one-sided 1 - alpha limit
        limit = f"{rung}'s one-sided {level} {'upper' if below else 'lower'} limit " \
                f"{one_sided.high if below else one_sided.low:.4g}"
        if p[rung] < alpha:
            verdict, reason = HOLDS, f"every rung {side} the bound (one-sided t; {limit})"
        else:
            verdict, reason = UNDECIDED, f"some rung's interval reaches past the bound ({limit})"
    v = Verdict(**{**asdict(base), **shown(rung, ivs[rung]), "p_bound": p[rung], "verdict": verdict,
                   "reason": reason})
    return with_power(v, ivs[rung].sd, {"kind": "one_sided", "threshold": base.bound,
                                        "side": "below" if below else "above"}, alpha)


CHECK_CELL = {"protocol": "sensor_faithful", "world": "causal", "schedule": "periodic"}


def rung_errors(rows: pd.DataFrame | None, cell: Mapping[str, str] = CHECK_CELL) -> dict[str, np.ndarray]:
    """{rung: peak separation - target_separation per seed} of ``cell``'s probe rows (shape (seeds,), in seed order;
    a seed without both values is left out)."""
    if rows is None or rows.empty:
        return {}
    d = rows
    for col, value in cell.items():
        d = d[d[col] == value]
    peak = d[d["metric"] == "peak_separation"].dropna(subset=["value"])
    target = d[d["metric"] == "target_separation"].dropna(subset=["value"]).groupby("seed")["value"].mean()
    out = {}
    for rung in RUNGS:
        mine = peak[peak["rung"] == rung].groupby("seed")["value"].mean()
        both = mine.index.intersection(target.index).sort_values()
        if len(both):
            out[rung] = (mine[both] - target[both]).to_numpy(float)
    return out


def _tracks(act: Act, rows: pd.DataFrame | None, spec: VerdictSpec, scope: Mapping[str, str]) -> Verdict:
    """The sensitivity check (module docstring): per rung, TOST of its error against the true separation within
    +-``act3_check_frac`` x target; holds when every rung's holds, fails when some rung's interval lies entirely
    beyond the bound (an undershoot or an overshoot). The row shows the deciding rung (a failing one, else the
    largest TOST p)."""
    cell = act.row(**CHECK_CELL)
    target = float(cell["target"]) if cell is not None else math.nan
    frac, alpha = spec.act3_check_frac, spec.alpha
    setting = " / ".join(CHECK_CELL.values())
    base = Verdict(SENSITIVITY, setting, "peak separation - true target (the deciding rung)",
                   f"TOST per rung: error within +-bound (two-sided), alpha={alpha:g}", frac * abs(target),
                   f"act3_check_frac={frac:g} x causal target {target:.4g}")
    if act.table is None:
        return not_run(base, act.absent)
    errors = rung_errors(rows)
    if not errors:
        return not_run(base, NOT_DONE)
    ivs = {r: at_confidence(paired_t_interval(e, np.zeros(len(e))), 1.0 - alpha) for r, e in errors.items()}
    if not math.isfinite(base.bound):
        rung = next(iter(ivs))
        decided = {rung: (UNDECIDED, math.nan, "no causal target")}
    else:
        decided = {r: equivalent(iv, base.bound, alpha) for r, iv in ivs.items()}
    failing = [r for r, (v, _, _) in decided.items() if v == FAILS]
    if failing:
        rung = failing[0]
        side = "overshoots" if ivs[rung].low > base.bound else "undershoots"
        verdict = FAILS
        reason = (f"{', '.join(failing)}: error interval entirely beyond the bound ({rung} {side} the target): the "
                  "models do not reproduce the worlds' separation even where the measurement shows the latch, so "
                  "the probe cannot tell an effect from an insensitive (or miscalibrated) model")
    else:
        rung = max(decided, key=lambda r: decided[r][1] if math.isfinite(decided[r][1]) else math.inf)
        verdict = HOLDS if all(v == HOLDS for v, _, _ in decided.values()) else UNDECIDED
        reason = (f"every rung within target +-bound ({rung}: {decided[rung][2]})" if verdict == HOLDS else
                  f"{rung}: {decided[rung][2]}")
    iv = ivs[rung]
    v = Verdict(**{**asdict(base), "setting": f"{setting} (rung {rung})", "estimate": iv.mean, "low": iv.low,
                   "high": iv.high, "n": iv.n, "p_bound": decided[rung][1], "verdict": verdict, "reason": reason})
    return act.complete(with_power(v, iv.sd, POWER_OF[equivalent](base.bound), alpha), scope)


SENSITIVITY = "Act 3 check: the models reproduce the worlds' separation where the measurement shows the latch"


def _gated_by(check: Verdict, v: Verdict, pending: bool) -> Verdict:
    """``v`` judged only when the sensitivity check holds, or cannot be run because its cell is not planned; else
    (``pending``: planned, no result yet) undecided, the data's own verdict kept in the reason."""
    if v.verdict == NOT_RUN or check.verdict == HOLDS or (check.verdict == NOT_RUN and not pending):
        return v
    state = ("has no result yet" if check.verdict == NOT_RUN else
             "fails" if check.verdict == FAILS else f"is {check.verdict}")
    return Verdict(**{**asdict(v), "verdict": UNDECIDED,
                      "reason": f"not judged: the sensitivity check {state}; the data alone: {v.verdict}, {v.reason}"})
