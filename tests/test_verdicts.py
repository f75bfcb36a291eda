"""Verdicts: TOST against statsmodels, each decision rule's holds / fails / undecided on hand-built data, and the
verdicts table built from the report's own tables (not run where a study is not planned)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from statsmodels.stats.weightstats import ttost_paired

from analysis import verdicts as V
from analysis.act1 import JITTER, prediction_table
from analysis.act2 import control_table
from analysis.act3 import act3_probe_table
from analysis.registry import REPORTS, StageResults, write_study_reports
from analysis.stats import at_confidence, interval_from_half_width, paired_t_interval, tost, tost_paired
from jobs.config import VerdictSpec
from jobs.names import RUNGS

SPEC = VerdictSpec(alpha=0.05, act3_bound_frac=0.10, act1_bound=0.01, act2_bound_frac=0.10, act2_planner_frac=0.5,
                   act3_check_frac=0.30, finetune_gate_bound=0.002)
BOUND = 0.2


def iv(diffs):
    d = np.asarray(diffs, dtype=float)
    return paired_t_interval(d, np.zeros_like(d))


@pytest.mark.parametrize("n", [2, 3, 9, 27])
def test_tost_matches_statsmodels(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(5):
        a, b = rng.normal(size=n), rng.normal(0.1, 0.5, size=n)
        for low, high in ((-0.5, 0.5), (-0.1, 0.3), (-2.0, 2.0)):
            want = ttost_paired(a, b, low, high)[0]
            assert tost_paired(a, b, low, high) == pytest.approx(want, rel=1e-9, abs=1e-15)
            pi = paired_t_interval(a, b)   # the same from a table row's (delta, half_width, n)
            row = interval_from_half_width(pi.mean, pi.half_width, pi.n)
            assert row.sd == pytest.approx(pi.sd, rel=1e-12)
            assert tost(row, low, high) == pytest.approx(want, rel=1e-9, abs=1e-15)


def test_interval_levels() -> None:
    pi = iv([0.1, 0.3, 0.2, 0.4])
    assert at_confidence(pi, 0.95).half_width == pytest.approx(pi.half_width)
    assert at_confidence(pi, 0.90).half_width < pi.half_width
    assert math.isnan(interval_from_half_width(0.1, math.nan, 1).sd)


CASES = {   # kind -> {expected verdict: paired differences}
    "positive": {"holds": [0.5, 0.6, 0.55, 0.52], "fails": [-0.5, -0.6, -0.55, -0.52],
                 "undecided": [1.0, -0.8, 0.3, 0.1]},
    "nonzero": {"holds": [-0.5, -0.6, -0.55, -0.52], "fails": [0.01, -0.01, 0.0, 0.005],
                "undecided": [1.0, -0.8, 0.3, 0.1]},
    "equivalent": {"holds": [0.01, -0.01, 0.0, 0.02], "fails": [0.5, 0.6, 0.55, 0.52],
                   "undecided": [1.0, -0.8, 0.3, 0.1]},
    "vanishes": {"holds": [0.01, -0.01, 0.0, -0.02], "fails": [0.05, 0.06, 0.055, 0.052],
                 "undecided": [-0.1, -0.4, 0.05, -0.3]},
    "not_positive": {"holds": [-0.05, 0.01, -0.02, 0.0], "fails": [0.05, 0.06, 0.055, 0.052],
                     "undecided": [1.0, -0.8, 0.3, 0.1]},
}


@pytest.mark.parametrize("kind", sorted(CASES))
def test_each_rule_has_every_outcome(kind: str) -> None:
    decide = getattr(V, kind)
    for expected, diffs in CASES[kind].items():
        verdict, p, reason = decide(iv(diffs), BOUND, 0.05)
        assert verdict == expected, (kind, diffs, reason)
    assert decide(iv([0.3]), BOUND, 0.05)[0] == V.UNDECIDED          # one pair: no interval
    assert decide(V.EMPTY, BOUND, 0.05)[0] == V.NOT_RUN


def test_positive_fails_by_equivalence_and_small_effects_are_not_nulls() -> None:
    assert V.positive(iv([0.01, -0.01, 0.0, 0.005]), BOUND, 0.05)[:1] == ("fails",)
    verdict, _, reason = V.equivalent(iv([0.05, 0.06, 0.055, 0.052]), BOUND, 0.05)
    assert verdict == "holds" and "not a null" in reason      # inside the bound, but the interval excludes 0


def probe_rows(deltas: dict[tuple[str, str, str], list[float]], target: float = 2.0) -> pd.DataFrame:
    """Probe rows: per cell and seed, A-ZOH 0.01, F-blind 1.0 + seed/100, F = F-blind + delta; targets per rung."""
    rows = []
    for (protocol, world, schedule), ds in deltas.items():
        for seed, d in enumerate(ds):
            base = {"stage": "probe", "protocol": protocol, "world": world, "schedule": schedule, "seed": seed}
            fb = 0.01 if world == "reveal" else 1.0 + seed / 100
            values = {"A-ZOH": 0.01, "F-blind": fb, "F": fb + d}
            for rung in RUNGS:
                key = f"{protocol}-{world}-{schedule}-{rung}-{seed}"
                rows.append({**base, "key": key, "rung": rung, "metric": "peak_separation", "value": values[rung]})
                rows.append({**base, "key": key, "rung": rung, "metric": "target_separation",
                             "value": 0.0 if world == "reveal" else target})
    return pd.DataFrame(rows)


def act3(deltas) -> dict[str, V.Verdict]:
    rows = probe_rows(deltas)
    table, _ = act3_probe_table(rows)
    return {f"{v.prediction} | {v.setting}": v for v in V.act3_verdicts(table, rows, SPEC)}, table


def test_act3_p1_outcomes_and_interval_from_the_table() -> None:
    cell = ("cutoff", "causal", "jitter50")
    for expected, ds in (("holds", [0.5, 0.6, 0.55]), ("fails", [-0.5, -0.6, -0.55]),
                         ("fails", [0.001, -0.002, 0.0]), ("undecided", [1.0, -0.8, 0.3])):
        out, table = act3({cell: ds})
        p1 = next(v for k, v in out.items() if k.startswith("Act 3 P1"))
        assert p1.verdict == expected, (ds, p1.reason)
        row = table[(table["world"] == "causal") & (table["schedule"] == "jitter50")].iloc[0]
        assert p1.estimate == pytest.approx(row["delta"]) and p1.n == 3
        assert p1.high - p1.estimate == pytest.approx(row["half_width"])
        assert p1.bound == pytest.approx(0.1 * 2.0)


def test_act3_reveal_separation_and_dose_response() -> None:
    out, _ = act3({("cutoff", "reveal", "periodic"): [0.0, 0.001, -0.001],
                   ("cutoff", "causal", "periodic"): [0.0, 0.01, -0.01],
                   ("cutoff", "causal", "jitter50"): [0.5, 0.62, 0.55]})
    p2a = next(v for k, v in out.items() if k.startswith("Act 3 P2a") and "periodic" in k)
    assert p2a.verdict == "holds" and p2a.setting == "cutoff / reveal / periodic (rung F)"
    dose = next(v for k, v in out.items() if k.startswith("Act 3 dose"))
    assert dose.verdict == "holds" and dose.n == 3
    p3 = next(v for k, v in out.items() if k.startswith("Act 3 P3"))
    assert p3.verdict == "holds"
    p2a_j = next(v for k, v in out.items() if k.startswith("Act 3 P2a") and "jitter50" in k)
    assert p2a_j.verdict == "not run"                     # no reveal / jitter50 rows
    loud = probe_rows({("cutoff", "reveal", "periodic"): [0.0, 0.0, 0.0]})
    loud.loc[(loud["metric"] == "peak_separation") & (loud["rung"] == "F"), "value"] = [0.5, 0.55, 0.6]
    loud = pd.concat([loud, probe_rows({("cutoff", "causal", "periodic"): [0.0, 0.0, 0.0]})])
    table, _ = act3_probe_table(loud)
    p2a = next(v for v in V.act3_verdicts(table, loud, SPEC) if v.prediction.startswith("Act 3 P2a"))
    assert p2a.verdict == "fails" and "F" in p2a.reason


def act1_rows(slope: dict[str, float], noise: float = 0.001) -> pd.DataFrame:
    """Act 1 evaluate rows: delta(ttr) = slope * jitter + noise per (env, seed)."""
    rows, rng = [], np.random.default_rng(0)
    for protocol, s in slope.items():
        for env in ("Ant-v4", "Walker2d-v4"):
            for schedule, x in JITTER.items():
                for seed in range(3):
                    d = s * x + rng.normal(0, noise)
                    for rung, value in (("A-ZOH", 0.5), ("F-blind", 0.6), ("F", 0.6 + d)):
                        rows.append({"stage": "evaluate", "protocol": protocol, "env": env, "schedule": schedule,
                                     "seed": seed, "rung": rung, "metric": "zoh_skill", "tier": "slow",
                                     "horizon": 50, "value": value})
    return pd.DataFrame(rows)


def test_act1_pooled_equivalence_and_slope() -> None:
    rows = act1_rows({"cutoff": 0.0, "sensor_faithful": 0.2})
    table, _ = prediction_table(rows)
    out = {(v.prediction, v.setting.split(" / ")[0]): v for v in V.act1_verdicts(table, rows, SPEC)}
    assert out[("Act 1: no ttr effect (pooled)", "cutoff")].verdict == "holds"
    assert out[("Act 1: no dose-response", "cutoff")].verdict == "holds"
    assert out[("Act 1: no dose-response", "sensor_faithful")].verdict == "fails"
    assert out[("Act 1: no dose-response", "sensor_faithful")].estimate == pytest.approx(0.2, abs=0.01)
    assert out[("Act 1: no ttr effect (pooled)", "sensor_faithful")].verdict == "fails"   # mean 0.08 >> 0.01


def control_rows(deltas: dict[str, list[float]], refs: dict[str, float] | None = None
                 ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Act 2 control rows: per env and evaluation seed A-ZOH 9, F-blind 10 + seed, F = F-blind + delta (both
    schedules); the reference planner's return ``refs[env]`` (default 15)."""
    rows = []
    for env, ds in deltas.items():
        for seed, d in enumerate(ds):
            for rung, value in (("A-ZOH", 9.0), ("F-blind", 10.0 + seed), ("F", 10.0 + seed + d)):
                for schedule in ("periodic", "jitter50"):
                    rows.append({"stage": "control", "env": env, "schedule": schedule, "rung": rung,
                                 "eval_seed": seed, "metric": "return", "value": value})
    ref = pd.DataFrame([{"stage": "reference_control", "env": env, "eval_seed": 0, "metric": "return",
                         "value": (refs or {}).get(env, 15.0)} for env in deltas])
    return pd.DataFrame(rows), ref


