"""Act 1 through every layer with tiny budgets: the DAG, the tables, determinism of a job key."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
from conftest import SMOKE_ACT1_SEEDS, assert_no_null_holds, copy_root, run_here
from mlflow import MlflowClient

from store.joblog import read_log

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
ONE = ["--set", "act1.envs=[HalfCheetah-v4]", "--set", "act1.schedules=[jitter50]", "--set", "seeds=[0]",
       "--set", "rungs=[F]"]


def cli(*args):
    """`asyncwm ARGS` in this process (conftest.run_here), exit 0 asserted."""
    return run_here(*args, env=ENV)


def values(root: Path) -> dict:
    out = {}
    for f in sorted((root / "results").rglob("*.parquet")):
        t = pq.read_table(f).to_pandas()
        cols = ["metric", "protocol", "tier", "horizon"]
        out[f.name] = sorted(map(tuple, t[cols + ["value"]].astype(str).values.tolist()))
    return out


def test_same_job_key_twice_gives_identical_metrics(tmp_path, smoke_act1):
    """One cell run alone in a fresh root, every job in the driver's process (`--executor inline`), gives
    the same keys, bit for bit, as the whole grid's root run on Ray."""
    one = tmp_path / "one"
    run_here("run", "--profile", "smoke", "--study", "act1", "--root", str(one), *ONE)   # inline, in this process
    va, vall = values(one), values(smoke_act1[0])
    assert len(va) == 7        # train_policy, collect, train, evaluate; the latched control's collect, train, evaluate
    assert set(va) <= set(vall)                            # the same job keys ...
    assert va == {name: vall[name] for name in va}         # ... and bit-identical values


@pytest.mark.slow   # a second SAC run on Ray (about 45 s); SAC's resume is exact in test_policy, a Ray retry in test_fault_worker
def test_a_sac_worker_sigkilled_mid_training_resumes_and_ends_where_the_grid_did(tmp_path, smoke_act1):
    """One cell run alone in a fresh root gives the same keys, bit for bit, as in the whole grid's root,
    though its SAC worker is SIGKILLed mid-training: the retried job continues from the last resume
    point (smoke: every 150 of 300 steps) and still ends where the uninterrupted one did."""
    one = tmp_path / "one"
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", "--profile", "smoke", "--study", "act1",
                             "--root", str(one), *ONE], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    killed_at, deadline = None, time.time() + 300
    while time.time() < deadline and killed_at is None and proc.poll() is None:
        for prog in (one / "artifacts" / "train_policy").glob("*/ckpt/progress.json"):
            try:                                              # files replaced or cleared just now: next round
                steps = json.loads(prog.read_text())["timesteps"]
                running = [json.loads(p.read_text()) for p in (one / "ledger" / "running").glob("*.json")]
            except (ValueError, OSError):
                continue
            rec = next((r for r in running if r.get("stage") == "train_policy"), None)
            if 150 <= steps < 300 and rec:                    # past the first resume point, before the last
                os.kill(int(rec["pid"]), signal.SIGKILL)      # the Ray worker running SAC
                killed_at = steps
        time.sleep(0.05)
    out, _ = proc.communicate(timeout=600)
    assert killed_at is not None, out
    assert proc.returncode == 0, out
    client = MlflowClient(tracking_uri=f"sqlite:///{one}/mlflow.db")
    exp = client.get_experiment_by_name("asyncwm-act1")
    runs = [r for r in client.search_runs([exp.experiment_id]) if r.data.tags["stage"] == "train_policy"]
    assert sorted(r.info.status for r in runs) == ["FINISHED", "KILLED"]
    fin = next(r for r in runs if r.info.status == "FINISHED")
    assert fin.data.metrics["resumed_from_step"] >= killed_at >= 150    # continued, not restarted
    assert fin.data.metrics["timesteps"] == 300
    log = read_log(one / "artifacts" / "train_policy" / fin.data.tags["asyncwm.key"] / "job.log")
    first, second = log.split("=== asyncwm attempt")[1:]
    assert "step 150/300: eval return " in first
    assert f"resumed at step {int(fin.data.metrics['resumed_from_step'])}/300" in second
    assert "step 300/300: eval return " in second
    va, vall = values(one), values(smoke_act1[0])
    assert len(va) == 7        # train_policy, collect, train, evaluate; the latched control's collect, train, evaluate
    assert set(va) <= set(vall)                            # the same job keys ...
    assert va == {name: vall[name] for name in va}         # ... and bit-identical values


