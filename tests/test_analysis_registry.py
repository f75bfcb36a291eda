"""The report registry: which studies a plan reports, what they read, and that each reads only what it declares."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from analysis.registry import REPORTS, StageResults, reads_of, reported, write_study_reports
from jobs.names import CELL_FIELDS, STAGES, STUDIES

COLS = ["key", "study", "stage", "env", "world", "schedule", "rung", "seed", "eval_seed", "arm",
        "protocol", "tier", "horizon", "metric", "value"]


def test_registry_names_and_reads() -> None:
    names = [t.name for study in REPORTS for t in study.tables]
    assert names == ["act1_prediction", "act1_dose_response", "act1_horizon", "act1_latched", "act1_instrument",
                     "act2_control", "act3_probe", "finetune"]
    for study in REPORTS:
        assert study.study in STUDIES and study.reads[0][0] == study.study
        assert all(s in STUDIES and stage in STAGES for s, stage in study.reads)


def test_reported_by_first_read() -> None:
    # act2 plans act1 training jobs but no act1 evaluate: no act1 tables
    assert [s.study for s in reported({("act1", "train"), ("act2", "control")})] == ["act2"]
    studies = reported({("finetune", "evaluate"), ("act1", "evaluate"), ("act3", "probe")})
    assert [s.study for s in studies] == ["act1", "act3", "finetune"]
    assert reads_of(studies) == [("act1", "evaluate"), ("act1", "train_policy"), ("act3", "probe"),
                                 ("finetune", "evaluate"),
                                 ("finetune", "finetune")]   # the fine-tuning runs: base-kept counts


def test_each_table_reads_only_its_declared_results(tmp_path: Path) -> None:
    empty = StageResults(pd.DataFrame(columns=COLS), pd.DataFrame(columns=list(CELL_FIELDS)))
    for study in REPORTS:
        inputs = {read: empty for read in study.reads}   # a builder reaching further raises KeyError
        out = write_study_reports(tmp_path / study.study, [study], inputs)
        for table in study.tables:
            # a table with a condition (the latched control: only where it is planned) is not built without it
            built = table.when is None or table.when(inputs)
            assert (tmp_path / study.study / "tables" / f"{table.name}.csv").is_file() == built
            assert out[table.name][0].columns.tolist() if built else table.name not in out
        assert [t.name for t in study.tables if t.when is not None] in ([], ["act1_latched"])
        assert not (tmp_path / study.study / "figures").exists()   # no results, no figures
        assert out["paths"]["md"].is_file()


def test_verdict_tally_counts_per_study_in_table_order():
    import pandas as pd

    from analysis.registry import verdict_tally
    table = pd.DataFrame({"prediction": ["Act 3 P1: a", "Act 3 P2a: b", "Act 3 dose-response: c", "Act 1: d",
                                         "fine-tuning: e", "Act 1: f", "other thing: g"],
                          "verdict": ["holds", "fails", "holds", "not run", "undecided", "undecided", "holds"]})
    assert verdict_tally(table) == ("**Tally** — Act 3: 2 holds, 1 fails · Act 1: 1 undecided, 1 not run · "
                                    "fine-tuning: 1 undecided · other thing: 1 holds.")
    assert verdict_tally(table.iloc[:0]) == ""
