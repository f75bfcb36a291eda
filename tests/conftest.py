"""Shared test fixtures."""

from collections.abc import Iterator

import pytest
import torch

# Modules that share a session-scoped root run on one pytest-xdist worker (the root is built once):
# `smoke_act1` and `smoke_act3`.
SHARED_ROOT_GROUPS = {"test_e2e_act1": "smoke_act1", "test_e2e_act2": "smoke_act1", "test_e2e_finetune": "smoke_act1",
                      "test_e2e_act3": "smoke_act3", "test_integrity": "smoke_act3"}


# The longest groups first (xdist hands out groups in collection order): a long one taken last would run
# alone while the other worker has nothing left to do.
LONGEST_FIRST = ("test_e2e_act1", "test_e2e_act2", "test_e2e_finetune", "test_e2e_act3", "test_integrity",
                 "test_secrets", "test_operate", "test_report_during_run", "test_disk_full", "test_mlflow_ui",
                 "test_remote_root", "test_store_tracking")


def pytest_collection_modifyitems(config, items):
    """The suite runs on two pytest-xdist workers with `--dist loadgroup` (pyproject's addopts); each
    module is one group, so its module-scoped fixtures are built once and its tests keep their order.
    Most tests wait on subprocesses (Ray, MLflow, the CLI), so two workers keep both cores busy."""
    rank = {m: i for i, m in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__.rsplit(".", 1)[-1], len(rank)))   # stable
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        item.add_marker(pytest.mark.xdist_group(SHARED_ROOT_GROUPS.get(module, module)))


#: the seeds of the shared smoke Act 1 root (two: paired intervals need n >= 2; a third costs a third more)
SMOKE_ACT1_SEEDS = ["--set", "seeds=[0, 1]"]


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Tiny models gain nothing from threads, and a busy machine makes thread barriers slow
    (one thread also fixes the order of reductions). Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def smoke_act1(tmp_path_factory):
    """The smoke Act 1 grid on two seeds (`SMOKE_ACT1_SEEDS`: every env, schedule and rung, the latched
    control) run once through the real CLI (Ray, MLflow, Parquet), shared by the end-to-end tests of
    Act 1, Act 2 and fine-tuning: (root, the run's stderr). Tests that write into a root work on a
    copy (`copy_root`), so this one stays as the run left it."""
    return _cli_run(tmp_path_factory.mktemp("smoke-act1") / "root",
                    ["--profile", "smoke", "--study", "act1", *SMOKE_ACT1_SEEDS])


@pytest.fixture(scope="session")
def smoke_act3(tmp_path_factory):
    """The whole smoke Act 3 grid (84 jobs: 12 toy_data, 36 train, 36 probe) run once through the real
    CLI, shared by its end-to-end test and the test that damages, invalidates and recomputes a
    finished root (on a `copy_root`): (root, the run's stderr). Its jobs run inline in this process
    (`run_here`): the shared Act 1 root above is the grid that goes through Ray, and an inline run's
    rows equal a Ray run's (tests/test_e2e_act1.py::test_same_job_key_twice_gives_identical_metrics)."""
    root = tmp_path_factory.mktemp("smoke-act3") / "root"
    return root, run_here("run", "--profile", "smoke", "--study", "act3", "--root", str(root),
                          env={"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}).stderr


def _cli_run(root, args):
    import os
    import subprocess
    import sys
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", *args, "--root", str(root)],
                       capture_output=True, text=True, timeout=900, env=env)
    assert p.returncode == 0, f"{p.stdout}\n{p.stderr}"
    return root, p.stderr


def copy_root(src, dst):
    """A copy of a finished store root (results, artifacts, MLflow database, ledger) to run on."""
    import shutil
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("report", "driver.lock"))
    return dst


def nulls_of(root, prefix: str):
    """The "no effect" rows of one study in a root's report/tables/verdicts.csv (prediction starts with
    `prefix`, and says "no ..." or "does not help"), as (prediction, setting, verdict, reason) tuples."""
    import pandas as pd
    t = pd.read_csv(root / "report" / "tables" / "verdicts.csv")
    mine = t[t["prediction"].str.startswith(prefix) & t["prediction"].str.contains(r": no |does not help", regex=True)]
    return list(mine[["prediction", "setting", "verdict", "reason"]].itertuples(index=False, name=None))


def assert_no_null_holds(root, prefix: str) -> None:
    """At smoke budgets the models see nothing: no null of the study may be `holds` (its instrument check
    fails or cannot be shown), and there are such rows to check."""
    rows = nulls_of(root, prefix)
    assert rows, f"no null rows of {prefix!r} in the report"
    assert all(v != "holds" for _, _, v, _ in rows), [r for r in rows if r[2] == "holds"]


def run_here(*args: str, env: dict[str, str] | None = None, cwd=None, check: bool = True):
    """`asyncwm ARGS` in this process with `--executor inline` (every job here too): what a subprocess
    run does, without its imports (torch, MLflow: about 6 s a process on 2 cores). For tests whose
    subject is the store, not the process: nothing here is killed. `env` entries are set for the call
    (and `ASYNCWM_EXECUTOR=inline`; `ASYNCWM_ROOT` is unset unless given); the signal handlers, torch's threads and the cwd are restored after.
    Returns a CompletedProcess (stdout, stderr captured)."""
    import contextlib
    import io
    import signal
    import subprocess

    from orchestrator.cli import main
    out, err = io.StringIO(), io.StringIO()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    threads = torch.get_num_threads()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        if "ASYNCWM_ROOT" not in (env or {}):
            mp.delenv("ASYNCWM_ROOT", raising=False)
        for k, v in {**(env or {}), "ASYNCWM_EXECUTOR": "inline"}.items():
            mp.setenv(k, v)
        if cwd is not None:
            mp.chdir(cwd)
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
            torch.set_num_threads(threads)
    p = subprocess.CompletedProcess(["asyncwm", *args], code, out.getvalue(), err.getvalue())
    if check and code != 0:
        raise AssertionError(f"asyncwm {' '.join(args)} -> {code}\n{p.stdout}\n{p.stderr}")
    return p
