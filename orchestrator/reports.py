"""`asyncwm report`: the planned results of every reported study, from the store, through `analysis.registry`."""

from __future__ import annotations

import pandas as pd

from analysis.registry import StageResults, reads_of, reported, write_study_reports
from analysis.report import budget_section
from jobs.config import Profile
from orchestrator.config import load_tree
from store.layout import Layout
from store.results import read_results
from workers.job import Job


def planned_cells(jobs: list[Job], study: str, stage: str) -> pd.DataFrame:
    return pd.DataFrame([j.cell for j in jobs if j.study == study and j.stage == stage])


def planned_results(layout: Layout, jobs: list[Job], study: str, stage: str) -> pd.DataFrame:
    """Committed rows of the planned jobs only: a root may also hold results of older configs."""
    df = read_results(layout, study=study, stage=stage)
    keys = {j.key for j in jobs if j.study == study and j.stage == stage}
    return df[df["key"].isin(keys)] if not df.empty else df


def write_reports(layout: Layout, jobs: list[Job], cfg: Profile | None = None) -> dict:
    """Writes every table of the planned studies and the report; returns {table name: (table, missing), "paths"}."""
    studies = reported({(j.study, j.stage) for j in jobs})
    inputs = {read: StageResults(planned_results(layout, jobs, *read), planned_cells(jobs, *read))
              for read in reads_of(studies)}
    preamble = [budget_section(cfg.model_dump(mode="json"), load_tree("paper"))] if cfg else []
    out = write_study_reports(layout.report_dir, studies, inputs, preamble)
    layout.push_report()   # remote root: the report also lands under <uri>/report/
    return out
