"""report.html of every study: one self-contained page whose images decode, whose tables have rows and whose
text holds no Markdown markup; provenance first, budgets folded last; short on an empty root."""

from __future__ import annotations

import base64
import io
import itertools
import os
import re
import shutil
from dataclasses import replace
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.figures import TRAJECTORIES
from analysis.provenance import Provenance, provenance_section
from analysis.registry import REPORTS, Inputs, StageResults, write_study_reports
from analysis.report import budget_section
from jobs.names import ARMS, CELL_FIELDS, PROTOCOLS, RUNGS, WORLDS

MARKUP = re.compile(r"`|\*\*|\]\(|^\s*#|\|\s*---|^\s*- |&lt;details|&lt;/?summary", re.M)


class Page(HTMLParser):
    """Images, tables (their body rows), folds, headings and the visible text of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.table_rows: list[int] = []
        self.details = 0
        self.h2: list[str] = []
        self.text: list[str] = []
        self._skip = self._in_body = self._in_h2 = False

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if tag in ("style", "title"):
            self._skip = True
        elif tag == "img":
            self.images.append(a.get("src", ""))
        elif tag == "table":
            self.table_rows.append(0)
        elif tag == "tbody":
            self._in_body = True
        elif tag == "tr" and self._in_body:
            self.table_rows[-1] += 1
        elif tag == "details":
            self.details += 1
        elif tag == "h2":
            self._in_h2 = True
            self.h2.append("")

    def handle_endtag(self, tag: str) -> None:
        if tag in ("style", "title"):
            self._skip = False
        elif tag == "tbody":
            self._in_body = False
        elif tag == "h2":
            self._in_h2 = False

    @property
    def words(self) -> str:
        """The visible text, whitespace collapsed."""
        return " ".join("".join(self.text).split())

    def handle_data(self, data: str) -> None:
        if self._in_h2:
            self.h2[-1] += data
        if not self._skip:
            self.text.append(data)


def check_page(path: Path) -> Page:
    """Parse ``path`` and assert what every report page must hold."""
    from PIL import Image

    raw = path.read_text(encoding="utf-8")
    page = Page()
    page.feed(raw)
    assert raw.startswith("<!DOCTYPE html>")
    assert not re.search(r'(src|href)="(?!data:|#)', raw), "the page links an outside resource"
    for src in page.images:
        head, _, data = src.partition(",")
        assert head == "data:image/png;base64"
        with Image.open(io.BytesIO(base64.b64decode(data, validate=True))) as im:
            im.verify()
            assert im.size[0] > 100 and im.size[1] > 100
    assert page.table_rows and all(n > 0 for n in page.table_rows), page.table_rows
    text = "".join(page.text)
    assert not MARKUP.search(text), MARKUP.search(text)
    return page


def _rows(n: int, **cols) -> pd.DataFrame:
    return pd.DataFrame({"key": [f"k{i}" for i in range(n)], **cols})


def study_inputs(seeds: tuple[int, ...] = (0, 1, 2)) -> Inputs:
    """Small rows of every study, step metrics and saved trajectories, enough for every table and figure."""
    rng = np.random.default_rng(0)
    envs, schedules = ("Ant-v4", "Walker2d-v4"), ("periodic", "jitter50")
    ev = pd.DataFrame([{"stage": "evaluate", "env": e, "schedule": s, "rung": r, "seed": sd, "protocol": p,
                        "tier": "slow", "horizon": k, "metric": m, "value": rng.normal(0.5, 0.1)}
                       for e, s, r, sd, p, k, m in itertools.product(envs, schedules, RUNGS, seeds, PROTOCOLS,
                                                                      range(1, 51), ("zoh_skill", "transition_mse"))])
    ev.insert(0, "key", [f"ev-{e}-{s}-{r}-{sd}" for e, s, r, sd in ev[["env", "schedule", "rung", "seed"]].values])
    ft = pd.concat([ev[ev["horizon"] == 50].assign(arm=a, value=lambda d: d["value"] + rng.normal(0, .01, len(d)))
                    for a in ARMS], ignore_index=True)
    ctl = pd.DataFrame([{"stage": "control", "env": e, "schedule": s, "rung": r, "eval_seed": sd, "metric": "return",
                         "value": rng.normal(5, 1)} for e, s, r, sd in itertools.product(envs, schedules, RUNGS, seeds)])
    ref = pd.DataFrame([{"stage": "reference_control", "env": e, "eval_seed": sd, "metric": "return", "value": 7.0}
                        for e, sd in itertools.product(envs, seeds)])
    probe = pd.DataFrame([{"stage": "probe", "key": f"p-{w}-{s}-{r}-{sd}", "world": w, "schedule": s, "rung": r,
                           "seed": sd, "protocol": p, "metric": m,
                           "value": (3.0 if w == "causal" else 0.0) if m == "target_separation" else rng.random()}
                          for w, s, r, sd, p, m in itertools.product(WORLDS, schedules, RUNGS, seeds, PROTOCOLS,
                                                                     ("peak_separation", "target_separation"))])
    t = np.arange(37, 87)
    traj = {"t": t.tolist(), "true_A": np.sin(t / 5).tolist(), "true_B": np.cos(t / 5).tolist(),
            "pred_A": (np.sin(t / 5) * .9).tolist(), "pred_B": (np.cos(t / 5) * .9).tolist()}
    saved = {f"p-causal-jitter50-{r}-0": {"format": 1, "pair": 0, "channel": 0, "refresh": {"A": 37, "B": 44},
                                          "protocols": {p: traj for p in PROTOCOLS}} for r in RUNGS}
    curves = pd.DataFrame([{"key": f"{e}{sd}", "env": e, "rung": r, "metric": "val_loss", "step": st,
                            "value": 1 / st + rng.random() * .1}
                           for e, r, sd, st in itertools.product(envs, RUNGS, seeds, range(1, 6))])
    sac = pd.DataFrame([{"key": f"{e}{sd}", "env": e, "rung": None, "metric": "eval_return", "step": st,
                         "value": st + rng.random()} for e, sd, st in itertools.product(envs, seeds, (150, 300))])

    def res(rows: pd.DataFrame) -> StageResults:
        return StageResults(rows, rows[[c for c in CELL_FIELDS if c in rows.columns]].drop_duplicates())

    runs = pd.DataFrame([{"stage": "finetune", "env": e, "schedule": s, "rung": r, "seed": sd, "arm": a,
                          "metric": "best_epoch", "value": float(sd % 2)}
                         for e, s, r, sd, a in itertools.product(envs, schedules, RUNGS, seeds, ARMS)])
    results = {("act1", "evaluate"): res(ev), ("act2", "control"): res(ctl), ("act2", "reference_control"): res(ref),
               ("act3", "probe"): res(probe), ("finetune", "evaluate"): res(ft), ("finetune", "finetune"): res(runs)}
    return Inputs(results, curves={("act1", "train"): curves, ("act1", "train_policy"): sac},
                  saved={("act3", "probe", TRAJECTORIES): saved})


def _provenance(jobs: int = 4) -> Provenance:
    states = pd.DataFrame({"study": ["act1"] * jobs, "stage": ["train"] * jobs, "key": list("abcd")[:jobs],
                           "state": ["done", "done", "failed", "pending"][:jobs]})
    committed = pd.DataFrame({"study": "act1", "stage": "train", "key": ["a", "b"], "config_hash": "h1",
                              "code_version": ["v1", "v2"],
                              "started_at": pd.to_datetime(["2026-01-01T10:00Z", "2026-01-01T11:00Z"]),
                              "finished_at": pd.to_datetime(["2026-01-01T10:30Z", "2026-01-02T09:00Z"])})
    return Provenance("smoke", "h1", ["train.epochs=1"], ["--profile smoke --study all"], committed, states)


def test_every_study_report_html(tmp_path: Path) -> None:
    out = write_study_reports(tmp_path, REPORTS, study_inputs(), [provenance_section(_provenance())],
                              [budget_section({"name": "smoke", "seeds": [0], "train": {"epochs": 1}},
                                              {"name": "paper", "seeds": [0, 1, 2], "train": {"epochs": 100}})])
    page = check_page(out["paths"]["html"])
    figures = sorted(p.stem for p in (tmp_path / "figures").iterdir())
    assert figures == sorted(f.name for s in REPORTS for t in s.tables for f in t.figures)
    assert len(page.images) == len(figures)
    assert page.h2[0] == "Provenance and completeness" and page.h2[-1] == "Budgets"
    assert page.details == 1   # the budgets; no missing cells here
    text = page.words
    assert "2 different" in text and "train.epochs=1" in text and "2 fields differ from paper" in text
    assert "first job started 2026-01-01 10:00 UTC, last finished 2026-01-02 09:00 UTC" in text
    md = out["paths"]["md"].read_text(encoding="utf-8")
    assert all(f"figures/{name}.png" in md for name in figures)
    # every figure says what it shows and what its bars are
    captions = {f.name: f.caption for s in REPORTS for t in s.tables for f in t.figures}
    assert all(captions.values())
    assert all(f"Figure {name}: " in md.replace("\\_", "_") for name in figures)
    html = out["paths"]["html"].read_text(encoding="utf-8")
    assert "<b>act3_separation</b>: Peak separation" in html and "95 % t intervals over seeds" in html


def test_a_narrower_report_leaves_no_stale_files(tmp_path: Path) -> None:
    write_study_reports(tmp_path, [s for s in REPORTS if s.study in ("act2", "act3")], study_inputs())
    (tmp_path / "tables" / "notes.txt").write_text("mine")   # not the report's kind of file: left alone
    (tmp_path / "tables" / "published.csv").write_text("x")   # nor a name the report writes
    act3 = [s for s in REPORTS if s.study == "act3"]
    out = write_study_reports(tmp_path, act3, study_inputs())
    tables = sorted(p.name for p in (tmp_path / "tables").iterdir())
    assert tables == ["act3_probe.csv", "act3_probe.md", "act3_probe.tex", "notes.txt", "published.csv"]
    figures = sorted(p.stem for p in (tmp_path / "figures").iterdir())
    assert figures == sorted(f.name for t in act3[0].tables for f in t.figures)
    md = out["paths"]["md"].read_text(encoding="utf-8")
    assert all(f"figures/{name}.png" in md for name in figures)


@pytest.mark.parametrize("saved", [{}, {"p-causal-jitter50-F-0": {"protocols": {"cutoff": {"t": [37]}}}}],
                         ids=["absent", "unreadable"])
def test_absent_trajectories_leave_a_note(tmp_path: Path, saved: dict) -> None:
    inputs = study_inputs()
    inputs = Inputs(inputs.results, inputs.curves, {("act3", "probe", TRAJECTORIES): saved})
    out = write_study_reports(tmp_path, [s for s in REPORTS if s.study == "act3"], inputs)
    check_page(out["paths"]["html"])
    assert not (tmp_path / "figures" / "act3_trajectories.png").exists()
    assert "Figure act3_trajectories not drawn" in out["paths"]["md"].read_text(encoding="utf-8")


def test_missing_cells_folded_and_counted(tmp_path: Path) -> None:
    inputs = study_inputs(seeds=(0, 1))
    control = inputs[("act2", "control")]
    cells = pd.DataFrame([{"env": e, "schedule": s, "rung": r, "eval_seed": sd} for e, s, r, sd in itertools.product(
        ("Ant-v4", "Walker2d-v4"), ("periodic", "jitter50"), RUNGS, range(60))])
    results = {**inputs.results, ("act2", "control"): StageResults(control.rows, cells)}
    out = write_study_reports(tmp_path, [s for s in REPORTS if s.study == "act2"], Inputs(results))
    page = check_page(out["paths"]["html"])
    assert page.details == 1
    text = page.words
    assert "Missing cells: 696 (control: 696)" in text and "596 more in tables/act2_control_missing.csv" in text
    assert len(pd.read_csv(tmp_path / "tables" / "act2_control_missing.csv")) == 696
    # the same report once every cell is in: the earlier list of missing cells goes with them
    write_study_reports(tmp_path, [s for s in REPORTS if s.study == "act2"], inputs)
    assert not any((tmp_path / "tables").glob("act2_control_missing.*"))


def test_empty_root_report_is_short(tmp_path: Path) -> None:
    from orchestrator.config import load_profile
    from orchestrator.grid import plan
    from orchestrator.reports import write_reports
    from store.layout import Layout

    cfg = load_profile("paper")
    jobs = plan(cfg, "all")
    out = write_reports(Layout(tmp_path / "root"), jobs, cfg)
    html = out["paths"]["html"]
    page = check_page(html)
    assert html.stat().st_size < 40_000, html.stat().st_size
    assert page.details == 0   # paper budgets, and nothing to list
    assert not page.images   # no verdict has a result: no verdicts figure either
    text = page.words
    assert f"0 of {len(jobs)} planned jobs done" in text and "No results yet" in text
    assert not (tmp_path / "root" / "mlflow.db").exists()


@pytest.mark.skipif(not os.environ.get("ASYNCWM_SMOKE_ROOT"), reason="set ASYNCWM_SMOKE_ROOT to a finished smoke root")
def test_smoke_root_report(tmp_path: Path) -> None:
    from orchestrator.config import load_profile
    from orchestrator.grid import plan
    from orchestrator.reports import write_reports
    from store.layout import Layout

    root = tmp_path / "root"
    shutil.copytree(os.environ["ASYNCWM_SMOKE_ROOT"], root, symlinks=True)
    cfg = load_profile("smoke")
    out = write_reports(Layout(root), plan(cfg, "all"), cfg)
    page = check_page(out["paths"]["html"])
    assert len(page.images) == len(list((root / "report" / "figures").iterdir())) >= 4


def test_saved_files_read_from_the_artifact_folders(tmp_path: Path) -> None:
    from store.integrity import saved_files
    from store.layout import Layout

    layout = Layout(tmp_path)
    good = layout.artifacts_dir("probe", "k1") / TRAJECTORIES
    good.write_text('{"protocols": {}}')
    (layout.artifacts_dir("probe", "k2") / TRAJECTORIES).write_text("{not json")
    assert saved_files(layout, {"k1", "k2", "k3"}, "probe", TRAJECTORIES) == {"k1": {"protocols": {}}}


def test_provenance_names_where_jobs_ran_and_flags_a_stage_that_mixes_precisions() -> None:
    """SAC in fp32 beside bf16 trainings is normal (a stage without a model); one stage whose jobs ran
    in bf16 and fp32 is flagged, since a key names what a job computes, not its arithmetic."""
    base = _provenance()
    jobs = pd.DataFrame({"study": "act1", "stage": ["train_policy", "train", "train", "train"],
                         "key": list("pqrs"), "config_hash": "h1", "code_version": "v1",
                         "started_at": pd.to_datetime(["2026-01-01T10:00Z"] * 4),
                         "finished_at": pd.to_datetime(["2026-01-01T10:30Z"] * 4), "device": "cpu",
                         "precision": ["fp32", "bf16", "bf16", "bf16"], "hardware": "Xeon"})
    text = provenance_section(replace(base, jobs=jobs)).body
    assert "- Computed on: `cpu bf16 Xeon` (3 jobs), `cpu fp32 Xeon` (1 jobs)\n" in text and "mixed" not in text
    jobs.loc[3, "precision"] = "fp32"
    text = provenance_section(replace(base, jobs=jobs)).body
    assert "**mixed within a stage: act1/train**" in text and "act1/train_policy" not in text


def test_verdict_bounds_alone_are_not_another_config(tmp_path: Path) -> None:
    """`report --set verdicts...` changes the profile's hash but no job: provenance says so instead of flagging
    every committed job as computed under another config; a job of a really different config is still flagged."""
    import json

    from orchestrator.config import config_hash, load_profile
    from orchestrator.grid import plan
    from orchestrator.reports import provenance
    from store.layout import Layout

    ran = load_profile("smoke")
    judged = load_profile("smoke", ["verdicts.act3_bound_frac=0.01"])
    assert config_hash(ran) != config_hash(judged)
    jobs = [j for j in plan(judged, "act3") if j.stage == "toy_data"]
    layout = Layout(tmp_path / "root").ensure()
    (layout.root / "manifest.json").write_text(json.dumps(
        {"runs": [{"config": ran.model_dump(mode="json"), "profile": "smoke", "sets": [], "study": "act3"}]}))
    bounds_only = provenance(layout, jobs, judged).bounds_only
    assert bounds_only == {config_hash(ran)}
    committed = pd.DataFrame({"study": "act3", "stage": "toy_data", "key": [j.key for j in jobs[:2]],
                              "config_hash": [config_hash(ran), "0123456789abcdef"], "code_version": "v1",
                              "started_at": pd.Timestamp("2026-01-01T10:00Z"),
                              "finished_at": pd.Timestamp("2026-01-01T10:30Z")})
    text = provenance_section(Provenance("smoke", config_hash(judged), [], [], committed,
                                         bounds_only=bounds_only)).body
    assert "**1 committed jobs carry another hash**" in text
    only = provenance_section(Provenance("smoke", config_hash(judged), [], [], committed[:1],
                                         bounds_only=bounds_only)).body
    assert "carry another hash" not in only and "1 committed jobs were run with other verdict bounds" in only


# -- the verdicts: the report's first screen is one picture of every verdict, then the table, reasons folded --------
def _bounds():
    from jobs.config import VerdictSpec
    return VerdictSpec(alpha=0.05, act3_bound_frac=0.10, act1_bound=0.01, act2_bound_frac=0.10, act2_planner_frac=0.5,
                       act3_check_frac=0.30, finetune_gate_bound=0.002)


class Order(HTMLParser):
    """The tags of a page in order (tag, attrs), and the text inside each folded cell's summary and body."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.cells: list[dict[str, str]] = []
        self._where: str | None = None

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        self.tags.append((tag, a))
        if tag == "td" and a.get("class") == "folded":
            self.cells.append({"summary": "", "body": ""})
            self._where = "body"
        elif tag == "summary" and self._where:
            self._where = "summary"

    def handle_endtag(self, tag: str) -> None:
        if tag == "summary" and self._where:
            self._where = "body"
        elif tag == "td":
            self._where = None

    def handle_data(self, data: str) -> None:
        if self._where:
            self.cells[-1][self._where] += data


