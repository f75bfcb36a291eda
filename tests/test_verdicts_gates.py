"""Each study's instrument check on hand-built tables: non-superiority holding and failing, the planner check, the
Act 1 latched control (holds / fails / absent) and its rows kept out of every other Act 1 table, the fine-tuning
gate's bound, and at smoke-like data (models that see nothing) no "no effect" row of Act 1, Act 2 or fine-tuning
holds."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from statsmodels.stats.weightstats import ttost_paired

from analysis import verdicts as V
from analysis.act1 import dose_response_table, horizon_table, prediction_table
from analysis.act1_control import instrument_table, latched_table
from analysis.act2 import control_table
from analysis.rules import non_superior
from analysis.stats import p_less, paired_t_interval
from jobs.config import VerdictSpec

SPEC = VerdictSpec(alpha=0.05, act3_bound_frac=0.10, act1_bound=0.01, act2_bound_frac=0.10, act2_planner_frac=0.5,
                   act3_check_frac=0.30, finetune_gate_bound=0.002)
ENVS = ("Ant-v4", "HalfCheetah-v4", "Walker2d-v4")


def iv(diffs):
    d = np.asarray(diffs, dtype=float)
    return paired_t_interval(d, np.zeros_like(d))


def test_non_superiority_holds_fails_and_is_undecided() -> None:
    """Bound 1: deltas near 0 (one-sided 95 % upper limit < 1) hold, p the one-sided t against +1 (statsmodels'
    TOST's upper test); a small advantage inside the bound holds and says so; deltas 3 +- 0.1 (interval entirely
    above 1) fail; a wide spread reaching past 1 is undecided. Absence of significance is no longer support."""
    ok = [0.1, -0.1, 0.05, 0.0]
    verdict, p, _ = non_superior(iv(ok), 1.0, 0.05)
    assert verdict == "holds" and p == pytest.approx(p_less(iv(ok), 1.0))
    assert p == pytest.approx(ttost_paired(np.array(ok), np.zeros(4), -100.0, 1.0)[2][1])
    verdict, _, reason = non_superior(iv([0.3, 0.35, 0.32, 0.31]), 1.0, 0.05)
    assert verdict == "holds" and "a small advantage inside the bound" in reason
    assert non_superior(iv([3.0, 3.1, 2.9, 3.05]), 1.0, 0.05)[0] == "fails"
    assert non_superior(iv([2.0, -1.5, 0.5, 1.0]), 1.0, 0.05)[0] == "undecided"   # interval contains 0: not support


def act2_rows(deltas: dict[str, list[float]], fblind: float, refs: dict[str, float], step: float = 1.0):
    """Act 2 control rows (both schedules): F-blind ``fblind`` + ``step`` x seed, F = F-blind + delta; the
    references."""
    rows = []
    for env, ds in deltas.items():
        for seed, d in enumerate(ds):
            for rung, value in (("A-ZOH", fblind - 1), ("F-blind", fblind + step * seed),
                                 ("F", fblind + step * seed + d)):
                for schedule in ("periodic", "jitter50"):
                    rows.append({"stage": "control", "env": env, "schedule": schedule, "rung": rung,
                                 "eval_seed": seed, "metric": "return", "value": value})
    ref = pd.DataFrame([{"stage": "reference_control", "env": env, "eval_seed": 0, "metric": "return",
                         "value": refs[env]} for env in deltas])
    return pd.DataFrame(rows), ref


def test_the_planner_check_gates_every_act2_row_of_its_env() -> None:
    """Ant's planner reaches 11 / 15 = 0.73 of its reference, one-sided lower limit 0.62 >= 0.5 (judged); Walker2d's
    11 / 100 = 0.11, its upper limit below 0.5 (too weak): its cells and every pooled row are undecided, the share
    and the data's own verdict in the reason. At reference 20 Ant's shares 0.5..0.6 (mean 0.55 >= 0.5) are not
    shown above 0.5 at 3 evaluation seeds: undecided, and its rows with it."""
    deltas = {"Ant-v4": [0.01, -0.01, 0.0], "Walker2d-v4": [0.05, -0.05, 0.0]}
    rows = act2_rows(deltas, 10.0, {"Ant-v4": 15.0, "Walker2d-v4": 100.0})
    table, _ = control_table(*rows)
    out = {(v.prediction, v.setting.split(" (")[0]): v for v in V.act2_verdicts(table, SPEC, rows=rows[0])}
    assert out[(V.PLANNER, "Ant-v4 / every schedule")].verdict == "holds"
    weak = out[(V.PLANNER, "Walker2d-v4 / every schedule")]
    assert weak.verdict == "fails" and weak.estimate == pytest.approx(0.11) and "0.11" in weak.reason
    assert weak.reason.startswith("planner too weak")
    assert out[(V.CELL, "Ant-v4 / periodic")].verdict == "holds"
    cell = out[(V.CELL, "Walker2d-v4 / periodic")]
    assert cell.verdict == "undecided" and cell.reason.startswith("not judged: planner too weak")
    assert "the data alone: holds" in cell.reason and cell.estimate == pytest.approx(0.0)
    assert out[(V.POOLED_ROW, "pooled / periodic")].verdict == "undecided"
    assert out[(V.EVERY, "every")].verdict == "undecided"
    check = out[(V.PLANNER, "Ant-v4 / every schedule")]
    shares = np.array([10.0, 11.0, 12.0]) / 15.0 + np.array([0.01, -0.01, 0.0]) / 15.0   # the deciding one: F
    assert check.low < check.estimate and check.n == 3 and check.p_bound < 0.05
    rows = act2_rows(deltas, 10.0, {"Ant-v4": 20.0, "Walker2d-v4": 100.0})
    table, _ = control_table(*rows)
    ant = next(v for v in V.act2_verdicts(table, SPEC, rows=rows[0]) if v.prediction == V.PLANNER)
    assert ant.verdict == "undecided" and ant.estimate >= 0.5 and "not shown to control" in ant.reason
    assert ant.p_bound == pytest.approx(stats.ttest_1samp(shares * 15.0 / 20.0, 0.5, alternative="greater").pvalue,
                                        abs=0.02)
    # a reference return that is not positive: no share can be stated, so no judgement
    rows = act2_rows({"Ant-v4": [0.0, 0.01, -0.01]}, -50.0, {"Ant-v4": -10.0})
    table, _ = control_table(*rows)
    check = next(v for v in V.act2_verdicts(table, SPEC, rows=rows[0]) if v.prediction == V.PLANNER)
    assert check.verdict == "undecided" and "not positive" in check.reason


def act1_rows(noise: float, effect: float = 0.0, seed: int = 0, world: str | None = None,
              envs=ENVS, schedules=("periodic", "jitter10", "jitter50")) -> pd.DataFrame:
    """Act 1 evaluate rows (both protocols): A-ZOH 0.5, F-blind 0.6, F = 0.6 + effect + N(0, noise)."""
    rng, rows = np.random.default_rng(seed), []
    for protocol in ("cutoff", "sensor_faithful"):
        for env in envs:
            for schedule in schedules:
                for s in range(3):
                    d = effect + rng.normal(0.0, noise)
                    for rung, value in (("A-ZOH", 0.5), ("F-blind", 0.6), ("F", 0.6 + d)):
                        rows.append({"stage": "evaluate", "protocol": protocol, "env": env, "world": world,
                                     "schedule": schedule, "seed": s, "rung": rung, "metric": "zoh_skill",
                                     "tier": "slow", "horizon": 50, "value": value})
    return pd.DataFrame(rows)


def latched(effect: float, noise: float = 0.005, seed: int = 1) -> pd.DataFrame:
    return act1_rows(noise, effect, seed, world="latched", envs=("HalfCheetah-v4",), schedules=("jitter50",))


def act1_table(rows: pd.DataFrame) -> pd.DataFrame:
    tables = {"act1_prediction": prediction_table(rows)[0], "act1_latched": latched_table(rows)[0]}
    if latched_table(rows)[0].empty:
        del tables["act1_latched"]
    return V.verdicts_table(tables, {"act1": rows}, SPEC)


@pytest.mark.parametrize("control, want", [(0.1, "holds"), (0.0, "fails"), (None, "not run")])
def test_act1_nulls_are_judged_only_where_the_latched_control_holds(control, want) -> None:
    """Ordinary cells with no ttr effect (noise 0.001: the pooled TOST within 0.01 holds on the data alone). The
    latched control sees ttr (+0.1, interval above 0): Act 1's nulls hold; it sees nothing (equivalent to 0:
    fails) or is not in the plan: they are undecided, their estimate kept and the data's own verdict in the
    reason."""
    rows = act1_rows(0.001)
    if control is not None:
        rows = pd.concat([rows, latched(control)], ignore_index=True)
    table = act1_table(rows)
    checks = table[table["prediction"] == V.CONTROL]
    assert list(checks["verdict"]) == [want, want]
    nulls = table[table["prediction"].str.startswith(("Act 1: no ttr", "Act 1: no dose"))]
    alone = pd.DataFrame([V.asdict(v) for v in V.act1_verdicts(prediction_table(rows)[0], rows, SPEC)])
    assert set(alone["verdict"]) == {"holds"}
    assert list(nulls["estimate"]) == pytest.approx(list(alone["estimate"]))    # latched rows not in them
    if want == "holds":
        assert set(nulls["verdict"]) == {"holds"}
    else:
        assert set(nulls["verdict"]) == {"undecided"}
        assert all(r.startswith("not judged:") and "the data alone: holds" in r for r in nulls["reason"])
        if control is None:
            assert all("the latched control is not in this plan" in r for r in nulls["reason"])
        else:
            assert all("Act 1's instrument check (the latched control) fails" in r for r in nulls["reason"])


def test_the_control_is_judged_per_protocol() -> None:
    """The control sees ttr under cutoff only: cutoff's nulls are judged, sensor_faithful's are not."""
    ctl = latched(0.1)
    ctl.loc[(ctl["protocol"] == "sensor_faithful") & (ctl["rung"] == "F"), "value"] = 0.6
    table = act1_table(pd.concat([act1_rows(0.001), ctl], ignore_index=True))
    nulls = table[table["prediction"].str.startswith("Act 1: no")].set_index(["prediction", "setting"])["verdict"]
    assert nulls.xs("cutoff / pooled", level="setting").item() == "holds"
    assert nulls.xs("sensor_faithful / pooled", level="setting").item() == "undecided"


def test_latched_rows_are_in_no_other_act1_table() -> None:
    """A latched control with a huge effect and planned cells of its own: the prediction, dose-response and horizon
    tables (and their missing lists) equal those without it; the control's own table holds it, pooled per
    protocol, and lists its planned-but-missing cells."""
    plain = act1_rows(0.01)
    horizons = pd.concat([plain.assign(horizon=h) for h in (5, 15, 50)], ignore_index=True)
    ctl = latched(0.5)
    ctl_h = pd.concat([ctl.assign(horizon=h) for h in (5, 15, 50)], ignore_index=True)
    cells = plain[["env", "world", "schedule", "rung", "seed"]].drop_duplicates()
    ctl_cells = pd.concat([ctl[["env", "world", "schedule", "rung", "seed"]].drop_duplicates(),
                           pd.DataFrame([{"env": "HalfCheetah-v4", "world": "latched", "schedule": "jitter50",
                                          "rung": "F", "seed": 3}])], ignore_index=True)
    both, both_cells = pd.concat([horizons, ctl_h], ignore_index=True), pd.concat([cells, ctl_cells])
    for build in (prediction_table, dose_response_table, horizon_table):
        with_ctl, without = build(both, both_cells), build(horizons, cells)
        pd.testing.assert_frame_equal(with_ctl[0], without[0])
        assert len(with_ctl[1]) == len(without[1]) == 0
    table, missing = latched_table(both, both_cells)
    pooled = table[table["env"] == "pooled"].set_index("protocol")
    assert pooled.loc["cutoff", "delta"] == pytest.approx(0.5, abs=0.02) and pooled.loc["cutoff", "n"] == 3
    assert len(missing) == 2 and set(missing["seed"]) == {3}             # seed 3's F, both protocols
    assert latched_table(horizons, cells)[0].empty                      # not planned: no table rows


def test_the_instrument_table_prints_every_envs_rung_skills_and_sac_return() -> None:
    rows = pd.concat([act1_rows(0.01), latched(0.1)], ignore_index=True)
    policy = pd.DataFrame([{"stage": "train_policy", "env": e, "metric": "final_eval_return", "value": r}
                           for e, r in zip(ENVS, (900.0, 2500.0, 1100.0), strict=True)])
    table, _ = instrument_table(rows, policy)
    assert len(table) == 2 * 3 + 2                       # (env, protocol) and the control's two protocols
    ant = table[(table["env"] == "Ant-v4") & (table["protocol"] == "cutoff")].iloc[0]
    assert ant["sac_return"] == 900.0 and ant["A-ZOH"] == pytest.approx(0.5) and ant["F-blind"] == pytest.approx(0.6)
    assert ant["n"] == 9                                 # 3 schedules x 3 seeds
    ctl = table[table["world"] == "latched"]
    assert set(ctl["sac_return"]) == {2500.0} and ctl["delta"].to_numpy() == pytest.approx([0.1, 0.1], abs=0.01)


def ft_row(protocol: str, gate: tuple[float, float], after: tuple[float, float]) -> dict:
    row = {"metric": "zoh_skill", "protocol": protocol, "arm": "aligned", "env": "pooled"}
    for name, (value, hw) in (("gate", gate), ("dttr_after", after)):
        row.update({name: value, f"{name}_half_width": hw, f"{name}_n": 18})
    return row


def test_the_gate_bound_is_below_the_papers_gate_effect() -> None:
    """A gate of the paper's size (+0.004, interval -0.001..0.009) was "equivalent to 0" (fails) under the old
    +-0.01 bound; under finetune_gate_bound 0.002 it is undecided, and a gate of 0 +- 0.0005 still fails; a gate
    whose interval excludes 0 holds (two-sided: differs from 0)."""
    table = pd.DataFrame([ft_row("cutoff", (0.004, 0.005), (0.0, 0.002))])
    old = VerdictSpec(**{**SPEC.model_dump(), "finetune_gate_bound": 0.01})
    for spec, want in ((old, "fails"), (SPEC, "undecided")):
        gate = next(v for v in V.finetune_verdicts(table, spec) if v.prediction.startswith("fine-tuning: the arms"))
        assert gate.verdict == want and gate.bound == spec.finetune_gate_bound
    table = pd.DataFrame([ft_row("cutoff", (0.0, 0.0005), (0.0, 0.002)),
                          ft_row("sensor_faithful", (0.004, 0.002), (0.0, 0.002))])
    gates = {v.setting: v.verdict for v in V.finetune_verdicts(table, SPEC) if v.prediction.startswith("fine-tuning: the arms")}
    assert gates == {"cutoff / aligned / pooled": "fails", "sensor_faithful / aligned / pooled": "holds"}


def test_finetunings_null_needs_its_gate_and_act1s_check() -> None:
    """Gate holds and "after" equivalent: holds only where Act 1's check of that protocol holds."""
    table = pd.DataFrame([ft_row("cutoff", (0.004, 0.002), (0.0, 0.002)),
                          ft_row("sensor_faithful", (0.004, 0.002), (0.0, 0.002))])
    rows = pd.concat([act1_rows(0.001), latched(0.1)], ignore_index=True)
    ctl = latched_table(rows)[0]
    ctl.loc[ctl["protocol"] == "sensor_faithful", ["delta", "half_width"]] = [0.0, 0.0005]   # sees nothing there
    out = V.verdicts_table({"act1_prediction": prediction_table(rows)[0], "act1_latched": ctl, "finetune": table},
                           {"act1": rows}, SPEC)
    after = out[out["prediction"].str.startswith("fine-tuning: no ttr")].set_index("setting")
    assert after.loc["cutoff / aligned / pooled", "verdict"] == "holds"
    sf = after.loc["sensor_faithful / aligned / pooled"]
    assert sf["verdict"] == "undecided" and "instrument check (the latched control) fails" in sf["reason"]