def test_act2_cells_and_pooled() -> None:
    """Planner check (returns 10..12 / reference 15: mean share 0.73, one-sided 95 % lower limit 0.62 >= 0.5)
    holds; each cell's non-superiority within bound 1.5 (10 % of 15) holds for deltas near 0; a cell with deltas ~5
    (interval entirely above 1.5) fails it."""
    rows = control_rows({"Ant-v4": [0.01, -0.01, 0.0], "Walker2d-v4": [0.0, 0.02, -0.02]})
    table, _ = control_table(*rows)
    out = {(v.prediction, v.setting.split(" (")[0]): v for v in V.act2_verdicts(table, SPEC, rows=rows[0])}
    assert out[(V.PLANNER, "Ant-v4 / every schedule")].verdict == "holds"
    assert out[(V.PLANNER, "Ant-v4 / every schedule")].estimate == pytest.approx(11.0 / 15.0, abs=0.01)
    cell = out[(V.CELL, "Ant-v4 / jitter50")]
    assert cell.verdict == "holds" and cell.bound == pytest.approx(1.5)
    assert out[(V.EVERY, "every")].verdict == "holds"
    assert out[(V.POOLED_ROW, "pooled / periodic")].verdict == "holds"
    assert out[(V.POOLED_ROW, "pooled / periodic")].bound == pytest.approx(0.10)   # normalised units
    rows = control_rows({"Ant-v4": [5.0, 5.5, 5.2], "Walker2d-v4": [0.0, 0.02, -0.02]})
    table, _ = control_table(*rows)
    out = {(v.prediction, v.setting.split(" (")[0]): v for v in V.act2_verdicts(table, SPEC, rows=rows[0])}
    assert out[(V.CELL, "Ant-v4 / periodic")].verdict == "fails"
    assert out[(V.CELL, "Walker2d-v4 / periodic")].verdict == "holds"
    every = out[(V.EVERY, "every")]
    assert every.verdict == "fails" and "Ant-v4 / periodic" in every.reason
    rows = control_rows({"Ant-v4": [0.1], "Walker2d-v4": [0.0]})
    table, _ = control_table(*rows)
    one = {(v.prediction, v.setting.split(" (")[0]): v for v in V.act2_verdicts(table, SPEC, rows=rows[0])}
    assert one[(V.CELL, "Ant-v4 / periodic")].verdict == "undecided"   # one evaluation seed: no interval
    assert one[(V.PLANNER, "Ant-v4 / every schedule")].verdict == "undecided"   # nor a share shown
    # without the per-seed returns no planner check can run, so no row is judged
    blind = V.act2_verdicts(table, SPEC)
    assert {v.verdict for v in blind if v.prediction == V.PLANNER} == {"not run"}
    assert "holds" not in {v.verdict for v in blind}


