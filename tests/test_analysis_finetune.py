"""Fine-tuning table with hand-worked values: gate, Δ(ttr), sign flip for the error metric, flags."""

import itertools

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.finetune import finetune_table

ENVS = ["Ant-v4", "HalfCheetah-v4"]


def frame(value, arms=("aligned", "teacher_forced")):
    rows = []
    for metric, prot, env, sch, rung, seed, arm in itertools.product(
            ["zoh_skill", "transition_mse"], ["cutoff", "sensor_faithful"], ENVS, ["periodic", "jitter50"],
            ["A-ZOH", "F-blind", "F"], [0, 1, 2], arms):
        rows.append({"stage": "evaluate", "metric": metric, "protocol": prot, "env": env, "schedule": sch,
                     "rung": rung, "seed": seed, "arm": arm, "tier": "slow", "horizon": 50,
                     "value": value(metric, sch, rung, seed, arm)})
    return pd.DataFrame(rows)


def value(metric, sch, rung, seed, arm):
    v = 0.5 + 0.1 * seed
    if arm == "aligned":
        v += 0.05 * (seed + 1)            # gate differences 0.05, 0.10, 0.15 per (env, rung, schedule)
    if rung == "F" and sch == "jitter50" and arm == "aligned":
        v += 0.02
    return v


def test_gate_and_dttr_hand_worked_and_sign_flip():
    ft = frame(value)
    base = frame(lambda m, s, r, x, a: 0.5 + (0.01 if r == "F" else 0.0), arms=(None,))
    table, missing = finetune_table(ft, base)
    assert missing.empty
    row = table[(table.metric == "zoh_skill") & (table.protocol == "cutoff") & (table.env == "Ant-v4")].iloc[0]
    # gate pairs: 3 rungs x 2 schedules x 3 seeds; F/jitter50 adds 0.02 to 3 of them
    d = np.array([0.05 * (s + 1) + (0.02 if (r == "F" and sch == "jitter50") else 0.0)
                  for r in ["A-ZOH", "F-blind", "F"] for sch in ["periodic", "jitter50"] for s in [0, 1, 2]])
    assert row["gate"] == pytest.approx(d.mean()) and row["gate_n"] == 18
    assert row["gate_half_width"] == pytest.approx(stats.t.ppf(0.975, 17) * d.std(ddof=1) / np.sqrt(18))
    assert row["gate_flag"] == ""
    assert row["dttr_jitter50"] == pytest.approx(0.02) and row["dttr_jitter50_n"] == 3
    assert row["dttr_periodic"] == pytest.approx(0.0)
    assert row["dttr_before"] == pytest.approx(0.01) and row["dttr_before_n"] == 6
    err = table[(table.metric == "transition_mse") & (table.protocol == "cutoff") & (table.env == "Ant-v4")].iloc[0]
    assert err["gate"] == pytest.approx(-d.mean())                   # higher error = worse: sign flipped
    assert err["dttr_jitter50"] == pytest.approx(-0.02)
    pooled = table[(table.metric == "zoh_skill") & (table.protocol == "cutoff") & (table.env == "pooled")].iloc[0]
    assert pooled["gate_n"] == 36 and pooled["dttr_jitter50_n"] == 6 and pooled["dttr_before_n"] == 12


def test_zero_gate_flagged_and_missing_listed():
    ft = frame(lambda m, s, r, x, a: 0.5 + 0.1 * x + (0.01 * (-1) ** x if a == "aligned" else 0.0))
    ft = ft[~((ft.env == "Ant-v4") & (ft.rung == "F") & (ft.seed == 2) & (ft.arm == "aligned")
              & (ft.schedule == "jitter50"))]
    exp = pd.DataFrame([{"env": e, "schedule": s, "rung": r, "seed": x, "arm": a} for e, s, r, x, a in
                        itertools.product(ENVS, ["periodic", "jitter50"], ["A-ZOH", "F-blind", "F"], [0, 1, 2],
                                          ["aligned", "teacher_forced"])])
    base = frame(lambda m, s, r, x, a: 0.5 + 0.1 * x, arms=(None,))
    # the base (Act 1) evaluation of HalfCheetah F-blind periodic seed 1 absent, of its seed 0 NaN
    hc = (base.env == "HalfCheetah-v4") & (base.rung == "F-blind") & (base.schedule == "periodic")
    base.loc[hc & (base.seed == 0), "value"] = np.nan
    base = base[~(hc & (base.seed == 1))]
    table, missing = finetune_table(ft, base, exp)
    assert (table[table.env != "pooled"]["gate_flag"] == "gate CI contains 0").all()
    own = missing[missing.arm == "aligned"]
    assert len(own) == 4                                              # 2 metrics x 2 protocols
    assert set(own.env) == {"Ant-v4"} and set(own.seed) == {"2"} and set(own.rung) == {"F"}
    listed = missing[missing.arm == "base (Act 1 evaluate)"]
    assert len(listed) == 8 and len(missing) == 12                    # 2 base cells x 2 metrics x 2 protocols
    assert set(listed.env) == {"HalfCheetah-v4"} and set(listed.seed) == {"0", "1"}
    assert set(listed.rung) == {"F-blind"} and set(listed.schedule) == {"periodic"}
    row = table[(table.metric == "zoh_skill") & (table.protocol == "cutoff") & (table.env == "Ant-v4")].iloc[0]
    assert row["gate_n"] == 17 and row["dttr_jitter50_n"] == 2 and row["dttr_before_n"] == 6
    hc_row = table[(table.metric == "zoh_skill") & (table.protocol == "cutoff") & (table.env == "HalfCheetah-v4")]
    assert hc_row.iloc[0]["dttr_before_n"] == 4                       # the two listed pairs are the ones left out


