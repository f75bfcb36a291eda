"""The MLflow adapter against a real sqlite tracking DB (and, opt-in, a real server)."""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow import MlflowClient
from mlflow.entities import ViewType

from store import tracking
from store.layout import Layout
from store.tracking import JobRun, finished_keys, flatten, init_tracking, search


@pytest.fixture(scope="module")
def migrated_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A freshly migrated DB (migrations take seconds; experiments are per test)."""
    layout = Layout(tmp_path_factory.mktemp("template"))
    start = time.perf_counter()
    assert init_tracking(layout.mlflow_uri, layout.mlartifacts, []) == {}
    print(f"fresh sqlite DB created and migrated in {time.perf_counter() - start:.2f}s")
    return layout.mlflow_db


@pytest.fixture
def layout(tmp_path: Path, migrated_db: Path) -> Layout:
    layout = Layout(tmp_path / "root").ensure()
    shutil.copy(migrated_db, layout.mlflow_db)
    return layout


@pytest.fixture
def ids(layout: Layout) -> dict[str, str]:
    return init_tracking(layout.mlflow_uri, layout.mlartifacts, ["act1", "act2"])


def _runs(layout: Layout, experiment_id: str, key: str | None = None) -> list:
    client = MlflowClient(tracking_uri=layout.mlflow_uri)
    flt = f"tags.`asyncwm.key` = '{key}'" if key else ""
    return client.search_runs([experiment_id], flt, ViewType.ALL, 1000)


def _start(layout: Layout, eid: str, key: str, **kw) -> JobRun:
    tags = {"study": "act1", "stage": "train", "env": "Ant-v4", "seed": 0, "world": None}
    return JobRun.start(layout.mlflow_uri, eid, key, f"train Ant-v4 {key}", tags, kw or None)


def test_init_tracking_creates_db_and_experiments(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    ids = init_tracking(layout.mlflow_uri, layout.mlartifacts, ["act1", "act2"])
    assert layout.mlflow_db.is_file()
    client = MlflowClient(tracking_uri=layout.mlflow_uri)
    for study, eid in ids.items():
        exp = client.get_experiment(eid)
        assert exp.name == f"asyncwm-{study}"
        assert exp.artifact_location == (layout.mlartifacts / study).as_uri()
    # "Default" also gets its artifacts under <root>, not under the cwd.
    assert client.get_experiment("0").artifact_location.startswith(layout.mlartifacts.as_uri())
    # Idempotent, and more studies can be added later.
    again = init_tracking(layout.mlflow_uri, layout.mlartifacts, ["act2", "act1", "act3"])
    assert again["act1"] == ids["act1"] and again["act2"] == ids["act2"]
    assert len({*again.values()}) == 3


def _schema(db: Path) -> tuple[list, list, list]:
    """(every CREATE statement, the alembic version, the experiments without their times) of a sqlite DB.

    A statement is compared as its sorted lines: MLflow's migrations write a table's CHECK constraints
    in an order that differs from one migration run to the next (two DBs it migrates differ so)."""
    def lines(sql: str) -> tuple[str, ...]:
        return tuple(sorted(line.strip().rstrip(",") for line in sql.splitlines()))

    with sqlite3.connect(db) as con:
        sql = sorted(lines(r[0]) for r in con.execute("SELECT sql FROM sqlite_master WHERE sql IS NOT NULL"))
        version = con.execute("SELECT * FROM alembic_version").fetchall()
        exps = con.execute("SELECT experiment_id, name, artifact_location, lifecycle_stage FROM experiments "
                           "ORDER BY experiment_id").fetchall()
    return sql, version, exps


def test_new_db_is_a_copy_of_the_empty_migrated_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A new sqlite DB starts from the host's empty migrated DB (built once): the same tables, indices,
    schema version and experiments, with its own artifact root, as the DB MLflow's migrations build."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "nocache"))
    (tmp_path / "nocache").write_text("a file, so no cache folder can be made: MLflow migrates")
    by_mlflow = Layout(tmp_path / "a")
    init_tracking(by_mlflow.mlflow_uri, by_mlflow.mlartifacts, ["act1", "act2"])
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    first, second = Layout(tmp_path / "b"), Layout(tmp_path / "c")
    init_tracking(first.mlflow_uri, first.mlartifacts, ["act1", "act2"])   # builds the empty DB, then copies it
    template = next((tmp_path / "cache" / "asyncwm").glob("mlflow-*-empty.db"))
    start = time.perf_counter()
    init_tracking(second.mlflow_uri, second.mlartifacts, ["act1", "act2"])
    print(f"second new DB from the empty one in {time.perf_counter() - start:.2f}s")
    sql, version, exps = _schema(by_mlflow.mlflow_db)
    assert len(sql) > 50 and version and [e[1] for e in exps] == ["Default", "asyncwm-act1", "asyncwm-act2"]
    for layout in (first, second):
        got = _schema(layout.mlflow_db)
        assert got[:2] == (sql, version)
        moved = [tuple(str(v).replace(str(layout.root), str(by_mlflow.root)) for v in e) for e in got[2]]
        assert moved == [tuple(map(str, e)) for e in exps]   # each with its own artifact root
    assert _schema(template)[2] == []                         # "Default" is made by each new DB
    client = MlflowClient(tracking_uri=second.mlflow_uri)
    assert client.get_experiment("0").artifact_location.startswith(second.mlartifacts.as_uri())


def test_damaged_empty_db_is_dropped_and_mlflow_builds_the_db(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    init_tracking(Layout(tmp_path / "a").mlflow_uri, Layout(tmp_path / "a").mlartifacts, [])
    template = next((tmp_path / "cache" / "asyncwm").glob("mlflow-*-empty.db"))
    with sqlite3.connect(template) as con:
        con.execute("UPDATE alembic_version SET version_num = 'not-a-revision'")
    layout = Layout(tmp_path / "b")
    ids = init_tracking(layout.mlflow_uri, layout.mlartifacts, ["act3"])
    assert not template.exists()                              # dropped; the next new DB rebuilds it
    assert _schema(layout.mlflow_db)[1] == _schema(Layout(tmp_path / "a").mlflow_db)[1]
    assert MlflowClient(tracking_uri=layout.mlflow_uri).get_experiment(ids["act3"]).name == "asyncwm-act3"


def test_a_tracking_store_that_does_not_answer_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The run's first task opens MLflow (workers.runner.open_tracking); a server that is not there
    (a closed loopback port) is one line naming it, credentials scrubbed, for `asyncwm run` to print."""
    from workers.runner import TrackingUnavailable, open_tracking

    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "5")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]   # closed again when the block ends: nothing listens there
    with pytest.raises(TrackingUnavailable) as err:
        open_tracking(str(tmp_path / "root"), f"http://127.0.0.1:{port}", ["act3"], [])
    message = str(err.value)
    assert message.startswith(f"cannot open the MLflow tracking store http://127.0.0.1:{port}: ")
    assert "\n" not in message and "Connection refused" in message
    layout = Layout(tmp_path / "ok")
    ids = open_tracking(layout.location, layout.mlflow_uri, ["act3"], [])   # a local store opens as before
    assert MlflowClient(tracking_uri=layout.mlflow_uri).get_experiment(ids["act3"]).name == "asyncwm-act3"


