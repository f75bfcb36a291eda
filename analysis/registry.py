"""The report registry: per study, the (study, stage) results it reads and the tables and figures built from them.

A study is reported when a job of its first read is planned. `write_study_reports` builds each reported table
(``tables/NAME.csv|md|tex``), draws its figures (``figures/NAME.png``, only when the study has results) and
writes ``report.md`` / ``report.html``. Adding a table or a study means adding an entry here; a study marked
``lead`` is shown before the provenance section, the others after it, in registry order.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import pandas as pd

from analysis import figures
from analysis.act1 import dose_response_table, horizon_table, prediction_table
from analysis.act2 import control_table
from analysis.act3 import act3_probe_table
from analysis.finetune import finetune_table
from analysis.reference import compare, load_reference, reference_sections
from analysis.render import write_table
from analysis.report import Section, pending_section, table_section, write_report
from analysis.style import FigureSkipped
from analysis.verdicts import verdicts_table
from jobs.config import VerdictSpec

Read = tuple[str, str]   # (study, stage)


class StageResults(NamedTuple):
    """What a builder gets for one (study, stage): the committed result rows and the planned cells."""

    rows: pd.DataFrame
    cells: pd.DataFrame


@dataclass(frozen=True)
class Curve:
    """Step metrics (MLflow metric histories) of the planned runs of one (study, stage)."""

    study: str
    stage: str
    metrics: tuple[str, ...]


@dataclass(frozen=True)
class Saved:
    """A small JSON file a job of (study, stage) may save in its artifact folder, read by a figure."""

    study: str
    stage: str
    name: str


@dataclass(frozen=True)
class Inputs(Mapping):
    """Every read of the reported studies (``inputs[(study, stage)]`` -> :class:`StageResults`), plus the step
    metrics of their curves (long: key, cell fields, metric, step, value) and their saved JSON files by key."""

    results: Mapping[Read, StageResults]
    curves: Mapping[Read, pd.DataFrame] = field(default_factory=dict)
    saved: Mapping[tuple[str, str, str], Mapping[str, Any]] = field(default_factory=dict)

    def __getitem__(self, read: Read) -> StageResults:
        return self.results[read]

    def __iter__(self) -> Iterator[Read]:
        return iter(self.results)

    def __len__(self) -> int:
        return len(self.results)

    def curve(self, study: str, stage: str) -> pd.DataFrame:
        return self.curves.get((study, stage), pd.DataFrame(columns=["key", "env", "rung", "metric", "step", "value"]))

    def files(self, study: str, stage: str, name: str) -> Mapping[str, Any]:
        return self.saved.get((study, stage, name), {})


@dataclass(frozen=True)
class Figure:
    name: str                                                  # file stem under figures/
    draw: Callable[[Inputs, pd.DataFrame, Path], Path]         # (inputs, its table, path) -> path; may raise
                                                               # FigureSkipped(note)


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
    curves: tuple[Curve, ...] = ()                             # step metrics its figures draw
    saved: tuple[Saved, ...] = ()                              # saved job files its figures draw
    lead: bool = False                                         # shown before the provenance section


ACT1, ACT2_CONTROL, ACT2_REFERENCE = ("act1", "evaluate"), ("act2", "control"), ("act2", "reference_control")
ACT3, FINETUNE, FINETUNE_RUNS = ("act3", "probe"), ("finetune", "evaluate"), ("finetune", "finetune")
ACT1_TRAIN, ACT1_POLICY = ("act1", "train"), ("act1", "train_policy")   # step metrics only

REPORTS: tuple[StudyReport, ...] = (
    StudyReport("act1", (ACT1,), (
        Table("act1_prediction", "Act 1 — open-loop prediction on MuJoCo",
              "Act 1 prediction: slow-tier ZOH skill at k=50 (rung means over seeds) and delta = F - F-blind paired "
              "by seed with its 95% t half-width; pooled rows pool every (env, schedule, seed) pair of a protocol.",
              lambda r: prediction_table(*r[ACT1]),
              (Figure("act1_dose_response", lambda r, table, path: figures.dose_response_figure(table, path)),
               Figure("act1_skill_horizon", lambda r, table, path: figures.skill_horizon_figure(r[ACT1].rows, path)),
               Figure("act1_sac_returns",
                      lambda r, table, path: figures.sac_returns_figure(r.curve(*ACT1_POLICY), path)),
               Figure("act1_model_loss",
                      lambda r, table, path: figures.model_loss_figure(r.curve(*ACT1_TRAIN), path)))),
        Table("act1_dose_response", "Act 1 — dose-response: Δ(ttr) from periodic to jitter50",
              "Act 1 dose-response: delta(ttr) in slow-tier ZOH skill at k=50 per protocol and schedule, pooling "
              "the (env, seed) pairs of each, periodic -> jitter10 -> jitter50; the slope row: the least-squares "
              "slope of delta on the jitter (periodic 0, jitter10 0.2, jitter50 1) per (env, seed), its mean and "
              "95% t half-width over the (env, seed) slopes.",
              lambda r: dose_response_table(*r[ACT1])),
        Table("act1_horizon", "Act 1 — Δ(ttr) by rollout horizon",
              "Act 1 delta(ttr) in slow-tier ZOH skill by rollout horizon, pooling the (env, seed) pairs of each "
              "protocol and schedule.",
              lambda r: horizon_table(*r[ACT1])),
    ), curves=(Curve(*ACT1_POLICY, ("eval_return",)), Curve(*ACT1_TRAIN, ("val_loss",)))),
    StudyReport("act2", (ACT2_CONTROL, ACT2_REFERENCE), (
        Table("act2_control", "Act 2 — closed-loop CEM control",
              "Act 2 closed-loop CEM control: mean episode return per rung (mean over evaluation seeds of each seed's "
              "episode mean), delta = F - F-blind paired by evaluation seed with its 95% t half-width, and the "
              "simulator reference planner's mean return per env; pooled rows pair every (env, evaluation seed) of a "
              "schedule, so envs with large returns dominate them.",
              lambda r: control_table(r[ACT2_CONTROL].rows, r[ACT2_REFERENCE].rows, r[ACT2_CONTROL].cells,
                                      r[ACT2_REFERENCE].cells),
              (Figure("act2_control", lambda r, table, path: figures.control_figure(
                  r[ACT2_CONTROL].rows, r[ACT2_REFERENCE].rows, path)),)),
    )),
    StudyReport("act3", (ACT3,), (
        Table("act3_probe", "Act 3 — refresh-gated positive control (paired-world probe)",
              "Act 3 paired-world probe: peak separation of the predicted velocity trajectories of worlds A and B "
              "(rung means over seeds), the true target, and delta = F - F-blind paired by seed with its 95% t "
              "half-width.",
              lambda r: act3_probe_table(*r[ACT3]),
              (Figure("act3_separation", lambda r, table, path: figures.separation_figure(r[ACT3].rows, path)),
               Figure("act3_trajectories", lambda r, table, path: figures.trajectories_figure(
                   r[ACT3].rows, r.files(*ACT3, figures.TRAJECTORIES), path)))),
    ), saved=(Saved(*ACT3, figures.TRAJECTORIES),)),
    StudyReport("finetune", (FINETUNE, ACT1, FINETUNE_RUNS), (
        Table("finetune", "Fine-tuning appendix — gate and Δ(ttr)",
              "Fine-tuning appendix (slow tier, k=50), one row group per rollout arm (aligned; aligned_cutoff when "
              "planned): gate = arm - teacher_forced paired by (rung, schedule, seed); dttr = F - F-blind within the "
              "arm (jitter50, periodic, and dttr_after pooling both) and before fine-tuning (base Act 1 checkpoints); "
              "runs / base_kept count the arm's runs and those whose selected checkpoint is the base one (epoch 0; "
              "_tf for teacher forcing, both_base_kept for pairs with a gate of exactly 0); positive = helped (the "
              "error metric's differences are taken the other way round); gate_flag marks a gate interval containing 0.",
              lambda r: finetune_table(r[FINETUNE].rows, r[ACT1].rows, r[FINETUNE].cells, runs=r[FINETUNE_RUNS].rows),
              (Figure("finetune_gate", lambda r, table, path: figures.gate_forest_figure(table, path)),)),
    )),
)


def reported(planned: Collection[Read]) -> list[StudyReport]:
    """The studies a plan reports, in report order (``planned``: the (study, stage) of every planned job)."""
    return [study for study in REPORTS if study.reads[0] in planned]


def reads_of(studies: Sequence[StudyReport]) -> list[Read]:
    """Every (study, stage) whose results ``studies`` read, each once."""
    return list(dict.fromkeys(read for study in studies for read in study.reads))


def curves_of(studies: Sequence[StudyReport]) -> list[Curve]:
    return [curve for study in studies for curve in study.curves]


def saved_of(studies: Sequence[StudyReport]) -> list[Saved]:
    return [saved for study in studies for saved in study.saved]


def _study_sections(report_dir: Path, study: StudyReport, inputs: Inputs, out: dict) -> list[Section]:
    sections = []
    has_rows = not inputs[study.reads[0]].rows.empty
    for spec in study.tables:
        table, missing = spec.build(inputs)
        write_table(table, report_dir / "tables", spec.name, spec.caption)
        out[spec.name] = (table, missing)
        # the missing cells as of this report: written when there are any, else an earlier report's list goes
        # (a stale one would name cells that are in by now)
        where = ""
        if len(missing):
            where = f"tables/{spec.name}_missing.csv"
            write_table(missing, report_dir / "tables", f"{spec.name}_missing", f"{spec.title}: missing cells")
        else:
            for suffix in (".csv", ".md", ".tex"):
                (report_dir / "tables" / f"{spec.name}_missing{suffix}").unlink(missing_ok=True)
        if not has_rows:
            sections.append(pending_section(spec.title, spec.caption, missing))
            continue
        drawn, notes = [], []
        for fig in spec.figures:
            try:
                drawn.append(fig.draw(inputs, table, report_dir / "figures" / f"{fig.name}.png"))
            except FigureSkipped as skipped:
                notes.append(f"Figure {fig.name} not drawn: {skipped}.")
        sections.append(table_section(spec.title, table, missing, spec.caption, drawn, notes, where))
    return sections


VERDICTS_TITLE = "Verdicts — the predicted ordering, checked"
VERDICTS_CAPTION = ("One row per prediction of the method: the statistic (estimate, its two-sided 1 - alpha paired-t "
                    "interval low..high, n pairs), the bound (profile `verdicts`), the test, p_bound (TOST p, or "
                    "the one-sided test against the bound) and the verdict: holds, fails, undecided (the interval "
                    "is too wide to decide) or not run. The rules are in analysis/verdicts.py.")


def verdict_tally(table: pd.DataFrame) -> str:
    """One line counting the verdicts per study (the prediction's leading "Act N" or "fine-tuning"), in
    table order: ``Act 3: 6 holds, 2 fails · Act 1: …``; "" for an empty table."""
    if table.empty:
        return ""
    studies = table["prediction"].astype(str).str.extract(r"^(Act \d+|fine-tuning)", expand=False)
    studies = studies.fillna(table["prediction"].astype(str).str.split(":").str[0])
    parts = []
    for study in dict.fromkeys(studies):
        counts = table.loc[studies == study, "verdict"].value_counts()
        parts.append(f"{study}: " + ", ".join(f"{int(counts[v])} {v}" for v in VERDICT_ORDER if v in counts))
    return "**Tally** — " + " · ".join(parts) + "."


VERDICT_ORDER = ("holds", "fails", "undecided", "not run")


def _verdicts_section(report_dir: Path, inputs: Inputs, out: dict, bounds: VerdictSpec) -> Section:
    """The verdicts table from the built tables (``out``) and the Act 1 / Act 3 rows (per-seed statistics)."""
    rows = {study: inputs[read].rows for study, read in (("act1", ACT1), ("act3", ACT3)) if read in inputs}
    table = verdicts_table({name: t for name, (t, _) in out.items()}, rows, bounds,
                           {name: m for name, (_, m) in out.items()})
    write_table(table, report_dir / "tables", "verdicts", VERDICTS_CAPTION)
    out["verdicts"] = (table, pd.DataFrame())
    tally = verdict_tally(table)
    return table_section(VERDICTS_TITLE, table, None, VERDICTS_CAPTION + (f"\n\n{tally}" if tally else ""))


def write_study_reports(report_dir: Path, studies: Sequence[StudyReport], inputs: Mapping[Read, StageResults],
                        preamble: Sequence[Section] = (), appendix: Sequence[Section] = (),
                        bounds: VerdictSpec | None = None, references: Sequence[Path | str] = ()) -> dict:
    """Write every table and figure of ``studies`` and the report: the verdicts (with ``bounds``), the ``lead``
    studies, ``preamble`` (provenance), the other studies, each of ``references`` beside its table (CSV paths; a
    :class:`analysis.reference.ReferenceError` before the report is written), ``appendix`` (budgets). ``inputs``
    holds every read of ``studies`` (a plain mapping or :class:`Inputs` with curves and saved files). Returns
    ``{table name: (table, missing), "paths": {"md", "html"}}``."""
    data = inputs if isinstance(inputs, Inputs) else Inputs(inputs)
    loaded = [load_reference(path) for path in references]
    out: dict = {}
    lead = [s for study in studies if study.lead for s in _study_sections(report_dir, study, data, out)]
    body = [s for study in studies if not study.lead for s in _study_sections(report_dir, study, data, out)]
    compared = [compare(ref, {name: t for name, (t, _) in out.items()}) for ref in loaded]
    first = [_verdicts_section(report_dir, data, out, bounds)] if bounds is not None else []
    out["paths"] = write_report(report_dir, [*first, *lead, *preamble, *body,
                                             *reference_sections(report_dir, compared), *appendix])
    return out
