"""The report registry: per study, the (study, stage) results it reads and the tables and figures built from them.

A study is reported when a job of its first read is planned. `write_study_reports` builds each reported table
(``tables/NAME.csv|md|tex``), draws its figures (``figures/NAME.png``, only when the study has results),
writes ``report.md`` / ``report.html`` and then removes what an earlier report left in ``tables/`` and
``figures/`` that this one did not write (`prune_stale`). Adding a table or a study means adding an entry here; a study marked
``lead`` is shown before the provenance section, the others after it, in registry order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import pandas as pd

from analysis import figures, reading
from analysis.act1 import dose_response_table, horizon_table, latched, ordinary, prediction_table
from analysis.act1_control import instrument_table, latched_table
from analysis.act2 import control_table
from analysis.act3 import act3_probe_table
from analysis.finetune import finetune_table
from analysis.reference import compare, load_reference, reference_sections
from analysis.render import format_value, write_table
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
    caption: str = ""                                          # under the figure: what it shows, what bars mean


@dataclass(frozen=True)
class Table:
    name: str                                                  # file stem under tables/
    title: str                                                 # report section title
    caption: str
    build: Callable[[Inputs], tuple[pd.DataFrame, pd.DataFrame]]   # -> (table, missing cells)
    figures: tuple[Figure, ...] = ()
    when: Callable[[Inputs], bool] | None = None               # None: always; else built only where it says so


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
ACT1_TRAIN, ACT1_POLICY = ("act1", "train"), ("act1", "train_policy")   # step metrics; the policy: its return too

REPORTS: tuple[StudyReport, ...] = (
    StudyReport("act1", (ACT1, ACT1_POLICY), (
        Table("act1_prediction", "Act 1 — open-loop prediction on MuJoCo",
              "Act 1 prediction: slow-tier ZOH skill at k=50 (rung means over seeds) and delta = F - F-blind paired "
              "by seed with its 95% t half-width; pooled rows pool every (env, schedule, seed) pair of a protocol.",
              lambda r: prediction_table(*r[ACT1]),
              (Figure("act1_dose_response", lambda r, table, path: figures.dose_response_figure(table, path),
                      "Δ(ttr) = F − F-blind in slow-tier ZOH skill at k=50 per env and protocol across the schedules "
                      "run (the paper: periodic → jitter10 → jitter50); bars: 95 % paired-t intervals over seeds."),
               Figure("act1_skill_horizon",
                      lambda r, table, path: figures.skill_horizon_figure(ordinary(r[ACT1].rows), path),
                      "Slow-tier ZOH skill against rollout horizon k per rung and protocol, the mean over envs, "
                      "schedules and seeds (no bars)."),
               Figure("act1_sac_returns",
                      lambda r, table, path: figures.sac_returns_figure(r.curve(*ACT1_POLICY), path),
                      "SAC evaluation return against environment steps per env (the policies that collect Act 1's "
                      "data); band: ± one standard deviation over seeds."),
               Figure("act1_model_loss",
                      lambda r, table, path: figures.model_loss_figure(ordinary(r.curve(*ACT1_TRAIN)), path),
                      "World-model validation loss against epoch per env and rung; band: ± one standard deviation "
                      "over schedules and seeds."))),
        Table("act1_dose_response", "Act 1 — dose-response: Δ(ttr) from periodic to jitter50",
              "Act 1 dose-response: delta(ttr) in slow-tier ZOH skill at k=50 per protocol and schedule, pooling "
              "the (env, seed) pairs of each, over the schedules run (the paper: periodic -> jitter10 -> jitter50); the slope row: the least-squares "
              "slope of delta on the jitter (periodic 0, jitter10 0.2, jitter50 1) per (env, seed), its mean and "
              "95% t half-width over the (env, seed) slopes.",
              lambda r: dose_response_table(*r[ACT1])),
        Table("act1_horizon", "Act 1 — Δ(ttr) by rollout horizon",
              "Act 1 delta(ttr) in slow-tier ZOH skill by rollout horizon, pooling the (env, seed) pairs of each "
              "protocol and schedule.",
              lambda r: horizon_table(*r[ACT1])),
        Table("act1_latched", "Act 1 — instrument check: the latched HalfCheetah control",
              "Act 1's positive control (ours, not the paper's): HalfCheetah whose actuators take the policy's command "
              "only when a slow sensor channel refreshes (held in between), trained and evaluated as an Act 1 cell. "
              "Slow-tier ZOH skill at k=50 (rung means over seeds) and delta = F - F-blind paired by seed with its 95% "
              "t half-width; the pooled row per protocol is the one its verdict reads. These rows are in no other "
              "Act 1 table.",
              lambda r: latched_table(*r[ACT1]),
              when=lambda r: not latched(r[ACT1].rows).empty or not latched(r[ACT1].cells).empty),
        Table("act1_instrument", "Act 1 — the instrument: SAC returns and rung skills per env",
              "Per env and protocol: the SAC policy's final evaluation return (the behaviour Act 1's data was "
              "collected with; the latched control uses its env's policy), and the slow-tier ZOH skill at k=50 per "
              "rung, mean over every (schedule, seed) of the env, with delta = F - F-blind paired by (schedule, seed) "
              "and its 95% t half-width.",
              lambda r: instrument_table(r[ACT1].rows, r[ACT1_POLICY].rows if ACT1_POLICY in r else None,
                                         r[ACT1].cells)),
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
                  r[ACT2_CONTROL].rows, r[ACT2_REFERENCE].rows, path),
                  "Mean episode return per rung and schedule under CEM control with each world model; bars: 95 % "
                  "t intervals over evaluation seeds; line: the simulator reference planner."),)),
    )),
    StudyReport("act3", (ACT3,), (
        Table("act3_probe", "Act 3 — refresh-gated positive control (paired-world probe)",
              "Act 3 paired-world probe: peak separation of the predicted velocity trajectories of worlds A and B "
              "(rung means over seeds), the true target, and delta = F - F-blind paired by seed with its 95% t "
              "half-width.",
              lambda r: act3_probe_table(*r[ACT3]),
              (Figure("act3_separation", lambda r, table, path: figures.separation_figure(r[ACT3].rows, path),
                      "Peak separation of the predicted velocity trajectories of worlds A and B per rung, beside the "
                      "true target, per world, protocol and schedule; bars: 95 % t intervals over seeds."),
               Figure("act3_trajectories", lambda r, table, path: figures.trajectories_figure(
                   r[ACT3].rows, r.files(*ACT3, figures.TRAJECTORIES), path),
                   "One probe pair per rung and protocol: predicted velocity v[0] of worlds A and B against the true "
                   "ones, with the gating refreshes (step 37 in A, 44 in B) marked."))),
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
              (Figure("finetune_gate", lambda r, table, path: figures.gate_forest_figure(table, path),
                      "The fine-tuning gate (rollout arm − teacher forcing, positive = helped) per env and protocol; "
                      "bars: 95 % paired-t intervals."),)),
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


OWNED = ("tables", "figures")                       # report/ folders holding this report's files only
OWNED_SUFFIXES = (".csv", ".md", ".tex", ".png")   # what the report writes there; nothing else is touched


def prune_stale(report_dir: Path, written: set[Path]) -> list[Path]:
    """Remove the files under report/tables and report/figures this report did not write (an earlier report's
    tables of studies not reported now, reference comparisons not asked for now, figures not drawn now, lists of
    missing cells that are all in by now), so the folder holds what report.md links and nothing stale. Only
    files the report itself names that way go (a table, its `_missing` list, a `_vs_` comparison, a figure);
    returns them."""
    keep = {p.resolve() for p in written}
    tables = {t.name for study in REPORTS for t in study.tables} | {"verdicts"}
    figures = {f.name for study in REPORTS for t in study.tables for f in t.figures}

    def ours(sub: str, stem: str) -> bool:   # a name the report writes: any other file there is the user's
        if sub == "figures":
            return stem in figures
        return stem in tables or any(stem == f"{t}_missing" or stem.startswith(f"{t}_vs_") for t in tables)

    removed = []
    for sub in OWNED:
        folder = report_dir / sub
        if not folder.is_dir():
            continue
        for path in sorted(folder.iterdir()):
            if (path.is_file() and path.suffix in OWNED_SUFFIXES and ours(sub, path.stem)
                    and path.resolve() not in keep):
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def _study_sections(report_dir: Path, study: StudyReport, inputs: Inputs, out: dict,
                    written: set[Path]) -> list[Section]:
    sections = []
    has_rows = not inputs[study.reads[0]].rows.empty
    for spec in study.tables:
        if spec.when is not None and not spec.when(inputs):
            continue
        table, missing = spec.build(inputs)
        written.update(write_table(table, report_dir / "tables", spec.name, spec.caption).values())
        out[spec.name] = (table, missing)
        # the missing cells as of this report, when there are any (an earlier list goes with `prune_stale`)
        where = ""
        if len(missing):
            where = f"tables/{spec.name}_missing.csv"
            written.update(write_table(missing, report_dir / "tables", f"{spec.name}_missing",
                                       f"{spec.title}: missing cells").values())
        if not has_rows:
            sections.append(pending_section(spec.title, spec.caption, missing))
            continue
        drawn, notes = [], []
        for fig in spec.figures:
            try:
                drawn.append(fig.draw(inputs, table, report_dir / "figures" / f"{fig.name}.png"))
            except FigureSkipped as skipped:
                notes.append(f"Figure {fig.name} not drawn: {skipped}.")
        written.update(drawn)
        section = table_section(spec.title, table, missing, spec.caption, drawn, notes, where)
        sections.append(replace(section, captions={fig.name: fig.caption for fig in spec.figures if fig.caption}))
    return sections


VERDICTS_TITLE = "Verdicts — the predicted ordering, checked"
VERDICTS_CAPTION = ("One row per prediction of the method: the statistic (estimate, its two-sided 1 - alpha paired-t "
                    "interval low..high, n pairs), the bound (profile `verdicts`), the test, p_bound (TOST p, or "
                    "the one-sided test against the bound) and the verdict: holds, fails, undecided (the interval "
                    "is too wide to decide, or the study's own instrument check does not hold) or not run; mde: the "
                    "smallest effect the row's test detects with 80 % power at its n and observed sd; n_needed "
                    "(undecided rows): the pairs, in the row's unit n, at which it would decide with 80 % power. The "
                    "rules are in "
                    "analysis/verdicts.py, the power in analysis/power.py (docs/METHOD.md §9).")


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
P1 = "Act 3 P1: ttr helps under causal jitter"
verdict_reading = reading.verdict_reading   # the reading line: `analysis.reading`


def _verdicts_section(report_dir: Path, inputs: Inputs, out: dict, bounds: VerdictSpec,
                      written: set[Path], note: str = "") -> Section:
    """The verdicts table from the built tables (``out``) and the Act 1 / Act 3 rows (per-seed statistics)."""
    rows = {study: inputs[read].rows for study, read in (("act1", ACT1), ("act2", ACT2_CONTROL), ("act3", ACT3))
            if read in inputs}
    table = verdicts_table({name: t for name, (t, _) in out.items()}, rows, bounds,
                           {name: m for name, (_, m) in out.items()})
    written.update(write_table(table, report_dir / "tables", "verdicts", VERDICTS_CAPTION + VIEW_NOTE,
                               shown=verdict_view(table)).values())
    out["verdicts"] = (table, pd.DataFrame())
    top = "\n\n".join(part for part in (note, verdict_tally(table)) if part)
    below = "\n\n".join(part for part in (verdict_reading(table), VERDICTS_CAPTION + VIEW_NOTE) if part)
    listed = table_section(VERDICTS_TITLE, verdict_view(table), None, below)
    try:   # the section leads with the picture of every verdict, the table below it
        drawn = [figures.verdicts_figure(table, report_dir / "figures" / f"{VERDICTS_FIGURE}.png")]
    except FigureSkipped:
        return replace(listed, body="\n\n".join(part for part in (top, listed.body) if part))
    written.update(drawn)
    return Section(VERDICTS_TITLE, top, drawn, after=listed.body, captions={VERDICTS_FIGURE: VERDICTS_FIGURE_CAPTION})


VERDICTS_FIGURE = "verdicts"
VERDICTS_FIGURE_CAPTION = ("every prediction's estimate (dot) and two-sided interval (line) in units of its own bound, "
                           "so the shaded band is each prediction's ±bound; colour and the word at the right give "
                           "the verdict (an arrow: the interval runs past the edge; the table below has the numbers)")


VIEW_NOTE = (" Shown with the interval as low..high and without the statistic and bound_rule columns, which "
             "tables/verdicts.csv has.")


def verdict_view(table: pd.DataFrame) -> pd.DataFrame:
    """The verdicts as the report shows them: the interval as one ``low..high`` column, and without the
    ``statistic`` and ``bound_rule`` columns (the table files keep every column)."""
    interval = [f"{format_value(lo)}..{format_value(hi)}" if pd.notna(lo) and pd.notna(hi) else format_value(math.nan)
                for lo, hi in zip(table["low"], table["high"], strict=True)]
    view = table.drop(columns=["low", "high", "statistic", "bound_rule"])
    view.insert(view.columns.get_loc("estimate") + 1, "interval", interval)
    # a p far below any level is not a number to read digits off
    view["p_bound"] = [p if pd.isna(p) or p >= P_SHOWN else f"< {P_SHOWN:g}" for p in table["p_bound"]]
    return view


P_SHOWN = 1e-4   # smaller p values show as "< 0.0001" (the CSV keeps them)


def write_study_reports(report_dir: Path, studies: Sequence[StudyReport], inputs: Mapping[Read, StageResults],
                        preamble: Sequence[Section] = (), appendix: Sequence[Section] = (),
                        bounds: VerdictSpec | None = None, references: Sequence[Path | str] = (),
                        note: str = "", title: str = "asyncwm report") -> dict:
    """Write every table and figure of ``studies`` and the report (``title``): the verdicts (with ``bounds``; ``note``,
    e.g. `analysis.report.profile_note`, and the tally and reading above them), the ``lead``
    studies, ``preamble`` (provenance), the other studies, each of ``references`` beside its table (CSV paths; a
    :class:`analysis.reference.ReferenceError` before the report is written), ``appendix`` (budgets). ``inputs``
    holds every read of ``studies`` (a plain mapping or :class:`Inputs` with curves and saved files). Returns
    ``{table name: (table, missing), "references": [Comparison], "paths": {"md", "html"}}``."""
    data = inputs if isinstance(inputs, Inputs) else Inputs(inputs)
    loaded = [load_reference(path) for path in references]
    out: dict = {}
    written: set[Path] = set()
    lead = [s for study in studies if study.lead for s in _study_sections(report_dir, study, data, out, written)]
    body = [s for study in studies if not study.lead for s in _study_sections(report_dir, study, data, out, written)]
    compared = [compare(ref, {name: t for name, (t, _) in out.items()}) for ref in loaded]
    first = [_verdicts_section(report_dir, data, out, bounds, written, note)] if bounds is not None else []
    out["paths"] = write_report(report_dir, [*first, *lead, *preamble, *body,
                                             *reference_sections(report_dir, compared, written), *appendix], title)
    out["references"] = compared
    prune_stale(report_dir, written | {Path(path) for path in references})   # a reference kept there stays   # after the new report is in place: a failed build leaves the old one whole
    return out
