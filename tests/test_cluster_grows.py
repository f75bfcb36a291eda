"""A cluster joined with `--address` that gains a node during the run: the driver uses it.

On a real cluster the workers often join after the driver has started (a head with no CPUs of
its own, workers that first run a start check). The driver used to size what fits once, from
the cluster as it was at the start, so a run begun on a one-CPU cluster stayed one job at a time
however many nodes joined. Here a real `ray.cluster_utils.Cluster` (a 1-CPU head on 127.0.0.1)
runs the smoke Act 3 grid through `asyncwm run --address`, a second 1-CPU node joins once the
first jobs are in, and the result rows' start and finish times must show jobs running side by side.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # read when ray is first imported

import pandas as pd
import pytest

# a real cluster of nodes (about 55 s on 2 cores): the decision it exercises (what fits follows the joined
# cluster's size) is the default suite's, on the scripted executor: test_driver_decisions.py::
# test_a_joined_cluster_that_grows_admits_more_at_once
pytestmark = pytest.mark.slow


@pytest.fixture
def head(monkeypatch):
    """A Ray head with 1 CPU on 127.0.0.1 and nothing else (nodes are added by the test)."""
    import ray._private.ray_constants as ray_constants
    from ray.cluster_utils import Cluster

    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        yield c
    finally:
        c.shutdown()


def overlaps(rows: pd.DataFrame) -> int:
    """Jobs whose [started_at, finished_at] interval overlaps another job's (a long training beside a
    run of short probes counts each of them, not only the pair that starts next to each other)."""
    spans = list(zip(pd.to_datetime(rows.started_at), pd.to_datetime(rows.finished_at), strict=True))
    return sum(1 for i, (s, e) in enumerate(spans)
               if any(s < e2 and s2 < e for j, (s2, e2) in enumerate(spans) if j != i))


def test_a_node_that_joins_during_the_run_gets_jobs(tmp_path, head):
    root, log_path = tmp_path / "runs", tmp_path / "driver.log"
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    with log_path.open("w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", "--profile", "smoke", "--study",
                                 "act3", "--address", head.address, "--root", str(root)],
                                env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            deadline = time.time() + 240
            while len(list((root / "results").rglob("*.parquet"))) < 3:   # the run is under way, one at a time
                assert proc.poll() is None and time.time() < deadline, log_path.read_text()
                time.sleep(0.2)
            joined = pd.Timestamp.now(tz="UTC")
            head.add_node(num_cpus=1)
            head.wait_for_nodes()
            assert proc.wait(timeout=480) == 0, log_path.read_text()
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, 9)
    out = log_path.read_text()
    assert "84 ran, 0 skipped, 0 failed, 0 blocked" in out, out
    assert "the Ray cluster now has 2 CPU and 0 GPU" in out, out
    rows = pd.concat(pd.read_parquet(p, columns=["key", "started_at", "finished_at"]).iloc[:1]
                     for p in (root / "results").rglob("*.parquet"))
    before = rows[pd.to_datetime(rows.finished_at) <= joined]
    assert len(before) >= 3 and overlaps(before) == 0        # one CPU: one job at a time
    assert overlaps(rows) >= 10, rows.sort_values("started_at")   # two CPUs after the join: side by side