def test_after_pooled_over_schedules_and_third_arm_rows():
    def v3(metric, sch, rung, seed, arm):
        v = 0.5 + 0.1 * seed
        if arm == "aligned_cutoff":
            v += 0.03 + 0.01 * seed        # gate differences vs teacher_forced: 0.03, 0.04, 0.05
        if rung == "F" and arm == "aligned":
            v += 0.02 if sch == "jitter50" else 0.04 * seed   # dttr: 0.02 (jitter50); 0, 0.04, 0.08 (periodic)
        return v

    ft = frame(v3, arms=("aligned", "teacher_forced", "aligned_cutoff"))
    table, _ = finetune_table(ft, ft.iloc[:0])
    assert list(dict.fromkeys(table["arm"])) == ["aligned", "aligned_cutoff"]
    sel = (table.metric == "zoh_skill") & (table.protocol == "cutoff") & (table.env == "Ant-v4")
    al, cut = table[sel & (table.arm == "aligned")].iloc[0], table[sel & (table.arm == "aligned_cutoff")].iloc[0]
    after = np.array([0.02, 0.02, 0.02, 0.0, 0.04, 0.08])           # (schedule, seed) pairs of F − F-blind
    assert al["dttr_after"] == pytest.approx(after.mean()) and al["dttr_after_n"] == 6
    assert al["dttr_after_half_width"] == pytest.approx(stats.t.ppf(0.975, 5) * after.std(ddof=1) / np.sqrt(6))
    pooled = table[(table.metric == "zoh_skill") & (table.protocol == "cutoff") & (table.env == "pooled")
                   & (table.arm == "aligned")].iloc[0]
    assert pooled["dttr_after"] == pytest.approx(after.mean()) and pooled["dttr_after_n"] == 12
    gate = np.array([0.03 + 0.01 * s for _ in range(6) for s in (0, 1, 2)])
    assert cut["gate"] == pytest.approx(gate.mean()) and cut["gate_n"] == 18
    assert cut["dttr_after"] == pytest.approx(0.0) and cut["dttr_jitter50"] == pytest.approx(0.0)
    assert np.isnan(cut["runs"])                                      # no finetune-stage rows given
    # paper profile: no third arm anywhere -> only the aligned rows, as before
    only, _ = finetune_table(frame(value), ft.iloc[:0])
    assert set(only["arm"]) == {"aligned"} and len(only) == 2 * 2 * 3


def test_base_kept_counts_from_finetune_stage_rows():
    ft = frame(value, arms=("aligned", "teacher_forced", "aligned_cutoff"))
    runs = []
    for env, sch, rung, seed, arm in itertools.product(ENVS, ["periodic", "jitter50"], ["A-ZOH", "F-blind", "F"],
                                                       [0, 1, 2], ["aligned", "teacher_forced", "aligned_cutoff"]):
        kept = (seed == 0) if arm != "teacher_forced" else (seed in (0, 1) and env == "Ant-v4")
        runs.append({"stage": "finetune", "env": env, "schedule": sch, "rung": rung, "seed": seed, "arm": arm,
                     "metric": "best_epoch", "value": 0.0 if kept else 1.0})
        runs.append({**runs[-1], "metric": "best_val_skill", "value": 0.0})
    table, _ = finetune_table(ft, ft.iloc[:0], runs=pd.DataFrame(runs))
    ant = table[(table.env == "Ant-v4") & (table.arm == "aligned")].iloc[0]
    assert (ant["runs"], ant["base_kept"], ant["runs_tf"], ant["base_kept_tf"], ant["both_base_kept"]) == (18, 6, 18, 12, 6)
    hc = table[(table.env == "HalfCheetah-v4") & (table.arm == "aligned_cutoff")].iloc[0]
    assert (hc["base_kept"], hc["base_kept_tf"], hc["both_base_kept"]) == (6, 0, 0)
    pooled = table[(table.env == "pooled") & (table.arm == "aligned")].iloc[0]
    assert (pooled["runs"], pooled["base_kept"], pooled["base_kept_tf"], pooled["both_base_kept"]) == (36, 12, 12, 6)
