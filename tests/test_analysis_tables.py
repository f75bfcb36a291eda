"""Paired rung-contrast tables: hand-worked means/deltas, missing cells, duplicates, pooling."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from analysis.stats import paired_t_interval
from analysis.tables import pooled_rows, rung_contrast_table

COLS = ["key", "study", "stage", "env", "world", "schedule", "rung", "seed", "eval_seed", "arm",
        "protocol", "tier", "horizon", "metric", "value"]
T_975_1 = 12.706204736174698
T_975_2 = 4.302652729911275

# (schedule, seed) -> (A-ZOH, F-blind, F); None = absent row
VALUES = {
    ("periodic", 0): (1.0, 2.0, 3.0),
    ("periodic", 1): (2.0, 3.0, 5.0),
    ("periodic", 2): (3.0, 4.0, 7.0),
    ("jitter50", 0): (0.5, 1.0, 1.5),
    ("jitter50", 1): (1.5, 2.0, 2.0),
    ("jitter50", 2): (2.5, 3.0, None),
}


def _row(env: str, schedule: str, rung: str, seed: int, value: float) -> dict:
    row = dict.fromkeys(COLS)
    row.update(key=f"k-{schedule}-{rung}-{seed}", study="act1", stage="evaluate", env=env,
               schedule=schedule, rung=rung, seed=seed, protocol="cutoff", tier="slow",
               horizon=None, metric="zoh_skill", value=value)
    return row


def _frame() -> pd.DataFrame:
    rows = [_row("Ant-v4", sched, rung, seed, v)
            for (sched, seed), vals in VALUES.items()
            for rung, v in zip(("A-ZOH", "F-blind", "F"), vals, strict=True) if v is not None]
    return pd.DataFrame(rows[::-1], columns=COLS)  # reversed: order must not matter


def test_hand_worked_table_and_missing() -> None:
    table, missing = rung_contrast_table(_frame(), ["env", "schedule"], "seed")
    assert list(table.columns) == ["env", "schedule", "A-ZOH", "F-blind", "F", "delta",
                                   "half_width", "n"]
    assert table["schedule"].tolist() == ["periodic", "jitter50"]  # vocabulary order, not alphabetic
    per, jit = table.iloc[0], table.iloc[1]
    # periodic: d = F - F-blind = [1, 2, 3] -> mean 2, sd 1
    assert (per["A-ZOH"], per["F-blind"], per["F"]) == pytest.approx((2.0, 3.0, 5.0))
    assert per["delta"] == pytest.approx(2.0)
    assert per["half_width"] == pytest.approx(T_975_2 / math.sqrt(3))
    assert per["n"] == 3
    # jitter50: F absent for seed 2 -> F and F-blind means over the complete pairs (seeds 0, 1), so
    # F - F-blind of the means is delta; d = [0.5, 0.0]; A-ZOH, outside the contrast, over all its seeds
    assert (jit["A-ZOH"], jit["F-blind"], jit["F"]) == pytest.approx((1.5, 1.5, 1.75))
    assert jit["delta"] == pytest.approx(0.25) == pytest.approx(jit["F"] - jit["F-blind"])
    assert jit["half_width"] == pytest.approx(T_975_1 * math.sqrt(0.125) / math.sqrt(2))
    assert jit["n"] == 2
    assert table["n"].dtype == np.int64
    assert list(missing.columns) == ["env", "schedule", "rung", "seed"]
    assert missing.to_dict("records") == [
        {"env": "Ant-v4", "schedule": "jitter50", "rung": "F", "seed": 2}]


def test_expected_adds_empty_group_and_missing_cells() -> None:
    df = _frame()
    expected = pd.DataFrame(
        [{"env": "Ant-v4", "schedule": s, "rung": r, "seed": float(seed)}  # float seeds match ints
         for s in ("periodic", "jitter10", "jitter50") for r in ("A-ZOH", "F-blind", "F")
         for seed in (0, 1, 2)])
    table, missing = rung_contrast_table(df, ["env", "schedule"], "seed", expected=expected)
    assert table["schedule"].tolist() == ["periodic", "jitter10", "jitter50"]
    empty = table.iloc[1]
    assert empty["n"] == 0 and math.isnan(empty["delta"]) and math.isnan(empty["half_width"])
    assert math.isnan(empty["F"])
    assert len(missing) == 9 + 1
    assert set(missing["schedule"]) == {"jitter10", "jitter50"}
    assert missing["schedule"].tolist()[:9] == ["jitter10"] * 9


def test_single_complete_pair_nan_half_width() -> None:
    df = _frame()
    df = df[~((df["schedule"] == "jitter50") & (df["seed"] == 1) & (df["rung"] == "F-blind"))]
    table, missing = rung_contrast_table(df, ["env", "schedule"], "seed")
    jit = table.iloc[1]
    assert jit["n"] == 1 and jit["delta"] == pytest.approx(0.5) and math.isnan(jit["half_width"])
    assert len(missing) == 2


def test_nan_value_counts_as_missing() -> None:
    df = _frame()
    df.loc[(df["schedule"] == "periodic") & (df["seed"] == 0) & (df["rung"] == "F"), "value"] = \
        np.nan
    table, missing = rung_contrast_table(df, ["env", "schedule"], "seed")
    assert table.iloc[0]["n"] == 2
    assert (table.iloc[0]["F"], table.iloc[0]["F-blind"]) == pytest.approx((6.0, 3.5))   # seeds 1, 2
    assert {"schedule": "periodic", "rung": "F", "seed": 0}.items() <= \
        missing.to_dict("records")[0].items()


def test_duplicates_raise() -> None:
    df = _frame()
    df = pd.concat([df, df.iloc[[0]]], ignore_index=True)
    with pytest.raises(ValueError, match="duplicate"):
        rung_contrast_table(df, ["env", "schedule"], "seed")


def test_several_metrics_raise() -> None:
    df = _frame()
    other = df.assign(metric="transition_mse")
    with pytest.raises(ValueError, match="one metric"):
        rung_contrast_table(pd.concat([df, other]), ["env", "schedule"], "seed")


def test_bad_contrast_and_columns_raise() -> None:
    with pytest.raises(ValueError, match="contrast"):
        rung_contrast_table(_frame(), ["env"], "seed", contrast=("F", "B"))
    with pytest.raises(ValueError, match="lacks"):
        rung_contrast_table(_frame().drop(columns="seed"), ["env"], "seed")


def test_null_group_values_and_extra_cols() -> None:
    df = _frame()  # horizon is null everywhere
    table, _ = rung_contrast_table(
        df, ["horizon", "schedule"], "seed",
        extra_cols={"metric": "zoh_skill", "rows": len})
    assert table["horizon"].isna().all()
    assert list(table.columns[2:7]) == ["A-ZOH", "F-blind", "F", "metric", "rows"]
    assert table["rows"].tolist() == [9, 8]
    assert table["metric"].tolist() == ["zoh_skill"] * 2


def test_pooled_rows_over_schedule() -> None:
    df = _frame()
    pooled = pooled_rows(df, ["env", "schedule"], ["schedule"], "seed")
    assert len(pooled) == 1
    row = pooled.iloc[0]
    assert row["env"] == "Ant-v4" and row["schedule"] == "pooled"
    d = np.array([1.0, 2.0, 3.0, 0.5, 0.0])
    ref = paired_t_interval(d, np.zeros_like(d))
    assert row["n"] == 5
    assert row["delta"] == pytest.approx(ref.mean)
    assert row["half_width"] == pytest.approx(ref.half_width)
    assert row["A-ZOH"] == pytest.approx(10.5 / 6)
    assert row["F"] == pytest.approx(18.5 / 5)


def test_pool_over_option_appends_sorted() -> None:
    df = _frame()
    walker = df.assign(env="Walker2d-v4", value=df["value"] * 2)
    table, missing = rung_contrast_table(pd.concat([walker, df]), ["env", "schedule"], "seed",
                                         pool_over=["schedule"])
    assert list(zip(table["env"], table["schedule"], strict=True)) == [
        ("Ant-v4", "periodic"), ("Ant-v4", "jitter50"), ("Ant-v4", "pooled"),
        ("Walker2d-v4", "periodic"), ("Walker2d-v4", "jitter50"), ("Walker2d-v4", "pooled")]
    assert table["n"].tolist() == [3, 2, 5, 3, 2, 5]
    assert table.loc[5, "delta"] == pytest.approx(2 * table.loc[2, "delta"])
    assert len(missing) == 2


def test_pooled_over_everything_counts_all_pairs() -> None:
    df = _frame()
    envs = [df.assign(env=e) for e in ("Ant-v4", "HalfCheetah-v4", "Walker2d-v4")]
    full = pd.concat(envs, ignore_index=True)
    full = full[full["value"].notna()]
    pooled = pooled_rows(full, ["protocol", "env", "schedule"], ["env", "schedule"], "seed")
    assert pooled.iloc[0]["protocol"] == "cutoff"
    assert pooled.iloc[0]["n"] == 15  # 3 envs x (3 + 2) complete pairs


def test_pool_over_must_be_group_col() -> None:
    with pytest.raises(ValueError, match="pool_over"):
        pooled_rows(_frame(), ["env"], ["schedule"], "seed")


def test_a_group_without_a_complete_pair_still_shows_its_rung_means() -> None:
    """F present for seeds 0 and 1, F-blind not yet: F's mean over its values, no delta (n 0)."""
    df = pd.DataFrame([_row("Ant-v4", "periodic", "F", s, v) for s, v in ((0, 0.5), (1, 0.7))], columns=COLS)
    table, missing = rung_contrast_table(df, ["env", "schedule"], "seed")
    row = table.iloc[0]
    assert row["F"] == pytest.approx(0.6) and math.isnan(row["F-blind"]) and math.isnan(row["delta"]) and row["n"] == 0
    assert len(missing) == 4                                   # A-ZOH and F-blind of both seeds


def test_a_group_whose_contrast_rungs_come_from_different_pairs_shows_neither_mean() -> None:
    """F-blind of seed 0 and F of seed 1 only: no complete pair, so no contrast, and the two means (5 and 9,
    of different seeds) are not printed side by side as if they were one; A-ZOH keeps its mean."""
    df = pd.DataFrame([_row("Ant-v4", "periodic", "F-blind", 0, 5.0), _row("Ant-v4", "periodic", "F", 1, 9.0),
                       _row("Ant-v4", "periodic", "A-ZOH", 0, 2.0)], columns=COLS)
    table, missing = rung_contrast_table(df, ["env", "schedule"], "seed")
    row = table.iloc[0]
    assert math.isnan(row["F"]) and math.isnan(row["F-blind"]) and math.isnan(row["delta"]) and row["n"] == 0
    assert row["A-ZOH"] == 2.0
    assert sorted(map(tuple, missing[["rung", "seed"]].to_numpy().tolist())) == [("A-ZOH", 1), ("F", 0), ("F-blind", 1)]
