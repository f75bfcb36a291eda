"""Operating a sweep: the manifest, logs, true live state, clean cancel, one driver per root, CLI polish.

The Ray tests run tiny smoke act3 grids through the real CLI, Ray, MLflow and Parquet.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import fakes
import pytest
from conftest import run_here
from mlflow import MlflowClient

from orchestrator.cli import build_parser, main
from orchestrator.config import load_profile
from orchestrator.grid import plan
from orchestrator.selection import select
from orchestrator.states import is_interrupted
from store import ledger, manifest
from store.joblog import attempts, capture, read_log
from store.layout import Layout
from store.lock import DriverLock, LockHeld, holder

REPO = Path(__file__).resolve().parents[1]
RAY_ENV = {k: v for k, v in os.environ.items() if k not in ("ASYNCWM_ROOT", "ASYNCWM_EXECUTOR")} | {
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "PYTHONPATH": str(REPO)}
# runs whose subject is the store, the manifest or the lock, not Ray: every job in the driver's process
# (`--executor inline`, the same jobs and rows without a cluster's start); the Ctrl-C test runs on Ray
ENV = RAY_ENV | {"ASYNCWM_EXECUTOR": "inline"}
TINY = ["--set", "seeds=[0]", "--set", "act3.toy.episodes=12", "--set", "act3.schedules=[periodic]"]
GRID28 = ["--set", "seeds=[0]", "--set", "act3.toy.episodes=12"]   # 4 toy_data + 12 train + 12 probe


def cli(*args, cwd=None, env=None, check=True, timeout=600):
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True,
                       timeout=timeout, env=env or ENV, cwd=cwd)
    if check and p.returncode != 0:
        raise AssertionError(f"asyncwm {' '.join(args)} -> {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def here(*args, cwd=None, env=None, check=True):
    """`cli`'s call in this process (conftest.run_here): for commands nothing kills or runs beside."""
    return run_here(*args, cwd=cwd, env=env or ENV, check=check)


def start(*args, log: Path, cwd=None, env=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "orchestrator.cli", *args], env=env or ENV, cwd=cwd,
                            stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True)


def result_files(root: Path) -> dict[str, int]:
    return {p.stem: p.stat().st_mtime_ns for p in (root / "results").rglob("*.parquet")}


def workers_gone(root: Path, limit_s: float = 60.0) -> bool:
    """Wait until no running record of `root` names a live process (judged as `asyncwm status` does)."""
    deadline = time.time() + limit_s
    while time.time() < deadline and any(r["alive"] for r in ledger.running(Layout(root))):
        time.sleep(0.2)
    return not any(r["alive"] for r in ledger.running(Layout(root)))


def wait_for(cond, proc: subprocess.Popen | None = None, limit_s: float = 400.0) -> bool:
    deadline = time.time() + limit_s
    while time.time() < deadline:
        if cond():
            return True
        if proc is not None and proc.poll() is not None:
            return cond()
        time.sleep(0.1)
    return False


def mlflow_runs(root: Path) -> dict[str, list[str]]:
    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    out: dict[str, list[str]] = {}
    for exp in client.search_experiments():
        for r in client.search_runs([exp.experiment_id], max_results=5000):
            out.setdefault(r.data.tags["asyncwm.key"], []).append(r.info.status)
    return out


def kill_session(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)


def planned_keys(root: Path, *sets: str) -> set[str]:
    out = cli("plan", "--profile", "smoke", "--study", "act3", "--root", str(root), *sets, "--json").stdout
    return {j["key"] for j in json.loads(out)["jobs"]}


# -- no Ray -------------------------------------------------------------------------------------------------
def test_lock_second_holder_refused_dead_holder_taken_over(tmp_path):
    with DriverLock(tmp_path) as mine:
        with pytest.raises(LockHeld) as exc:
            DriverLock(tmp_path).acquire()
        assert f"pid {os.getpid()}" in str(exc.value) and holder(tmp_path)["pid"] == os.getpid()
        assert mine.body["since"]
    assert holder(tmp_path) is None
    code = f"import time; from store.lock import DriverLock; DriverLock({str(tmp_path)!r}).acquire(); " \
           "print('held', flush=True); time.sleep(600)"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(LockHeld) as exc:
            DriverLock(tmp_path).acquire()
        assert exc.value.holder["pid"] == proc.pid
    finally:
        proc.kill()
        proc.wait()
    lock = DriverLock(tmp_path).acquire()           # the OS released the dead holder's lock
    assert holder(tmp_path)["pid"] == os.getpid()
    lock.release()


