"""The driver's decisions against a scripted executor, no Ray: submission order, refusal, blocking,
retry, cancel, and a cluster's fault kept apart from a job's (`orchestrator.executor.Outcome`).

`fakes.FakeExecutor` plays a cluster (its docstring says how). What a real Ray
cluster does with the same decision is covered by one real-Ray test each (the module docstring of
tests/test_fault_raylet.py lists them).
"""

from __future__ import annotations

import io
import os
import signal
from collections import Counter

import pytest
from fakes import FakeExecutor, short

from orchestrator import driver
from orchestrator.config import load_profile
from orchestrator.executor import ClusterDown, classify
from orchestrator.grid import plan
from store import ledger
from store.layout import Layout
from store.results import committed_keys

TINY = ["seeds=[0]", "act3.toy.episodes=12", "act3.schedules=[periodic]"]
DEAD_SERVER = "http://127.0.0.1:9"   # nothing listens: a cancel's MLflow clean-up gives up at once


def reveal_jobs(*sets: str):
    """One world of the tiny Act 3 grid: toy_data, then trains A-ZOH, F-blind, F, each with its probe."""
    cfg = load_profile("smoke", [*TINY, *sets])
    return cfg, [j for j in plan(cfg, "act3") if "world=reveal" in j.name]


def run(tmp_path, jobs, cfg, retry_failed=False, **fake):
    layout = Layout(tmp_path / "root")
    layout.ensure()
    ex = FakeExecutor(layout, **fake)
    out = io.StringIO()
    summary = driver.run_grid(cfg, jobs, layout, tracking_uri=DEAD_SERVER, retry_failed=retry_failed, out=out,
                              executor=ex)
    return summary, ex, out.getvalue(), layout


