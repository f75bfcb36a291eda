"""Act 3 probe table: column layout, sorting, targets, pairing by seed, missing cells."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from analysis.act3 import COLUMNS, act3_probe_table

RUNGS = ("A-ZOH", "F-blind", "F")


def _rows(protocol: str, world: str, schedule: str, peaks: dict, targets: dict) -> list[dict]:
    """peaks: {(rung, seed): value}; targets: {seed: value} (reported by every rung's job)."""
    rows = []
    for (rung, seed), v in peaks.items():
        base = dict(key=f"{protocol}-{world}-{schedule}-{rung}-{seed}", study="act3",
                    stage="probe", env=None, world=world, schedule=schedule, rung=rung,
                    seed=seed, eval_seed=None, arm=None, protocol=protocol, tier=None,
                    horizon=None)
        rows.append({**base, "metric": "peak_separation", "value": v})
        if seed in targets:
            rows.append({**base, "metric": "target_separation", "value": targets[seed]})
    return rows


def _full(scale: float, target: float) -> tuple[dict, dict]:
    peaks = {(r, s): scale * (i + 1) + s for i, r in enumerate(RUNGS) for s in (0, 1, 2)}
    return peaks, {s: target + s for s in (0, 1, 2)}


def _frame() -> pd.DataFrame:
    rows = []
    for proto in ("sensor_faithful", "cutoff"):
        for world, tgt in (("causal", 1.0), ("reveal", 0.0)):
            for sched in ("jitter50", "periodic"):
                peaks, targets = _full(1.0 if proto == "cutoff" else 2.0,
                                       tgt if world == "causal" else 0.0)
                if world == "reveal":
                    targets = dict.fromkeys(targets, 0.0)
                rows += _rows(proto, world, sched, peaks, targets)
    return pd.DataFrame(rows)


def test_columns_sorting_and_values() -> None:
    table, missing = act3_probe_table(_frame(), None)
    assert list(table.columns) == COLUMNS == [
        "protocol", "world", "schedule", "A-ZOH", "F-blind", "F", "target", "A-ZOH err", "F-blind err", "F err",
        "delta", "half_width", "n"]
    assert list(zip(table["protocol"], table["world"], table["schedule"], strict=True)) == [
        (p, w, s) for p in ("cutoff", "sensor_faithful") for w in ("reveal", "causal")
        for s in ("periodic", "jitter50")]
    first = table.iloc[0]  # cutoff/reveal/periodic: peaks = (i+1) + seed
    assert (first["A-ZOH"], first["F-blind"], first["F"]) == pytest.approx((2.0, 3.0, 4.0))
    assert first["target"] == 0.0
    # the error against the true separation: the rung's mean minus the target (reveal: the spurious separation)
    assert (first["A-ZOH err"], first["F-blind err"], first["F err"]) == pytest.approx((2.0, 3.0, 4.0))
    assert first["delta"] == pytest.approx(1.0) and first["half_width"] == pytest.approx(0.0)
    assert first["n"] == 3
    causal = table.iloc[2]  # cutoff/causal/periodic: target = mean(1, 2, 3)
    assert causal["target"] == pytest.approx(2.0)
    assert causal["F err"] == pytest.approx(causal["F"] - 2.0)     # signed: > 0 is an overshoot
    sf = table.iloc[4]
    assert sf["delta"] == pytest.approx(2.0)
    assert len(missing) == 0


def test_missing_rung_seed_and_expected_cells() -> None:
    df = _frame()
    drop = (df["protocol"] == "cutoff") & (df["world"] == "causal") & \
        (df["schedule"] == "periodic") & (df["rung"] == "F-blind") & (df["seed"] == 2)
    df = df[~drop]
    expected = pd.DataFrame([{"world": w, "schedule": s, "seed": seed, "study": "act3"}
                             for w in ("reveal", "causal") for s in ("periodic", "jitter10")
                             for seed in (0, 1, 2)])  # no protocol / rung: crossed with all
    table, missing = act3_probe_table(df, expected)
    assert len(table) == 12  # 8 with data + 4 expected jitter10 groups without data
    row = table[(table["protocol"] == "cutoff") & (table["world"] == "causal")
                & (table["schedule"] == "periodic")].iloc[0]
    assert row["n"] == 2
    assert row["F-blind"] == pytest.approx((2.0 + 3.0) / 2)
    j10 = table[table["schedule"] == "jitter10"]
    assert (j10["n"] == 0).all() and j10["target"].isna().all() and j10["delta"].isna().all()
    peak_missing = missing[missing["rung"] != "target"]
    assert len(peak_missing) == 1 + 2 * 2 * 3 * 3  # dropped cell + jitter10 cells
    assert len(missing[missing["rung"] == "target"]) == 2 * 2 * 3  # jitter10 seeds lack targets
    assert list(missing.columns) == ["protocol", "world", "schedule", "rung", "seed"]


def test_missing_target_listed() -> None:
    rows = _rows("cutoff", "causal", "periodic", _full(1.0, 1.0)[0], {0: 1.0, 1: 2.0})
    table, missing = act3_probe_table(pd.DataFrame(rows), None)
    assert table.iloc[0]["target"] == pytest.approx(1.5)
    assert missing.to_dict("records") == [
        {"protocol": "cutoff", "world": "causal", "schedule": "periodic", "rung": "target",
         "seed": 2}]


def test_inconsistent_target_raises() -> None:
    df = _frame()
    bad = (df["metric"] == "target_separation") & (df["rung"] == "F") & (df["seed"] == 0)
    df.loc[bad, "value"] = df.loc[bad, "value"] + 0.5
    with pytest.raises(ValueError, match="differs"):
        act3_probe_table(df, None)


def test_other_stages_ignored_and_duplicates_raise() -> None:
    df = _frame()
    other = df.assign(stage="train", value=math.nan)
    table, _ = act3_probe_table(pd.concat([df, other]), None)
    assert table["n"].tolist() == [3] * 8
    with pytest.raises(ValueError, match="duplicate"):
        act3_probe_table(pd.concat([df, df.iloc[[0]]]), None)
