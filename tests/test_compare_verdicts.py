"""benchmarks/compare_verdicts.py: two verdict tables matched on (prediction, setting), flips counted."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "compare_verdicts.py"


def _table(rows):
    return pd.DataFrame(rows, columns=["prediction", "setting", "verdict", "estimate", "low", "high"])


def test_flips_are_counted_and_a_rungs_parenthesis_does_not_split_a_row(tmp_path):
    a = _table([("Act 1: no ttr effect (pooled)", "cutoff / pooled", "holds", 0.001, -0.002, 0.004),
                ("Act 2 check: the learned planner controls", "Ant-v4 / every schedule (F 0.61)", "holds", 0.6, 0.55, 0.65),
                ("Act 3 P1: ttr helps under causal jitter", "cutoff / causal / jitter50", "holds", 3.0, 2.0, 4.0),
                ("only in a", "x", "fails", 1.0, 0.5, 1.5)])
    b = _table([("Act 1: no ttr effect (pooled)", "cutoff / pooled", "undecided", 0.012, 0.001, 0.023),
                ("Act 2 check: the learned planner controls", "Ant-v4 / every schedule (F 0.58)", "holds", 0.58, 0.52, 0.64),
                ("Act 3 P1: ttr helps under causal jitter", "cutoff / causal / jitter50", "fails", 0.1, -1.0, 1.2)])
    (tmp_path / "a" / "report" / "tables").mkdir(parents=True)
    a.to_csv(tmp_path / "a" / "report" / "tables" / "verdicts.csv", index=False)   # a root
    b.to_csv(tmp_path / "b.csv", index=False)                                       # a file
    p = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "a"), str(tmp_path / "b.csv"),
                        "--labels", "bf16", "fp32", "--skip", "Act 3"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    body = [x for x in lines if x.startswith("| ") and not x.startswith("| prediction")]
    assert len(body) == 3                                   # Act 3 left out; the Ant rows matched despite (F ...)
    flipped = next(x for x in body if x.startswith("| Act 1"))
    assert "| holds | +0.001 (-0.002..0.004) | undecided | +0.012 (0.001..0.023) | **no** |" in flipped
    assert any(x.startswith("| Act 2 check") and x.endswith("| yes |") for x in body)
    assert "| only in a | x | fails | +1 (0.5..1.5) | — |  | **no** |" in body       # one side only
    assert lines[-1] == "verdicts that differ: 2 of 3"


def test_a_root_without_a_report_is_said(tmp_path):
    p = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), str(tmp_path)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1 and "run `asyncwm report --root ROOT` first" in p.stderr