NULLS = ("Act 1: no", "Act 2: ttr does not help", "Act 2: no", "fine-tuning: no ttr")


@pytest.mark.parametrize("seed, fblind", [(0, 3.0), (1, 3.0), (2, 6.0), (3, 6.0)])
def test_at_smoke_like_data_no_null_of_act1_act2_or_finetuning_holds(seed: int, fblind: float) -> None:
    """Models that can see nothing: every rung alike up to noise (so the ordinary Act 1 cells' equivalence would
    hold on the data alone), a latched control without an effect, learned planners far below the reference, and
    fine-tuning arms that differ from teacher forcing (the gate holds) with "after" equivalent to 0. No "no effect"
    row of Act 1, Act 2 or fine-tuning holds: each study's instrument check fails. Act 2's planners either far
    below the reference (``fblind`` 3 of 1000) or, as in the real smoke run (Ant: 0.99 of the reference), near it
    (6 and 8 of 7: the CEM searches residuals around the SAC policy) at 2 evaluation seeds with that spread,
    which shows no share above 0.5."""
    rng = np.random.default_rng(seed)
    rows = pd.concat([act1_rows(0.001, seed=seed), latched(0.0, 0.001, seed + 10)], ignore_index=True)
    n_eval = 3 if fblind < 5 else 2
    deltas = {e: list(rng.normal(0.0, 0.05 if fblind > 5 else 0.5, size=n_eval)) for e in ENVS}
    a2rows = act2_rows(deltas, fblind, dict.fromkeys(ENVS, 1000.0 if fblind < 5 else 7.0), 1.0 if fblind < 5 else 2.0)
    act2, _ = control_table(*a2rows)
    ft = pd.DataFrame([ft_row(p, (0.01, 0.003), (0.0, 0.001)) for p in ("cutoff", "sensor_faithful")])
    tables = {"act1_prediction": prediction_table(rows)[0], "act1_latched": latched_table(rows)[0],
              "act2_control": act2, "finetune": ft}
    out = V.verdicts_table(tables, {"act1": rows, "act2": a2rows[0]}, SPEC)
    nulls = out[out["prediction"].str.startswith(NULLS)]
    assert len(nulls) >= 2 * 2 + 3 * 2 + 1 + 2 + 2 and "holds" not in set(nulls["verdict"])
    assert set(out.loc[out["prediction"] == V.CONTROL, "verdict"]) == {"fails"}
    assert set(out.loc[out["prediction"] == V.PLANNER, "verdict"]) == ({"fails"} if fblind < 5 else {"undecided"})
    # the data alone would have called several of them "no effect"
    alone = [*V.act1_verdicts(tables["act1_prediction"], rows, SPEC), *V.finetune_verdicts(ft, SPEC)]
    assert any(v.verdict == "holds" and v.prediction.startswith(NULLS) for v in alone)


