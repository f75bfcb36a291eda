"""An MLflow tracking server that goes away is not a job's failure: the job records nothing, the driver stops
with one line (as for a full disk), a cancel does not wait for the server, and MLflow's retries are bounded."""

from __future__ import annotations

import io
import os
import socket
import time

import pytest
from mlflow.exceptions import MlflowException

from orchestrator.config import load_profile
from orchestrator.grid import plan
from store import ledger
from store.layout import Layout
from workers.runner import execute, tracking_gone


@pytest.fixture
def dead_server() -> str:
    with socket.socket() as probe:      # a port nothing listens on once closed
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    return f"http://127.0.0.1:{port}"


def test_only_mlflow_errors_against_a_dead_server_count_as_the_server_gone(dead_server) -> None:
    try:
        raise MlflowException("API request to endpoint /api/2.0/mlflow/runs/create failed")
    except MlflowException as exc:
        mlflow_error = exc
    assert tracking_gone(mlflow_error, dead_server).startswith(f"the MLflow tracking server {dead_server} stopped "
                                                               "answering (connection refused")
    assert tracking_gone(ValueError("nan at step 3"), dead_server) is None      # the job's own error
    try:
        raise RuntimeError("while logging") from mlflow_error                   # wrapped: still the server
    except RuntimeError as exc:
        assert tracking_gone(exc, dead_server) is not None
    with socket.socket() as live:                                               # a server that answers
        live.bind(("127.0.0.1", 0))
        live.listen()
        assert tracking_gone(mlflow_error, f"http://127.0.0.1:{live.getsockname()[1]}") is None
    assert tracking_gone(mlflow_error, "sqlite:///x.db") is None                # no server to lose


def test_a_job_whose_server_is_gone_records_no_failure(tmp_path, dead_server, monkeypatch) -> None:
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    layout = Layout(tmp_path / "root").ensure()
    job = next(j for j in plan(load_profile("smoke"), "act3") if j.stage == "toy_data")
    res = execute(job.to_json(), str(layout.root), dead_server, "1", {"profile": "smoke", "device": "cpu"})
    assert res["status"] == "failed" and res["store_error"].startswith("the MLflow tracking server")
    assert ledger.failures(layout) == [] and ledger.running(layout) == []
    assert not layout.result_path(job.study, job.stage, job.key).exists()


def test_mlflow_retries_are_bounded_by_default() -> None:
    """MLflow's own defaults (7 retries, backoff factor 2) hold each call about 4 minutes against a dead server."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_HTTP_REQUEST_")}
    code = ("import store._mlflow, os; from mlflow.environment_variables import MLFLOW_HTTP_REQUEST_MAX_RETRIES as R, "
            "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR as B; print(R.get(), B.get())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.split() == ["4", "1"]   # (set with os.environ.setdefault: a user's own value stays)


def test_a_cancel_does_not_wait_for_a_dead_server(tmp_path, dead_server) -> None:
    from orchestrator.driver import close_cancelled

    layout = Layout(tmp_path / "root").ensure()
    job = next(j for j in plan(load_profile("smoke"), "act3") if j.stage == "toy_data")
    ledger.mark_running(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                          "pid": os.getpid(), "host": "here"})
    out, t0 = io.StringIO(), time.monotonic()
    assert close_cancelled({1: job}, {job.key}, layout, dead_server, ["1"], out) == set()
    assert time.monotonic() - t0 < 10 and ledger.running(layout) == []
    assert "cancelled 1 submitted jobs (1 had started); their MLflow runs stay open: no tracking server answers " \
           "(connection refused), and the next run closes them" in out.getvalue()


def test_the_stop_line_names_the_remedy(tmp_path) -> None:
    from orchestrator.resources import StoreUnwritable, WorkerStoreError, stop_if_store_error

    out = io.StringIO()
    with pytest.raises(StoreUnwritable):
        stop_if_store_error(WorkerStoreError("the MLflow tracking server http://h:1 stopped answering (refused)"),
                            Layout(tmp_path), [], out)
    assert "stopped: the MLflow tracking server http://h:1 stopped answering (refused); 0 of 0 jobs done, " \
           "committed results are intact; start the server again, then resume with: asyncwm run --root" \
           in out.getvalue()


def test_a_job_that_loses_the_server_mid_stage_records_no_failure(tmp_path, dead_server) -> None:
    """The stage raised because logging its curve failed (MLflow's error), and the server no longer answers:
    no failure record, no MLflow call (which would only wait), the driver is told to stop; a job's own error
    while the server is down is still its failure."""
    from workers.runner import _failed

    class Run:   # a JobRun whose every call would fail: none must be made
        def __getattr__(self, name):
            raise AssertionError(f"MLflow called: {name}")

    layout = Layout(tmp_path / "root").ensure()
    job = next(j for j in plan(load_profile("smoke"), "act3") if j.stage == "toy_data")
    try:
        raise MlflowException("API request to endpoint /api/2.0/mlflow/runs/log-batch failed")
    except MlflowException as exc:
        res = _failed(job, layout, Run(), None, None, exc, "here", time.perf_counter(), dead_server)
    assert res["store_error"].startswith("the MLflow tracking server") and ledger.failures(layout) == []
    try:
        raise FloatingPointError("non-finite training loss at step 3") from None
    except FloatingPointError as exc:
        res = _failed(job, layout, type("R", (), {"finish": lambda *a, **k: None, "log_artifact": lambda *a: None})(),
                      type("C", (), {"flush": lambda self: None})(), None, exc, "here", time.perf_counter(),
                      dead_server)
    assert "store_error" not in res and res["reason"].startswith("FloatingPointError: non-finite")
    assert [f["key"] for f in ledger.failures(layout)] == [job.key]