def test_the_report_leads_with_a_forest_plot_of_every_verdict_then_the_table_with_reasons_folded(tmp_path) -> None:
    from PIL import Image

    from analysis.report import FOLD_AT

    out = write_study_reports(tmp_path, REPORTS, study_inputs(), [provenance_section(_provenance())],
                              bounds=_bounds())
    page = check_page(out["paths"]["html"])
    assert page.h2[0].startswith("Verdicts")
    order = Order()
    order.feed(out["paths"]["html"].read_text(encoding="utf-8"))
    tags = [t for t, _ in order.tags]
    first_img, first_table = tags.index("img"), tags.index("table")
    assert first_img < first_table, "the verdicts figure comes before any table"
    assert order.tags[first_img][1]["alt"] == "verdicts"
    with Image.open(tmp_path / "figures" / "verdicts.png") as im:   # one row per verdict: the figure grows with them
        assert im.size[0] > 1000 and im.size[1] > 0.3 * 100 * len(out["verdicts"][0])
    verdicts = pd.read_csv(tmp_path / "tables" / "verdicts.csv")
    long = [r for r in verdicts["reason"].astype(str) if len(r) > FOLD_AT]
    assert long, "the synthetic verdicts have long reasons to fold"
    assert len(order.cells) == len(long)
    for cell, reason in zip(order.cells, long, strict=True):
        body = " ".join(cell["body"].split())
        assert body == " ".join(reason.split()), "the fold holds the whole reason"
        assert cell["summary"].endswith(" …") and len(cell["summary"]) <= FOLD_AT + 2
        assert " ".join(reason.split()).startswith(cell["summary"][:-2])
    # report.md keeps the reasons whole, in the table, and names the figure first
    md = out["paths"]["md"].read_text(encoding="utf-8")
    verdicts_md = md.split("## ")[1]
    assert verdicts_md.index("figures/verdicts.png") < verdicts_md.index("| prediction")
    assert "<details>" not in verdicts_md


