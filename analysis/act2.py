"""Act 2 control table: per (env, schedule) rung means of each evaluation seed's mean episode return,
delta = F − F-blind paired by evaluation seed (95% t half-width, n pairs) and `reference`, the simulator
planner's mean return for the env. Pooled rows (env = pooled) pair every (env, evaluation seed) of a schedule."""

from __future__ import annotations

import math

import pandas as pd

from analysis.tables import CONTRAST, POOLED, rung_contrast_table
from jobs.names import RUNGS

COLUMNS = ["env", "schedule", *RUNGS, "delta", "half_width", "n", "reference"]


def seed_means(df: pd.DataFrame, stage: str, by: list[str]) -> pd.DataFrame:
    """Mean `return` over the episodes of each (by..., eval_seed), from one stage's rows; a NaN episode
    makes its seed's mean NaN, which the table then lists as missing (not averaged away)."""
    d = df[(df["stage"] == stage) & (df["metric"] == "return")] if not df.empty else df
    if d.empty:
        return pd.DataFrame(columns=[*by, "eval_seed", "value"])
    # mean(skipna=False) needs pandas 3; a lambda works on every pandas the project allows
    return d.groupby([*by, "eval_seed"], as_index=False, dropna=False)["value"].agg(lambda v: v.mean(skipna=False))


def control_table(control: pd.DataFrame, reference: pd.DataFrame, cells: pd.DataFrame | None = None,
                  reference_cells: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """control: control-stage rows; reference: reference_control rows (long format).

    `cells` / `reference_cells`: the planned cells (env, schedule, rung, eval_seed) and
    (env, eval_seed); every planned cell without a committed result is listed in `missing`
    (column `stage` says which), never dropped.
    """
    per_seed = seed_means(control, "control", ["env", "schedule", "rung"])
    exp = cells[["env", "schedule", "rung", "eval_seed"]] if cells is not None and not cells.empty else None
    table, missing = rung_contrast_table(per_seed, ["env", "schedule"], "eval_seed", RUNGS, CONTRAST, exp,
                                         pool_over=["env"])
    missing.insert(0, "stage", "control")
    ref = seed_means(reference, "reference_control", ["env"])
    ref_mean = ref.groupby("env")["value"].mean().to_dict() if not ref.empty else {}
    table["reference"] = [ref_mean.get(e, math.nan) if e != POOLED else math.nan for e in table["env"]]
    if reference_cells is not None and not reference_cells.empty:
        scored = ref[ref["value"].notna()]   # a seed with a NaN episode counts as missing, like a control cell
        have = set(zip(scored["env"].astype(str), scored["eval_seed"].astype(int), strict=True))
        ref_missing = [{"stage": "reference_control", "env": e, "eval_seed": int(s)}
                       for e, s in zip(reference_cells["env"], reference_cells["eval_seed"], strict=True)
                       if (str(e), int(s)) not in have]
        if ref_missing:
            missing = pd.concat([missing, pd.DataFrame(ref_missing)], ignore_index=True)
    return table[COLUMNS], missing
