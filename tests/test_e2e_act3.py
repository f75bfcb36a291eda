"""End to end through every layer: CLI -> Ray (local, 2 CPUs) -> workers -> MLflow + Parquet -> report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import fakes
import pandas as pd
import pytest
from conftest import copy_root
from mlflow import MlflowClient

from orchestrator.cli import main
from store.joblog import read_log

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def cli(*args, check=True, timeout=600):
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True,
                       timeout=timeout, env=ENV)
    if check and p.returncode != 0:
        raise AssertionError(f"asyncwm {' '.join(args)} -> {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def result_files(root: Path) -> dict[str, float]:
    return {str(p): p.stat().st_mtime_ns for p in (root / "results").rglob("*.parquet")}


def all_files(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*") if p.is_file()}


def runs_by_key(root: Path) -> dict[str, list[str]]:
    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    exps = {e.experiment_id: e.name for e in client.search_experiments()}
    out: dict[str, list[str]] = {}
    for eid, name in exps.items():
        for r in client.search_runs([eid], max_results=5000):
            if name == "Default":
                raise AssertionError("a run landed in the Default experiment")
            out.setdefault(r.data.tags["asyncwm.key"], []).append(r.info.status)
    return out


def test_smoke_act3_end_to_end_rerun_writes_nothing(tmp_path, smoke_act3):
    root = copy_root(smoke_act3[0], tmp_path / "smoke")    # conftest: the whole smoke act3 grid, run once
    assert "84 ran" in smoke_act3[1]
    files = result_files(root)
    assert len(files) == 84
    runs = runs_by_key(root)
    assert len(runs) == 84 and all(v == ["FINISHED"] for v in runs.values())
    cli("report", "--profile", "smoke", "--root", str(root))
    table = pd.read_csv(root / "report" / "tables" / "act3_probe.csv")
    assert list(table.columns) == ["protocol", "world", "schedule", "A-ZOH", "F-blind", "F", "target", "A-ZOH err",
                                   "F-blind err", "F err", "delta", "half_width", "n"]
    assert len(table) == 8 and (table["n"] == 3).all()
    assert (table.loc[table.world == "reveal", "target"] == 0).all()
    assert (table.loc[table.world == "causal", "target"] > 0).all()
    assert "act3_probe" in (root / "report" / "report.md").read_text() or "| protocol |" in (root / "report" / "report.md").read_text()
    before = all_files(root)
    p = cli("run", "--profile", "smoke", "--study", "act3", "--root", str(root))
    assert "nothing to do" in p.stderr
    assert all_files(root) == before                      # executes no job and writes nothing
    st = cli("status", "--profile", "smoke", "--root", str(root)).stdout
    assert "train" in st and "36" in st


NAN_SETS = ["--set", "seeds=[0]", "--set", "act3.worlds=[reveal]", "--set", "act3.schedules=[periodic]",
            "--set", "rungs=[F]", "--set", "train.lr=1e30"]


@pytest.fixture(scope="module")
def nan_run(tmp_path_factory):
    """One toy_data and one training whose loss overflows (lr 1e30), its probe blocked: (root, the run).
    The module's tests read it in order (the logs first), and re-run only on a copy."""
    root = tmp_path_factory.mktemp("nan") / "root"
    return root, cli("run", "--profile", "smoke", "--study", "act3", "--root", str(root), *NAN_SETS, check=False)


