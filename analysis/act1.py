"""Act 1 tables: slow-tier ZOH skill at k=50 per cell and pooled, Δ(ttr) by horizon (figures: `analysis.figures`)."""

from __future__ import annotations

import pandas as pd

from analysis.tables import CONTRAST, END_SCHEDULES, rung_contrast_table
from jobs.names import PROTOCOLS, RUNGS

HEADLINE = {"metric": "zoh_skill", "tier": "slow", "horizon": 50}
HORIZONS = (5, 15, 50)
HORIZON_SCHEDULES = END_SCHEDULES


def _select(df: pd.DataFrame, metric: str = HEADLINE["metric"], tier: str = HEADLINE["tier"],
            horizons=(HEADLINE["horizon"],)) -> pd.DataFrame:
    d = df[(df["stage"] == "evaluate") & (df["metric"] == metric) & (df["tier"] == tier)]
    return d[d["horizon"].astype(int).isin(list(horizons))]


def _expected(cells: pd.DataFrame | None, extra: dict) -> pd.DataFrame | None:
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
    if cells is not None and not cells.empty:
        c = cells[cells["schedule"].isin(HORIZON_SCHEDULES)].copy()
        c["pair"] = c["env"].astype(str) + "/" + c["seed"].astype(str)
        exp = _expected(c, {"protocol": PROTOCOLS, "horizon": HORIZONS})
    return rung_contrast_table(d, ["protocol", "schedule", "horizon"], "pair", RUNGS, CONTRAST, exp)