def test_forest_rows_scale_by_the_bound_and_tolerate_other_columns(tmp_path) -> None:
    from analysis.figures import VERDICT_COLORS, forest_rows, verdicts_figure
    from analysis.style import FigureSkipped

    table = pd.DataFrame({"prediction": ["Act 3 P1: x", "Act 2: y", "Act 1: z", "fine-tuning: w"],
                          "setting": ["cutoff / causal", "", None, "s"],
                          "verdict": ["holds", "not run", "fails", "undecided"],
                          "estimate": [3.0, np.nan, 0.5, -0.02], "low": [2.0, np.nan, 0.25, -0.2],
                          "high": [4.0, np.nan, 0.75, 0.16], "bound": [1.0, np.nan, np.nan, 0.01],
                          "mde": [0.4, np.nan, 1.0, 0.3], "n_needed": [3, 0, 9, 120]})   # columns still to come
    rows = forest_rows(table)
    # no bound: drawn in its own units, and said so; a row with no number (not run) says nothing of units
    assert rows["label"].tolist() == ["Act 3 P1: x · cutoff / causal", "Act 2: y", "Act 1: z [own units]",
                                      "fine-tuning: w · s"]
    assert rows["color"].tolist() == [VERDICT_COLORS[v] for v in table["verdict"]]
    assert rows.loc[0, ["x", "low", "high"]].tolist() == [3.0, 2.0, 4.0]
    assert rows.loc[2, ["x", "low", "high"]].tolist() == [0.5, 0.25, 0.75]   # no bound: its own units
    assert np.allclose(rows.loc[3, ["x", "low", "high"]].astype(float), [-2.0, -20.0, 16.0])
    assert rows.loc[1, ["x", "low", "high"]].isna().all()
    path = verdicts_figure(table, tmp_path / "v.png")
    from PIL import Image
    with Image.open(path) as im:
        pixels = {tuple(p[:3]) for p in im.convert("RGB").getdata()}
    for verdict in table["verdict"]:
        rgb = tuple(int(VERDICT_COLORS[verdict][i:i + 2], 16) for i in (1, 3, 5))
        assert rgb in pixels, verdict
    with pytest.raises(FigureSkipped):
        verdicts_figure(table.iloc[:0], tmp_path / "none.png")
    with pytest.raises(FigureSkipped, match="no verdict has a result yet"):   # an empty root: no picture of nothing
        verdicts_figure(table.assign(verdict="not run"), tmp_path / "none.png")


