"""The report's provenance and completeness section: where the numbers came from and how many are there.

Input is plain data gathered by the caller (:class:`Provenance`): the profile, its overrides and config hash,
one row per committed planned job (its config hash, code version and dates) and the planned jobs' states.
Output is one short :class:`Section` whatever the size of the grid: counts, never a list per job.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import pandas as pd

from analysis.render import md_code, md_text, to_markdown
from analysis.report import Section
from analysis.tables import sort_rows

JOB_COLUMNS = ["study", "stage", "key", "config_hash", "code_version", "started_at", "finished_at", "device",
               "precision", "hardware"]
STATE_COLUMNS = ["study", "stage", "key", "state"]


@dataclass(frozen=True)
class Provenance:
    profile: str
    config_hash: str | None = None                   # of the profile this report was asked for
    overrides: Sequence[str] | None = None            # the --set values of the runs reported (None: not recorded)
    runs: Sequence[str] = field(default_factory=tuple)   # the runs the report covers, as flags
    jobs: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=JOB_COLUMNS))    # committed jobs
    states: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=STATE_COLUMNS))  # planned jobs
    # hashes of the same config but for its `verdicts` (a report's `--set verdicts...`): the bounds only judge the
    # results, so jobs carrying one are not computed under another config
    bounds_only: frozenset[str] = frozenset()


def _versions(jobs: pd.DataFrame, column: str) -> str:
    counts = jobs[column].fillna("?").astype(str).value_counts()
    if counts.empty:
        return "none yet"
    text = ", ".join(f"{md_code(v)} ({n} jobs)" for v, n in counts.items())
    return f"**{len(counts)} different**: {text}" if len(counts) > 1 else text


def _computed_on(jobs: pd.DataFrame) -> str:
    """Where the committed jobs ran (device, precision, hardware) with job counts, and in bold every stage
    whose jobs ran in more than one way: a job's key names what it computes, not the arithmetic, so
    such a stage's numbers mix precisions (or machines)."""
    cols = [c for c in ("device", "precision", "hardware") if c in jobs.columns]
    if jobs.empty or not cols:
        return "not recorded"
    how = jobs[cols].fillna("?").astype(str).agg(" ".join, axis=1)
    text = ", ".join(f"{md_code(v)} ({n} jobs)" for v, n in how.value_counts().items())
    per_stage = how.groupby([jobs["study"].astype(str), jobs["stage"].astype(str)]).nunique()
    mixed = [f"{st}/{sg}" for (st, sg), n in per_stage.items() if n > 1]
    if mixed:
        text += f" — **mixed within a stage: {', '.join(mixed)}** (its numbers come from more than one arithmetic)"
    return text


def _dates(jobs: pd.DataFrame) -> str:
    start = pd.to_datetime(jobs["started_at"], utc=True, errors="coerce").dropna()
    end = pd.to_datetime(jobs["finished_at"], utc=True, errors="coerce").dropna()
    if start.empty or end.empty:
        return "no job finished yet"
    fmt = "%Y-%m-%d %H:%M UTC"
    return f"first job started {start.min().strftime(fmt)}, last finished {end.max().strftime(fmt)}"


def completeness_table(states: pd.DataFrame) -> pd.DataFrame:
    """Per (study, stage): planned, done, failed, running and missing (= not done, failed or running) jobs."""
    if states.empty:
        return pd.DataFrame(columns=["study", "stage", "planned", "done", "failed", "running", "missing"])
    counts = pd.crosstab([states["study"], states["stage"]], states["state"])
    table = pd.DataFrame({"planned": counts.sum(axis=1)})
    for state in ("done", "failed", "running"):
        table[state] = counts[state] if state in counts.columns else 0
    table["missing"] = table["planned"] - table["done"] - table["failed"] - table["running"]
    return sort_rows(table.reset_index(), ["study", "stage"]).astype(
        {c: "int64" for c in ("planned", "done", "failed", "running", "missing")})


def provenance_section(prov: Provenance) -> Section:
    """Profile, overrides, config hash, code version(s), dates and jobs done / failed / missing per stage."""
    jobs = prov.jobs
    if prov.overrides is None:
        overrides = "not recorded (the root has no manifest)"
    else:
        overrides = ", ".join(md_code(f"--set {s}") for s in prov.overrides) or "none"
    hashes = jobs["config_hash"].fillna("?").astype(str) if not jobs.empty else pd.Series(dtype=str)
    bounds = hashes.isin(prov.bounds_only - {prov.config_hash})
    other = int(((hashes != prov.config_hash) & ~bounds).sum()) if prov.config_hash else 0
    hash_text = md_code(prov.config_hash) if prov.config_hash else "unknown"
    if other:
        hash_text += f" (**{other} committed jobs carry another hash**: {_versions(jobs, 'config_hash')})"
    elif bounds.any():
        hash_text += (f" ({int(bounds.sum())} committed jobs were run with other verdict bounds, "
                      f"{_versions(jobs, 'config_hash')}: the bounds only judge the results, no job differs)")
    table = completeness_table(prov.states)
    totals = table[["planned", "done", "failed", "running", "missing"]].sum() if len(table) else None
    summary = (f"{int(totals['done'])} of {int(totals['planned'])} planned jobs done, {int(totals['failed'])} "
               f"failed, {int(totals['missing']) + int(totals['running'])} not done yet"
               if totals is not None else "no job planned")
    lines = [f"- Profile: {md_code(prov.profile)}; overrides: {overrides}",
             f"- Config hash: {hash_text}",
             f"- Code version: {_versions(jobs, 'code_version') if not jobs.empty else 'none yet'}",
             f"- Computed on: {_computed_on(jobs) if not jobs.empty else 'no job finished yet'}",
             f"- Dates: {_dates(jobs) if not jobs.empty else 'no job finished yet'}",
             f"- Jobs: {summary}"]
    if prov.runs:
        lines.append("- Runs: " + "; ".join(md_text(r) for r in prov.runs))
    return Section("Provenance and completeness", "\n".join(lines) + "\n\n" + to_markdown(table))