def test_capture_takes_fd_level_output_and_restores(tmp_path, capfd):
    log = tmp_path / "a" / "job.log"
    before = os.fstat(1).st_ino, os.fstat(2).st_ino
    for _ in range(2):
        with capture(log, "train x"):
            print("python print")
            os.write(1, b"raw fd 1\n")
            os.write(2, b"raw fd 2\n")
            subprocess.run(["sh", "-c", "echo from a child; echo child err >&2"], check=True)
            print("python stderr", file=sys.stderr)
            subprocess.run([sys.executable, "-c", "import warnings; warnings.warn('a warning')"], check=True)
    assert (os.fstat(1).st_ino, os.fstat(2).st_ino) == before
    print("after")
    assert "after" in capfd.readouterr().out
    text = read_log(log)
    for line in ("python print", "python stderr", "raw fd 1", "raw fd 2", "from a child", "child err", "a warning"):
        assert text.count(line) == 2, line
    assert attempts(log) == 2 and read_log(log, tail=1).strip().endswith("a warning")


def test_interrupted_rule():
    driver = {"host": "h", "pid": 1, "since": "2030-01-01T00:00:10+00:00"}
    live = {"alive": True, "started_at": "2030-01-01T00:00:11+00:00"}
    assert not is_interrupted(live, driver)
    assert is_interrupted({**live, "alive": False}, driver)                      # its pid is gone
    assert is_interrupted(live, None)                                            # no driver holds the root
    assert is_interrupted({**live, "alive": None, "started_at": "2030-01-01T00:00:09+00:00"}, driver)  # older


def test_manifest_replans_recorded_runs_by_key(tmp_path, capsys):
    layout = Layout(tmp_path)
    sets_a = ["seeds=[0]", "act3.worlds=[reveal]", "train.epochs=1"]
    cfg_a = load_profile("smoke", sets_a)
    rid = manifest.start_run(layout, "smoke", sets_a, "act3", cfg_a.model_dump(mode="json"), "v1")
    manifest.end_run(layout, rid, "finished", {"done": 1})
    cfg_b = load_profile("smoke", ["seeds=[1]"])
    manifest.start_run(layout, "smoke", ["seeds=[1]"], "act1", cfg_b.model_dump(mode="json"), "v1")
    (entry_a, entry_b) = manifest.read_runs(layout)
    assert entry_a["outcome"] == "finished" and "ended_at" in entry_a and "ended_at" not in entry_b
    assert {"profile", "sets", "study", "config", "code_version", "host", "started_at"} <= set(entry_b)
    none = argparse.Namespace(profile=None, sets=None, study=None, root=str(tmp_path))
    sel = select(none, "status", layout)
    want = [j.key for j in plan(cfg_a, "act3")] + [j.key for j in plan(cfg_b, "act1")]
    assert sorted(j.key for j in sel.jobs) == sorted(dict.fromkeys(want))
    assert [j.key for j in select(none, "run", layout).jobs] == [j.key for j in plan(cfg_b, "act1")]  # resumes
    capsys.readouterr()
    explicit = argparse.Namespace(profile="smoke", sets=None, study="act3", root=str(tmp_path))
    assert {j.key for j in select(explicit, "status", layout).jobs} == {j.key for j in plan(load_profile("smoke"),
                                                                                               "act3")}
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning" in err and "act3.worlds=[reveal]" in err


def test_manifest_union_takes_each_cell_from_the_latest_run(tmp_path, capsys):
    """Two recorded runs of one study with another probe setting: one job per cell (the later run's,
    with a note), and a report asked for one run names that run's overrides only."""
    layout = Layout(tmp_path)
    base = ["seeds=[0]", "act3.worlds=[reveal]"]
    later = [*base, "act3.probe.pairs=3"]
    for sets in (base, later):
        manifest.start_run(layout, "smoke", sets, "act3", load_profile("smoke", sets).model_dump(mode="json"), "v1")
    first, second = plan(load_profile("smoke", base), "act3"), plan(load_profile("smoke", later), "act3")
    changed = {j.key for j in first} - {j.key for j in second}
    assert changed and {j.stage for j in first if j.key in changed} == {"probe"}
    none = argparse.Namespace(profile=None, sets=None, study=None, root=str(tmp_path))
    capsys.readouterr()
    sel = select(none, "report", layout)
    assert sorted(j.key for j in sel.jobs) == sorted(j.key for j in second)   # the later probes
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{len(changed)} jobs of earlier recorded runs" in err
    assert "act3.probe.pairs=3" in err
    from orchestrator.reports import provenance
    one = provenance(layout, first, load_profile("smoke", base), planned=[("smoke", base, "act3")])
    assert list(one.overrides) == base and "(1 other recorded run not in this report)" in one.runs
    assert sel.runs == [("smoke", later, "act3")]                              # the first run adds no job
    shown = provenance(layout, sel.jobs, sel.cfg, planned=sel.runs)
    assert list(shown.overrides) == later and shown.runs[1] == "(1 other recorded run not in this report)"


