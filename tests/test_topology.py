"""The Docker topology (docker/compose.yaml) without Docker, on 127.0.0.1 only.

A Ray head and a Ray worker node (separate raylets, one GCS: `ray.cluster_utils.Cluster`), an
`mlflow server` process with a sqlite backend and proxied artifacts, and `asyncwm run --address
... --tracking-uri http://...` as its own process (the compose `driver` service) run the smoke
act3 grid to the end; `report` and `query` then read the store and the server. While everything
runs, every socket that a process started here listens on must be a loopback address
(docs/ARCHITECTURE.md §4: services listen on 127.0.0.1). A second test checks the same for the local cluster
that the driver starts itself when no `--address` is given.

Measured here (Ray 2.61, MLflow 3.18, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0): the GCS, raylets,
core workers (the driver's and every task worker's), dashboard agents, runtime-env agents and the
MLflow server all bind 127.0.0.1 (Ray's gRPC servers show as the IPv4-mapped ::ffff:127.0.0.1);
nothing binds 0.0.0.0, [::] or a non-loopback interface.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # read when ray is first imported

import pytest
from mlflow import MlflowClient

pytestmark = pytest.mark.slow

LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
MLFLOW = str(Path(sys.executable).with_name("mlflow"))


def cli_args(*args: str) -> list[str]:
    return [sys.executable, "-m", "orchestrator.cli", *args]


# -- processes and sockets -------------------------------------------------------------------
def descendants(root_pid: int) -> set[int]:
    """Every live process below `root_pid` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    out, todo = set(), [root_pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


_SS_PID = re.compile(r'\("([^"]*)",pid=(\d+)')


def listening(pids: set[int]) -> set[tuple[str, int, str, int]]:
    """(address, port, process name, pid) of every TCP/UDP socket that one of `pids` listens on."""
    out = subprocess.run(["ss", "-ltunpH"], capture_output=True, text=True, check=True).stdout
    found = set()
    for line in out.splitlines():
        parts = line.split()
        if len(parts) < 6:
            continue
        addr, _, port = parts[4].rpartition(":")
        addr = addr.strip("[]").split("%", 1)[0]
        for name, pid in _SS_PID.findall(line):
            if int(pid) in pids:
                found.add((addr, int(port) if port.isdigit() else -1, name, int(pid)))
    return found


class SocketWatch:
    """Accumulates the listening sockets of this test's process tree (sampled while things run)."""

    def __init__(self) -> None:
        self.seen: set[tuple[str, int, str, int]] = set()

    def sample(self) -> None:
        self.seen |= listening(descendants(os.getpid()))

    def names(self) -> set[str]:
        return {name for _, _, name, _ in self.seen}

    def ports(self) -> set[int]:
        return {port for _, port, _, _ in self.seen}

    def non_loopback(self) -> list[tuple[str, int, str, int]]:
        return sorted(s for s in self.seen if s[0] not in LOOPBACK)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_session(proc: subprocess.Popen) -> None:
    """SIGTERM the process group (started with start_new_session), then SIGKILL what is left."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)       # also children that outlive their parent
    except ProcessLookupError:
        pass
    if proc.poll() is None:
        proc.wait(timeout=20)


# -- fixtures --------------------------------------------------------------------------------
@pytest.fixture
def cluster(monkeypatch):
    """A Ray head (1 CPU; the driver attaches to it) and a worker node (1 CPU) on 127.0.0.1."""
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
def mlflow_server(tmp_path):
    """`mlflow server` on 127.0.0.1:<free port>, sqlite backend, proxied artifacts; yields its URI."""
    port = free_port()
    log = (tmp_path / "mlflow-server.log").open("w")
    proc = subprocess.Popen([MLFLOW, "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
                             "--backend-store-uri", f"sqlite:///{tmp_path}/srv.db",
                             "--artifacts-destination", str(tmp_path / "art")],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            # no job-execution runner (10 huey consumers: slow to start and stop here)
                            env={**{k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"},
                                 "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 120
        while True:
            assert proc.poll() is None, (tmp_path / "mlflow-server.log").read_text()
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert time.time() < deadline, "mlflow server did not answer /health\n" + (
                tmp_path / "mlflow-server.log").read_text()
            time.sleep(0.5)
        yield {"uri": uri, "port": port, "proc": proc}
    finally:
        stop_session(proc)
        log.close()


@pytest.fixture
def procs():
    """Processes a test starts (each in its own session); stopped if the test ends early."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        stop_session(p)


def run_watched(args: list[str], env: dict, log_path: Path, watch: SocketWatch, procs: list, timeout: float) -> int:
    log = log_path.open("w")
    proc = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    procs.append(proc)
    deadline = time.time() + timeout
    try:
        while proc.poll() is None:
            assert time.time() < deadline, f"{' '.join(args)} ran past {timeout}s\n" + log_path.read_text()
            watch.sample()
            time.sleep(0.5)
    finally:
        log.close()
    return proc.returncode


# -- tests -----------------------------------------------------------------------------------
def test_cluster_plus_mlflow_server_full_smoke_act3(tmp_path, cluster, mlflow_server, procs):
    root = tmp_path / "runs"
    uri = mlflow_server["uri"]
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}   # carries the cluster's RAY_AUTH_MODE
    watch = SocketWatch()
    watch.sample()
    rc = run_watched(cli_args("run", "--profile", "smoke", "--study", "act3", "--address", cluster.address,
                              "--tracking-uri", uri, "--root", str(root)),
                     env, tmp_path / "driver.log", watch, procs, timeout=540)
    out = (tmp_path / "driver.log").read_text()
    assert rc == 0, out
    assert "84 ran, 0 skipped, 0 failed, 0 blocked" in out, out
    keys = [p.stem for p in (root / "results").rglob("*.parquet")]
    assert len(keys) == len(set(keys)) == 84
    assert not (root / "mlflow.db").exists()                       # everything went to the server

    # every run is on the server: one FINISHED run per key, in asyncwm-act3
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("asyncwm-act3")
    runs = client.search_runs([exp.experiment_id], max_results=5000)
    assert sorted(r.data.tags["asyncwm.key"] for r in runs) == sorted(keys)
    assert {r.info.status for r in runs} == {"FINISHED"}
    default = client.get_experiment_by_name("Default")
    assert default is None or not client.search_runs([default.experiment_id])

    p = subprocess.run(cli_args("report", "--profile", "smoke", "--root", str(root)), env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    table = list(csv.DictReader((root / "report" / "tables" / "act3_probe.csv").open()))
    assert len(table) == 8 and all(row["n"] == "3" for row in table)
    assert (root / "report" / "report.md").is_file()

    def query(*extra: str) -> list[dict]:
        q = subprocess.run(cli_args("query", "--tracking-uri", uri, "--study", "act3", "--filter", "rung=F",
                                    "--metric", "peak_separation", "--format", "csv", *extra),
                           env=env, capture_output=True, text=True, timeout=300)
        assert q.returncode == 0, q.stdout + q.stderr
        return list(csv.DictReader(io.StringIO(q.stdout)))

    # `--filter rung=F` keeps every FINISHED run of rung F: 12 train + 12 probe (worlds x schedules x seeds)
    rows = query()
    assert len(rows) == 24
    assert sorted(r["stage"] for r in rows) == ["probe"] * 12 + ["train"] * 12
    assert all(r["rung"] == "F" and r["status"] == "FINISHED" for r in rows)
    assert {"peak_separation.cutoff", "peak_separation.sensor_faithful"} <= set(rows[0])
    for r in rows:                                                  # the metric belongs to the probe runs
        assert (r["peak_separation.cutoff"] != "") == (r["stage"] == "probe"), r
    probes = query("--stage", "probe")                              # one row per FINISHED F probe run
    assert len(probes) == 12 and len({r["key"] for r in probes}) == 12
    assert all(float(r["peak_separation.cutoff"]) >= 0 for r in probes)

    # everything this test started listened on loopback only
    watch.sample()
    seen = watch.names()
    assert {"gcs_server", "raylet"} <= seen, sorted(watch.seen)
    assert int(cluster.address.rsplit(":", 1)[1]) in watch.ports()  # the GCS
    assert mlflow_server["port"] in watch.ports()                   # the MLflow server
    assert any(name.startswith("ray::") for name in seen), sorted(watch.seen)   # task workers were sampled
    assert len({pid for _, _, name, pid in watch.seen if name == "raylet"}) == 2   # both nodes
    print("listening sockets seen:", *sorted(watch.seen), sep="\n  ")
    assert watch.non_loopback() == [], watch.non_loopback()


def test_local_cluster_started_by_driver_binds_loopback(tmp_path, procs):
    """`asyncwm run` without --address starts its own Ray cluster: loopback only, like the server."""
    root = tmp_path / "runs"
    one_cell = ["--set", "seeds=[0]", "--set", "act3.worlds=[causal]", "--set", "act3.schedules=[jitter50]",
                "--set", "rungs=[F]", "--set", "train.epochs=20"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    watch = SocketWatch()
    rc = run_watched(cli_args("run", "--profile", "smoke", "--study", "act3", "--root", str(root), *one_cell),
                     env, tmp_path / "driver.log", watch, procs, timeout=300)
    out = (tmp_path / "driver.log").read_text()
    assert rc == 0, out
    assert "3 ran" in out, out
    seen = watch.names()
    assert {"gcs_server", "raylet"} <= seen, sorted(watch.seen)
    print("listening sockets seen:", *sorted(watch.seen), sep="\n  ")
    assert watch.non_loopback() == [], watch.non_loopback()
    plan = json.loads(subprocess.run(cli_args("plan", "--profile", "smoke", "--study", "act3", "--root", str(root),
                                              *one_cell, "--json"), env=env, capture_output=True, text=True,
                                     check=True, timeout=120).stdout)
    assert plan["states"] == {"done": 3}
