"""The Act 2 control table, on hand-made rows."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.act2 import COLUMNS, control_table


def rows(stage, cells):
    """cells: {(env, schedule, rung, eval_seed): [episode returns]} (schedule/rung None for reference)."""
    out = []
    for (env, schedule, rung, s), returns in cells.items():
        for v in returns:
            out.append({"stage": stage, "env": env, "schedule": schedule, "rung": rung, "eval_seed": s,
                        "metric": "return", "value": v})
            out.append({"stage": stage, "env": env, "schedule": schedule, "rung": rung, "eval_seed": s,
                        "metric": "length", "value": 500.0})          # other metrics are ignored
    return pd.DataFrame(out)


CONTROL = {
    ("Ant-v4", "jitter50", "A-ZOH", 0): [10.0, 12.0], ("Ant-v4", "jitter50", "A-ZOH", 1): [8.0, 8.0],
    ("Ant-v4", "jitter50", "F-blind", 0): [20.0, 22.0], ("Ant-v4", "jitter50", "F-blind", 1): [14.0, 18.0],
    ("Ant-v4", "jitter50", "F", 0): [30.0, 26.0], ("Ant-v4", "jitter50", "F", 1): [20.0, 20.0],
    ("Walker2d-v4", "jitter50", "A-ZOH", 0): [1.0], ("Walker2d-v4", "jitter50", "F-blind", 0): [2.0],
    ("Walker2d-v4", "jitter50", "F", 0): [5.0],
}
REFERENCE = {("Ant-v4", None, None, 0): [100.0, 110.0], ("Ant-v4", None, None, 1): [90.0, 90.0],
             ("Walker2d-v4", None, None, 0): [7.0]}


def test_hand_worked_table():
    t, missing = control_table(rows("control", CONTROL), rows("reference_control", REFERENCE))
    assert list(t.columns) == COLUMNS and missing.empty
    ant = t[(t.env == "Ant-v4")].iloc[0]
    # seed means: A-ZOH 11, 8; F-blind 21, 16; F 28, 20 -> rung means 9.5, 18.5, 24; d = (7, 4)
    assert (ant["A-ZOH"], ant["F-blind"], ant["F"]) == (9.5, 18.5, 24.0)
    assert ant["delta"] == 5.5 and ant["n"] == 2
    d = np.array([7.0, 4.0])
    hw = stats.t.ppf(0.975, 1) * d.std(ddof=1) / math.sqrt(2)
    assert ant["half_width"] == pytest.approx(hw)
    assert ant["reference"] == pytest.approx((105.0 + 90.0) / 2)
    walker = t[t.env == "Walker2d-v4"].iloc[0]
    assert walker["delta"] == 3.0 and walker["n"] == 1 and math.isnan(walker["half_width"])
    assert walker["reference"] == 7.0
    pooled = t[t.env == "pooled"].iloc[0]
    pd_ = np.array([7.0, 4.0, 3.0])
    assert pooled["schedule"] == "jitter50" and pooled["n"] == 3 and pooled["delta"] == pytest.approx(pd_.mean())
    assert pooled["half_width"] == pytest.approx(stats.t.ppf(0.975, 2) * pd_.std(ddof=1) / math.sqrt(3))
    assert math.isnan(pooled["reference"])


def test_missing_cells_are_listed_and_pairs_stay_complete():
    control = {k: v for k, v in CONTROL.items() if k != ("Ant-v4", "jitter50", "F", 1)}
    reference = {k: v for k, v in REFERENCE.items() if k[0] != "Walker2d-v4"}
    cells = pd.DataFrame([{"env": e, "schedule": s, "rung": r, "eval_seed": x} for e, s, r, x in CONTROL])
    ref_cells = pd.DataFrame([{"env": e, "eval_seed": x} for e, _, _, x in REFERENCE])
    t, missing = control_table(rows("control", control), rows("reference_control", reference), cells, ref_cells)
    ant = t[t.env == "Ant-v4"].iloc[0]
    assert ant["n"] == 1 and ant["delta"] == 7.0 and ant["F"] == 28.0       # only seed 0 is a complete pair
    assert math.isnan(t[t.env == "Walker2d-v4"].iloc[0]["reference"])
    got = {(m["stage"], m["env"], None if pd.isna(m.get("rung")) else m["rung"], int(m["eval_seed"]))
           for _, m in missing.iterrows()}
    assert got == {("control", "Ant-v4", "F", 1), ("reference_control", "Walker2d-v4", None, 0)}


def test_empty_store_gives_planned_rows_and_lists_everything():
    cells = pd.DataFrame([{"env": e, "schedule": s, "rung": r, "eval_seed": x} for e, s, r, x in CONTROL])
    empty = pd.DataFrame(columns=["stage", "env", "schedule", "rung", "eval_seed", "metric", "value"])
    t, missing = control_table(empty, empty, cells, None)
    assert set(t.env) == {"Ant-v4", "Walker2d-v4", "pooled"} and (t["n"] == 0).all()
    assert len(missing) == len(CONTROL)


def test_a_nan_episode_makes_its_seed_missing_not_averaged_away():
    """One NaN episode return of Ant F seed 1 (and of Ant's reference seed 1): those seeds are listed as
    missing, and the Ant contrast is seed 0's alone (28 - 21 = 7), not a mean over the finite episode."""
    control = {**CONTROL, ("Ant-v4", "jitter50", "F", 1): [20.0, math.nan]}
    reference = {**REFERENCE, ("Ant-v4", None, None, 1): [90.0, math.nan]}
    cells = pd.DataFrame([{"env": e, "schedule": s, "rung": r, "eval_seed": x} for e, s, r, x in CONTROL])
    ref_cells = pd.DataFrame([{"env": e, "eval_seed": x} for e, _, _, x in REFERENCE])
    t, missing = control_table(rows("control", control), rows("reference_control", reference), cells, ref_cells)
    ant = t[t.env == "Ant-v4"].iloc[0]
    assert ant["n"] == 1 and ant["delta"] == 7.0 and ant["reference"] == 105.0
    got = {(m["stage"], m["env"], None if pd.isna(m.get("rung")) else m["rung"], int(m["eval_seed"]))
           for _, m in missing.iterrows()}
    assert got == {("control", "Ant-v4", "F", 1), ("reference_control", "Ant-v4", None, 1)}