def test_a_later_run_replaces_its_study_whole_and_what_was_computed_from_it(tmp_path, capsys):
    """No table mixes settings: seeds [0, 1] then seeds [0] with other probe pairs shows the later run's
    seed 0 only; a later act1 run with other epochs leaves out the earlier act2 and fine-tuning jobs
    computed from the earlier act1 models (and says so)."""
    def record(layout, study, sets):
        manifest.start_run(layout, "smoke", sets, study, load_profile("smoke", sets).model_dump(mode="json"), "v1")

    none = argparse.Namespace(profile=None, sets=None, study=None, root=None)
    one = Layout(tmp_path / "one")
    record(one, "act3", ["seeds=[0, 1]"])
    record(one, "act3", ["seeds=[0]", "act3.probe.pairs=3"])
    capsys.readouterr()
    sel = select(none, "report", one)
    assert sorted(j.key for j in sel.jobs) == sorted(j.key for j in plan(load_profile(
        "smoke", ["seeds=[0]", "act3.probe.pairs=3"]), "act3"))
    assert {j.cell["seed"] for j in sel.jobs} == {0} and "not shown" in capsys.readouterr().err
    two = Layout(tmp_path / "two")
    record(two, "all", [])
    record(two, "act1", ["act1.train.epochs=3"])
    sel = select(none, "report", two)
    later = {j.key for j in plan(load_profile("smoke", ["act1.train.epochs=3"]), "act1")}
    act1 = {j.key for j in sel.jobs if j.study == "act1"}
    assert act1 == later
    trains = {j.key for j in sel.jobs if j.stage == "train" and j.study == "act1"}
    assert all(d in {j.key for j in sel.jobs} for j in sel.jobs for d in j.dep_keys())   # no input left out
    assert not [j for j in sel.jobs if j.study in ("act2", "finetune") and not set(j.dep_keys()) & trains
                and j.stage in ("control", "finetune")]
    assert {j.study for j in sel.jobs} == {"act1", "act2", "act3"}   # act3 untouched; act2's reference stays
    err = capsys.readouterr().err
    assert "jobs computed from them are left out too" in err


def test_a_refused_run_changes_nothing_under_the_root(tmp_path):
    """`run --retry-failed` on a root another driver holds: its failure records and a damaged result stay."""
    layout = Layout(tmp_path)
    layout.ensure()
    cfg = load_profile("smoke", ["seeds=[0]", "act3.worlds=[reveal]", "act3.schedules=[periodic]", "rungs=[F]"])
    jobs = plan(cfg, "act3")
    toy, train = (next(j for j in jobs if j.stage == stage) for stage in ("toy_data", "train"))
    ledger.record_failure(layout, train.key, {"stage": train.stage, "study": train.study, "name": train.name},
                          "boom", "a traceback")
    damaged = layout.result_path(toy.study, toy.stage, toy.key)
    damaged.parent.mkdir(parents=True, exist_ok=True)
    damaged.write_bytes(b"not parquet")
    from orchestrator.driver import run_grid
    with DriverLock(tmp_path):
        with pytest.raises(LockHeld):
            run_grid(cfg, jobs, layout, retry_failed=True, before_work=lambda: DriverLock(tmp_path).acquire())
    assert [f["key"] for f in ledger.failures(layout)] == [train.key] and damaged.read_bytes() == b"not parquet"
    assert not (tmp_path / "quarantine").exists()


def test_a_plain_run_logs_to_the_server_the_last_run_used(tmp_path, capsys):
    """A root whose last run logged to an MLflow server: `run --root R` (the resume hint `status` prints) logs
    there too instead of to a new sqlite file under the root; here nothing listens, so it says so at once."""
    import socket

    with socket.socket() as probe:      # a port nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    layout = Layout(tmp_path / "root").ensure()
    server = f"http://127.0.0.1:{port}"
    manifest.start_run(layout, "smoke", [], "act3", load_profile("smoke").model_dump(mode="json"), "test", server)
    assert main(["run", "--root", str(layout.root)]) == 1
    err = capsys.readouterr().err
    assert f"logging to the MLflow server this root's last run used: {server}" in err
    assert f"no MLflow server answers at {server}" in err and not layout.mlflow_db.exists()
    assert f"pass --tracking-uri sqlite:///{layout.mlflow_db} to use the root's own database instead" in err


def test_what_changed_before_the_root_was_taken_is_read_again(tmp_path):
    """`run` reads what is committed before it takes the root (a run with nothing to do takes nothing); an
    `invalidate` in between removes a result it counted as done: it is read again once the root is held, so the
    removed job runs instead of its dependents failing on a missing input."""
    from orchestrator import driver
    from store.results import write_result

    layout = Layout(tmp_path)
    layout.ensure()
    cfg = load_profile("smoke", ["seeds=[0]", "act3.worlds=[reveal]", "act3.schedules=[periodic]", "rungs=[F]"])
    jobs = plan(cfg, "act3")
    toy, train, probe = (next(j for j in jobs if j.stage == stage) for stage in ("toy_data", "train", "probe"))
    for job in (toy, train):
        write_result(layout, job.study, job.stage, job.key, [{**job.cell, "metric": "m", "value": 1.0}])
    ex = fakes.FakeExecutor(layout)   # a scripted cluster (tests/fakes.py)
    summary = driver.run_grid(cfg, jobs, layout, executor=ex,
                              before_work=lambda: layout.result_path(toy.study, toy.stage, toy.key).unlink())
    # the removed toy_data runs again; the probe, whose training is still committed, is ready at once and, a
    # quick leaf, goes first; the training is not run again
    assert ex.submitted == ["probe F", "toy"] and summary.skipped == 1 and summary.ok


