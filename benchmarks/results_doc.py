"""Write the current results into docs/RESULTS.md, the README's headline table and its picture, from a real root.

    asyncwm report --root ROOT          # first: the report's tables and figures under ROOT/report/
    python benchmarks/results_doc.py ROOT [--readme README.md] [--results docs/RESULTS.md]

Each study the root has results for replaces its own block of docs/RESULTS.md (between the
``<!-- results:STUDY begin -->`` and ``end`` markers): which run (profile, code version, dates, jobs), the machine
(the rows' ``hardware`` and ``precision``; the CPU kind and flags of this host when it is the host the rows name),
the per-stage job times, the report's tables for that study and its verdict rows. Blocks of studies the root has no
results for are left as they are (they say which run they came from). With Act 3 in the root, the README's headline
block (``<!-- headline begin -->``) gets the Act 3 probe's Δ(ttr) rows, the verdict tally of Act 3 and of every study, the
report's reading line (which nulls are validated, by which instrument check), and
``docs/img/act3_trajectories.png`` (the probe's first pair) is copied from the report. Nothing here is typed in: every number is read from ROOT.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import sys
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.registry import REPORTS, verdict_reading, verdict_tally  # noqa: E402
from analysis.render import format_value, to_markdown  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PREFIX = {"act1": "Act 1", "act2": "Act 2", "act3": "Act 3", "finetune": "fine-tuning"}
PICTURE = ("act3_trajectories", "docs/img/act3_trajectories.png")
ROW_COLUMNS = ["key", "study", "stage", "code_version", "profile", "started_at", "finished_at", "wall_s", "host",
               "device", "precision", "hardware"]


def cpu_kind() -> str:
    """This host's CPU: model name, core count and the flags that decide bf16 (AMX, AVX512-BF16)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return f"{os.cpu_count()} cores"
    model = re.search(r"^model name\s*:\s*(.+)$", info, re.M)
    flags = sorted(set(re.findall(r"\b(amx[a-z_]*|avx512_bf16)\b", info)))
    return (f"{model.group(1).strip() if model else 'unknown CPU'}, {os.cpu_count()} cores, "
            f"{' '.join(flags) if flags else 'no AMX, no AVX512-BF16'}")


def study_rows(root: Path, study: str) -> pd.DataFrame:
    """One row per committed job of ``study`` (its provenance columns), from the root's Parquet results."""
    files = sorted((root / "results" / f"study={study}").glob("stage=*/*.parquet"))
    if not files:
        return pd.DataFrame(columns=ROW_COLUMNS)
    import pyarrow.parquet as pq
    frames = []
    for f in files:
        names = pq.read_schema(f).names
        t = pq.read_table(f, columns=[c for c in ROW_COLUMNS if c in names]).slice(0, 1).to_pandas()
        frames.append(t)
    return pd.concat(frames, ignore_index=True)


def _minutes(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} m {s:02d} s" if h else f"{m} m {s:02d} s"


def completeness(root: Path) -> str:
    """The report's own count of planned and done jobs ("84 of 84 planned jobs done, 0 failed, ..."), or ""."""
    md = root / "report" / "report.md"
    found = re.search(r"\d+ of \d+ planned jobs done[^.;\n]*", md.read_text(encoding="utf-8")) if md.is_file() else None
    return found.group(0).replace("\\", "") if found else ""


def run_line(rows: pd.DataFrame, machine: str, complete: str = "") -> str:
    """Which run the block comes from: profile, code version, jobs, dates, wall, machine."""
    start, end = pd.to_datetime(rows["started_at"], utc=True), pd.to_datetime(rows["finished_at"], utc=True)
    kinds = rows.groupby(["hardware", "device", "precision"], dropna=False).size()
    ran = "; ".join(f"{h} {d} {p} ({n} jobs)" for (h, d, p), n in kinds.items())
    codes = ", ".join(f"`{c}`" for c in sorted(rows["code_version"].astype(str).unique()))
    profiles = ", ".join(f"`{p}`" for p in sorted(rows["profile"].astype(str).unique()))
    return (f"- Run: profile {profiles}, code version {codes}, {len(rows)} jobs, first started "
            f"{start.min():%Y-%m-%d %H:%M} UTC, last finished {end.max():%Y-%m-%d %H:%M} UTC "
            f"({_minutes((end.max() - start.min()).total_seconds())} from first start to last finish)"
            f"{f'; the report: {complete}' if complete else ''}\n"
            f"- Machine: {machine}\n- Computed on: {ran}")


def stage_table(rows: pd.DataFrame) -> str:
    g = rows.groupby("stage", sort=False)["wall_s"]
    t = pd.DataFrame({"stage": list(g.groups), "jobs": g.size().values, "mean job wall (s)": g.mean().values,
                      "max (s)": g.max().values, "summed": [_minutes(s) for s in g.sum().values]})
    return to_markdown(t)


