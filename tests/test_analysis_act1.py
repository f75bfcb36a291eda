"""Act 1 tables with hand-worked values: per-cell delta, pooled row, horizon pooling, missing cells."""

import itertools

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.act1 import horizon_table, prediction_table

ENVS = ["Ant-v4", "HalfCheetah-v4"]
SCHED = ["periodic", "jitter50"]


def rows(value_fn, drop=()):
    out = []
    for prot, env, sch, rung, seed, k in itertools.product(["cutoff", "sensor_faithful"], ENVS, SCHED,
                                                           ["A-ZOH", "F-blind", "F"], [0, 1, 2], [5, 15, 50]):
        if (prot, env, sch, rung, seed) in drop:
            continue
        out.append({"stage": "evaluate", "protocol": prot, "env": env, "schedule": sch, "rung": rung, "seed": seed,
                    "tier": "slow", "horizon": k, "metric": "zoh_skill", "value": value_fn(env, sch, rung, seed, k)})
    out.append({**out[0], "metric": "mse_model", "value": 99.0})     # other metrics are ignored
    return pd.DataFrame(out)


def value(env, sch, rung, seed, k):
    base = {"A-ZOH": 0.1, "F-blind": 0.2, "F": 0.2}[rung]
    bump = (seed + 1) * 0.01 if rung == "F" else 0.0                 # F - F-blind = 0.01, 0.02, 0.03
    return base + bump + k * 0.001 + (0.5 if env == "Ant-v4" else 0.0)


def test_prediction_table_cells_and_pooled_row():
    table, missing = prediction_table(rows(value))
    assert missing.empty
    cell = table[(table.protocol == "cutoff") & (table.env == "Ant-v4") & (table.schedule == "periodic")].iloc[0]
    assert cell["F-blind"] == pytest.approx(0.2 + 0.05 + 0.5)
    assert cell["delta"] == pytest.approx(0.02) and cell["n"] == 3
    # d = 0.01, 0.02, 0.03: sd 0.01, half-width t_{.975,2} * 0.01 / sqrt(3)
    assert cell["half_width"] == pytest.approx(stats.t.ppf(0.975, 2) * 0.01 / np.sqrt(3))
    pooled = table[table.env == "pooled"]
    assert len(pooled) == 2 and (pooled["n"] == 12).all()          # 2 envs x 2 schedules x 3 seeds
    d = np.tile([0.01, 0.02, 0.03], 4)
    assert pooled["half_width"].iloc[0] == pytest.approx(stats.t.ppf(0.975, 11) * d.std(ddof=1) / np.sqrt(12))


def test_missing_cell_listed_and_pair_dropped():
    cells = pd.DataFrame([{"env": e, "schedule": s, "rung": r, "seed": x} for e, s, r, x in
                          itertools.product(ENVS, SCHED, ["A-ZOH", "F-blind", "F"], [0, 1, 2])])
    table, missing = prediction_table(rows(value, drop={("cutoff", "Ant-v4", "periodic", "F", 1)}), cells)
    assert len(missing) == 1 and missing.iloc[0]["rung"] == "F" and missing.iloc[0]["seed"] == 1
    cell = table[(table.protocol == "cutoff") & (table.env == "Ant-v4") & (table.schedule == "periodic")].iloc[0]
    assert cell["n"] == 2 and cell["delta"] == pytest.approx(0.02)  # pairs 0 and 2: 0.01, 0.03
    assert table[(table.protocol == "cutoff") & (table.env == "pooled")].iloc[0]["n"] == 11


def test_horizon_table_pools_env_and_seed():
    table, missing = horizon_table(rows(value))
    assert missing.empty
    assert len(table) == 2 * 2 * 3 and (table["n"] == 6).all()     # 2 envs x 3 seeds per cell
    assert np.allclose(table["delta"].astype(float), 0.02)


def test_dose_response_table_pools_env_and_seed_per_schedule_and_adds_the_slope_row():
    """delta = 0.005 + b * dose per (env, seed), with b known: the schedule rows pool the 6 (env, seed) pairs,
    the slope row recovers the b's exactly (3 points on a line), with scipy's t half-width over the 6."""
    from analysis.act1 import JITTER, SLOPE, dose_response_table
    b = {(env, seed): 0.01 * (1 + seed) * (2 if env == "Ant-v4" else 1) for env in ENVS for seed in (0, 1, 2)}
    out = []
    for prot, env, sch, rung, seed in itertools.product(["cutoff", "sensor_faithful"], ENVS, list(JITTER),
                                                        ["A-ZOH", "F-blind", "F"], [0, 1, 2]):
        v = {"A-ZOH": 0.1, "F-blind": 0.3, "F": 0.3 + 0.005 + b[(env, seed)] * JITTER[sch]}[rung]
        out.append({"stage": "evaluate", "protocol": prot, "env": env, "schedule": sch, "rung": rung, "seed": seed,
                    "tier": "slow", "horizon": 50, "metric": "zoh_skill", "value": v})
    table, missing = dose_response_table(pd.DataFrame(out))
    assert missing.empty
    assert table[["protocol", "schedule"]].values.tolist() == [
        [p, s] for p in ("cutoff", "sensor_faithful") for s in ("periodic", "jitter10", "jitter50", SLOPE)]
    bs = np.array(list(b.values()))
    for sch, dose in JITTER.items():
        row = table[(table.protocol == "cutoff") & (table.schedule == sch)].iloc[0]
        assert row["delta"] == pytest.approx(0.005 + bs.mean() * dose) and row["n"] == 6
        assert (row["A-ZOH"], row["F-blind"]) == pytest.approx((0.1, 0.3))
    slope = table[(table.protocol == "sensor_faithful") & (table.schedule == SLOPE)].iloc[0]
    assert slope["delta"] == pytest.approx(bs.mean()) and slope["n"] == 6 and np.isnan(slope["F"])
    assert slope["half_width"] == pytest.approx(stats.t.ppf(0.975, 5) * bs.std(ddof=1) / np.sqrt(6))
