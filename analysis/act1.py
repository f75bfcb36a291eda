"""Act 1 tables: slow-tier ZOH skill at k=50 per cell and pooled, Δ(ttr) by horizon (figures: `analysis.figures`)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from analysis.stats import paired_t_interval
from analysis.tables import CONTRAST, END_SCHEDULES, rung_contrast_table
from jobs.names import LATCHED, PROTOCOLS, RUNGS, SCHEDULES

HEADLINE = {"metric": "zoh_skill", "tier": "slow", "horizon": 50}
JITTER = {"periodic": 0.0, "jitter10": 0.2, "jitter50": 1.0}  # dose: jitter as a fraction of jitter50's ±50 %
SLOPE = "slope (per jitter50)"   # the dose-response table's row of per-(env, seed) slopes
HORIZONS = (5, 15, 50)
HORIZON_SCHEDULES = END_SCHEDULES


def ordinary(df: pd.DataFrame | None) -> pd.DataFrame | None:
    """``df`` (result rows or planned cells) without the latched control's (``world == "latched"``): every Act 1
    table but the control's own reads only the ordinary cells, whose ``world`` is null (or has no column)."""
    if df is None or "world" not in df.columns:
        return df
    return df[df["world"].astype(object) != LATCHED]


def latched(df: pd.DataFrame | None) -> pd.DataFrame | None:
    """The latched control's rows (or planned cells) of ``df``: ``world == "latched"`` (empty without the column)."""
    if df is None:
        return df
    if "world" not in df.columns:
        return df.iloc[:0]
    return df[df["world"].astype(object) == LATCHED]


def _select(df: pd.DataFrame, metric: str = HEADLINE["metric"], tier: str = HEADLINE["tier"],
            horizons=(HEADLINE["horizon"],)) -> pd.DataFrame:
    """Evaluate rows of one metric, tier and horizons, the latched control's excluded (`ordinary`)."""
    df = ordinary(df)
    d = df[(df["stage"] == "evaluate") & (df["metric"] == metric) & (df["tier"] == tier)]
    return d[d["horizon"].astype(int).isin(list(horizons))]


def _expected(cells: pd.DataFrame | None, extra: dict) -> pd.DataFrame | None:
    cells = ordinary(cells)
    if cells is None or cells.empty:
        return None
    exp = cells.copy()
    for col, values in extra.items():
        exp = exp.merge(pd.DataFrame({col: list(values)}), how="cross")
    return exp


def prediction_table(df: pd.DataFrame, cells: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Rows (protocol, env, schedule) + one pooled row per protocol (env=pooled, n = all pairs).

    Values: slow-tier zoh_skill at k=50; rung means over seeds; delta = F − F-blind paired by seed.
    `cells`: the planned evaluate cells (env, schedule, rung, seed) so absent ones are listed.
    """
    d = _select(df)
    exp = _expected(cells, {"protocol": PROTOCOLS})
    table, missing = rung_contrast_table(d, ["protocol", "env", "schedule"], "seed", RUNGS, CONTRAST, exp,
                                         pool_over=["env", "schedule"])
    return table, missing


def horizon_table(df: pd.DataFrame, cells: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Δ(ttr) in slow-tier zoh_skill per (protocol, schedule ∈ {periodic, jitter50}, k ∈ {5, 15, 50}),
    pooling the (env, seed) pairs of that protocol and schedule (9 on the paper grid)."""
    d = _select(df, horizons=HORIZONS)
    d = d[d["schedule"].isin(HORIZON_SCHEDULES)].copy()
    d["pair"] = d["env"].astype(str) + "/" + d["seed"].astype(str)
    exp = None
    cells = ordinary(cells)
    if cells is not None and not cells.empty:
        c = cells[cells["schedule"].isin(HORIZON_SCHEDULES)].copy()
        c["pair"] = c["env"].astype(str) + "/" + c["seed"].astype(str)
        exp = _expected(c, {"protocol": PROTOCOLS, "horizon": HORIZONS})
    return rung_contrast_table(d, ["protocol", "schedule", "horizon"], "pair", RUNGS, CONTRAST, exp)


def dose_slopes(per_seed: pd.DataFrame) -> np.ndarray:
    """Least-squares slopes of delta on :data:`JITTER`, one per (env, seed) with a complete pair in >= 2
    schedules. ``per_seed``: one row per (env, schedule, seed) with ``delta`` and ``n`` (1 = a complete pair)."""
    slopes = []
    for _, g in per_seed[per_seed["n"] == 1].groupby(["env", "seed"]):
        x = np.array([JITTER[s] for s in g["schedule"]], dtype=float)
        if len(set(x)) >= 2:
            xc = x - x.mean()
            slopes.append(float(np.dot(xc, g["delta"].to_numpy(float)) / np.dot(xc, xc)))
    return np.array(slopes, dtype=float)


def dose_response_table(df: pd.DataFrame, cells: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Δ(ttr) in slow-tier zoh_skill at k=50 per (protocol, schedule), pooling the (env, seed) pairs of each
    (9 on the paper grid), periodic → jitter10 → jitter50; then per protocol a row of the least-squares
    slopes of Δ on the dose (:data:`JITTER`, per jitter50), one per (env, seed): their mean, 95 % half-width, n."""
    d = _select(df).copy()
    d["pair"] = d["env"].astype(str) + "/" + d["seed"].astype(str)
    exp = None
    cells = ordinary(cells)
    if cells is not None and not cells.empty:
        c = cells.copy()
        c["pair"] = c["env"].astype(str) + "/" + c["seed"].astype(str)
        exp = _expected(c, {"protocol": PROTOCOLS})
    table, missing = rung_contrast_table(d, ["protocol", "schedule"], "pair", RUNGS, CONTRAST, exp)
    per_seed, _ = rung_contrast_table(d, ["protocol", "env", "schedule", "seed"], "seed", RUNGS, CONTRAST)
    rows = []
    for protocol in dict.fromkeys([*table["protocol"], *PROTOCOLS]):
        slopes = dose_slopes(per_seed[per_seed["protocol"] == protocol])
        if not len(slopes):
            continue
        pi = paired_t_interval(slopes, np.zeros(len(slopes)))
        rows.append({"protocol": protocol, "schedule": SLOPE, **dict.fromkeys(RUNGS, math.nan),
                     "delta": pi.mean, "half_width": pi.half_width, "n": pi.n})
    out = pd.concat([table, pd.DataFrame(rows, columns=table.columns)], ignore_index=True) if rows else table
    order = {p: i for i, p in enumerate(PROTOCOLS)}
    rank = {s: i for i, s in enumerate([*SCHEDULES, SLOPE])}
    out = out.sort_values(["protocol", "schedule"], key=lambda c: c.map(order if c.name == "protocol" else rank),
                          kind="stable").reset_index(drop=True)
    out["n"] = out["n"].astype("int64")
    return out, missing
