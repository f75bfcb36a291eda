"""`asyncwm report`: tables and report.md from the store (analysis does the statistics)."""

from __future__ import annotations

import pandas as pd

from analysis.act3 import act3_probe_table
from analysis.render import write_table
from analysis.report import table_section, write_report
from orchestrator.grid import Job
from store.layout import Layout
from store.results import read_results

ACT3_CAPTION = ("Act 3 paired-world probe: peak separation of the predicted velocity trajectories of worlds A "
                "and B (rung means over seeds), the true target, and delta = F - F-blind paired by seed with its "
                "95% t half-width.")


def planned_cells(jobs: list[Job], study: str, stage: str) -> pd.DataFrame:
    return pd.DataFrame([j.cell for j in jobs if j.study == study and j.stage == stage])


def write_reports(layout: Layout, jobs: list[Job]) -> dict:
    """Writes every table whose study is planned; returns {table name: (table, missing)}."""
    tables_dir = layout.report_dir / "tables"
    sections, out = [], {}
    studies = {j.study for j in jobs}
    if "act3" in studies:
        df = read_results(layout, study="act3", stage="probe")
        table, missing = act3_probe_table(df, planned_cells(jobs, "act3", "probe"))
        write_table(table, tables_dir, "act3_probe", ACT3_CAPTION)
        sections.append(table_section("Act 3 — refresh-gated positive control (paired-world probe)", table, missing,
                                      ACT3_CAPTION))
        out["act3_probe"] = (table, missing)
    paths = write_report(layout.report_dir, sections)
    out["paths"] = paths
    return out