def test_what_waits_behind_a_blocked_job_is_blocked_too(tmp_path, monkeypatch, capsys):
    """A toy_data that can never fit the local cluster fails at once, before any cluster starts (a local
    cluster's CPUs are known beforehand); its training is blocked, and so is the probe behind the
    training (counted, not left out of the summary). Two schedules: the two refusals share one
    reason, which the run's lines and `status` say once."""
    root = tmp_path / "root"
    sets = [*NAN_SETS[:-2], "--set", "act3.schedules=[periodic,jitter50]"]
    p = cli("run", "--profile", "smoke", "--study", "act3", "--root", str(root), *sets,
            "--set", "resources.toy_data.num_cpus=99", check=False)
    assert p.returncode == 1 and "0 ran, 0 skipped, 2 failed, 4 blocked" in p.stderr, p.stderr
    assert "4 jobs blocked by failed dependencies" in p.stderr and "in flight -" not in p.stderr
    assert not (root / "mlflow.db").exists()              # no cluster: MLflow is opened by a run's first task
    reason = (f"needs 99 CPU (resources.toy_data) but the local Ray cluster has {os.cpu_count()} CPU in all "
              "(ray.num_cpus, else this machine's), so it could never start")
    # once in the jobs' lines, once in the closing list of failures
    assert p.stderr.count(reason) == 2 and "FAILED: the reason of [1] above" in p.stderr, p.stderr
    assert f"  2 jobs: {reason}" in p.stderr
    st = cli("status", "--root", str(root)).stdout
    assert st.count(reason) == 1 and f"2 jobs: {reason}" in st and st.count("toy_data world=reveal schedule=") == 2, st
    # a refusal for resources is no failed computation: the next run with settings that fit runs it (on a
    # scripted executor: that a refused job runs once it fits is the driver's decision, not Ray's)
    made = fakes.install(monkeypatch)
    assert main(["run", "--profile", "smoke", "--study", "act3", "--root", str(root), *sets]) == 0
    assert "6 ran, 0 skipped, 0 failed, 0 blocked" in capsys.readouterr().err
    assert len(made[0].submitted) == 6


def test_logs_of_a_failed_nan_job(nan_run):
    root, p = nan_run
    assert p.returncode == 1
    failed = cli("plan", "--root", str(root), "--json").stdout
    train = next(j["key"] for j in json.loads(failed)["jobs"] if j["stage"] == "train")
    out = cli("logs", train[:10], "--root", str(root)).stdout
    assert "state    failed" in out and "NonFiniteLossError" in out and "traceback:" in out
    assert "Traceback (most recent call last)" in read_log(root / "artifacts" / "train" / train / "job.log")
    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    exp = client.get_experiment_by_name("asyncwm-act3")
    (run,) = [r for r in client.search_runs([exp.experiment_id]) if r.data.tags["asyncwm.key"] == train]
    assert run.info.status == "FAILED" and [a.path for a in client.list_artifacts(run.info.run_id)] == ["job.log"]
    tail = cli("logs", train, "--root", str(root), "--tail", "2").stdout
    assert "last 2 lines of" in tail


def test_nan_loss_fails_job_with_reason_and_blocks_dependents(tmp_path, nan_run, monkeypatch, capsys):
    root, p = nan_run
    sets = NAN_SETS
    assert p.returncode == 1
    assert "non-finite training loss" in p.stderr and "1 jobs blocked" in p.stderr
    st = cli("status", "--profile", "smoke", "--root", str(root), *sets).stdout
    assert "NonFiniteLossError" in st
    # the probe behind the failed training is blocked, not pending: every state is a key, zero or not
    coverage = json.loads(cli("status", "--profile", "smoke", "--root", str(root), *sets, "--json").stdout)["coverage"]
    cov = {c["stage"]: c for c in coverage}
    assert cov["probe"]["blocked"] == 1 and cov["probe"]["pending"] == 0 and cov["train"]["failed"] == 1
    assert all(set(c) >= {"done", "failed", "running", "interrupted", "blocked", "pending", "total"} for c in coverage)
    runs = runs_by_key(root)
    assert sorted(s for v in runs.values() for s in v) == ["FAILED", "FINISHED"]  # toy_data ok, train failed
    root = copy_root(root, tmp_path / "nan")
    p = cli("run", "--profile", "smoke", "--study", "act3", "--root", str(root), *sets, check=False)
    assert "nothing" not in p.stderr and p.returncode == 1 and "re-run them with --retry-failed" in p.stderr
    assert len(runs_by_key(root)) == 2                    # not re-run without --retry-failed
    # --retry-failed submits the failed training again (on a scripted executor, where it fails again: a fresh
    # attempt's MLflow run and record are the worker's, asserted with real Ray by tests/test_fault_worker.py)
    made = fakes.install(monkeypatch, script={"train F": ["fail"]})
    assert main(["run", "--profile", "smoke", "--study", "act3", "--root", str(root), *sets, "--retry-failed"]) == 1
    assert made[0].submitted == ["train F"] and "1 jobs blocked" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [["--study", "act0"], ["--set", "act3.toy.episodes=-5"]])
def test_bad_input_before_any_job(tmp_path, bad):
    p = cli("run", "--profile", "smoke", "--root", str(tmp_path / "x"), *bad, check=False)
    assert p.returncode == 2 and not (tmp_path / "x").exists()
