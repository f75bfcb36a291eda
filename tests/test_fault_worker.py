"""Fault injection with real processes: a Ray worker SIGKILLed mid-training (docs/ARCHITECTURE.md §4).

The same for SAC (a worker killed mid-`train_policy`) is in tests/test_e2e_act1.py, where the
resumed cell is also compared bit for bit with the uninterrupted grid."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from mlflow import MlflowClient

# a real Ray worker killed (about 25 s): the driver's side (a lost task submitted again, bounded) is the default
# suite's on the scripted executor (test_driver_decisions.py::test_a_task_lost_with_its_node_is_submitted_again_bounded),
# a training's resume from its epoch checkpoint is test_train.py's
pytestmark = pytest.mark.slow

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
ONE_CELL = ["--set", "seeds=[0]", "--set", "act3.worlds=[causal]", "--set", "act3.schedules=[jitter50]",
            "--set", "rungs=[F]", "--set", "train.epochs=12", "--set", "act3.toy.episodes=300"]


def test_worker_sigkill_mid_training_resumes_from_epoch_checkpoint(tmp_path):
    root = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", "--profile", "smoke", "--study", "act3",
                             "--root", str(root), *ONE_CELL], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    killed_at = None
    deadline = time.time() + 240
    while time.time() < deadline and killed_at is None:
        for ck in (root / "artifacts" / "train").glob("*/epoch.json"):
            epoch = json.loads(ck.read_text())["epoch"]
            running = list((root / "ledger" / "running").glob("*.json"))
            if epoch >= 3 and running:
                rec = json.loads(running[0].read_text())
                if rec.get("stage") == "train":
                    os.kill(int(rec["pid"]), signal.SIGKILL)      # the Ray worker running the training
                    killed_at = epoch
        time.sleep(0.05)
    out, _ = proc.communicate(timeout=300)
    assert killed_at is not None, out
    print(f"worker killed after epoch {killed_at} of 12")
    assert proc.returncode == 0, out
    files = list((root / "results").rglob("*.parquet"))
    assert len(files) == 3                                  # toy_data, train, probe: each committed once
    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    exp = client.get_experiment_by_name("asyncwm-act3")
    runs = [r for r in client.search_runs([exp.experiment_id]) if r.data.tags["stage"] == "train"]
    assert sorted(r.info.status for r in runs) == ["FINISHED", "KILLED"]
    fin = next(r for r in runs if r.info.status == "FINISHED")
    assert fin.data.metrics["resumed_from_epoch"] >= killed_at  # continued from its last epoch checkpoint
    assert fin.data.metrics["epochs_run"] == 12
    # the curve the report draws is whole: epochs up to the resume point from the killed attempt, the rest
    # from the finished one (each attempt flushes its points at every epoch's validation)
    from store.curves import step_metrics
    from store.layout import Layout
    curve = step_metrics(f"sqlite:///{root}/mlflow.db", "act3", "train", ["val_loss"], root=Layout(root).store_id)
    assert list(curve["step"]) == list(range(1, 13))
    killed = next(r for r in runs if r.info.status == "KILLED")
    assert len(client.get_metric_history(killed.info.run_id, "val_loss")) >= killed_at
    # the job's log (`asyncwm logs`): both attempts, each epoch's line, the resume between them
    from store.joblog import read_log
    log = read_log(root / "artifacts" / "train" / fin.data.tags["asyncwm.key"] / "job.log")
    resumed = int(fin.data.metrics["resumed_from_epoch"])
    first, second = log.split("=== asyncwm attempt")[1:]
    assert f"epoch {killed_at}/12: step " in first and "resumed" not in first
    line = f"resumed after epoch {resumed} (step "
    assert line in second and second.index(line) < second.index("\nepoch ")   # before its first epoch line
    assert f"epoch {resumed + 1}/12: step " in second and "epoch 12/12: step " in second and "val_loss " in second
