"""Act 1's instrument tables: the latched HalfCheetah positive control and, per env and protocol, the rung skills
beside the SAC policy's evaluation return (what the collected behaviour was).

The latched control (ours, not the paper's; docs/METHOD.md): one MuJoCo env whose actuators take the policy's
command only when a slow sensor channel refreshes (the command held in between), collected with that env's SAC
policy and trained and evaluated exactly as an Act 1 cell. Its result rows are Act 1 ``evaluate`` rows with cell
field ``world == "latched"`` (`jobs.names.LATCHED`); every other Act 1 table excludes them.
"""

from __future__ import annotations

import math

import pandas as pd

from analysis.act1 import _select, latched, ordinary
from analysis.tables import CONTRAST, POOLED, rung_contrast_table
from jobs.names import PROTOCOLS, RUNGS

POLICY_METRIC = "final_eval_return"   # act1 train_policy rows, cell {env}
GROUP = ["protocol", "env", "schedule"]


def _expected(cells: pd.DataFrame | None, pair: bool = False) -> pd.DataFrame | None:
    """Planned evaluate cells crossed with both protocols (``pair``: a ``pair`` column = schedule/seed)."""
    if cells is None or cells.empty:
        return None
    exp = cells.merge(pd.DataFrame({"protocol": list(PROTOCOLS)}), how="cross")
    if pair:
        exp = exp.assign(pair=exp["schedule"].astype(str) + "/" + exp["seed"].astype(str))
    return exp


def latched_table(df: pd.DataFrame, cells: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The latched control: per (protocol, env, schedule) and pooled per protocol (env = schedule = pooled), the
    slow-tier ZOH skill at k=50 rung means over seeds and delta = F - F-blind paired by seed (95 % half-width, n).

    ``df``: Act 1 result rows (the ``world == "latched"`` ones are used); ``cells``: Act 1's planned evaluate cells
    (its latched ones are expected). Returns ``(table, missing)`` as `analysis.act1.prediction_table`; both empty
    (no rows) when the control is neither planned nor has results."""
    mine = latched(df)
    d = _select(mine.assign(world=None)) if not mine.empty else mine   # `_select` keeps the ordinary rows only
    exp = _expected(latched(cells))
    if d.empty and exp is None:
        return (pd.DataFrame(columns=[*GROUP, *RUNGS, "delta", "half_width", "n"]),
                pd.DataFrame(columns=[*GROUP, "rung", "seed"]))
    return rung_contrast_table(d, GROUP, "seed", RUNGS, CONTRAST, exp, pool_over=["env", "schedule"])


def sac_returns(policy: pd.DataFrame | None) -> dict[str, float]:
    """{env: mean ``final_eval_return`` of its act1 ``train_policy`` rows} (NaN-free envs only)."""
    if policy is None or policy.empty or "metric" not in policy.columns:
        return {}
    d = policy[(policy["metric"] == POLICY_METRIC) & policy["value"].notna()]
    return {str(e): float(v) for e, v in d.groupby("env")["value"].mean().items()}


def instrument_table(df: pd.DataFrame, policy: pd.DataFrame | None = None, cells: pd.DataFrame | None = None
                     ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per (env, world, protocol): the env's SAC evaluation return (``sac_return``, the policy that collected the
    data), the slow-tier ZOH skill at k=50 rung means over every (schedule, seed) of the env and delta = F - F-blind
    paired by (schedule, seed) (95 % half-width, n). ``world``: null for Act 1's cells, "latched" for the control
    (which uses its env's policy). Shape: one row per (env, world, protocol) with results or planned cells."""
    returns = sac_returns(policy)
    parts, missing = [], []
    for world, rows, planned in ((None, ordinary(df), ordinary(cells)), ("latched", latched(df), latched(cells))):
        d = _select(rows.assign(world=None)) if rows is not None and not rows.empty else None
        exp = _expected(planned, pair=True)
        if (d is None or d.empty) and exp is None:
            continue
        d = d.assign(pair=d["schedule"].astype(str) + "/" + d["seed"].astype(str)) if d is not None else \
            pd.DataFrame(columns=["protocol", "env", "rung", "pair", "value"])
        table, miss = rung_contrast_table(d, ["env", "protocol"], "pair", RUNGS, CONTRAST, exp)
        table.insert(1, "world", world)
        table.insert(3, "sac_return", [returns.get(str(e), math.nan) for e in table["env"]])
        parts.append(table)
        missing.append(miss.assign(world=world))
    cols = ["env", "world", "protocol", "sac_return", *RUNGS, "delta", "half_width", "n"]
    if not parts:
        return pd.DataFrame(columns=cols), pd.DataFrame(columns=["env", "protocol", "rung", "pair", "world"])
    table = pd.concat(parts, ignore_index=True)[cols]
    table["n"] = table["n"].astype("int64")
    return table, pd.concat(missing, ignore_index=True)


def control_row(table: pd.DataFrame | None, protocol: str) -> pd.Series | None:
    """The latched control's pooled row of ``protocol`` (env = schedule = pooled), None when absent."""
    if table is None or table.empty:
        return None
    hit = table[(table["protocol"] == protocol) & (table["env"] == POOLED) & (table["schedule"] == POOLED)]
    return hit.iloc[0] if len(hit) else None