def test_while_a_driver_holds_the_root_nothing_else_moves_or_removes_files(tmp_path, capsys):
    """invalidate refuses and removes nothing; status and verify report damage but leave it in place;
    once the root is free, they act. And a --filter value no cell can have is bad input."""
    root = tmp_path / "root"
    flags = ["--root", str(root), "--profile", "smoke", "--set", "seeds=[0]", "--set", "act3.worlds=[reveal]",
             "--set", "act3.schedules=[periodic]", "--set", "rungs=[F]"]
    layout = Layout(root)
    layout.ensure()
    jobs = plan(load_profile("smoke", ["seeds=[0]", "act3.worlds=[reveal]", "act3.schedules=[periodic]",
                                       "rungs=[F]"]), "act3")
    toy, train = (next(j for j in jobs if j.stage == stage) for stage in ("toy_data", "train"))
    from store.integrity import artifact_folder
    resume_point = artifact_folder(layout, train.stage, train.key)   # a dependent of the toy data
    resume_point.mkdir(parents=True)
    damaged = layout.result_path(toy.study, toy.stage, toy.key)
    damaged.parent.mkdir(parents=True, exist_ok=True)
    damaged.write_bytes(b"not parquet")
    invalidate = ["invalidate", *flags, "--study", "act3", "--stage", "toy_data", "--yes"]
    with DriverLock(root):
        assert main(invalidate) == 1
        assert "another driver is running" in capsys.readouterr().err and resume_point.is_dir()
        assert main(["status", *flags]) == 0
        assert "not moved (a driver holds the root)" in capsys.readouterr().err and damaged.is_file()
        assert main(["verify", "--root", str(root)]) == 1
        assert "(nothing moved)" in capsys.readouterr().out and damaged.is_file()
    assert main(["invalidate", *flags[:2], "--study", "act3", "--stage", "probe", "--filter", "rung=X"]) == 2
    assert "unknown rung 'X'; allowed:" in capsys.readouterr().err
    assert main(["status", *flags]) == 0                         # free now: the damage is moved aside
    assert "moved 1 damaged job(s) aside" in capsys.readouterr().err and not damaged.exists()
    assert main([*invalidate, "--filter", "seed=00"]) == 0        # 00 is seed 0: the resume point goes
    assert "removed 1 jobs" in capsys.readouterr().out and not resume_point.exists()


def test_a_file_uri_root_is_the_local_folder_it_names(tmp_path, monkeypatch):
    from orchestrator.query import tracking_uri_of
    from orchestrator.selection import root_arg
    monkeypatch.chdir(tmp_path)
    uri = f"file://{tmp_path}/a%20b"
    assert root_arg(argparse.Namespace(root=uri)) == tmp_path / "a b"
    assert Layout(uri).root == tmp_path / "a b"
    assert tracking_uri_of(argparse.Namespace(root=uri, tracking_uri=None, profile="smoke")) == \
        f"sqlite:///{tmp_path}/a b/mlflow.db"


def test_cli_polish_and_missing_root(tmp_path, capsys, monkeypatch):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("asyncwm ")
    # an option before any command: said so, with the commands (argparse alone: "required: cmd")
    assert main(["--profile", "smoke", "status"]) == 2
    err = capsys.readouterr().err
    assert "'--profile' before a command: options come after the command, one of plan, run, status" in err
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name in ("plan", "run", "status", "report", "logs", "query"):
        assert "examples:\n" in sub.choices[name].format_help(), name
    with pytest.raises(SystemExit) as exc:
        main(["status", "--study", "act0"])
    assert exc.value.code == 2
    missing = tmp_path / "nope"
    for cmd in ("status", "report", "logs"):
        argv = [cmd, "--root", str(missing)] + (["abc"] if cmd == "logs" else [])
        assert main(argv) == 1
        assert "no store at" in capsys.readouterr().err
    monkeypatch.setenv("ASYNCWM_ROOT", str(missing))
    assert main(["status"]) == 1 and str(missing) in capsys.readouterr().err
    assert not missing.exists()