def test_finetune_gate_and_after_per_arm() -> None:
    def row(arm: str, gate: float, after: float) -> dict:
        return {"metric": "zoh_skill", "protocol": "cutoff", "arm": arm, "env": "pooled", "gate": gate,
                "gate_half_width": 0.01, "gate_n": 18, "dttr_jitter50": 0.3, "dttr_jitter50_half_width": 0.01,
                "dttr_jitter50_n": 9, "dttr_after": after, "dttr_after_half_width": 0.002, "dttr_after_n": 18,
                "dttr_before": 0.3, "dttr_before_half_width": 0.01, "dttr_before_n": 18}
    # the gate: +0.05 and -0.05 (each +-0.01) both pass it (the arms differ); 0.0 +- 0.001 within the
    # bound 0.01 is equivalent to 0: it fails (the arms cannot be told apart)
    table = pd.DataFrame([row("aligned", 0.05, 0.0), row("aligned_cutoff", -0.05, 0.05),
                          {**row("other", 0.0, 0.0), "gate_half_width": 0.001}])
    out = {(v.prediction, v.setting): v.verdict for v in V.finetune_verdicts(table, SPEC)}
    gate, after = "fine-tuning: the arms differ (gate)", "fine-tuning: no ttr effect after (dttr_after)"
    assert out == {(gate, "cutoff / aligned / pooled"): "holds", (after, "cutoff / aligned / pooled"): "holds",
                   (gate, "cutoff / aligned_cutoff / pooled"): "holds",
                   (after, "cutoff / aligned_cutoff / pooled"): "fails",
                   # the method: with the gate at zero no conclusion about ttr can be drawn, so the "after"
                   # row is not judged there, although its interval alone is equivalent to 0
                   (gate, "cutoff / other / pooled"): "fails", (after, "cutoff / other / pooled"): "undecided",
                   **{(what, f"sensor_faithful / {arm} / pooled"): "not run" for what in (gate, after)
                      for arm in ("aligned", "aligned_cutoff", "other")}}
    reasons = {v.setting: v.reason for v in V.finetune_verdicts(table, SPEC) if v.prediction == gate}
    assert reasons["cutoff / aligned_cutoff / pooled"] == "interval below 0"
    after_reason = {v.setting: v.reason for v in V.finetune_verdicts(table, SPEC) if v.prediction == after}
    assert after_reason["cutoff / other / pooled"].startswith("not judged: the gate fails (gate)")
    assert "the data alone: holds" in after_reason["cutoff / other / pooled"]


