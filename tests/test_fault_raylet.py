"""Fault injection with real processes: the local Ray cluster's raylet SIGKILLed mid-run.

A dead cluster is no job's failure (docs/OPERATING.md): the driver starts a new local cluster, submits
what the old one held again, and the grid completes with no failure recorded; `status` shows none.

This is the real-Ray test of the driver's restart path. Every decision of the driver is tested in the
default suite against a scripted executor (tests/test_driver_decisions.py); each keeps one real-Ray
test, those with a cluster of their own under `pytest -m slow`:

- submission order and warm-up: every real run (tests/conftest.py's smoke Act 1 grid);
- refusal before a cluster starts: tests/test_e2e_act3.py::test_what_waits_behind_a_blocked_job_is_blocked_too
  (its first run; the re-run that fits moved to the fake);
- a job's own exception stays its failure, its dependents blocked: tests/test_e2e_act3.py's `nan_run`;
- cancel on SIGINT (`-m slow`): tests/test_operate.py::test_sigint_cancels_cleanly_then_resume_completes;
- a worker lost and retried by Ray (`-m slow`): tests/test_fault_worker.py;
- a joined cluster that grows (`-m slow`): tests/test_cluster_grows.py; a node lost (`-m slow`):
  tests/test_fault_cluster.py;
- the cluster restarted after its raylet died (`-m slow`): this module.

Every job goes through the same `workers.runner.execute` on either executor; on Ray in the default
suite: the smoke Act 1 grid (tests/conftest.py `smoke_act1`: SAC, collection, training, evaluation,
the latched control) and Act 3's failing run (`nan_run`); the smoke Act 3 grid runs inline. Tests whose subject is the store, the manifest, the lock, the
bucket, the report or the secrets run their jobs with `--executor inline` (in the driver's process,
no cluster start): tests/test_operate.py (but its Ctrl-C test), test_disk_full.py,
test_report_during_run.py, test_remote_root.py, test_secrets.py, test_integrity.py's run, and the
Act 2 and fine-tuning end-to-end runs; tests/test_e2e_act1.py::test_same_job_key_twice_gives_identical_metrics
checks that an inline run's rows equal the Ray grid's, bit for bit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from store import ledger
from store.layout import Layout

# a real raylet killed (about 50 s): the decisions (restart, resubmit, bounded, the stop line and a plain run that
# finishes) are the default suite's on the scripted executor (test_driver_decisions.py)
pytestmark = pytest.mark.slow

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
ONE_CELL = ["--set", "seeds=[0]", "--set", "act3.worlds=[causal]", "--set", "act3.schedules=[jitter50]",
            "--set", "rungs=[F]", "--set", "train.epochs=12", "--set", "act3.toy.episodes=300"]


def children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def raylet_of(driver: int) -> int | None:
    """The raylet the driver process `driver` started (a descendant named `raylet`)."""
    todo = [driver]
    while todo:
        pid = todo.pop()
        try:
            if Path(f"/proc/{pid}/comm").read_text().strip() == "raylet":
                return pid
        except OSError:
            continue
        todo += children(pid)
    return None


def test_a_killed_raylet_is_no_jobs_failure_the_cluster_restarts_and_the_grid_completes(tmp_path):
    root = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", "--profile", "smoke", "--study", "act3",
                             "--root", str(root), *ONE_CELL], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    killed = None
    try:
        deadline = time.time() + 300
        while time.time() < deadline and killed is None and proc.poll() is None:
            for ck in (root / "artifacts" / "train").glob("*/epoch.json"):
                if json.loads(ck.read_text())["epoch"] >= 2 and (raylet := raylet_of(proc.pid)) is not None:
                    os.kill(raylet, signal.SIGKILL)         # the cluster's raylet, while a training runs
                    killed = raylet
            time.sleep(0.05)
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
    assert killed is not None, out
    assert proc.returncode == 0, out
    assert "the local Ray cluster failed (" in out and "starting a new one (restart 1 of 2)" in out, out
    assert "3 ran, 0 skipped, 0 failed, 0 blocked" in out, out
    assert "FAILED" not in out and "Traceback" not in out
    assert len(list((root / "results").rglob("*.parquet"))) == 3   # toy_data, train, probe: each committed once
    assert ledger.failures(Layout(root)) == []
    st = subprocess.run([sys.executable, "-m", "orchestrator.cli", "status", "--root", str(root), "--json"],
                        capture_output=True, text=True, env=ENV, timeout=120)
    status = json.loads(st.stdout)
    assert status["failures"] == [] and all(c["failed"] == 0 and c["done"] == c["total"] for c in status["coverage"])