def test_a_root_that_is_a_file_or_a_folder_without_a_store(tmp_path, capsys):
    """A file as --root is refused (2) before anything reads or writes it; a folder without a store is no store
    for status/report/logs/verify/invalidate (1; the stores one level down are named), and `run` refuses one that
    holds other files (2) but takes an empty one. Nothing is written into either folder."""
    afile = tmp_path / "ok.yaml"
    afile.write_text("base: smoke\n")
    for cmd in ("run", "plan", "status", "report"):
        assert main([cmd, "--profile", "smoke", "--study", "act3", "--root", str(afile)]) == 2, cmd
        assert f"--root {afile} is a file, not a store folder" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine\n")
    store = other / "local"
    Layout(store).ensure()
    for argv in (["status"], ["report"], ["logs", "abc"], ["verify"], ["invalidate", "--study", "act3", "--stage",
                                                                       "train", "--yes"]):
        assert main([*argv, "--root", str(other)]) == 1, argv
        assert f"no store at {other}: the folder holds no asyncwm store" in (err := capsys.readouterr().err)
        assert f"the stores under it: {store}" in err
    assert main(["run", "--profile", "smoke", "--study", "act3", "--root", str(other)]) == 2
    assert "holds other files (local, notes.txt) and no asyncwm store" in capsys.readouterr().err
    assert sorted(p.name for p in other.iterdir()) == ["local", "notes.txt"]      # no report/, nothing written
    kept = tmp_path / "kept"           # what may sit in a new root: a .gitkeep, the profile file, a lock
    kept.mkdir()
    for name in (".gitkeep", "mine.yaml", "driver.lock"):
        (kept / name).write_text("")
    from store.layout import root_problem
    assert root_problem(kept, must_exist=False) is None and root_problem(kept, must_exist=True)[0] == 1


# -- Ray ----------------------------------------------------------------------------------------------------
def test_manifest_defaults_logs_and_union(tmp_path):
    """Two runs with different --set, then plain status/plan/report/query/logs see both as they ran."""
    a = [*TINY, "--set", "act3.worlds=[reveal]"]
    b = [*TINY, "--set", "act3.worlds=[causal]", "--set", "train.epochs=1"]
    p = run_here("run", "--profile", "smoke", "--study", "act3", *a, cwd=tmp_path, env=ENV)
    assert "(execute pid=" not in p.stdout + p.stderr          # worker output goes to job logs
    run_here("run", "--profile", "smoke", "--study", "act3", *b, cwd=tmp_path, env=ENV)
    root = tmp_path / "asyncwm-runs" / "smoke"
    runs = manifest.read_runs(Layout(root))
    assert [r["sets"] for r in runs] == [a[1::2], b[1::2]] and all(r["outcome"] == "finished" for r in runs)
    st = here("status", cwd=tmp_path)
    assert str(root) in st.stdout and st.stdout.count("runs of") == 2 and not st.stderr
    plan_json = json.loads(here("plan", "--json", cwd=tmp_path).stdout)
    assert plan_json["states"] == {"done": 14}                                  # 2 x (1 + 3 + 3)
    rep = here("report", cwd=tmp_path).stdout
    assert "act3_probe: 4 rows, 0 missing cells" in rep                        # both worlds, 2 protocols
    q = here("query", "--study", "act3", "--stage", "probe", "--filter", "rung=F", "--metric", "peak_separation",
            "--format", "csv", cwd=tmp_path).stdout
    assert len(q.strip().splitlines()) == 3                                     # header + one per world
    other = tmp_path / "elsewhere"
    other.mkdir()
    st = json.loads(run_here("status", "--json", cwd=other, env={**ENV, "ASYNCWM_ROOT": str(root)}).stdout)
    assert st["root"] == str(root) and sum(c["done"] for c in st["coverage"]) == 14
    warned = here("status", "--profile", "smoke", "--study", "act3", cwd=tmp_path)
    assert warned.stderr.count("warning") == 1 and "records runs of" in warned.stderr
    keys = [j["key"] for j in plan_json["jobs"]]
    toy = next(j["key"] for j in plan_json["jobs"] if j["stage"] == "toy_data")
    out = here("logs", toy[:8], cwd=tmp_path).stdout
    assert "state    done" in out and "attempts 1" in out and "job.log" in out and "=== asyncwm attempt" in out
    shared = max(((x, y) for x in keys for y in keys if x < y), key=lambda xy: len(os.path.commonprefix(xy)))
    prefix = os.path.commonprefix(shared)
    if prefix:
        amb = here("logs", prefix, cwd=tmp_path, check=False)
        assert amb.returncode == 2 and shared[0][:16] in amb.stderr and shared[1][:16] in amb.stderr


