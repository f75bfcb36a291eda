"""Layout paths and the running/failed ledger."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from store import ledger
from store.atomic import pid_alive
from store.layout import Layout


def test_layout_paths(tmp_path: Path) -> None:
    layout = Layout(tmp_path / "root")
    root = (tmp_path / "root").resolve()
    assert layout.results_dir == root / "results"
    assert layout.mlflow_uri == f"sqlite:///{root}/mlflow.db"
    assert layout.mlartifacts == root / "mlartifacts"
    assert layout.mlartifacts_uri == (root / "mlartifacts").as_uri()
    assert layout.report_dir == root / "report"
    assert layout.ledger_dir == root / "ledger"
    assert not root.exists()  # properties create nothing
    art = layout.artifacts_dir("train", "abc123")
    assert art == root / "artifacts" / "train" / "abc123" and art.is_dir()
    assert layout.result_path("act1", "train", "k") == (root / "results" / "study=act1" / "stage=train" / "k.parquet")
    assert Layout(root, tracking_uri_override="http://127.0.0.1:5000").mlflow_uri.startswith("http")


def test_layout_relative_root_is_absolute(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert Layout(Path("runs")).root == tmp_path.resolve() / "runs"


def test_running_records(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    ledger.mark_running(layout, "k1", {"stage": "train", "study": "act1", "cell": "Ant F s0"})
    ledger.mark_running(layout, "k2", {"pid": 2**22 + 12345, "stage": "probe"})  # a dead pid
    ledger.mark_running(layout, "k3", {"pid": 1, "host": "elsewhere"})
    recs = {r["key"]: r for r in ledger.running(layout)}
    assert set(recs) == {"k1", "k2", "k3"}
    assert recs["k1"]["pid"] == os.getpid() and recs["k1"]["host"] == socket.gethostname()
    assert recs["k1"]["cell"] == "Ant F s0" and "started_at" in recs["k1"]
    assert recs["k1"]["alive"] is True
    assert recs["k2"]["alive"] is False
    assert recs["k3"]["alive"] is None  # other host: unknown
    ledger.clear_running(layout, "k1")
    ledger.clear_running(layout, "k1")  # idempotent
    assert {r["key"] for r in ledger.running(layout)} == {"k2", "k3"}
    assert not list(layout.ledger_dir.rglob(".*"))


def test_a_zombie_worker_is_not_alive(tmp_path: Path) -> None:
    # a worker that has exited but whose parent has not reaped it yet still answers kill(pid, 0)
    layout = Layout(tmp_path)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        ledger.mark_running(layout, "k", {"pid": child.pid, "stage": "train"})
        assert [r["alive"] for r in ledger.running(layout)] == [True]
        child.kill()
        deadline = time.monotonic() + 10
        while Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
            assert time.monotonic() < deadline, "the killed child never became a zombie"
            time.sleep(0.01)
        os.kill(child.pid, 0)                    # the zombie still answers the signal-0 probe ...
        assert [r["alive"] for r in ledger.running(layout)] == [False]   # ... but counts as dead
        assert not pid_alive(child.pid) and pid_alive(os.getpid()) and not pid_alive(0)
    finally:
        child.kill()
        child.wait()
    assert not pid_alive(child.pid)              # reaped: gone


def test_failure_records(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    assert ledger.failures(layout) == []
    ledger.mark_running(layout, "k1", {"stage": "train"})
    ledger.record_failure(layout, "k1", {"stage": "train"}, "NonFiniteLossError: nan", "Tb 1")
    ledger.record_failure(layout, "k1", {"stage": "train"}, "again", "x" * 50_000)
    ledger.record_failure(layout, "k2", None, "boom", "")
    fails = {f["key"]: f for f in ledger.failures(layout)}
    assert set(fails) == {"k1", "k2"}
    assert fails["k1"]["attempts"] == 2 and fails["k1"]["reason"] == "again"
    assert len(fails["k1"]["traceback"]) <= ledger.MAX_TRACEBACK_CHARS + 10
    assert fails["k1"]["first_failed_at"] <= fails["k1"]["failed_at"]
    assert ledger.running(layout) == []  # a failure clears the running record
    assert ledger.failure(layout, "k2")["reason"] == "boom"
    ledger.clear_failure(layout, "k1")
    assert [f["key"] for f in ledger.failures(layout)] == ["k2"]
    assert ledger.failure(layout, "k1") is None


def test_bad_key_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        ledger.mark_running(Layout(tmp_path), "../evil", {})
