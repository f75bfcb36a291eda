"""The report registry: per study, the (study, stage) results it reads and the tables and figures built from them.

A study is reported when a job of its first read is planned. `write_study_reports` builds each reported table
(``tables/NAME.csv|md|tex``), draws its figures (``figures/NAME.png``, only when the study has results) and
writes ``report.md`` / ``report.html``. Adding a table or a study means adding an entry here.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import pandas as pd

from analysis.act1 import dose_response_figure, horizon_table, prediction_table, skill_horizon_figure
from analysis.act2 import control_table
from analysis.act3 import act3_probe_table
from analysis.finetune import finetune_table
from analysis.render import write_table
from analysis.report import Section, table_section, write_report

Read = tuple[str, str]   # (study, stage)


class StageResults(NamedTuple):
    """What a builder gets for one (study, stage): the committed result rows and the planned cells."""

    rows: pd.DataFrame
    cells: pd.DataFrame


Inputs = Mapping[Read, StageResults]


@dataclass(frozen=True)
class Figure:
    name: str                                                  # file stem under figures/
    draw: Callable[[Inputs, pd.DataFrame, Path], Path]         # (inputs, its table, path) -> path


@dataclass(frozen=True)
class Table:
    name: str                                                  # file stem under tables/
    title: str                                                 # report section title
    caption: str
    build: Callable[[Inputs], tuple[pd.DataFrame, pd.DataFrame]]   # -> (table, missing cells)
    figures: tuple[Figure, ...] = ()


@dataclass(frozen=True)
class StudyReport:
    study: str
    reads: tuple[Read, ...]                                    # reads[0]: planned -> the study is reported
    tables: tuple[Table, ...]


ACT1, ACT2_CONTROL, ACT2_REFERENCE = ("act1", "evaluate"), ("act2", "control"), ("act2", "reference_control")
ACT3, FINETUNE = ("act3", "probe"), ("finetune", "evaluate")

REPORTS: tuple[StudyReport, ...] = (
    StudyReport("act1", (ACT1,), (
        Table("act1_prediction", "Act 1 — open-loop prediction on MuJoCo",
              "Act 1 prediction: slow-tier ZOH skill at k=50 (rung means over seeds) and delta = F - F-blind paired "
              "by seed with its 95% t half-width; pooled rows pool every (env, schedule, seed) pair of a protocol.",
              lambda r: prediction_table(*r[ACT1]),
              (Figure("act1_dose_response", lambda r, table, path: dose_response_figure(table, path)),
               Figure("act1_skill_horizon", lambda r, table, path: skill_horizon_figure(r[ACT1].rows, path)))),
        Table("act1_horizon", "Act 1 — Δ(ttr) by rollout horizon",
              "Act 1 delta(ttr) in slow-tier ZOH skill by rollout horizon, pooling the (env, seed) pairs of each "
              "protocol and schedule.",
              lambda r: horizon_table(*r[ACT1])),
    )),
    StudyReport("act2", (ACT2_CONTROL, ACT2_REFERENCE), (
        Table("act2_control", "Act 2 — closed-loop CEM control",
              "Act 2 closed-loop CEM control: mean episode return per rung (mean over evaluation seeds of each seed's "
              "episode mean), delta = F - F-blind paired by evaluation seed with its 95% t half-width, and the "
              "simulator reference planner's mean return per env; pooled rows pair every (env, evaluation seed) of a "
              "schedule, so envs with large returns dominate them.",
              lambda r: control_table(r[ACT2_CONTROL].rows, r[ACT2_REFERENCE].rows, r[ACT2_CONTROL].cells,
                                      r[ACT2_REFERENCE].cells)),
    )),
    StudyReport("act3", (ACT3,), (
        Table("act3_probe", "Act 3 — refresh-gated positive control (paired-world probe)",
              "Act 3 paired-world probe: peak separation of the predicted velocity trajectories of worlds A and B "
              "(rung means over seeds), the true target, and delta = F - F-blind paired by seed with its 95% t "
              "half-width.",
              lambda r: act3_probe_table(*r[ACT3])),
    )),
    StudyReport("finetune", (FINETUNE, ACT1), (
        Table("finetune", "Fine-tuning appendix — gate and Δ(ttr)",
              "Fine-tuning appendix (slow tier, k=50): gate = aligned - teacher_forced paired by (rung, schedule, "
              "seed); dttr = F - F-blind within the aligned arm (jitter50, periodic) and before fine-tuning (base "
              "Act 1 checkpoints, periodic + jitter50); positive = helped (the error metric's differences are taken "
              "the other way round); gate_flag marks a gate interval containing 0.",
              lambda r: finetune_table(r[FINETUNE].rows, r[ACT1].rows, r[FINETUNE].cells)),
    )),
)


def reported(planned: Collection[Read]) -> list[StudyReport]:
    """The studies a plan reports, in report order (``planned``: the (study, stage) of every planned job)."""
    return [study for study in REPORTS if study.reads[0] in planned]


def reads_of(studies: Sequence[StudyReport]) -> list[Read]:
    """Every (study, stage) whose results ``studies`` read, each once."""
    return list(dict.fromkeys(read for study in studies for read in study.reads))


def write_study_reports(report_dir: Path, studies: Sequence[StudyReport], inputs: Inputs,
                        preamble: Sequence[Section] = ()) -> dict:
    """Write every table and figure of ``studies`` and the report; returns ``{table name: (table, missing),
    "paths": {"md": path, "html": path}}``. ``inputs`` holds every read of ``studies``."""
    sections, out = list(preamble), {}
    for study in studies:
        has_rows = not inputs[study.reads[0]].rows.empty
        for spec in study.tables:
            table, missing = spec.build(inputs)
            write_table(table, report_dir / "tables", spec.name, spec.caption)
            figures = [fig.draw(inputs, table, report_dir / "figures" / f"{fig.name}.png")
                       for fig in spec.figures] if has_rows else []
            sections.append(table_section(spec.title, table, missing, spec.caption, figures))
            out[spec.name] = (table, missing)
    out["paths"] = write_report(report_dir, sections)
    return out