@pytest.mark.slow   # a real Ray run cancelled (about 50 s); the decision is the default suite's on the scripted
# executor (test_driver_decisions.py::test_a_sigint_stops_submitting_and_cancels_what_runs), MLflow's side in
# test_close_cancelled_clears_a_record_left_by_a_job_that_committed_before_its_worker_stopped below
def test_sigint_cancels_cleanly_then_resume_completes(tmp_path):
    """Ctrl-C stops the run cleanly (exit 130, nothing left running, the resume command printed); the
    resume completes the grid, rewriting nothing committed."""
    root = tmp_path / "cancel"
    keys = planned_keys(root, *GRID28)
    assert len(keys) == 28
    log = tmp_path / "driver.log"
    proc = start("run", "--profile", "smoke", "--study", "act3", "--root", str(root), *GRID28, log=log, env=RAY_ENV)
    try:
        assert wait_for(lambda: len(result_files(root)) >= 6, proc), log.read_text()
        os.kill(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=300)
    finally:
        kill_session(proc)
    out = log.read_text()
    assert rc == 130, out
    assert "Traceback" not in out and "KeyboardInterrupt" not in out
    assert f"resume with: asyncwm run --root {root}" in out and "jobs done" in out
    committed = result_files(root)
    assert 0 < len(committed) < 28
    assert not list((root / "ledger" / "running").glob("*.json"))
    assert all("RUNNING" not in v for v in mlflow_runs(root).values())
    assert manifest.read_runs(Layout(root))[-1]["outcome"] == "cancelled"
    resume = shlex.split(out.split("resume with: ", 1)[1].splitlines()[0])
    assert resume[:2] == ["asyncwm", "run"]

    # (a second Ctrl-C while the driver stops: test_a_second_interrupt_exits_at_once)
    p = cli(*resume[1:])   # inline: what the resume must do (finish, commit nothing twice) is the store's
    assert "resuming the last run recorded" in p.stderr
    after = result_files(root)
    assert set(after) == keys                                             # the grid completes
    assert all(after[k] == t for k, t in committed.items())               # no key committed twice
    assert len(list((root / "results").rglob("*.parquet"))) == 28
    runs = mlflow_runs(root)
    assert set(runs) == keys
    for statuses in runs.values():
        assert statuses.count("FINISHED") == 1 and "RUNNING" not in statuses


