"""`asyncwm report --reference FILE.csv`: a hand-made reference CSV beside act3_probe and act1_prediction, and
clear errors for unknown columns, unknown key values and a table that is not in the report."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from analysis.act1 import prediction_table
from analysis.act3 import act3_probe_table
from analysis.reference import ReferenceError, compare, load_reference
from analysis.registry import REPORTS, StageResults, write_study_reports
from orchestrator.cli import build_parser
from tests.test_verdicts import act1_rows, probe_rows


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture
def tables() -> dict[str, pd.DataFrame]:
    probe = probe_rows({("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55],
                        ("cutoff", "reveal", "jitter50"): [0.0, 0.01, -0.01]})
    act1 = act1_rows({"cutoff": 0.0, "sensor_faithful": 0.0})
    return {"act3_probe": act3_probe_table(probe)[0], "act1_prediction": prediction_table(act1)[0]}


def test_act3_side_by_side(tmp_path: Path, tables) -> None:
    ref = load_reference(write(tmp_path / "paper.csv",
                               "protocol,world,schedule,F,target,delta,half_width\n"
                               "cutoff,causal,jitter50,1.0,4.0,-0.2,0.1\n"
                               "cutoff,reveal,jitter50,0.05,0,0.0,0.02\n"
                               "sensor_faithful,causal,jitter50,1.0,4.0,0.1,0.1\n"))
    comp = compare(ref, tables)
    assert comp.table == "act3_probe"
    out = comp.frame.set_index(["protocol", "world", "schedule"])
    row = out.loc[("cutoff", "causal", "jitter50")]
    ours = tables["act3_probe"].set_index(["protocol", "world", "schedule"]).loc[("cutoff", "causal", "jitter50")]
    assert row["F"] == pytest.approx(ours["F"]) and row["F_ref"] == 1.0
    assert row["F_diff"] == pytest.approx(ours["F"] - 1.0)
    assert row["delta_sign_agrees"] == "no"                 # ours +0.55, theirs -0.2
    assert row["delta_overlap"] == "no"
    assert row["F_frac"] == pytest.approx(ours["F"] / 2.0)  # our target 2, theirs 4
    assert row["F_ref_frac"] == pytest.approx(0.25)
    assert out.loc[("cutoff", "reveal", "jitter50"), "delta_sign_agrees"] == ""   # reference 0: no sign
    assert out.loc[("sensor_faithful", "causal", "jitter50"), "in_report"] == "no"


def test_act1_side_by_side(tmp_path: Path, tables) -> None:
    ref = load_reference(write(tmp_path / "pub.csv", "protocol,env,schedule,delta,half_width\n"
                                                     "cutoff,pooled,pooled,-0.0044,0.0011\n"
                                                     "cutoff,Ant-v4,periodic,0.0,0.01\n"))
    comp = compare(ref, tables)
    assert comp.table == "act1_prediction"
    pooled = comp.frame.iloc[0]
    assert pooled["delta_ref"] == -0.0044 and pooled["delta_overlap"] in ("yes", "no")
    assert "delta_frac" not in comp.frame.columns           # act1 has no target


@pytest.mark.parametrize("text, message", [
    ("protocol,world,schedule,F,peak_sep\ncutoff,causal,jitter50,0.9,1\n", "unknown columns ['peak_sep']"),
    ("protocol,world,schedule,F\ncutoff,causal,jitter30,0.9\n", "unknown schedule values ['jitter30']"),
    ("protocol,world,schedule,F\ncutoff,causal,jitter50,x\n", "not numbers"),
    ("protocol,world,schedule,F\ncutoff,causal,jitter50,1\ncutoff,causal,jitter50,2\n", "repeated rows"),
    ("protocol,world,schedule,F,F\ncutoff,causal,jitter50,1,2\n", "repeated columns ['F']"),
    ("env,schedule,delta\nAnt-v4,periodic,0.1\n", "act2_control, which is not in this report"),
    ("what,ever\n1,2\n", "key columns of no report table"),
    # one field too many: pandas would take the first as an index and shift every value by one
    ("protocol,world,schedule,F\ncutoff,causal,jitter50,1,5\n", "line 2 has 5 fields, the header 4"),
    ("protocol,world,schedule,F\n", "no rows under the header"),
    ("protocol,world,schedule,F\ncutoff,pooled,jitter50,1\n", "unknown world values ['pooled']"),
])
def test_bad_reference_names_the_problem(tmp_path: Path, tables, text: str, message: str) -> None:
    with pytest.raises(ReferenceError, match=message.replace("[", r"\[").replace("]", r"\]")):
        compare(load_reference(write(tmp_path / "bad.csv", text)), tables)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ReferenceError, match="cannot read"):
        load_reference(tmp_path / "absent.csv")


def test_report_shows_reference_and_cli_flag(tmp_path: Path) -> None:
    probe = probe_rows({("cutoff", "causal", "jitter50"): [0.5, 0.6, 0.55]})
    study = next(s for s in REPORTS if s.study == "act3")
    inputs = {study.reads[0]: StageResults(probe, pd.DataFrame(columns=["world", "schedule", "rung", "seed"]))}
    ref = write(tmp_path / "paper.csv", "protocol,world,schedule,delta,half_width\ncutoff,causal,jitter50,0.5,0.1\n")
    write_study_reports(tmp_path / "r", [study], inputs, references=[ref])
    md = (tmp_path / "r" / "report.md").read_text()
    assert "## Reference — paper.csv vs act3\\_probe" in md or "## Reference — paper.csv vs act3_probe" in md
    assert (tmp_path / "r" / "tables" / "act3_probe_vs_paper.csv").is_file()
    kept = write(tmp_path / "r" / "tables" / "published.csv", ref.read_text())   # a reference kept in tables/
    write_study_reports(tmp_path / "r", [study], inputs, references=[kept])
    assert kept.is_file() and (tmp_path / "r" / "tables" / "act3_probe_vs_published.csv").is_file()
    write_study_reports(tmp_path / "r", [study], inputs)             # the next report without --reference
    assert not any((tmp_path / "r" / "tables").glob("*_vs_*")) and (tmp_path / "r" / "tables" / "act3_probe.csv").is_file()
    assert kept.is_file()                                            # not a name the report writes: the user's
    bad = write(tmp_path / "bad.csv", "protocol,world,schedule,nope\ncutoff,causal,jitter50,1\n")
    with pytest.raises(ReferenceError, match="nope"):
        write_study_reports(tmp_path / "r2", [study], inputs, references=[bad])
    assert not (tmp_path / "r2" / "report.md").exists()
    args = build_parser().parse_args(["report", "--reference", "a.csv", "--reference", "b.csv"])
    assert args.reference == ["a.csv", "b.csv"]


def test_numbers_as_keys_text_columns_and_the_summary(tmp_path: Path, tables) -> None:
    """A horizon written 50.0 is horizon 50; the allowed values are listed in numeric order without `pooled`
    where the table has no pooled rows; a text column of the table (finetune's gate_flag) is named, not
    compared, so the report's own CSV can be given back as a reference."""
    from analysis.act1 import horizon_table
    from tests.test_verdicts import act1_rows

    rows = act1_rows({"cutoff": 0.0, "sensor_faithful": 0.0})
    horizon = horizon_table(pd.concat([rows.assign(horizon=h) for h in (50, 5, 15)]))[0]
    ours = {**tables, "act1_horizon": horizon}
    first = horizon[(horizon["protocol"] == "cutoff") & (horizon["schedule"] == "periodic")].iloc[0]
    k = int(first["horizon"])
    ref = load_reference(write(tmp_path / "h.csv", f"protocol,schedule,horizon,delta\ncutoff,periodic,{k}.0,0.5\n"))
    comp = compare(ref, ours)
    assert comp.frame.loc[0, "in_report"] == "yes" and comp.frame.loc[0, "horizon"] == str(k)
    assert comp.frame.loc[0, "delta"] == pytest.approx(first["delta"])
    with pytest.raises(ReferenceError) as bad:
        compare(load_reference(write(tmp_path / "b.csv", "protocol,schedule,horizon,delta\ncutoff,periodic,7,1\n")),
                ours)
    allowed = str(bad.value).split("allowed: ")[1].split(", ")
    numbers = [a for a in allowed if a.lstrip("-").isdigit()]
    assert "pooled" not in allowed and numbers == ["5", "15", "50"]
    table = ours["act3_probe"].assign(note=lambda t: ["x"] * len(t))
    written = write(tmp_path / "own.csv", table.to_csv(index=False))
    comp = compare(load_reference(written), {**ours, "act3_probe": table})
    assert comp.ignored == ("note",) and "note" not in comp.frame.columns
    assert (comp.frame["F_diff"].abs() < 1e-12).all()                 # our own table against itself
    assert comp.summary() == (f"reference own.csv: {len(table)} rows beside act3_probe ({len(table)} of them in this "
                              "report); text columns not compared: note")


def test_a_reference_of_text_columns_only_compares_nothing_and_says_so(tmp_path: Path, tables) -> None:
    table = tables["act3_probe"].assign(note="x")
    ref = load_reference(write(tmp_path / "t.csv", "protocol,world,schedule,note\ncutoff,causal,jitter50,x\n"))
    with pytest.raises(ReferenceError, match="no value columns for table act3_probe"):
        compare(ref, {**tables, "act3_probe": table})