def test_table_lists_every_prediction_and_not_run(tmp_path: Path) -> None:
    only_act3 = V.verdicts_table({"act3_probe": act3({("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55]})[1]},
                                 {"act3": probe_rows({("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55]})}, SPEC)
    assert list(only_act3.columns) == V.COLUMNS
    assert only_act3.loc[0, "prediction"] == V.SENSITIVITY and only_act3.loc[0, "verdict"] == "not run"
    assert only_act3.loc[1, "verdict"] == "holds"              # P1, judged: the check could not be run here
    rest = only_act3[~only_act3["prediction"].str.startswith("Act 3")]
    assert len(rest) == 11 and set(rest["verdict"]) == {"not run"}
    assert set(rest["reason"]) == {"act1 is not in this plan", "act2 is not in this plan",
                                   "finetune is not in this plan"}
    # through the registry: verdicts first, even with no results at all
    study = next(s for s in REPORTS if s.study == "act3")
    empty = StageResults(probe_rows({})[:0].reindex(columns=["key", "stage", "protocol", "world", "schedule",
                                                              "rung", "seed", "metric", "value"]),
                         pd.DataFrame(columns=["world", "schedule", "rung", "seed"]))
    out = write_study_reports(tmp_path, [study], {study.reads[0]: empty}, bounds=SPEC)
    assert set(out["verdicts"][0]["verdict"]) == {"not run"}
    md = (tmp_path / "report.md").read_text()
    assert md.index("## Verdicts") < md.index("## Act 3")
    assert (tmp_path / "tables" / "verdicts.tex").is_file()


def test_an_undecided_equivalence_names_the_sign_of_an_interval_that_excludes_0() -> None:
    """Differences 1.2..2.2 against bound 0.2 are handled as 'entirely beyond +bound' (fails); 0.15..0.45
    straddles the bound and excludes 0: undecided, but the reason says the effect's sign is shown."""
    verdict, _, reason = V.equivalent(iv([0.15, 0.45, 0.3, 0.2]), BOUND, 0.05)
    assert verdict == "undecided" and reason.startswith("interval above 0 (an effect of that sign)")
    verdict, _, reason = V.equivalent(iv([1.0, -0.8, 0.3, 0.1]), BOUND, 0.05)
    assert verdict == "undecided" and reason == "interval reaches past +-bound"


def test_tost_decisions_print_the_interval_tost_decides_on() -> None:
    """The table's low..high is the 95 % interval; TOST at alpha 0.05 decides on the 90 % one, named in the reason."""
    pi = iv([0.01, -0.01, 0.0, 0.02])
    tight = at_confidence(pi, 0.90)
    verdict, _, reason = V.equivalent(pi, BOUND, 0.05)
    assert verdict == "holds" and f"its 90 % interval {tight.low:.4g}..{tight.high:.4g}" in reason
    assert tight.low > pi.low and tight.high < pi.high


def test_act2_pooled_rows_pool_returns_normalised_by_each_envs_reference() -> None:
    """References 20 (Ant) and 2000 (Walker2d): the pooled row is the paired t interval of every (env, evaluation
    seed) difference divided by its env's reference, computed from the cells' summaries exactly (scipy on the
    per-pair values), so Walker2d's large raw deltas do not swamp Ant's."""
    ant, walker = [1.0, 1.6, 0.4], [120.0, 50.0, 150.0]
    table, _ = control_table(*control_rows({"Ant-v4": ant, "Walker2d-v4": walker},
                                           {"Ant-v4": 20.0, "Walker2d-v4": 2000.0}))
    pooled = next(v for v in V.act2_verdicts(table, SPEC)
                  if v.prediction == V.POOLED_ROW and v.setting.startswith("pooled / periodic"))
    x = np.array([*(np.array(ant) / 20.0), *(np.array(walker) / 2000.0)])
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert pooled.n == 6 and pooled.estimate == pytest.approx(x.mean())
    assert (pooled.low, pooled.high) == pytest.approx((lo, hi))
    assert pooled.p_bound == pytest.approx(ttost_paired(x, np.zeros(6), -0.1, 0.1)[0])


def test_a_verdict_whose_scope_lacks_cells_is_undecided_and_says_so() -> None:
    """Act 1 (its data alone, ungated): HalfCheetah planned but not run, so both protocols' pooled rows (2 of 3 envs)
    hold on their complete pairs but are undecided, naming the count and the missing-cells file. Act 3: seed 3 of
    cutoff / causal / jitter50 planned but not run: P1 is undecided, while P3 (cutoff / causal / periodic,
    complete) is judged; seed 3 of causal / periodic (the check's cell) planned: the check and so every row waits."""
    rows = act1_rows({"cutoff": 0.0, "sensor_faithful": 0.0})
    cells = rows[["env", "schedule", "rung", "seed"]].drop_duplicates()
    planned = pd.concat([cells, cells[cells["env"] == "Ant-v4"].assign(env="HalfCheetah-v4")], ignore_index=True)
    table, missing = prediction_table(rows, planned)
    assert len(missing) == 2 * 27                              # per protocol: 3 schedules x 3 rungs x 3 seeds
    out = {(v.prediction, v.setting.split(" / ")[0]): v for v in V.act1_verdicts(table, rows, SPEC, missing)}
    for protocol in ("cutoff", "sensor_faithful"):
        pooled = out[("Act 1: no ttr effect (pooled)", protocol)]
        assert pooled.verdict == "undecided" and pooled.reason.startswith(
            "27 planned cells of its scope have no result (tables/act1_prediction_missing.csv); "
            "on the complete pairs alone it holds")
        assert out[("Act 1: no dose-response", protocol)].verdict == "undecided"
    deltas = {("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55], ("cutoff", "causal", "periodic"): [0.0, 0.01, -0.01]}
    probe = pd.concat([probe_rows(deltas), sensor_faithful_rows({r: [1.95, 2.0, 2.05] for r in RUNGS})])
    for late in ("periodic", "jitter50"):     # seed 3 of one causal schedule planned, not run
        planned3 = pd.DataFrame([{"world": w, "schedule": sch, "seed": seed} for (_, w, sch), ds in deltas.items()
                                 for seed in range(len(ds) + (sch == late))])
        table3, missing3 = act3_probe_table(probe, planned3)
        out3 = {v.prediction: v for v in V.act3_verdicts(table3, probe, SPEC, missing3)}
        check, p1 = out3[V.SENSITIVITY], out3["Act 3 P1: ttr helps under causal jitter"]
        p3 = out3["Act 3 P3: no ttr effect when timing is inferable from phase"]
        if late == "periodic":   # the check's own cell (sensor_faithful / causal / periodic) waits: every row waits
            assert check.verdict == "undecided" and "on the complete pairs alone it holds" in check.reason
            assert p3.verdict == "undecided" and "on the complete pairs alone it holds" in p3.reason
            assert p1.verdict == "undecided" and p1.reason.startswith("not judged: the sensitivity check is undecided")
            assert "the data alone: holds" in p1.reason
        else:                    # the check holds: P3 (complete) is judged, P1 waits for its own cell
            assert check.verdict == "holds" and p3.verdict == "holds"
            assert p1.verdict == "undecided" and "on the complete pairs alone it holds" in p1.reason


def _ft_row(arm: str, **cols: tuple[float, float]) -> dict:
    row = {"metric": "zoh_skill", "protocol": "cutoff", "arm": arm, "env": "pooled"}
    for name, (value, hw) in cols.items():
        row.update({name: value, f"{name}_half_width": hw, f"{name}_n": 18})
    return row


def test_a_missing_teacher_forced_cell_leaves_the_gate_undecided() -> None:
    """The gate is aligned - teacher_forced: a teacher_forced cell without a result is in its scope (not only the
    aligned arm's cells); the "after" row, within the aligned arm, is then not judged, the gate not holding."""
    table = pd.DataFrame([_ft_row("aligned", gate=(0.05, 0.01), dttr_after=(0.0, 0.002))])
    missing = pd.DataFrame([{"metric": "zoh_skill", "protocol": "cutoff", "env": "Ant-v4", "schedule": "periodic",
                             "rung": "F", "seed": 0, "arm": "teacher_forced"}])
    out = {v.prediction: v for v in V.finetune_verdicts(table, SPEC, missing) if v.setting.startswith("cutoff")}
    gate, after = out["fine-tuning: the arms differ (gate)"], out["fine-tuning: no ttr effect after (dttr_after)"]
    assert gate.verdict == "undecided" and gate.reason.startswith("1 planned cells of its scope have no result")
    assert after.verdict == "undecided" and after.reason.startswith("not judged: the gate is undecided")
    complete = {v.prediction: v.verdict for v in V.finetune_verdicts(table, SPEC) if v.setting.startswith("cutoff")}
    assert complete == {"fine-tuning: the arms differ (gate)": "holds",
                        "fine-tuning: no ttr effect after (dttr_after)": "holds"}


def test_per_schedule_gates_gate_their_own_schedule_only() -> None:
    """gate_periodic equivalent to 0 (fails), gate_jitter50 away from 0 (holds): dttr_jitter50 is judged,
    dttr_periodic is not."""
    table = pd.DataFrame([_ft_row("aligned", gate_periodic=(0.0, 0.001), gate_jitter50=(0.05, 0.01),
                                  dttr_periodic=(0.0, 0.002), dttr_jitter50=(0.0, 0.002))])
    out = {v.prediction: v for v in V.finetune_verdicts(table, SPEC) if v.setting.startswith("cutoff")}
    assert out["fine-tuning: the arms differ (gate_periodic)"].verdict == "fails"
    assert out["fine-tuning: the arms differ (gate_jitter50)"].verdict == "holds"
    assert out["fine-tuning: no ttr effect after (dttr_jitter50)"].verdict == "holds"
    periodic = out["fine-tuning: no ttr effect after (dttr_periodic)"]
    assert periodic.verdict == "undecided" and periodic.reason.startswith("not judged: the gate fails (gate_periodic)")


def sensor_faithful_rows(values: dict[str, list[float]], target: float = 2.0, schedule: str = "periodic"
                         ) -> pd.DataFrame:
    """Probe rows of sensor_faithful / causal / ``schedule`` (periodic: the sensitivity check's cell): each rung's
    peak separation per seed."""
    rows = []
    for rung, seeds in values.items():
        for seed, value in enumerate(seeds):
            base = {"stage": "probe", "protocol": "sensor_faithful", "world": "causal", "schedule": schedule,
                    "seed": seed, "key": f"sf-{schedule}-{rung}-{seed}", "rung": rung}
            rows += [{**base, "metric": "peak_separation", "value": value},
                     {**base, "metric": "target_separation", "value": target}]
    return pd.DataFrame(rows)


@pytest.mark.parametrize("values, verdict, rung", [
    ({"A-ZOH": [1.95, 2.0, 2.05], "F-blind": [1.9, 2.0, 2.1], "F": [1.98, 2.0, 2.02]}, "holds", "F-blind"),
    # the paper's F sensor-faithful at 84 % of the target (16 % off) clears the 30 % bound
    ({"A-ZOH": [1.95, 2.0, 2.05], "F-blind": [1.9, 2.0, 2.1], "F": [1.60, 1.68, 1.76]}, "holds", "F"),
    ({"A-ZOH": [0.3, 0.35, 0.4], "F-blind": [1.9, 2.0, 2.1], "F": [1.98, 2.0, 2.02]}, "fails", "A-ZOH"),   # under
    ({"A-ZOH": [1.95, 2.0, 2.05], "F-blind": [1.9, 2.0, 2.1], "F": [3.0, 3.05, 3.1]}, "fails", "F"),       # over
    ({"A-ZOH": [1.95, 2.0, 2.05], "F-blind": [1.0, 2.0, 3.0], "F": [1.98, 2.0, 2.02]}, "undecided", "F-blind"),
])
def test_act3_sensitivity_check_gates_the_other_rows(values, verdict, rung) -> None:
    """Target 2, act3_check_frac 0.3: every rung's error (peak - target) by TOST within +-0.6 (two-sided: an
    overshoot fails as an undershoot does); the row shows the deciding rung (a failing one, else the largest TOST p)
    with that rung's p (statsmodels' ttost_paired); a check that is not "holds" leaves every other Act 3 row
    undecided, its own verdict kept in the reason. The check's cell is sensor_faithful / causal / periodic, not P4's
    (jitter50)."""
    rows = pd.concat([probe_rows({("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55]}), sensor_faithful_rows(values)])
    table, _ = act3_probe_table(rows)
    out = V.act3_verdicts(table, rows, SPEC)
    check, p1 = out[0], next(v for v in out if v.prediction.startswith("Act 3 P1"))
    assert check.prediction == V.SENSITIVITY and check.verdict == verdict, check.reason
    assert check.bound == pytest.approx(0.6) and check.setting == f"sensor_faithful / causal / periodic (rung {rung})"
    x = np.asarray(values[rung])
    assert check.estimate == pytest.approx(x.mean() - 2.0) and check.n == 3
    assert check.p_bound == pytest.approx(ttost_paired(x, np.full(3, 2.0), -0.6, 0.6)[0])
    if verdict == "fails":
        assert ("overshoots" if x.mean() > 2.0 else "undershoots") in check.reason
    if verdict == "holds":
        assert p1.verdict == "holds" and p1.reason == "interval above 0"
    else:
        assert p1.verdict == "undecided" and p1.reason.startswith(f"not judged: the sensitivity check {'fails' if verdict == 'fails' else 'is undecided'}")
        assert "the data alone: holds, interval above 0" in p1.reason
        assert all(v.verdict in ("undecided", "not run") for v in out[1:])
    # the probe table shows each rung's error against the true separation (overshoot visible as > 0)
    row = table[(table["protocol"] == "sensor_faithful") & (table["schedule"] == "periodic")].iloc[0]
    assert row[f"{rung} err"] == pytest.approx(x.mean() - 2.0)


def test_a_one_sided_decision_names_the_limit_it_decided_on() -> None:
    """not_positive at alpha 0.05 decides on the one-sided 95 % upper limit (the two-sided 90 % one), which can
    lie below the bound while the printed 95 % interval's high does not."""
    d = iv([-0.008, 0.002, 0.012, -0.003, 0.007])      # mean 0.002, sd 0.0079, n 5
    verdict, _, reason = V.not_positive(d, 0.01, 0.05)
    upper = at_confidence(d, 0.90).high
    assert d.low < 0 and d.high > 0.01 > upper            # 95 %: -0.0078..0.0118; one-sided 95 % upper 0.0095
    assert verdict == "holds" and f"one-sided 95 % upper limit {upper:.4g}" in reason


def latched_rows(deltas: dict[str, list[float]]) -> pd.DataFrame:
    """The latched control's Act 1 evaluate rows (world latched, HalfCheetah, jitter50): per protocol and seed A-ZOH
    0.5, F-blind 0.6, F = 0.6 + delta."""
    rows = []
    for protocol, ds in deltas.items():
        for seed, d in enumerate(ds):
            for rung, value in (("A-ZOH", 0.5), ("F-blind", 0.6), ("F", 0.6 + d)):
                rows.append({"stage": "evaluate", "protocol": protocol, "env": "HalfCheetah-v4", "world": "latched",
                             "schedule": "jitter50", "seed": seed, "rung": rung, "metric": "zoh_skill",
                             "tier": "slow", "horizon": 50, "value": value})
    return pd.DataFrame(rows)


def test_the_reading_line_claims_a_validated_null_only_where_the_study_check_holds() -> None:
    from analysis.act1_control import latched_table
    from analysis.registry import verdict_reading, verdict_view

    ordinary = act1_rows({"cutoff": 0.0, "sensor_faithful": 0.0})
    probe = probe_rows({("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55]})

    def reading(control: dict[str, list[float]] | None) -> tuple[str, pd.DataFrame]:
        rows = pd.concat([ordinary, latched_rows(control)]) if control else ordinary
        tables = {"act1_prediction": prediction_table(rows)[0], "act3_probe": act3_probe_table(probe)[0]}
        if control:
            tables["act1_latched"] = latched_table(rows)[0]
        table = V.verdicts_table(tables, {"act1": rows, "act3": probe}, SPEC)
        return verdict_reading(table), table

    seen = {"cutoff": [0.1, 0.12, 0.11], "sensor_faithful": [0.1, 0.12, 0.11]}
    text, table = reading(seen)          # the control sees ttr under both protocols: Act 1's nulls validated
    assert "validated nulls" in text and "Act 1: no ttr effect (pooled) (cutoff / pooled)" in text
    assert "Act 1's instrument check holds for cutoff / HalfCheetah-v4 latched / pooled" in text
    assert "Act 3's toy positive control detected the predicted effect (P1 holds: Δ(ttr) 0.55" in text
    assert "validates no other study's null" in text
    blind = {"cutoff": [0.001, -0.002, 0.0005], "sensor_faithful": [0.1, 0.12, 0.11]}
    text, _ = reading(blind)             # no effect under cutoff: cutoff's nulls not validated, sensor_faithful's are
    assert "(cutoff / pooled)" not in text.split("Act 1's instrument")[0]
    assert "(sensor_faithful / pooled)" in text and "does not hold for cutoff / HalfCheetah-v4 latched / pooled: fails" in text
    text, _ = reading(None)              # no control in the plan: no Act 1 null is validated
    assert text.startswith("**Reading** — no \"no ttr effect\" is a validated null here")
    assert "the latched control is not in this plan" in text
    assert verdict_reading(table[table["prediction"].str.startswith("Act 3 P1")]) == ""
    view = verdict_view(table)
    assert "statistic" not in view.columns and "bound_rule" not in view.columns and "low" not in view.columns
    assert {"mde", "n_needed"} <= set(view.columns)        # the report shows both
    p1 = table[table["prediction"].str.startswith("Act 3 P1")].iloc[0]
    shown = view[view["prediction"].str.startswith("Act 3 P1")].iloc[0]
    from analysis.render import format_value
    assert shown["interval"] == f"{format_value(p1['low'])}..{format_value(p1['high'])}" and ".." in shown["interval"]
    assert list(view.columns[view.columns.get_loc("estimate"):][:2]) == ["estimate", "interval"]


def test_the_profile_note_names_differing_budgets() -> None:
    from analysis.report import profile_note

    paper = {"name": "paper", "train": {"epochs": 100}, "seeds": [0, 1, 2]}
    assert profile_note(paper, paper) == ""
    note = profile_note({"name": "smoke", "train": {"epochs": 2}, "seeds": [0, 1, 2]}, paper)
    assert "1 budget and setting fields differ" in note and "say nothing about the method" in note


def test_a_pending_sensitivity_check_holds_the_other_act3_rows() -> None:
    """Reveal / periodic and causal / jitter50 probes in, the causal / periodic ones (which carry the check's
    sensor-faithful cell) planned but not run yet: P2a would hold on its own, but waits for the check; without that
    cell in the plan at all, the rows are judged."""
    rows = probe_rows({("cutoff", "reveal", "periodic"): [0.0, 0.001, -0.001],
                       ("cutoff", "causal", "periodic"): [0.0, 0.01, -0.01],
                       ("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55]})
    table, _ = act3_probe_table(rows)
    pending = pd.DataFrame([{"protocol": "sensor_faithful", "world": "causal", "schedule": "periodic", "rung": r,
                             "seed": s} for r in RUNGS for s in range(3)])
    out = V.act3_verdicts(table, rows, SPEC, pending)
    assert out[0].verdict == "not run"
    p2a = next(v for v in out if v.prediction.startswith("Act 3 P2a") and "periodic" in v.setting)
    assert p2a.verdict == "undecided" and p2a.reason.startswith("not judged: the sensitivity check has no result yet")
    assert "the data alone: holds" in p2a.reason
    alone = next(v for v in V.act3_verdicts(table, rows, SPEC)
                 if v.prediction.startswith("Act 3 P2a") and "periodic" in v.setting)
    assert alone.verdict == "holds"