def test_smoke_act1_dag_and_tables(tmp_path, smoke_act1):
    src, stderr = smoke_act1
    assert "128 ran" in stderr     # 114 of Act 1's own grid on two seeds + 14 of its latched control (2 collect, 6 train, 6 evaluate)
    root = copy_root(src, tmp_path / "s")
    cli("report", "--profile", "smoke", "--study", "act1", "--root", str(root), *SMOKE_ACT1_SEEDS)
    t = pd.read_csv(root / "report" / "tables" / "act1_prediction.csv")
    assert list(t.columns) == ["protocol", "env", "schedule", "A-ZOH", "F-blind", "F", "delta", "half_width", "n"]
    assert len(t) == 2 * 9 + 2 and (t[t.env != "pooled"]["n"] == 2).all()
    assert (t[t.env == "pooled"]["n"] == 18).all()
    h = pd.read_csv(root / "report" / "tables" / "act1_horizon.csv")
    assert len(h) == 2 * 2 * 3 and (h["n"] == 6).all()
    dose = pd.read_csv(root / "report" / "tables" / "act1_dose_response.csv")
    assert len(dose) == 2 * (3 + 1) and (dose["n"] == 6).all()        # 3 schedules + the slope row per protocol
    for (prot, sch), row in dose[dose.schedule != "slope (per jitter50)"].set_index(["protocol", "schedule"]).iterrows():
        cells = t[(t.protocol == prot) & (t.schedule == sch) & (t.env != "pooled")]
        assert row["delta"] == pytest.approx(cells["delta"].mean(), rel=1e-9)   # 3 envs x 2 pairs, equal weights
    for name in ("act1_dose_response.png", "act1_skill_horizon.png"):
        assert (root / "report" / "figures" / name).stat().st_size > 1000
    md = (root / "report" / "report.md").read_text()
    assert "Act 1" in md and "act1_dose_response.png" in md
    assert_no_null_holds(root, "Act 1")   # smoke models see nothing: the latched control does not validate a null


def _record_server(root: Path, uri: str) -> None:
    """What `run --tracking-uri URI` leaves in the manifest: its last run logged to URI."""
    from store import manifest
    from store.layout import Layout
    manifest.start_run(Layout(root), "smoke", [], "act1", {}, "test", tracking_uri=uri)


def test_reading_commands_use_the_tracking_server_the_run_logged_to(tmp_path, smoke_act1):
    """A root whose runs logged to `--tracking-uri` has no database of its own: `report` reads the
    curves from where the last run logged (here another sqlite file stands in for a server)."""
    root = copy_root(smoke_act1[0], tmp_path / "s")
    elsewhere = tmp_path / "server" / "mlflow.db"
    elsewhere.parent.mkdir()
    (root / "mlflow.db").rename(elsewhere)
    _record_server(root, f"sqlite:///{elsewhere}")
    p = cli("report", "--profile", "smoke", "--study", "act1", "--root", str(root), *SMOKE_ACT1_SEEDS)
    assert "step metrics in MLflow" not in p.stdout + p.stderr, p.stdout + p.stderr
    for name in ("act1_model_loss.png", "act1_sac_returns.png"):            # the curves, from the recorded store
        assert (root / "report" / "figures" / name).stat().st_size > 1000
    assert not (root / "mlflow.db").exists()


def test_report_says_so_when_the_recorded_tracking_server_is_down(tmp_path, smoke_act1):
    import socket
    root = copy_root(smoke_act1[0], tmp_path / "s")
    (root / "mlflow.db").unlink()
    with socket.socket() as s:   # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    _record_server(root, f"http://127.0.0.1:{port}")
    p = cli("report", "--profile", "smoke", "--study", "act1", "--root", str(root), *SMOKE_ACT1_SEEDS)   # exit 0: the rest is written
    assert f"no MLflow server answers at http://127.0.0.1:{port}" in p.stderr, p.stderr
    assert "training-curve figures are left out" in p.stderr
    assert (root / "report" / "tables" / "act1_prediction.csv").is_file()
    assert not (root / "report" / "figures" / "act1_model_loss.png").exists()
    p = cli("invalidate", "--root", str(root), "--study", "act1", "--stage", "evaluate", "--yes")
    assert f"no MLflow server answers at http://127.0.0.1:{port}" in p.stdout + p.stderr   # said at once, not retried
