"""`asyncwm report` and `asyncwm status` as separate processes while `asyncwm run` commits results."""

import os
import subprocess
import sys
import time

import pandas as pd
from conftest import run_here

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver (no Ray: not the subject)
ARGS = ["--profile", "smoke", "--study", "act3", "--set", "seeds=[0, 1]", "--set", "act3.toy.episodes=12"]


def cli(*args):
    """`report` / `status` in this process (conftest.run_here) while the run's own process writes."""
    return run_here(*args, env=ENV, check=False)


def test_report_and_status_while_a_run_writes(tmp_path):
    root = str(tmp_path / "r")
    run = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", *ARGS, "--root", root],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    seen_rows, reports, partial_reports = [], 0, 0
    try:
        deadline = time.monotonic() + 120       # report/status on a root that does not exist yet exit 1 (by design)
        while not (tmp_path / "r" / "results").exists() and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        while run.poll() is None:
            rep = cli("report", *ARGS, "--root", root)
            assert rep.returncode == 0, rep.stdout + rep.stderr      # no read error on half-written state
            assert "Traceback" not in rep.stderr
            if run.poll() is None:
                reports += 1
            table = pd.read_csv(tmp_path / "r" / "report" / "tables" / "act3_probe.csv")
            seen_rows.append(int(table["n"].sum()))
            verdicts = pd.read_csv(tmp_path / "r" / "report" / "tables" / "verdicts.csv")
            # read from the missing-cells file, not from the verdicts' own words: while P1's cell (cutoff /
            # causal / jitter50) lacks a result, P1 is not decided
            gaps = tmp_path / "r" / "report" / "tables" / "act3_probe_missing.csv"
            missing = pd.read_csv(gaps) if gaps.exists() else pd.DataFrame(columns=["protocol", "world", "schedule"])
            p1_open = ((missing["protocol"] == "cutoff") & (missing["world"] == "causal")
                       & (missing["schedule"] == "jitter50")).any()
            p1 = verdicts[verdicts["prediction"].str.startswith("Act 3 P1")].iloc[0]
            if p1_open:
                partial_reports += 1
                assert p1["verdict"] in ("undecided", "not run"), p1.to_dict()
            waiting = verdicts["reason"].astype(str).str.contains("planned cells of its scope have no result")
            if waiting.any():
                assert f"{int(waiting.sum())} undecided until their missing cells are in" in rep.stdout
            st = cli("status", *ARGS, "--root", root, "--json")
            assert st.returncode == 0, st.stderr
            time.sleep(1.0)   # a few reports overlap the run; back to back they would mostly slow it
        out = run.stdout.read()
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, out
    print(f"{reports} reports overlapped the run")
    assert reports >= 2, f"only {reports} reports overlapped the run"
    assert partial_reports >= 1, "no report saw P1's cell incomplete"
    final = cli("report", *ARGS, "--root", root)
    assert "act3_probe: 8 rows, 0 missing cells" in final.stdout
    assert "undecided until their missing cells" not in final.stdout
    assert seen_rows == sorted(seen_rows)                            # coverage only grows
    assert int(pd.read_csv(tmp_path / "r" / "report" / "tables" / "act3_probe.csv")["n"].sum()) == 8 * 2
