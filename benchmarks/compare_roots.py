"""Compare the result rows of two store roots: the check that a refactor kept behaviour.

    python benchmarks/compare_roots.py ROOT_BEFORE ROOT_AFTER [--rtol 0]

Rows are matched on (study, stage, cell fields, protocol, tier, horizon, metric) — not on the
job key, so a change that re-keys jobs (a spec field renamed) is still compared cell by cell —
and every value is compared (exactly with the default --rtol 0). Provenance columns (times,
host, code version, config hash) are ignored; attempt-dependent metrics listed in IGNORED too.
Prints a per-(study, stage) summary and exits 1 when anything differs or is missing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.dataset as pads

ID = ["study", "stage", "env", "world", "schedule", "rung", "seed", "eval_seed", "arm", "protocol", "tier",
      "horizon", "metric"]
IGNORED = {"wall_s", "train_wall_s", "policy_wall_s", "ft_wall_s"}     # wall-clock metrics, if any were stored


def load(root: Path) -> pd.DataFrame:
    ds = pads.dataset(root / "results", format="parquet", partitioning="hive")
    df = ds.to_table().to_pandas()
    df = df[~df["metric"].isin(IGNORED)]
    cols = [c for c in ID if c in df.columns]
    for c in cols:
        df[c] = df[c].astype("string").fillna("<null>")
    # a job may write several rows of one identity (one `return` per control episode): number them in file order
    df = df.sort_values(["key", *cols], kind="stable")
    df["occurrence"] = df.groupby(cols, dropna=False).cumcount().astype("string")
    return df[[*cols, "occurrence", "value"]]


def compare(a: pd.DataFrame, b: pd.DataFrame, rtol: float) -> tuple[pd.DataFrame, int]:
    cols = [c for c in [*ID, "occurrence"] if c in a.columns and c in b.columns]
    dup_a, dup_b = a.duplicated(cols).sum(), b.duplicated(cols).sum()
    if dup_a or dup_b:
        print(f"warning: duplicated row identities (before {dup_a}, after {dup_b}); comparing first occurrences")
    m = a.drop_duplicates(cols).merge(b.drop_duplicates(cols), on=cols, how="outer", suffixes=("_a", "_b"),
                                      indicator=True)
    va, vb = m["value_a"].to_numpy(float), m["value_b"].to_numpy(float)
    both = m["_merge"] == "both"
    same = np.isclose(va, vb, rtol=rtol, atol=0.0, equal_nan=True) if rtol else ((va == vb) | (np.isnan(va) & np.isnan(vb)))
    m["status"] = np.where(~both, m["_merge"].map({"left_only": "only_before", "right_only": "only_after"}),
                           np.where(same, "equal", "differs"))
    rel = np.abs(va - vb) / np.maximum(np.abs(va), 1e-300)
    m["rel_diff"] = np.where(both, rel, np.nan)
    summary = m.groupby(["study", "stage", "status"]).size().unstack(fill_value=0)
    bad = int((m["status"] != "equal").sum())
    return summary, bad, m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--rtol", type=float, default=0.0, help="relative tolerance (default 0: bit-identical)")
    ap.add_argument("--show", type=int, default=10, help="rows that differ to print")
    args = ap.parse_args(argv)
    summary, bad, m = compare(load(args.before), load(args.after), args.rtol)
    print(summary.to_string())
    n = len(m)
    print(f"\n{n} rows compared; {n - bad} equal, {bad} differ or are missing (rtol {args.rtol:g})")
    if bad:
        worst = m[m["status"] != "equal"].sort_values("rel_diff", ascending=False)
        print(worst.drop(columns=["_merge"]).head(args.show).to_string())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
