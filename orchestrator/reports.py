"""`asyncwm report`: tables and report.md from the store (analysis does the statistics)."""

from __future__ import annotations

import pandas as pd

from analysis.act1 import dose_response_figure, horizon_table, prediction_table, skill_horizon_figure
from analysis.act2 import control_table
from analysis.act3 import act3_probe_table
from analysis.finetune import finetune_table
from analysis.render import write_table
from analysis.report import Section, table_section, write_report
from store.layout import Layout
from store.results import read_results
from workers.job import Job

ACT3_CAPTION = ("Act 3 paired-world probe: peak separation of the predicted velocity trajectories of worlds A "
                "and B (rung means over seeds), the true target, and delta = F - F-blind paired by seed with its "
                "95% t half-width.")


ACT1_CAPTION = ("Act 1 prediction: slow-tier ZOH skill at k=50 (rung means over seeds) and delta = F - F-blind "
                "paired by seed with its 95% t half-width; pooled rows pool every (env, schedule, seed) pair of a "
                "protocol.")
ACT1_HORIZON_CAPTION = ("Act 1 delta(ttr) in slow-tier ZOH skill by rollout horizon, pooling the (env, seed) pairs "
                        "of each protocol and schedule.")


ACT2_CAPTION = ("Act 2 closed-loop CEM control: mean episode return per rung (mean over evaluation seeds of "
                "each seed's episode mean), delta = F - F-blind paired by evaluation seed with its 95% t half-width, "
                "and the simulator reference planner's mean return per env; pooled rows pair every (env, evaluation "
                "seed) of a schedule, so envs with large returns dominate them.")


FINETUNE_CAPTION = ("Fine-tuning appendix (slow tier, k=50): gate = aligned - teacher_forced paired by (rung, "
                    "schedule, seed); dttr = F - F-blind within the aligned arm (jitter50, periodic) and before "
                    "fine-tuning (base Act 1 checkpoints, periodic + jitter50); positive = helped (the error metric's "
                    "differences are taken the other way round); gate_flag marks a gate interval containing 0.")


TABLE_STAGES = {("act1", "evaluate"), ("act2", "control"), ("act3", "probe"), ("finetune", "evaluate")}


def planned_cells(jobs: list[Job], study: str, stage: str) -> pd.DataFrame:
    return pd.DataFrame([j.cell for j in jobs if j.study == study and j.stage == stage])


def planned_results(layout: Layout, jobs: list[Job], study: str, stage: str) -> pd.DataFrame:
    """Committed rows of the planned jobs only: a root may also hold results of older configs."""
    df = read_results(layout, study=study, stage=stage)
    keys = {j.key for j in jobs if j.study == study and j.stage == stage}
    return df[df["key"].isin(keys)] if not df.empty else df


def budget_section(cfg: dict) -> Section:
    """Every profile value that differs from the paper profile, side by side (what was shrunk)."""
    from orchestrator.config import load_profile
    paper = load_profile("paper")

    def leaves(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from leaves(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v
    ref = dict(leaves(paper))
    diff = [(k, v, ref.get(k)) for k, v in leaves(cfg) if k != "name" and ref.get(k) != v]
    if not diff:
        body = "This report uses the paper profile's budgets (SPEC values)."
    else:
        body = (f"Profile `{cfg['name']}` differs from the paper profile in these fields "
                "(budgets shrunk to fit this machine, or execution settings):\n\n| field | this profile | paper |\n|---|---|---|\n"
                + "\n".join(f"| `{k}` | {v} | {p} |" for k, v, p in diff))
    return Section("Budgets", body)


def write_reports(layout: Layout, jobs: list[Job], cfg: dict | None = None) -> dict:
    """Writes every table whose study is planned; returns {table name: (table, missing)}."""
    tables_dir = layout.report_dir / "tables"
    sections, out = ([budget_section(cfg)] if cfg else []), {}
    studies = {j.study for j in jobs if (j.study, j.stage) in TABLE_STAGES}  # act2 plans act1 jobs, no act1 table
    if "act1" in studies:
        df = planned_results(layout, jobs, "act1", "evaluate")
        cells = planned_cells(jobs, "act1", "evaluate")
        table, missing = prediction_table(df, cells)
        write_table(table, tables_dir, "act1_prediction", ACT1_CAPTION)
        htable, hmissing = horizon_table(df, cells)
        write_table(htable, tables_dir, "act1_horizon", ACT1_HORIZON_CAPTION)
        figs = [dose_response_figure(table, layout.report_dir / "figures" / "act1_dose_response.png"),
                skill_horizon_figure(df, layout.report_dir / "figures" / "act1_skill_horizon.png")] if not df.empty else []
        sections.append(table_section("Act 1 — open-loop prediction on MuJoCo", table, missing, ACT1_CAPTION, figs))
        sections.append(table_section("Act 1 — Δ(ttr) by rollout horizon", htable, hmissing, ACT1_HORIZON_CAPTION))
        out["act1_prediction"] = (table, missing)
        out["act1_horizon"] = (htable, hmissing)
    if "act2" in studies:
        table, missing = control_table(planned_results(layout, jobs, "act2", "control"),
                                       planned_results(layout, jobs, "act2", "reference_control"),
                                       planned_cells(jobs, "act2", "control"),
                                       planned_cells(jobs, "act2", "reference_control"))
        write_table(table, tables_dir, "act2_control", ACT2_CAPTION)
        sections.append(table_section("Act 2 — closed-loop CEM control", table, missing, ACT2_CAPTION))
        out["act2_control"] = (table, missing)
    if "act3" in studies:
        df = planned_results(layout, jobs, "act3", "probe")
        table, missing = act3_probe_table(df, planned_cells(jobs, "act3", "probe"))
        write_table(table, tables_dir, "act3_probe", ACT3_CAPTION)
        sections.append(table_section("Act 3 — refresh-gated positive control (paired-world probe)", table, missing,
                                      ACT3_CAPTION))
        out["act3_probe"] = (table, missing)
    if "finetune" in studies:
        ft = planned_results(layout, jobs, "finetune", "evaluate")
        base = planned_results(layout, jobs, "act1", "evaluate")
        table, missing = finetune_table(ft, base, planned_cells(jobs, "finetune", "evaluate"))
        write_table(table, tables_dir, "finetune", FINETUNE_CAPTION)
        sections.append(table_section("Fine-tuning appendix — gate and Δ(ttr)", table, missing, FINETUNE_CAPTION))
        out["finetune"] = (table, missing)
    paths = write_report(layout.report_dir, sections)
    layout.push_report()   # remote root: the report also lands under <uri>/report/
    out["paths"] = paths
    return out