# -- order ----------------------------------------------------------------------------------------------------
def test_one_slot_runs_the_toy_then_each_training_with_its_probe_right_after(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, _, layout = run(tmp_path, jobs, cfg, cpus=1)
    # trains tie on downstream work (plan order); a probe is a quick leaf: it goes first once its train is done
    assert ex.submitted == ["toy", "train A-ZOH", "probe A-ZOH", "train F-blind", "probe F-blind", "train F", "probe F"]
    assert summary.ok and len(summary.done) == 7 and ex.max_running == 1
    assert ex.events == ["start", "stop"]
    assert committed_keys(layout) == {j.key for j in jobs}


def test_two_slots_run_two_trainings_at_once_and_warm_one_worker_more_than_ready_jobs_need(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, _, _ = run(tmp_path, jobs, cfg, cpus=2)
    assert ex.submitted[:3] == ["toy", "train A-ZOH", "train F-blind"] and ex.max_running == 2
    assert ex.warm_ups == (0, 1)   # one job is ready at the start: its own worker, no warm-up beside it
    assert summary.ok


def test_a_second_run_submits_nothing_committed(tmp_path):
    cfg, jobs = reveal_jobs()
    run(tmp_path, jobs, cfg)
    summary, ex, out, _ = run(tmp_path, jobs, cfg)
    assert ex.submitted == [] and ex.events == [] and summary.skipped == 7 and "nothing to do" in out


# -- refusal --------------------------------------------------------------------------------------------------
def test_a_job_larger_than_the_local_cluster_is_refused_before_any_cluster_starts(tmp_path):
    cfg, jobs = reveal_jobs("resources.toy_data.num_cpus=99")
    summary, ex, out, layout = run(tmp_path, jobs, cfg)
    assert ex.events == [] and ex.submitted == []          # nothing else could run: no cluster started
    assert list(summary.failed) == [jobs[0].key] and len(summary.blocked) == 6
    reason = summary.failed[jobs[0].key]
    assert reason.startswith(f"needs 99 CPU (resources.toy_data) but the local Ray cluster has {os.cpu_count()} CPU")
    assert [f.get("unschedulable") for f in ledger.failures(layout)] == [True]
    # a refusal is no failed computation: the next run with settings that fit runs it (no --retry-failed)
    cfg2, jobs2 = reveal_jobs()
    summary, ex, _, _ = run(tmp_path, jobs2, cfg2)
    assert summary.ok and len(ex.submitted) == 7


def test_a_gpu_job_on_a_local_cluster_without_gpus_is_refused_once_it_is_up_its_dependents_blocked(tmp_path):
    cfg, jobs = reveal_jobs("resources.train.num_gpus=1")
    summary, ex, _, _ = run(tmp_path, jobs, cfg, gpus=0)
    assert ex.submitted == ["toy"]
    trains = [j.key for j in jobs if j.stage == "train"]
    assert sorted(summary.failed) == sorted(trains) and len(summary.blocked) == 3
    assert all("--set resources.train.num_gpus=0 runs it on CPU" in summary.failed[k] for k in trains)


def test_on_a_joined_cluster_a_job_larger_than_it_waits_for_a_node_not_refused(tmp_path):
    cfg, jobs = reveal_jobs("resources.train.num_gpus=1")
    summary, ex, _, _ = run(tmp_path, jobs, cfg, gpus=0, local=False)
    assert summary.ok and len(ex.submitted) == 7   # Ray holds the task until a GPU node joins


def test_a_joined_cluster_that_grows_admits_more_at_once(tmp_path, monkeypatch):
    monkeypatch.setattr(driver, "RESIZE_S", 0.0)
    cfg, jobs = reveal_jobs()
    grow = {}

    def on_wait(n):
        if n == 2:
            grow["ex"].cpus = 3
    layout = Layout(tmp_path / "root")
    layout.ensure()
    ex = grow["ex"] = FakeExecutor(layout, cpus=1, local=False, on_wait=on_wait)
    out = io.StringIO()
    summary = driver.run_grid(cfg, jobs, layout, tracking_uri=DEAD_SERVER, out=out, executor=ex)
    assert summary.ok and ex.max_running == 3
    assert "asyncwm: the Ray cluster now has 3 CPU and 0 GPU" in out.getvalue()


# -- blocking and retry ---------------------------------------------------------------------------------------
def test_a_failed_training_blocks_only_its_probe_then_waits_for_retry_failed(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, _, layout = run(tmp_path, jobs, cfg, cpus=1, script={"train F-blind": ["fail"]})
    failed = next(j for j in jobs if short(j) == "train F-blind")
    probe = next(j for j in jobs if short(j) == "probe F-blind")
    assert summary.failed == {failed.key: "FloatingPointError: loss is nan"} and summary.blocked == [probe.key]
    assert len(summary.done) == 5 and "probe F-blind" not in ex.submitted and not summary.ok
    # a plain re-run: the failure stands, nothing is submitted, no cluster starts
    summary, ex, _, _ = run(tmp_path, jobs, cfg, cpus=1)
    assert ex.events == [] and list(summary.failed) == [failed.key] and summary.blocked == [probe.key]
    # --retry-failed runs the training again, then its probe
    summary, ex, _, _ = run(tmp_path, jobs, cfg, cpus=1, retry_failed=True)
    assert ex.submitted == ["train F-blind", "probe F-blind"] and summary.ok
    assert ledger.failures(layout) == []


def test_a_task_that_raises_is_the_jobs_failure_recorded_by_the_driver(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, _, layout = run(tmp_path, jobs, cfg, cpus=1, script={"probe F": ["raise"]})
    probe = next(j for j in jobs if short(j) == "probe F")
    assert summary.failed == {probe.key: "KeyError: 'x'"} and ex.events == ["start", "stop"]
    (record,) = ledger.failures(layout)
    assert record["key"] == probe.key and record["reason"] == "KeyError: 'x'"


# -- cancel ---------------------------------------------------------------------------------------------------
def test_a_sigint_stops_submitting_and_cancels_what_runs(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, out, _ = run(tmp_path, jobs, cfg, cpus=2,
                              on_wait=lambda n: n == 3 and os.kill(os.getpid(), signal.SIGINT))
    assert summary.cancelled == "SIGINT" and not summary.ok
    # wait 1: toy ends, trains A-ZOH and F-blind go; wait 2: A-ZOH ends, its probe goes; wait 3: the signal,
    # as F-blind commits: nothing more is submitted, both submitted tasks are cancelled, and F-blind, committed
    # before its cancel landed, counts as done (`close_cancelled`)
    assert ex.submitted == ["toy", "train A-ZOH", "train F-blind", "probe A-ZOH"]
    assert ex.events == ["start", "cancel 2"]
    assert [short(j) for j in jobs if j.key in summary.done] == ["toy", "train A-ZOH", "train F-blind"]
    assert summary.failed == {} and summary.blocked == []
    assert "cancelled 1 submitted jobs (0 had started)" in out and "their MLflow runs stay open" in out
    assert signal.getsignal(signal.SIGINT) is not None and not isinstance(signal.getsignal(signal.SIGINT),
                                                                          driver.StopSignal)


# -- a cluster's fault is no job's failure ----------------------------------------------------------------------
def test_a_local_cluster_that_dies_is_restarted_and_its_jobs_resubmitted_no_failure(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, out, layout = run(tmp_path, jobs, cfg, cpus=2, script={"train F-blind": ["down"]})
    assert summary.ok and summary.failed == {} and ledger.failures(layout) == []
    assert ex.events == ["start", "restart", "stop"]
    # wait 1: toy ends, trains A-ZOH and F-blind go; wait 2: A-ZOH ends, its probe goes; wait 3: the cluster
    # dies under F-blind: both submitted jobs go again on the new cluster, in submission order (probe first)
    assert ex.submitted[:6] == ["toy", "train A-ZOH", "train F-blind", "probe A-ZOH", "probe A-ZOH", "train F-blind"]
    assert Counter(ex.submitted) == Counter({"train F-blind": 2, "probe A-ZOH": 2, "toy": 1, "train A-ZOH": 1,
                                             "train F": 1, "probe F-blind": 1, "probe F": 1})
    assert ("the local Ray cluster failed (LocalRayletDiedError: The task's local raylet died.), not a failure of any "
            "job: starting a new one (restart 1 of 2) and submitting its 2 jobs again") in out
    assert committed_keys(layout) == {j.key for j in jobs}


def test_a_local_cluster_that_keeps_dying_stops_the_run_then_a_plain_run_finishes_it(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, out, layout = run(tmp_path, jobs, cfg, cpus=1, script={"train F": ["down", "down", "down"]})
    assert ex.events == ["start", "restart", "restart", "stop"]
    assert "stopped after 0m00s: 5 ran, 0 skipped, 0 failed, 0 blocked" in out
    assert summary.stopped == ("the local Ray cluster failed (LocalRayletDiedError: The task's local raylet died.) "
                               "3 times")
    assert summary.failed == {} and summary.blocked == [] and ledger.failures(layout) == [] and not summary.ok
    assert len(summary.done) == 5                       # toy, A-ZOH and F-blind with their probes
    summary, ex, _, _ = run(tmp_path, jobs, cfg, cpus=1)
    assert ex.submitted == ["train F", "probe F"] and summary.ok


def test_a_local_cluster_that_fails_to_start_is_started_again_and_a_joined_one_stops(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, _, _ = run(tmp_path, jobs, cfg, fail_starts=1)
    assert ex.events == ["start", "stop", "start", "stop"] and summary.ok and len(summary.done) == 7
    summary, ex, _, layout = run(tmp_path / "b", jobs, cfg, fail_starts=1, local=False)
    assert ex.events == ["start", "stop"] and summary.stopped == "the Ray cluster failed (ConnectionError: the GCS " \
        "did not answer)" and summary.failed == {} and ledger.failures(layout) == []


def test_a_joined_cluster_that_goes_down_stops_at_once_without_restarting(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, _, layout = run(tmp_path, jobs, cfg, cpus=1, local=False, script={"toy": ["down"]})
    assert ex.events == ["start", "stop"] and summary.stopped.startswith("the Ray cluster failed (LocalRayletDied")
    assert summary.failed == {} and ledger.failures(layout) == [] and summary.done == []


def test_a_task_lost_with_its_node_is_submitted_again_bounded(tmp_path):
    cfg, jobs = reveal_jobs()
    summary, ex, out, layout = run(tmp_path, jobs, cfg, cpus=1, local=False, script={"train A-ZOH": ["lost", "lost"]})
    assert summary.ok and ex.submitted.count("train A-ZOH") == 3 and ledger.failures(layout) == []
    assert "submitting it again (1 of 2)" in out and "submitting it again (2 of 2)" in out
    summary, ex, _, layout = run(tmp_path / "b", jobs, cfg, cpus=1, local=False, script={"train F": ["lost"] * 3})
    assert summary.stopped.startswith("train world=reveal schedule=periodic rung=F seed=0 lost its task 3 times")
    assert summary.failed == {} and ledger.failures(layout) == [] and len(summary.done) == 5


def test_the_cli_says_the_stop_in_one_line_with_the_resume_command_and_a_plain_run_finishes(tmp_path, monkeypatch,
                                                                                               capsys):
    from orchestrator.cli import main
    from store import manifest
    root = tmp_path / "root"
    fakes = []

    def make(cfg, address):
        fakes.append(FakeExecutor(Layout(root), cpus=1, script={"train F": ["down"] * 3} if not fakes else {}))
        return fakes[-1]
    monkeypatch.setattr(driver, "RayExecutor", make)
    args = ["run", "--profile", "smoke", "--study", "act3", *[a for s in TINY for a in ("--set", s)],
            "--root", str(root)]
    assert main(args) == 1
    err = capsys.readouterr().err
    (line,) = [x for x in err.splitlines() if x.startswith("asyncwm: stopped:")]
    assert line == ("asyncwm: stopped: the local Ray cluster failed (LocalRayletDiedError: The task's local raylet "
                    "died.) 3 times, not a failure of any job; 6 of 14 jobs done (6 this run), committed results "
                    f"are intact; resume with: asyncwm run --root {root}")
    # one slot: both toys, then reveal's A-ZOH and F-blind with their probes; reveal's train F meets the dead
    # cluster three times
    assert manifest.read_runs(Layout(root))[-1]["outcome"] == "stopped"
    assert main(["run", "--root", str(root)]) == 0      # no flag: the eight jobs left run, nothing was failed
    assert Counter(fakes[1].submitted) == Counter({"train F": 2, "probe F": 2, "train A-ZOH": 1, "probe A-ZOH": 1,
                                                   "train F-blind": 1, "probe F-blind": 1})
    assert manifest.read_runs(Layout(root))[-1]["outcome"] == "finished"


# -- classification -------------------------------------------------------------------------------------------
def ray_exceptions():
    import ray.exceptions as rex
    cause = ValueError("bad input")
    return [
        (rex.RayTaskError("execute", "Traceback ...", cause), "job", "ValueError: bad input"),
        (rex.OutOfMemoryError("Task was killed due to the node running low on memory."), "job", None),
        (rex.TaskUnschedulableError("node gone"), "job", None),
        (rex.WorkerCrashedError(), "lost", "WorkerCrashedError: The worker died unexpectedly while executing this task. Check "
                                         "python-core-worker-*.log files for more information."),
        (rex.NodeDiedError("node 1 died"), "lost", "NodeDiedError: node 1 died"),
        (rex.ObjectLostError("ab" * 14, None, ""), "lost", None),
        (rex.OwnerDiedError("ab" * 14, None, ""), "lost", None),
        (rex.LocalRayletDiedError(), "down", "LocalRayletDiedError: The task's local raylet died. Check raylet.out "
                                             "for more information."),
        (rex.RaySystemError("raylet gone"), "down", "RaySystemError: System error: raylet gone"),
        (ConnectionError("GCS unreachable"), "down", "ConnectionError: GCS unreachable"),
    ]


@pytest.mark.parametrize("index", range(10))
def test_what_ends_a_task_is_classified_job_lost_or_down(index):
    exc, kind, reason = ray_exceptions()[index]
    outcome = classify(exc)
    assert outcome.kind == kind, (type(exc).__name__, outcome)
    if reason is not None:
        assert outcome.reason == reason


def test_cluster_down_is_a_runtime_error_with_its_line():
    assert str(ClusterDown("the raylet died")) == "the raylet died" and issubclass(ClusterDown, RuntimeError)


# -- the inline executor (`asyncwm run --executor inline`) ------------------------------------------------------
def test_the_inline_executor_runs_each_job_here_oldest_first_and_a_raising_job_is_its_failure(tmp_path, monkeypatch):
    """Real jobs in this process, no Ray: submitted in the driver's order, run oldest first when it waits;
    one raising out of the worker's code is the job's failure (recorded, its probe blocked) as on Ray."""
    from orchestrator.executor import InlineExecutor
    from workers import runner
    cfg, jobs = reveal_jobs()
    names = {j.key: short(j) for j in jobs}
    ran, real_execute = [], runner.execute

    def execute(job_json, *args):
        ran.append(names[job_json["key"]])
        if ran[-1] == "train F-blind":
            raise KeyError("x")
        return real_execute(job_json, *args)
    monkeypatch.setattr(runner, "execute", execute)
    layout = Layout(tmp_path / "root")
    layout.ensure()
    summary = driver.run_grid(cfg, jobs, layout, tracking_uri=f"sqlite:///{tmp_path}/mlflow.db", out=io.StringIO(),
                              executor=InlineExecutor(cfg))
    assert ran == ["toy", "train A-ZOH", "train F-blind", "probe A-ZOH", "train F", "probe F"]   # two slots' order
    assert summary.failed == {next(k for k, n in names.items() if n == "train F-blind"): "KeyError: 'x'"}
    assert len(summary.done) == 5 and len(summary.blocked) == 1
    assert committed_keys(layout) == {k for k, n in names.items() if n not in ("train F-blind", "probe F-blind")}
    (failure,) = ledger.failures(layout)
    assert failure["reason"] == "KeyError: 'x'" and "Traceback" in failure["traceback"]
    assert ledger.running(layout) == []


def test_inline_takes_no_address_and_a_bad_executor_variable_is_said(tmp_path, capsys, monkeypatch):
    from orchestrator.cli import main
    args = ["run", "--profile", "smoke", "--study", "act3", "--root", str(tmp_path / "r")]
    assert main([*args, "--executor", "inline", "--address", "127.0.0.1:6379"]) == 2
    assert "--executor inline runs every job in this process: it takes no --address" in capsys.readouterr().err
    monkeypatch.setenv("ASYNCWM_EXECUTOR", "threads")
    assert main(args) == 2
    assert "ASYNCWM_EXECUTOR='threads' is not an executor: choose from ray, inline" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