def _init(uri: str, root: str, out: mp.Queue) -> None:
    out.put(init_tracking(uri, root, ["act1", "act2", "act3"]))


def test_concurrent_init_is_serialized(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Parallel first-time migrations of a fresh sqlite DB fail in MLflow; the locks prevent it (here
    three processes also race to build the host's empty migrated DB)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    layout = Layout(tmp_path / "root")
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_init, args=(layout.mlflow_uri, str(layout.mlartifacts), out)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0, 0]
    results = [out.get(timeout=5) for _ in procs]
    assert results[0] == results[1] == results[2] and len(set(results[0].values())) == 3


def test_file_store_rejected(tmp_path: Path) -> None:
    for uri in (str(tmp_path / "mlruns"), (tmp_path / "mlruns").as_uri()):
        with pytest.raises(ValueError, match="file store"):
            init_tracking(uri, None, ["act1"])


def test_deleted_experiment_is_restored(layout: Layout, ids: dict[str, str]) -> None:
    client = MlflowClient(tracking_uri=layout.mlflow_uri)
    client.delete_experiment(ids["act1"])
    again = init_tracking(layout.mlflow_uri, layout.mlartifacts, ["act1"])
    assert again["act1"] == ids["act1"]
    assert client.get_experiment(ids["act1"]).lifecycle_stage == "active"


def test_start_requires_initialized_db(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="init_tracking"):
        JobRun.start(Layout(tmp_path).mlflow_uri, "1", "k", "n", {}, {})
    assert not (tmp_path / "mlflow.db").exists()


def test_restart_kills_stale_run(layout: Layout, ids: dict[str, str]) -> None:
    first = _start(layout, ids["act1"], "k1", lr=1e-3)  # this attempt "dies": never finished
    second = _start(layout, ids["act1"], "k1", lr=1e-3)
    second.log_metrics({"loss": 0.5})
    second.finish()
    client = MlflowClient(tracking_uri=layout.mlflow_uri)
    assert client.get_run(first.run_id).info.status == "KILLED"
    run = client.get_run(second.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["asyncwm.key"] == "k1" and run.data.tags["asyncwm.attempt"] == "2"
    assert run.data.tags["study"] == "act1" and run.data.tags["env"] == "Ant-v4"
    assert "world" not in run.data.tags  # None tags are dropped
    assert run.info.run_name == "train Ant-v4 k1"
    assert run.info.experiment_id == ids["act1"]
    assert [r.info.status for r in _runs(layout, ids["act1"], "k1")].count("FINISHED") == 1
    assert finished_keys(layout.mlflow_uri, ids["act1"]) == {"k1"}
    assert _runs(layout, "0") == []  # nothing in "Default"


def test_rerun_after_finish_supersedes(layout: Layout, ids: dict[str, str]) -> None:
    old = _start(layout, ids["act1"], "k2")
    old.finish()
    new = _start(layout, ids["act1"], "k2")
    new.finish()
    runs = {r.info.run_id: r for r in _runs(layout, ids["act1"], "k2")}
    assert runs[new.run_id].info.status == "FINISHED"
    assert runs[old.run_id].info.status == "KILLED"
    assert runs[old.run_id].data.tags["asyncwm.superseded_by"] == new.run_id


def test_params_metrics_curves(layout: Layout, ids: dict[str, str]) -> None:
    params = {
        "model": {"d_model": 128, "n_layer": 4, "extra": {"dropout": 0.0}},
        "budget": 1000,
        "note": "x" * 10_000,
        **{f"p{i}": i for i in range(150)},  # more than one log_batch
    }
    run = _start(layout, ids["act2"], "k3", **params)
    run.log_metrics({"mse_model/h=1": 0.25, "skipped": None, "nan": float("nan")}, step=3)
    run.log_curve("train/loss", [(s, 1.0 / (s + 1)) for s in range(2500)])
    run.finish()
    client = MlflowClient(tracking_uri=layout.mlflow_uri)
    data = client.get_run(run.run_id).data
    assert data.params["model.d_model"] == "128"
    assert data.params["model.extra.dropout"] == "0.0"
    assert len(data.params["note"]) <= 6000 and data.params["note"].endswith("...")
    assert len(data.params) == 3 + 2 + 150
    assert data.metrics["mse_model/h_1"] == 0.25  # '=' is not allowed in MLflow names
    assert "skipped" not in data.metrics
    history = client.get_metric_history(run.run_id, "train/loss")
    assert len(history) == 2500 and {m.step for m in history} == set(range(2500))
    # The run is in act2's experiment, not act1's.
    assert client.get_run(run.run_id).info.experiment_id == ids["act2"]
    assert _runs(layout, ids["act1"]) == []


def test_failed_run_keeps_truncated_error(layout: Layout, ids: dict[str, str]) -> None:
    run = _start(layout, ids["act1"], "k4")
    run.finish("FAILED", error="NonFiniteLossError: " + "e" * 20_000)
    run2 = _start(layout, ids["act1"], "k5")
    with pytest.raises(ValueError):
        run2.finish("DONE")
    with pytest.raises(ZeroDivisionError), run2:
        1 / 0  # noqa: B018
    client = MlflowClient(tracking_uri=layout.mlflow_uri)
    r = client.get_run(run.run_id)
    assert r.info.status == "FAILED"
    assert r.data.tags["asyncwm.error"].startswith("NonFiniteLossError")
    assert len(r.data.tags["asyncwm.error"]) <= 8000
    r2 = client.get_run(run2.run_id)
    assert r2.info.status == "FAILED" and "ZeroDivisionError" in r2.data.tags["asyncwm.error"]
    assert finished_keys(layout.mlflow_uri, ids["act1"]) == set()


def test_artifact_dir(layout: Layout, ids: dict[str, str], tmp_path: Path) -> None:
    src = tmp_path / "ckpt"
    src.mkdir()
    (src / "best.json").write_text("{}")
    with _start(layout, ids["act1"], "k6") as run:
        run.log_artifact_dir(src, "checkpoint")
    assert (layout.mlartifacts / "act1" / run.run_id / "artifacts" / "checkpoint" / "best.json").is_file()
    assert run.status == "FINISHED"


def test_search(layout: Layout, ids: dict[str, str]) -> None:
    for key, stage, env in [("a", "train", "Ant-v4"), ("b", "probe", "Ant-v4"), ("c", "probe", "Walker2d-v4")]:
        run = JobRun.start(layout.mlflow_uri, ids["act1"], key, f"cell-{key}",
                           {"study": "act1", "stage": stage, "env": env}, {"lr": 0.1})  # fmt: skip
        run.log_metrics({"peak_separation": float(ord(key))})
        run.finish()
    dead = JobRun.start(layout.mlflow_uri, ids["act2"], "d", "cell-d", {"study": "act2"}, {})
    df = search(layout.mlflow_uri, study="act1")
    assert sorted(df["asyncwm.key"]) == ["a", "b", "c"]
    assert {"run_id", "run_name", "status", "stage", "env", "metrics.peak_separation"} <= set(df.columns)
    assert not any(c.startswith(("tags.", "params.")) for c in df.columns)
    df = search(layout.mlflow_uri, study="act1", filters={"stage": "probe", "env": "Ant-v4"})
    assert df["asyncwm.key"].tolist() == ["b"] and df["metrics.peak_separation"][0] == ord("b")
    df = search(layout.mlflow_uri, filters={"params.lr": "0.1"}, metrics=["peak_separation", "nope"], params=True)
    assert len(df) == 3 and df["metrics.nope"].isna().all() and (df["params.lr"] == "0.1").all()
    assert search(layout.mlflow_uri, status="RUNNING")["run_id"].tolist() == [dead.run_id]
    assert len(search(layout.mlflow_uri)) == 4  # every asyncwm-* experiment
    assert search(layout.mlflow_uri, study="finetune").empty
    assert os.environ.get("MLFLOW_TRACKING_URI") is None  # global state restored


def _worker(uri: str, experiment_ids: dict[str, str], worker: int, n: int) -> None:
    for i in range(n):
        study = "act1" if (worker + i) % 2 else "act2"
        key = f"w{worker}-j{i}"
        run = JobRun.start(uri, experiment_ids[study], key, f"cell {key}",
                           {"study": study, "stage": "train", "seed": i},
                           {"model": {"d": 64}, "seed": i})  # fmt: skip
        run.log_curve("loss", [(s, 1.0 / (s + 1)) for s in range(200)])
        run.log_metrics({"best_val_loss": 0.1 * i})
        run.finish()


def test_concurrent_worker_processes(layout: Layout, ids: dict[str, str]) -> None:
    n_workers, n_jobs = 4, 6
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(layout.mlflow_uri, ids, w, n_jobs)) for w in range(n_workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(180)
    assert [p.exitcode for p in procs] == [0] * n_workers
    want = {f"w{w}-j{i}" for w in range(n_workers) for i in range(n_jobs)}
    got = finished_keys(layout.mlflow_uri, ids["act1"]) | finished_keys(layout.mlflow_uri, ids["act2"])
    assert got == want
    runs = _runs(layout, ids["act1"]) + _runs(layout, ids["act2"])
    assert len(runs) == len(want) and all(r.info.status == "FINISHED" for r in runs)
    for r in runs:
        expected = "act1" if r.data.tags["study"] == "act1" else "act2"
        assert r.info.experiment_id == ids[expected]
    assert _runs(layout, "0") == []  # nothing leaked into "Default"


def test_flatten() -> None:
    assert flatten({"a": {"b": 1, "c": {"d": [1, 2]}}, "e": {}, "f": None}) == {
        "a.b": "1", "a.c.d": "[1, 2]", "e": "{}", "f": "None",
    }  # fmt: skip
    assert tracking.clean_name("a=b,c") == "a_b_c"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # starts an MLflow server (~10-15 s)
def test_server_uri(tmp_path: Path, migrated_db: Path) -> None:
    shutil.copy(migrated_db, tmp_path / "mlflow.db")
    port = _free_port()
    cmd = [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
           "--backend-store-uri", f"sqlite:///{tmp_path}/mlflow.db",
           "--default-artifact-root", (tmp_path / "art").as_uri(), "--workers", "1"]  # fmt: skip
    server = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 60
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if time.time() > deadline or server.poll() is not None:
                    pytest.fail("MLflow server did not start")
                time.sleep(0.2)
        ids = init_tracking(uri, None, ["act3"])
        first = JobRun.start(uri, ids["act3"], "k", "cell", {"study": "act3"}, {"a": {"b": 1}})
        second = JobRun.start(uri, ids["act3"], "k", "cell", {"study": "act3"}, {})
        second.log_curve("c", [(i, float(i)) for i in range(1500)])
        second.finish()
        df = search(uri, study="act3")
        assert dict(zip(df["run_id"], df["status"], strict=True)) == {first.run_id: "KILLED", second.run_id: "FINISHED"}
        assert finished_keys(uri, ids["act3"]) == {"k"}
    finally:
        server.terminate()
        server.wait(30)


def test_reconcile_closes_a_committed_key_left_running(tmp_path):
    """A worker killed between its commit and run.finish leaves RUNNING; reconcile makes it FINISHED."""
    from store.reconcile import reconcile_runs
    from store.tracking import JobRun, init_tracking

    uri = f"sqlite:///{tmp_path}/m.db"
    eid = init_tracking(uri, tmp_path / "art", ["act3"])["act3"]
    JobRun.start(uri, eid, "k1", "a", {"stage": "train"}, {})      # committed, never finished
    JobRun.start(uri, eid, "k2", "b", {"stage": "train"}, {})      # not committed
    assert reconcile_runs(uri, [eid], committed={"k1"}, key="k1") == {"finished": 1, "killed": 0}
    assert reconcile_runs(uri, [eid], committed={"k1"}) == {"finished": 0, "killed": 1}
    from mlflow import MlflowClient
    st = {r.data.tags["asyncwm.key"]: r.info.status for r in MlflowClient(uri).search_runs([eid])}
    assert st == {"k1": "FINISHED", "k2": "KILLED"}


def test_two_stores_sharing_one_tracking_store_leave_each_others_runs_alone(tmp_path):
    """Stores A and B run the same job (the same content-addressed key) against one tracking store. B's start,
    finish and reconcile touch only B's runs: A's RUNNING run stays RUNNING and its FINISHED one FINISHED. A run
    without the tag (written before it existed) is still every store's, as it was; a moved store keeps its id."""
    from store.reconcile import reconcile_runs, retire_runs

    uri = f"sqlite:///{tmp_path}/shared.db"
    eid = init_tracking(uri, tmp_path / "art", ["act3"])["act3"]
    a, b = Layout(tmp_path / "a").ensure(), Layout(tmp_path / "b").ensure()
    assert a.store_id and b.store_id and a.store_id != b.store_id
    tag = {"stage": "train"}
    done_a = JobRun.start(uri, eid, "k", "train", {**tag, "asyncwm.root": a.store_id})
    done_a.finish("FINISHED")
    live_a = JobRun.start(uri, eid, "k2", "train", {**tag, "asyncwm.root": a.store_id})     # A is training k2
    run_b = JobRun.start(uri, eid, "k", "train", {**tag, "asyncwm.root": b.store_id})
    run_b.finish("FINISHED")                                # does not supersede A's FINISHED run of k
    JobRun.start(uri, eid, "k2", "train", {**tag, "asyncwm.root": b.store_id})            # does not kill A's k2
    assert reconcile_runs(uri, [eid], committed={"k"}, root=b.store_id) == {"finished": 0, "killed": 1}
    client = MlflowClient(uri)
    assert client.get_run(done_a.run_id).info.status == "FINISHED"
    assert client.get_run(live_a.run_id).info.status == "RUNNING"
    assert client.get_run(run_b.run_id).info.status == "FINISHED"
    assert retire_runs(uri, {"act3": {"k"}}, "invalidated", root=b.store_id) == 1     # B's run of k only
    assert client.get_run(done_a.run_id).info.status == "FINISHED"
    legacy = JobRun.start(uri, eid, "k3", "train", tag)                                  # no store tag
    assert reconcile_runs(uri, [eid], committed=set(), root=b.store_id)["killed"] == 1
    assert client.get_run(legacy.run_id).info.status == "KILLED"
    moved, id_a = tmp_path / "a-moved", a.store_id
    (tmp_path / "a").rename(moved)
    assert Layout(moved).store_id == id_a


def test_a_resumed_jobs_curve_joins_its_killed_attempts_points(tmp_path):
    """Attempt 1 was killed after epochs 1-3, attempt 2 resumed and FINISHED epochs 3-5 (epoch 3 again): the curve
    is epochs 1-5, epoch 3 from the finished attempt; a retired run of the key and another store's run add nothing."""
    from store.curves import step_metrics

    uri = f"sqlite:///{tmp_path}/m.db"
    eid = init_tracking(uri, tmp_path / "art", ["act1"])["act1"]
    tags = {"stage": "train", "env": "Ant-v4", "rung": "F", "asyncwm.root": "store-a"}
    retired = JobRun.start(uri, eid, "k", "train", tags)
    retired.log_curve("val_loss", [(s, 9.0) for s in range(1, 6)])
    retired.finish("FINISHED")
    MlflowClient(uri).set_tag(retired.run_id, "asyncwm.retired", "invalidated")
    time.sleep(0.01)
    killed = JobRun.start(uri, eid, "k", "train", tags)          # start() marks the older RUNNING ones KILLED
    killed.log_curve("val_loss", [(1, 1.0), (2, 0.8), (3, 0.7)])
    time.sleep(0.01)
    other = JobRun.start(uri, eid, "k", "train", {**tags, "asyncwm.root": "store-b"})
    other.log_curve("val_loss", [(1, 5.0)])
    other.finish("FINISHED")
    time.sleep(0.01)
    final = JobRun.start(uri, eid, "k", "train", tags)
    assert MlflowClient(uri).get_run(killed.run_id).info.status == "KILLED"
    final.log_curve("val_loss", [(3, 0.65), (4, 0.6), (5, 0.55)])
    final.finish("FINISHED")
    curve = step_metrics(uri, "act1", "train", ["val_loss"], root="store-a")
    assert list(zip(curve["step"], curve["value"], strict=True)) == [(1, 1.0), (2, 0.8), (3, 0.65), (4, 0.6), (5, 0.55)]
    assert set(curve["env"]) == {"Ant-v4"} and set(curve["key"]) == {"k"}


def test_a_copied_root_logs_into_its_own_artifact_folder(tmp_path):
    """cp -a / mv of a root takes its sqlite DB along, whose experiment named the old root's artifact folder: the
    next open points it (and the old runs' artifact URIs) at the copy's folder, leaving the original alone."""
    import shutil

    from mlflow import MlflowClient

    from store.tracking import JobRun, init_tracking
    a = tmp_path / "a"
    a.mkdir()
    ids = init_tracking(f"sqlite:///{a}/mlflow.db", a / "mlartifacts", ["act3"])
    run = JobRun.start(f"sqlite:///{a}/mlflow.db", ids["act3"], "k1", "first", {"study": "act3"})
    run.finish("FINISHED")
    shutil.copytree(a, tmp_path / "b")
    b = tmp_path / "b"
    shared = init_tracking(f"sqlite:///{b}/mlflow.db", tmp_path / "other" / "mlartifacts", ["act3"])  # not own
    assert shared == ids and MlflowClient(f"sqlite:///{b}/mlflow.db").get_experiment(ids["act3"]).artifact_location \
        == (a / "mlartifacts" / "act3").as_uri()                      # a DB another root may share: left alone
    assert init_tracking(f"sqlite:///{b}/mlflow.db", b / "mlartifacts", ["act3"], own_db=True) == ids
    client = MlflowClient(f"sqlite:///{b}/mlflow.db")
    assert client.get_experiment(ids["act3"]).artifact_location == (b / "mlartifacts" / "act3").as_uri()
    assert client.get_run(run.run_id).info.artifact_uri.startswith((b / "mlartifacts" / "act3").as_uri() + "/")
    new = JobRun.start(f"sqlite:///{b}/mlflow.db", ids["act3"], "k2", "second", {"study": "act3"})
    assert client.get_run(new.run_id).info.artifact_uri.startswith((b / "mlartifacts").as_uri())
    original = MlflowClient(f"sqlite:///{a}/mlflow.db")
    assert original.get_experiment(ids["act3"]).artifact_location == (a / "mlartifacts" / "act3").as_uri()