def test_a_second_interrupt_exits_at_once():
    """The driver's signal handler (`orchestrator.driver.StopSignal`): the first SIGINT says it stops and lets
    the run wind down; a second, while it does, exits at once with status 130 (whatever the driver waits on:
    here a sleep standing for `ray.shutdown`). Moved out of the real-Ray cancel test above: the handler is
    the driver's, the same with or without a cluster."""
    code = ("import os, signal, sys, time\n"
            "from orchestrator.driver import StopSignal\n"
            "stop = StopSignal().install()\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "print('name', stop.name, flush=True)\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "time.sleep(60)\n"
            "print('not reached')\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
    assert p.returncode == 130 and p.stdout == "name SIGINT\n", (p.stdout, p.stderr)
    assert "asyncwm: SIGINT: stopping (cancelling running jobs; again to exit at once)" in p.stderr
    assert "second interrupt: exiting now" in p.stderr and "Traceback" not in p.stderr


def test_two_drivers_one_root_then_killed_driver_shows_interrupted(tmp_path):
    root = tmp_path / "two"
    log = tmp_path / "first.log"
    first = start("run", "--profile", "smoke", "--study", "act3", "--root", str(root), *GRID28, log=log)
    try:
        running = root / "ledger" / "running"
        assert wait_for(lambda: len(result_files(root)) >= 2 and any(running.glob("*.json")), first), log.read_text()
        second = here("run", "--profile", "smoke", "--study", "act3", "--root", str(root), *GRID28, check=False)
        assert second.returncode == 1
        assert f"pid {first.pid}" in second.stderr and "since" in second.stderr and "host" in second.stderr
        assert ": asyncwm run --profile smoke --study act3" in second.stderr     # what the holder runs
        done_now = result_files(root)
        inv = here("invalidate", "--root", str(root), "--study", "act3", "--stage", "toy_data", "--yes", check=False)
        assert inv.returncode == 1 and f"pid {first.pid}" in inv.stderr and "nothing removed" in inv.stderr
        assert set(done_now) <= set(result_files(root))         # nothing removed under the live driver
        os.killpg(first.pid, signal.SIGKILL)                   # the driver and its cluster die at once
        first.wait(timeout=60)
    finally:
        kill_session(first)
    workers_gone(root)   # a worker can outlive its killed driver and raylet by a moment
    # a job killed between its commit and clearing its record is done, not interrupted
    left = {p.stem for p in running.glob("*.json")} - set(result_files(root))
    st = here("status", "--root", str(root))
    assert " running:" not in st.stdout and "\nrunning:" not in st.stdout
    if left:
        assert "interrupted" in st.stdout and f"resume with `asyncwm run --root {root}`" in st.stdout
        status_json = json.loads(here("status", "--root", str(root), "--json").stdout)
        assert {r["key"] for r in status_json["interrupted"]} == left and status_json["running"] == []
    p = run_here("run", "--root", str(root), env=ENV)           # takes the dead driver's lock over
    assert "0 failed, 0 blocked" in p.stderr
    assert [r.get("outcome") for r in manifest.read_runs(Layout(root))] == ["interrupted", "finished"]
    keys = planned_keys(root, *GRID28)
    assert len(keys) == 28 and set(result_files(root)) == keys
    assert len(list((root / "results").rglob("*.parquet"))) == 28           # no key committed twice
    assert json.loads(here("plan", "--root", str(root), "--json").stdout)["states"] == {"done": 28}
    assert not list(running.glob("*.json"))
    runs = mlflow_runs(root)
    assert set(runs) == keys and all(v.count("FINISHED") == 1 and "RUNNING" not in v for v in runs.values())
    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    default = client.get_experiment_by_name("Default")
    assert default is None or not client.search_runs([default.experiment_id])   # no run landed there


def test_close_cancelled_clears_a_record_left_by_a_job_that_committed_before_its_worker_stopped(tmp_path):
    """A worker stopped between its commit and its own clean-up leaves a running record for a done
    job (seen in a SIGINT run under load): the driver's cancel clears every submitted job's record,
    reports the committed one as done all the same, and closes the other's MLflow run KILLED."""
    import io

    from orchestrator.driver import close_cancelled
    from store.results import write_result
    from store.tracking import JobRun
    from workers.runner import open_tracking

    layout = Layout(tmp_path / "root")
    done, cut = [j for j in plan(load_profile("smoke"), "act3") if j.stage == "train"][:2]
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    exp_ids = open_tracking(layout.location, uri, ["act3"], [])
    runs = {}
    for j in (done, cut):
        ledger.mark_running(layout, j.key, {"stage": j.stage, "study": j.study, "name": j.name,
                                            "pid": os.getpid(), "host": "elsewhere"})
        runs[j.key] = JobRun.start(uri, exp_ids["act3"], j.key, j.name, {"asyncwm.key": j.key}, {})
    write_result(layout, done.study, done.stage, done.key, [{**done.cell, "metric": "m", "value": 1.0}])
    runs[done.key].finish("FINISHED")   # committed and finished, stopped before clear_running
    assert {r["key"] for r in ledger.running(layout)} == {done.key, cut.key}
    out = io.StringIO()
    late = close_cancelled({1: done, 2: cut}, {done.key, cut.key}, layout, uri, list(exp_ids.values()), out)
    assert late == {done.key}
    assert ledger.running(layout) == []
    assert "cancelled 1 submitted jobs (1 had started)" in out.getvalue()
    status = {r.data.tags["asyncwm.key"]: r.info.status
              for r in MlflowClient(tracking_uri=uri).search_runs(list(exp_ids.values()))}
    assert status == {done.key: "FINISHED", cut.key: "KILLED"}


def test_an_omitted_study_comes_from_the_record_with_other_flags(tmp_path, capsys):
    """`run --set resources…` (the fix a failure suggests) changes the last recorded run: its study and its own
    --set list, the new one applied after; other commands keep planning all studies from the flags, and
    `--profile` given plans afresh."""
    layout = Layout(tmp_path / "root").ensure()
    last = ["act3.probe.pairs=1"]
    manifest.start_run(layout, "smoke", last, "act3", load_profile("smoke", last).model_dump(mode="json"), "test")
    only_set = argparse.Namespace(profile=None, sets=["resources.train.num_gpus=0"], study=None)
    sel = select(only_set, "run", layout)
    both = [*last, "resources.train.num_gpus=0"]
    assert sel.runs == [("smoke", both, "act3")] and {j.study for j in sel.jobs} == {"act3"}
    assert {j.key for j in sel.jobs} == {j.key for j in plan(load_profile("smoke", both), "act3")}
    assert "re-planning the last run recorded in" in capsys.readouterr().err
    all_studies = {j.study for j in plan(load_profile("smoke"), "all")}
    assert all_studies > {"act3"}
    for command in ("status", "plan", "invalidate"):     # reading commands: the flags alone, all studies
        assert {j.study for j in select(only_set, command, layout).jobs} == all_studies, command
    with_profile = argparse.Namespace(profile="smoke", sets=None, study=None)
    assert {j.study for j in select(with_profile, "run", layout).jobs} == all_studies


def test_a_set_given_again_replaces_the_recorded_value_and_a_study_resumes_its_own_record(tmp_path, capsys):
    """`--set train.epochs=3`, then `=5`, then `=3` again ends at 3 (the recorded list keeps one entry per key);
    `run --study act3` on a root whose last run was act1 changes act3's recorded run, with act3's own --set."""
    from orchestrator.selection import merge_sets

    assert merge_sets(["train.epochs=3", "act3.probe.pairs=1"], ["train.epochs=5"]) == \
        ["act3.probe.pairs=1", "train.epochs=5"]
    assert merge_sets(["train.lr=1e30", "train.lr=1e-3"], ["train.lr=1e30"]) == ["train.lr=1e30"]
    layout = Layout(tmp_path / "root").ensure()
    act3_sets = ["train.epochs=1"]
    manifest.start_run(layout, "smoke", act3_sets, "act3", load_profile("smoke", act3_sets).model_dump(mode="json"),
                       "test")
    manifest.start_run(layout, "local", ["train.epochs=5"], "act1",
                       load_profile("local", ["train.epochs=5"]).model_dump(mode="json"), "test")
    sel = select(argparse.Namespace(profile=None, sets=None, study="act3"), "run", layout)
    assert sel.runs == [("smoke", act3_sets, "act3")] and sel.cfg.name == "smoke"   # act3's own profile too
    assert {j.key for j in sel.jobs} == {j.key for j in plan(load_profile("smoke", act3_sets), "act3")}
    again = select(argparse.Namespace(profile=None, sets=["train.epochs=2", "train.epochs=1"], study="act1"), "run",
                   layout)
    assert again.runs == [("local", ["train.epochs=1"], "act1")] and again.cfg.train.epochs == 1
    capsys.readouterr()


def test_an_unreadable_manifest_is_warned_about_and_kept_aside_not_overwritten(tmp_path, capsys):
    layout = Layout(tmp_path / "root").ensure()
    broken = '{"runs": [{"profile": "smoke", "study": "act3"'                  # cut off mid-write by hand
    manifest.manifest_path(layout.root).write_text(broken)
    assert manifest.read_runs(layout) == [] and manifest.problem(layout).startswith("not JSON")
    sel = select(argparse.Namespace(profile=None, sets=None, study=None), "status", layout)
    assert "manifest.json cannot be read (not JSON" in capsys.readouterr().err and sel.cfg.name == "local"
    manifest.start_run(layout, "smoke", [], "act3", {}, "test")               # what `run` does, holding the root
    kept = sorted(p.name for p in layout.root.glob("manifest.json.unreadable-*"))
    assert len(kept) == 1 and (layout.root / kept[0]).read_text() == broken
    assert [r["study"] for r in manifest.read_runs(layout)] == ["act3"] and manifest.problem(layout) is None
    manifest.manifest_path(layout.root).write_bytes(b'\xff\xfe{"runs": []}')   # not UTF-8: warned, kept aside
    assert manifest.problem(layout).startswith("not UTF-8")
    select(argparse.Namespace(profile=None, sets=None, study=None), "status", layout)
    assert "manifest.json cannot be read (not UTF-8" in capsys.readouterr().err
    assert manifest.set_aside_unreadable(layout).startswith("manifest.json.unreadable-")


def test_a_manifest_that_cannot_be_read_at_all_stops_a_run_before_it_writes(tmp_path, capsys, monkeypatch):
    """A read error (not a missing file): `run` exits 1 naming it, and the file is not written over."""
    layout = Layout(tmp_path / "root").ensure()
    path = manifest.manifest_path(layout.root)
    path.write_text('{"runs": []}')
    from store.fs import StoreFS
    real = StoreFS.read_bytes

    def failing(self, rel):   # the store reads through its filesystem (root may read any file, so no chmod)
        if rel == manifest.MANIFEST_NAME:
            raise PermissionError(13, "Permission denied")
        return real(self, rel)

    monkeypatch.setattr(StoreFS, "read_bytes", failing)
    assert manifest.problem(layout) == "cannot be read: Permission denied"
    with pytest.raises(manifest.ManifestUnreadable, match="not starting a run over it"):
        manifest.start_run(layout, "smoke", [], "act3", {}, "test")
    monkeypatch.undo()
    assert path.read_text() == '{"runs": []}'


def test_a_lock_left_by_a_killed_driver_is_taken_over_and_named(tmp_path):
    """A driver killed holding the root leaves its lock body; the next holder learns whose lock it took over (the
    CLI says so), while a lock released cleanly leaves nothing to name."""
    code = ("import os, sys; from store.lock import DriverLock; from pathlib import Path; "
            "DriverLock(Path(sys.argv[1])).acquire({'command': 'run'}); os._exit(0)")
    dead = subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True)
    assert dead.returncode == 0
    lock = DriverLock(tmp_path).acquire()
    assert lock.previous.get("command") == "run" and isinstance(lock.previous.get("pid"), int)
    assert lock.previous["pid"] != os.getpid()
    lock.release()
    assert DriverLock(tmp_path).acquire().previous == {}