def test_only_long_cells_of_a_reason_column_are_folded(tmp_path) -> None:
    from analysis.report import FOLD_AT, Section, fold_summary, render_html

    long = "not judged: the sensitivity check is undecided; " + "the data alone say more " * 6
    body = ("| prediction | reason | note |\n|---|---|---|\n"
            f"| a | short | {long} |\n| b | {long} | x |\n| c | `code` and **bold**: then more {'words ' * 20} | y |")
    html = render_html([Section("T", body)], tmp_path, "t")
    order = Order()
    order.feed(html)
    assert len(order.cells) == 2   # the long reasons; a long cell of another column is not folded
    assert order.cells[0]["summary"] == "not judged: the sensitivity check is undecided …"
    assert order.cells[1]["summary"].startswith("code and bold: then more words") and \
        len(order.cells[1]["summary"]) == FOLD_AT + 2   # no clause ends before the limit: cut there
    assert fold_summary("x" * 200).endswith(" …") and len(fold_summary("x" * 200)) == FOLD_AT + 2
    assert html.count("<details>") == 2 and "short</td>" in html


@pytest.mark.skipif(not os.environ.get("ASYNCWM_REPORT_ROOT"),
                    reason="set ASYNCWM_REPORT_ROOT to a finished root (any profile and study)")
def test_a_real_root_report_leads_with_its_verdicts(tmp_path: Path) -> None:
    """`asyncwm report` on a copy of a real root: the first image is the verdicts figure, every verdict row of
    verdicts.csv is a row of the page's first table, and each long reason is folded there and whole in the CSV."""
    import subprocess
    import sys

    from analysis.report import FOLD_AT

    root = tmp_path / "root"
    shutil.copytree(os.environ["ASYNCWM_REPORT_ROOT"], root, symlinks=True,
                    ignore=shutil.ignore_patterns("report", "driver.lock"))
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", "report", "--root", str(root)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    html = root / "report" / "report.html"
    page = check_page(html)
    order = Order()
    order.feed(html.read_text(encoding="utf-8"))
    imgs = [a for t, a in order.tags if t == "img"]
    assert imgs[0]["alt"] == "verdicts" and page.h2[0].startswith("Verdicts")
    verdicts = pd.read_csv(root / "report" / "tables" / "verdicts.csv")
    assert page.table_rows[0] == len(verdicts)
    assert len(order.cells) == sum(len(str(r)) > FOLD_AT for r in verdicts["reason"])