def verdict_rows(verdicts: pd.DataFrame, study: str) -> pd.DataFrame:
    v = verdicts[verdicts["prediction"].astype(str).str.startswith(PREFIX[study])]
    interval = [f"{format_value(lo)}..{format_value(hi)}" for lo, hi in zip(v["low"], v["high"], strict=True)]
    return pd.DataFrame({"prediction": v["prediction"], "setting": v["setting"], "verdict": v["verdict"],
                         "estimate": v["estimate"], "interval": interval, "n": v["n"], "bound": v["bound"]})


def study_block(root: Path, study, rows: pd.DataFrame, verdicts: pd.DataFrame | None, machine: str) -> str:
    tables = root / "report" / "tables"
    parts = [run_line(rows, machine, completeness(root)), "Job times (`asyncwm status` reads the same rows):", stage_table(rows)]
    for spec in study.tables:
        md = tables / f"{spec.name}.md"
        if md.is_file():
            parts.append(f"`{spec.name}` — {md.read_text(encoding='utf-8').strip()}")
    if verdicts is not None:
        v = verdict_rows(verdicts, study.study)
        if len(v):
            parts.append("Verdicts (reasons in the report's `tables/verdicts.csv`):\n\n" + to_markdown(v))
    return "\n\n".join(parts)


def replace_block(text: str, name: str, body: str) -> str:
    begin, end = f"<!-- {name} begin -->", f"<!-- {name} end -->"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise SystemExit(f"results_doc: no {begin} ... {end} block to replace")
    return pattern.sub(lambda _: f"{begin}\n{body.strip()}\n{end}", text)


def headline(root: Path, verdicts: pd.DataFrame | None, rows: pd.DataFrame) -> str:
    probe = pd.read_csv(root / "report" / "tables" / "act3_probe.csv")
    probe = probe[probe["delta"].notna()]   # a cell with no complete pair yet has no Δ to show
    t = pd.DataFrame({"protocol": probe["protocol"], "world": probe["world"], "schedule": probe["schedule"],
                      "Δ(ttr) = F − F-blind": probe["delta"], "± 95 % half-width": probe["half_width"],
                      "n seeds": probe["n"], "true separation": probe["target"]})
    code = ", ".join(sorted(rows["code_version"].astype(str).unique()))
    hw = ", ".join(sorted(rows["hardware"].astype(str).unique()))
    when = pd.to_datetime(rows["finished_at"], utc=True).max()
    tally = verdict_tally(verdicts[verdicts["prediction"].astype(str).str.startswith("Act 3")]) \
        if verdicts is not None else ""
    complete = completeness(root)
    every = ""
    if verdicts is not None and not verdicts.empty:   # every study's tally and the report's reading line
        every = (f"\n\nEvery study of that run: {verdict_tally(verdicts).removeprefix('**Tally** — ')}"
                 + (f"\n\n{reading}" if (reading := verdict_reading(verdicts)) else ""))
    return (to_markdown(t) + f"\n\nAct 3 at the `{'`, `'.join(sorted(rows['profile'].astype(str).unique()))}` "
            f"budgets, code `{code}`, {hw}, {when:%Y-%m-%d}" + (f" ({complete})" if complete else "") + f". {tally}"
            + every)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path, help="a store root on which `asyncwm report` has run")
    ap.add_argument("--results", type=Path, default=REPO / "docs" / "RESULTS.md")
    ap.add_argument("--readme", type=Path, default=REPO / "README.md")
    ap.add_argument("--picture", type=Path, default=REPO / PICTURE[1], help="where the README's picture goes")
    ap.add_argument("--machine", default=None,
                    help="the machine the run ran on, in words (default: this host's CPU when the rows name it)")
    args = ap.parse_args(argv)
    root = args.root
    if not (root / "report" / "tables").is_dir():
        print(f"results_doc: {root}/report/tables is missing: run `asyncwm report --root {root}` first",
              file=sys.stderr)
        return 1
    vpath = root / "report" / "tables" / "verdicts.csv"
    verdicts = pd.read_csv(vpath) if vpath.is_file() else None
    text = args.results.read_text(encoding="utf-8")
    done = []
    for study in REPORTS:
        rows = study_rows(root, study.study)
        if rows.empty:
            continue
        hosts = set(rows["host"].astype(str))
        machine = args.machine or (cpu_kind() if hosts == {socket.gethostname()} else ", ".join(
            sorted(set(rows["hardware"].astype(str)))) + f" (hosts {', '.join(sorted(hosts))})")
        text = replace_block(text, f"results:{study.study}", study_block(root, study, rows, verdicts, machine))
        done.append(study.study)
        if study.study == "act3":
            readme = args.readme.read_text(encoding="utf-8")
            args.readme.write_text(replace_block(readme, "headline", headline(root, verdicts, rows)),
                                   encoding="utf-8")
            fig = root / "report" / "figures" / f"{PICTURE[0]}.png"
            if fig.is_file():
                args.picture.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(fig, args.picture)
    if not done:
        print(f"results_doc: {root} has no results", file=sys.stderr)
        return 1
    args.results.write_text(text, encoding="utf-8")
    print(f"results_doc: {', '.join(done)} written to {args.results}"
          + (f"; the headline of {args.readme} and {args.picture} from act3" if "act3" in done else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
