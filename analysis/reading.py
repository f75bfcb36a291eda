"""The report's reading line: what the verdicts let one claim, in one paragraph above the verdicts table.

A "no ttr effect" is claimed as a validated null only where that study's own instrument check holds (docs/METHOD.md; the
method: without a positive control "no effect found" cannot be told from an insensitive model or metric): Act 1 by
its latched control, per protocol; Act 2 by its planner check, per env; fine-tuning by its gate and Act 1's check;
Act 3 by its sensitivity check. Act 3's toy detecting the effect (P1) is a different model and budget and
validates no other study's null. The rows' verdicts already carry these gates (`analysis.verdicts`); this line
names them.
"""

from __future__ import annotations

import pandas as pd

P1 = "Act 3 P1: ttr helps under causal jitter"
NULLS = ("Act 1: no ttr effect", "Act 1: no dose-response", "Act 2: ttr does not help", "Act 2: no cell",
         "Act 2: no ttr effect", "fine-tuning: no ttr effect", "Act 3 P2", "Act 3 P3", "Act 3 P4")
CHECKS = {"Act 1": "Act 1 check:", "Act 2": "Act 2 check:", "Act 3": "Act 3 check:"}


def _first(reason: object) -> str:
    return str(reason).split(";")[0]


def _checks(table: pd.DataFrame, study: str) -> str:
    rows = table[table["prediction"].astype(str).str.startswith(CHECKS[study])]
    rows = rows[rows["verdict"] != "not run"] if study != "Act 1" else rows
    if rows.empty:
        return ""
    good = [str(s).split(" (")[0] for s, v in zip(rows["setting"], rows["verdict"], strict=True) if v == "holds"]
    bad = [f"{str(s).split(' (')[0]}: {v}, {_first(r)}"
           for s, v, r in zip(rows["setting"], rows["verdict"], rows["reason"], strict=True) if v != "holds"]
    parts = []
    if good:
        parts.append(f"holds for {', '.join(good)}")
    if bad:
        parts.append(f"does not hold for {'; '.join(bad)}")
    return f"{study}'s instrument check {' and '.join(parts)}"


def _p1(table: pd.DataFrame) -> str:
    p1 = table[table["prediction"] == P1]
    if p1.empty or p1.iloc[0]["verdict"] == "not run":
        return ""
    row = p1.iloc[0]
    shown = f"Δ(ttr) {row['estimate']:.3g}, interval {row['low']:.3g}..{row['high']:.3g}, n {int(row['n'])}"
    said = {"holds": "detected the predicted effect", "fails": "did not detect the predicted effect"}
    what = said.get(row["verdict"], f"has not decided ({_first(row['reason'])})")
    return (f"Act 3's toy positive control {what} (P1 {row['verdict']}: {shown}); it is a different model and "
            "budget, so it validates no other study's null")


def verdict_reading(table: pd.DataFrame) -> str:
    """The reading line (module docstring); "" for a table without any "no effect" row that ran."""
    if table.empty:
        return ""
    pred = table["prediction"].astype(str)
    nulls = table[pred.str.startswith(NULLS)]
    if nulls.empty or (nulls["verdict"] == "not run").all():
        return ""
    held = nulls[nulls["verdict"] == "holds"]
    valid = "; ".join(f"{p} ({s})" for p, s in zip(held["prediction"], held["setting"], strict=True))
    parts = [f"validated nulls (a \"no effect\" that holds where its study's own instrument check holds): "
             f"{valid}" if valid else "no \"no ttr effect\" is a validated null here: each either did not hold or "
             "was not judged because its study's instrument check does not hold"]
    studies = {"Act 1": "Act 1", "Act 2": "Act 2", "Act 3": "Act 3"}
    for study in studies:
        if pred.str.startswith(study).any() and (text := _checks(table, study)):
            parts.append(text)
    if (pred.str.startswith("Act 1").any() and not pred.str.startswith(CHECKS["Act 1"]).any()
            and (table.loc[pred.str.startswith("Act 1"), "verdict"] != "not run").any()):
        parts.append("Act 1's latched control is not in this plan, so its nulls are not validated")
    if text := _p1(table):
        parts.append(text)
    return "**Reading** — " + ". ".join(parts) + "."
