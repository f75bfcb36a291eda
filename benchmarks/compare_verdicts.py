"""Two reports' verdicts side by side: which predictions got the same verdict, which flipped.

    python benchmarks/compare_verdicts.py ROOT_A ROOT_B [--labels bf16 fp32] [--skip "Act 3"]

Each ROOT is a store root after `asyncwm report` (its report/tables/verdicts.csv is read), or a verdicts.csv
itself. Rows are matched on (prediction, setting), the setting without its trailing parenthesis (a
rung's own numbers); a row only one side has is shown with an empty other side. Prints a Markdown table
and the count of verdicts that differ; the exit status is 0 either way (it compares, it does not judge).
Used for the precision check: the same studies run under `--set precision=bf16` and `fp32`.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.render import to_markdown  # noqa: E402  (the project's pipe tables: escapes | in cells)


def read(where: str) -> pd.DataFrame:
    path = Path(where)
    if path.is_dir():
        path = path / "report" / "tables" / "verdicts.csv"
    if not path.is_file():
        raise SystemExit(f"compare_verdicts: {path} not found (run `asyncwm report --root ROOT` first)")
    table = pd.read_csv(path)
    table["setting"] = table["setting"].map(lambda s: re.sub(r" \(.*\)$", "", str(s)))
    return table


def shown(row: pd.Series, side: str) -> str:
    est = row.get(f"estimate_{side}")
    if pd.isna(est):
        return ""
    return f"{est:+.4g} ({row[f'low_{side}']:.3g}..{row[f'high_{side}']:.3g})"


def compare(a: pd.DataFrame, b: pd.DataFrame, labels: tuple[str, str]) -> tuple[str, int, int]:
    """(Markdown table, verdicts that differ, rows)."""
    x, y = labels
    m = a.merge(b, on=["prediction", "setting"], how="outer", suffixes=(f"_{x}", f"_{y}"))
    same = m[f"verdict_{x}"] == m[f"verdict_{y}"]
    t = pd.DataFrame({"prediction": m["prediction"], "setting": m["setting"]})
    for side in (x, y):
        t[side] = m[f"verdict_{side}"].fillna("—")
        t[f"{side} estimate (interval)"] = [shown(r, side) for _, r in m.iterrows()]
    t["same"] = same.map({True: "yes", False: "**no**"})
    return to_markdown(t), int((~same).sum()), len(m)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="example: python benchmarks/compare_verdicts.py runs/bf16 runs/fp32 "
                                        "--labels bf16 fp32 --skip 'Act 3'")
    ap.add_argument("a", help="first root (or its verdicts.csv)")
    ap.add_argument("b", help="second root (or its verdicts.csv)")
    ap.add_argument("--labels", nargs=2, default=("a", "b"), metavar=("A", "B"), help="column labels")
    ap.add_argument("--skip", action="append", default=[], metavar="PREFIX",
                    help="leave out predictions starting with PREFIX (repeatable)")
    args = ap.parse_args(argv)
    if args.labels[0] == args.labels[1]:
        ap.error("--labels must differ")
    a, b = read(args.a), read(args.b)
    for prefix in args.skip:
        a, b = (t[~t["prediction"].astype(str).str.startswith(prefix)] for t in (a, b))
    text, differ, rows = compare(a, b, tuple(args.labels))
    print(text)
    print(f"\nverdicts that differ: {differ} of {rows}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