def test_a_damaged_result_warning_is_one_plain_line_once(capsys, monkeypatch):
    import warnings

    from orchestrator.cli import _plain_warnings
    from store.results import DamagedResultWarning

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)   # restored after the test
    _plain_warnings()
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        for _ in range(2):
            warnings.warn("skipping damaged result file r.parquet: bad footer", DamagedResultWarning, stacklevel=1)
    err = capsys.readouterr().err
    assert err == "asyncwm: warning: skipping damaged result file r.parquet: bad footer\n"


def test_joining_a_cluster_leaves_rays_node_address_alone(monkeypatch):
    """`--address`: the loopback-only switch is for a local cluster; on a real cluster's host it would make Ray
    take 127.0.0.1 as the node's IP (its raylet registered the host's), so it is not set there."""
    import ray

    from orchestrator import driver

    monkeypatch.delenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", raising=False)
    calls = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: calls.append(kw))
    assert driver.start_ray(load_profile("smoke"), "10.0.0.1:6379") is True
    assert calls[0]["address"] == "10.0.0.1:6379" and "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER" not in os.environ
    assert driver.start_ray(load_profile("smoke"), None) is True
    assert calls[1]["address"] == "local" and os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "0"


def test_an_unknown_option_is_said_by_the_commands_own_parser(capsys):
    for command, listed in (("status", "--json"), ("verify", "--dry-run"), ("query", "--metric")):
        with pytest.raises(SystemExit) as exc:
            main([command, "--bogus"])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith(f"usage: asyncwm {command} ") and listed in err
        assert f"asyncwm {command}: error: unrecognized arguments: --bogus" in err
