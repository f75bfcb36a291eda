"""`asyncwm report`: the planned results of every reported study, from the store, through `analysis.registry`.

Gathers what the registry's studies read (result rows, planned cells, MLflow step metrics, saved JSON files),
the provenance of the planned jobs, and the budgets; `analysis` turns them into tables, figures and the report.
"""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

from analysis.provenance import JOB_COLUMNS, Provenance, provenance_section
from analysis.registry import Inputs, StageResults, curves_of, reads_of, reported, saved_of, write_study_reports
from analysis.report import budget_section, profile_note
from jobs.config import Profile
from orchestrator.config import config_hash, hash_of, load_tree
from orchestrator.log import get
from orchestrator.selection import describe
from orchestrator.states import job_states
from store.endpoints import tracking_server_down
from store.integrity import saved_files
from store.layout import Layout
from store.manifest import read_runs
from store.results import read_results
from workers.job import Job

_log = get("reports")


def planned_cells(jobs: list[Job], study: str, stage: str) -> pd.DataFrame:
    return pd.DataFrame([j.cell for j in jobs if j.study == study and j.stage == stage])


def _keys(jobs: list[Job], study: str, stage: str) -> set[str]:
    return {j.key for j in jobs if j.study == study and j.stage == stage}


def planned_results(layout: Layout, jobs: list[Job], study: str, stage: str) -> pd.DataFrame:
    """Committed rows of the planned jobs only: a root may also hold results of older configs."""
    df = read_results(layout, study=study, stage=stage)
    return df[df["key"].isin(_keys(jobs, study, stage))] if not df.empty else df


def provenance(layout: Layout, jobs: list[Job], cfg: Profile | None,
               planned: Sequence[tuple[str, list[str], str]] | None = None) -> Provenance:
    """Profile, overrides and runs, committed jobs' provenance and every planned job's state.

    `planned`: the (profile, sets, study) runs the jobs were planned from (`Selection.runs`); the
    overrides and runs shown are theirs. None: every run the manifest records."""
    runs = read_runs(layout)
    if planned is not None:
        shown = [describe(p, list(sets), st) for p, sets, st in planned]
        others = {describe(str(r.get("profile")), list(r.get("sets") or []), str(r.get("study"))) for r in runs} \
            - set(shown)
        overrides = list(dict.fromkeys(s for _, sets, _ in planned for s in sets)) if runs else None
        shown = shown + ([f"({len(others)} other recorded run{'s' * (len(others) > 1)} not in this report)"]
                         if others else [])
    else:
        shown = [describe(str(r.get("profile")), list(r.get("sets") or []), str(r.get("study"))) for r in runs]
        overrides = list(dict.fromkeys(s for r in runs for s in r.get("sets") or [])) if runs else None
    keys = {j.key for j in jobs}
    rows = read_results(layout, columns=JOB_COLUMNS)
    committed = (rows[rows["key"].isin(keys)].drop_duplicates("key") if not rows.empty
                 else pd.DataFrame(columns=JOB_COLUMNS))
    states = job_states(jobs, layout)
    bounds_only = frozenset()
    if cfg is not None:   # this config with a recorded run's verdict bounds: the same jobs, judged otherwise
        dumped = cfg.model_dump(mode="json")
        bounds_only = frozenset(hash_of({**dumped, "verdicts": r["config"]["verdicts"]}) for r in runs
                                if isinstance(r.get("config"), dict) and "verdicts" in r["config"])
    return Provenance(
        profile=cfg.name if cfg else (runs[-1].get("profile", "?") if runs else "?"),
        config_hash=config_hash(cfg) if cfg else None,
        overrides=overrides,
        runs=shown,
        jobs=committed,
        states=pd.DataFrame([{"study": j.study, "stage": j.stage, "key": j.key, "state": states[j.key]}
                             for j in jobs], columns=["study", "stage", "key", "state"]),
        bounds_only=bounds_only)


def write_reports(layout: Layout, jobs: list[Job], cfg: Profile | None = None, references: Sequence[str] = (),
                  runs: Sequence[tuple[str, list[str], str]] | None = None) -> dict:
    """Writes every table of the planned studies and the report; returns {table name: (table, missing), "paths"}.

    `runs`: the recorded runs the jobs were planned from, named in the provenance (None: all recorded)."""
    studies = reported({(j.study, j.stage) for j in jobs})
    curves = curves_of(studies)
    if curves:   # only Act 1 draws training curves; MLflow takes 1.5-4 s to import, so only then
        from store.curves import no_curves, step_metrics
    down = tracking_server_down(layout.mlflow_uri) if curves else None
    if down:
        from store.redact import display_uri
        _log.warning(f"no MLflow server answers at {display_uri(layout.mlflow_uri)} ({down}), where "
                     f"this root's runs logged: the training-curve figures are left out")
    inputs = Inputs(
        results={read: StageResults(planned_results(layout, jobs, *read), planned_cells(jobs, *read))
                 for read in reads_of(studies)},
        curves={(c.study, c.stage): no_curves() if down else step_metrics(
                    layout.mlflow_uri, c.study, c.stage, c.metrics, _keys(jobs, c.study, c.stage), root=layout.store_id)
                for c in curves},
        saved={(s.study, s.stage, s.name): saved_files(layout, _keys(jobs, s.study, s.stage), s.stage, s.name)
               for s in saved_of(studies)})
    preamble = [provenance_section(provenance(layout, jobs, cfg, runs))]
    profile, paper = (cfg.model_dump(mode="json"), load_tree("paper")) if cfg else ({}, {})
    appendix = [budget_section(profile, paper)] if cfg else []
    out = write_study_reports(layout.report_dir, studies, inputs, preamble, appendix,
                              bounds=cfg.verdicts if cfg else None, references=references,
                              note=profile_note(profile, paper) if cfg else "",
                              title=f"asyncwm report — profile {cfg.name}" if cfg else "asyncwm report")
    out["uploaded"] = layout.push_report()   # files uploaded to a URI root's <uri>/report/ (0 on a local root)
    return out