def test_the_report_writes_the_control_table_only_where_it_is_planned_and_judges_act1_by_it(tmp_path) -> None:
    """Through the registry: with latched rows the report writes tables/act1_latched.csv and the SAC returns in
    act1_instrument, and Act 1's nulls hold where the control does; without them, no control table (its section
    would be empty) and the nulls are undecided, the control "not run"."""
    from analysis.registry import REPORTS, StageResults, write_study_reports

    study = next(s for s in REPORTS if s.study == "act1")
    policy = pd.DataFrame([{"stage": "train_policy", "env": e, "metric": "final_eval_return", "value": 1000.0 + i}
                           for i, e in enumerate(ENVS)])
    for with_control in (True, False):
        rows = act1_rows(0.001)
        if with_control:
            rows = pd.concat([rows, latched(0.1)], ignore_index=True)
        cells = rows[["env", "world", "schedule", "rung", "seed"]].drop_duplicates()
        out_dir = tmp_path / str(with_control)
        out = write_study_reports(out_dir, [study], {("act1", "evaluate"): StageResults(rows, cells),
                                                     ("act1", "train_policy"): StageResults(policy, policy[["env"]])},
                                  bounds=SPEC)
        verdicts = out["verdicts"][0].set_index(["prediction", "setting"])["verdict"]
        assert (out_dir / "tables" / "act1_latched.csv").is_file() == with_control
        assert set(out["act1_instrument"][0]["sac_return"]) == {1000.0, 1001.0, 1002.0}
        nulls = verdicts[verdicts.index.get_level_values(0).str.startswith("Act 1: no")]
        assert set(nulls) == ({"holds"} if with_control else {"undecided"})
        assert set(verdicts.loc[V.CONTROL]) == ({"holds"} if with_control else {"not run"})
        csv = pd.read_csv(out_dir / "tables" / "verdicts.csv")
        assert {"mde", "n_needed"} <= set(csv.columns) and csv["mde"].notna().sum() >= 4


def test_a_planned_control_without_results_leaves_act1_waiting() -> None:
    """The control's cells planned, none run yet: its table lists them missing, its verdict is "not run" (no
    complete pair) and Act 1's nulls say the check has no result yet (not that it is absent from the plan)."""
    rows = act1_rows(0.001)
    planned = latched(0.1)[["env", "world", "schedule", "rung", "seed"]].drop_duplicates()
    table, missing = latched_table(rows, planned)
    assert len(missing) == 2 * 9 and (table["n"] == 0).all()
    out = V.verdicts_table({"act1_prediction": prediction_table(rows)[0], "act1_latched": table}, {"act1": rows},
                           SPEC, {"act1_latched": missing})
    assert set(out.loc[out["prediction"] == V.CONTROL, "verdict"]) == {"not run"}
    nulls = out[out["prediction"].str.startswith("Act 1: no")]
    assert set(nulls["verdict"]) == {"undecided"}
    assert all("(the latched control) has no result yet" in r for r in nulls["reason"])
