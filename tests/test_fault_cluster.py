"""Fault injection with real processes: a node of a 2-node Ray cluster is lost mid-sweep (docs/ARCHITECTURE.md §4).

The cluster is a real multi-node `ray.cluster_utils.Cluster` (one GCS, a raylet per node, all on
127.0.0.1); the sweep is `asyncwm run --address <gcs>` in its own process, so it joins the cluster
as a driver exactly as it would join a remote one. While a training runs on the second node that
node is killed (every process of it, SIGKILL); a fresh node joins so capacity remains. Ray's own
retries are off (`ray.max_retries=0`, tests/test_fault_worker.py covers them), so the lost task
reaches the driver (`NodeDiedError` / `WorkerCrashedError`): a cluster's fault, not the job's
(`orchestrator.executor.classify`). The driver submits it again, records no failure, and the grid
completes: the re-run resumes from the epoch checkpoint on the shared store, and MLflow ends with
one FINISHED run per key and no RUNNING run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # read when ray is first imported

import pytest
from mlflow import MlflowClient

from store.atomic import pid_alive

pytestmark = pytest.mark.slow

SETS = ["--set", "seeds=[0, 1]", "--set", "train.epochs=30",      # 8 toy_data + 24 train + 24 probe
        "--set", "ray.max_retries=0"]
N_JOBS = 56


def cli_args(*args: str) -> list[str]:
    return [sys.executable, "-m", "orchestrator.cli", *args]


def ppid(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])   # field 4, after the parenthesised command name


def descends_from(pid: int, ancestor: int, depth: int = 6) -> bool:
    for _ in range(depth):
        pid = ppid(pid)
        if pid is None or pid <= 1:
            return False
        if pid == ancestor:
            return True
    return False


def raylet_pid(node) -> int:
    return node.all_processes["raylet"][0].process.pid


@pytest.fixture
def cluster(monkeypatch):
    """Head (1 CPU; the driver attaches to it) + a worker node (1 CPU), shut down at the end."""
    import ray._private.ray_constants as ray_constants
    from ray.cluster_utils import Cluster

    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)   # bind 127.0.0.1 even if ray was imported
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        c.add_node(num_cpus=1)
        c.wait_for_nodes()
        yield c
    finally:
        c.shutdown()


@pytest.fixture
def driver_proc():
    """Holds the `asyncwm run` process; kills its whole session if the test ends early."""
    procs: list[subprocess.Popen] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)


def committed(root: Path) -> list[str]:
    return [p.stem for p in (root / "results").rglob("*.parquet")]


def running_on(root: Path, raylet: int) -> list[dict]:
    """Ledger running records of train jobs whose worker process is a child of `raylet`."""
    out = []
    for f in (root / "ledger" / "running").glob("*.json"):
        try:
            rec = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if rec.get("stage") == "train" and descends_from(int(rec["pid"]), raylet):
            out.append(rec)
    return out


def test_lose_a_node_mid_sweep_grid_completes(tmp_path, cluster, driver_proc):
    root = tmp_path / "runs"
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}   # carries the cluster's RAY_AUTH_MODE
    plan = subprocess.run(cli_args("plan", "--profile", "smoke", "--study", "act3", "--root", str(root), *SETS,
                                   "--json"), capture_output=True, text=True, env=env, check=True, timeout=120)
    planned = {j["key"] for j in json.loads(plan.stdout)["jobs"] if j["study"] == "act3"}
    assert len(planned) == N_JOBS

    log = (tmp_path / "driver.log").open("w")
    proc = subprocess.Popen(cli_args("run", "--profile", "smoke", "--study", "act3", "--address", cluster.address,
                                     "--root", str(root), *SETS), env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    driver_proc.append(proc)
    (worker,) = cluster.worker_nodes
    victim, deadline = None, time.time() + 300
    while victim is None and time.time() < deadline and proc.poll() is None:
        if len(committed(root)) >= 3:
            for rec in running_on(root, raylet_pid(worker)):
                ck = root / "artifacts" / "train" / rec["key"] / "epoch.json"
                if ck.exists() and json.loads(ck.read_text())["epoch"] >= 2:   # its MLflow run exists
                    victim = {**rec, "epoch": json.loads(ck.read_text())["epoch"]}
                    break
        time.sleep(0.05)
    driver_log = lambda: (tmp_path / "driver.log").read_text()  # noqa: E731
    assert victim is not None, "no training ever ran on the second node\n" + driver_log()
    n_at_kill = len(committed(root))
    cluster.remove_node(worker, allow_graceful=False)               # SIGKILL raylet & co: the node is lost
    t_lost = time.time()
    while pid_alive(int(victim["pid"])) and time.time() - t_lost < 30:  # its workers die with their raylet
        time.sleep(0.1)
    assert not pid_alive(int(victim["pid"])), "the lost node's worker outlived its raylet"
    cluster.add_node(num_cpus=1)                                    # a fresh node: capacity remains

    rc = proc.wait(timeout=600)
    log.close()
    out = driver_log()
    assert rc == 0, out
    assert 0 < n_at_kill < N_JOBS
    assert f"{N_JOBS} ran, 0 skipped, 0 failed, 0 blocked" in out, out
    assert "its task was lost with its worker or node (" in out and "submitting it again (1 of 2)" in out, out

    keys = committed(root)
    assert len(keys) == len(set(keys)) == N_JOBS and set(keys) == planned   # every key committed exactly once
    assert not list((root / "ledger" / "failed").glob("*.json"))
    assert not list((root / "ledger" / "running").glob("*.json"))

    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    runs: dict[str, list] = {}
    for exp in client.search_experiments():
        for r in client.search_runs([exp.experiment_id], max_results=5000):
            assert exp.name == "asyncwm-act3", f"run {r.info.run_name} in experiment {exp.name}"
            runs.setdefault(r.data.tags["asyncwm.key"], []).append(r)
    assert set(runs) == planned
    for key, rs in runs.items():
        statuses = [r.info.status for r in rs]
        assert statuses.count("FINISHED") == 1, (key, statuses)
        assert "RUNNING" not in statuses, (key, statuses)
    lost = runs[victim["key"]]
    assert sorted(r.info.status for r in lost) == ["FINISHED", "KILLED"]        # the lost attempt, the re-run
    fin = next(r for r in lost if r.info.status == "FINISHED")
    assert fin.data.metrics["resumed_from_epoch"] >= victim["epoch"]             # resumed from the shared checkpoint
    assert fin.data.metrics["epochs_run"] == 30
    assert fin.data.tags["asyncwm.attempt"] == "2"
