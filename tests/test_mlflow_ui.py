"""The MLflow UI on a local root: `mlflow ui` bound to 127.0.0.1 serves a run of every study, with its artifacts,
through the REST API the UI itself uses. The server is always terminated; every wait is bounded.

The root is a small one made here (one run per study, logged as the workers log them), or a copy of a finished
smoke root when ``ASYNCWM_SMOKE_ROOT`` names one.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from jobs.names import STUDIES

START_TIMEOUT_S = 180   # a loaded 2-core machine takes tens of seconds to start the server
STAGE_OF = {"act1": "train", "act2": "control", "act3": "probe", "finetune": "finetune"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _small_root(root: Path) -> Path:
    """One FINISHED run per study with a step metric, a job log and a best.json artifact."""
    from store.layout import Layout
    from store.tracking import JobRun, init_tracking

    layout = Layout(root).ensure()
    ids = init_tracking(layout.mlflow_uri, layout.mlartifacts, STUDIES)
    for study, stage in STAGE_OF.items():
        folder = root / "artifacts" / stage / f"key-{study}"
        folder.mkdir(parents=True)
        (folder / "job.log").write_text("hello\n")
        (folder / "best.json").write_text(json.dumps({"epoch": 1, "val_loss": 0.5}))
        with JobRun.start(layout.mlflow_uri, ids[study], f"key-{study}", f"{stage} {study}",
                          {"study": study, "stage": stage, "seed": "0"}) as run:
            run.log_curve("val_loss", [(1, 0.9), (2, 0.5)])
            run.log_artifact(folder / "job.log")
            run.log_artifact(folder / "best.json")
    return root


def _call(base: str, path: str, body: dict | None = None, timeout: float = 30) -> dict:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(base + path, data=data, headers={"Content-Type": "application/json"},
                                 method="POST" if body is not None else "GET")
    with urllib.request.urlopen(req, timeout=timeout) as resp:
        return json.loads(resp.read() or b"{}")


def _wait_ready(base: str, proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"mlflow ui exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(base + "/health", timeout=5) as resp:
                if resp.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(1)
    pytest.fail(f"mlflow ui not ready after {START_TIMEOUT_S} s:\n{log.read_text()[-3000:]}")


def _stop(proc: subprocess.Popen) -> None:
    """Terminate the server's process group (it was started in a session of its own), then kill it."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=20)


def test_mlflow_ui_serves_a_run_of_each_study(tmp_path: Path) -> None:
    smoke = os.environ.get("ASYNCWM_SMOKE_ROOT")
    root = tmp_path / "root"
    if smoke:
        shutil.copytree(smoke, root, symlinks=True)
    else:
        _small_root(root)
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = tmp_path / "mlflow-ui.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "mlflow", "ui", "--backend-store-uri",
                                 f"sqlite:///{root}/mlflow.db", "--host", "127.0.0.1", "--port", str(port),
                                 "--workers", "1"],
                                stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path, start_new_session=True)
    try:
        _wait_ready(base, proc, log)
        experiments = _call(base, "/api/2.0/mlflow/experiments/search", {"max_results": 100})["experiments"]
        by_name = {e["name"]: e["experiment_id"] for e in experiments}
        for study in STUDIES:
            runs = _call(base, "/api/2.0/mlflow/runs/search", {
                "experiment_ids": [by_name[f"asyncwm-{study}"]], "max_results": 5,
                "filter": "attributes.status = 'FINISHED'"})["runs"]
            assert runs, f"no finished run of {study}"
            run = runs[0]
            tags = {t["key"]: t["value"] for t in run["data"]["tags"]}
            assert tags["study"] == study and tags["asyncwm.key"]
            if not smoke:   # runs made here carry their artifacts and a step metric
                files = _call(base, f"/api/2.0/mlflow/artifacts/list?run_id={run['info']['run_id']}")["files"]
                assert {"best.json", "job.log"} <= {f["path"] for f in files}
                history = _call(base, f"/api/2.0/mlflow/metrics/get-history?run_id={run['info']['run_id']}"
                                      "&metric_key=val_loss")["metrics"]
                assert [m["step"] for m in history] == [1, 2]
    finally:
        _stop(proc)
    assert proc.poll() is not None
