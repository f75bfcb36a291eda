"""The driver: plan -> skip committed -> submit ready jobs as Ray tasks -> ray.wait loop.

Committed result files are the ledger of "done" (tasks die with the driver); re-running the same
command resumes. Application failures are recorded by the worker and re-run only with
--retry-failed; their dependents are reported as blocked. The first SIGINT/SIGTERM stops
submitting, ends the submitted tasks by shutting Ray down (they die with their owner) and marks
their MLflow runs KILLED (the summary says `cancelled`); a second one exits the process at once
with status 130. Workers' output goes to
each job's log, not to this terminal.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from jobs.config import Profile
from orchestrator.config import config_hash
from orchestrator.progress import Progress
from orchestrator.resources import raise_store_error, stop_if_store_error, warn_if_short
from orchestrator.schedule import Slots, dependents, measured_means, submission_order
from orchestrator.verify import inspect_done, set_aside
from store import ledger
from store.layout import Layout
from store.redact import redact
from store.results import committed_keys
from workers.job import Job

RESIZE_S = 5.0   # a cluster joined with --address: how often the driver re-reads its size


@dataclass
class RunSummary:
    planned: int
    skipped: int
    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    cancelled: str | None = None   # the signal's name when a SIGINT/SIGTERM stopped the run

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked and not self.cancelled


class StopSignal:
    """SIGINT/SIGTERM handler: the first sets `name` (the loop winds down), a second exits now."""

    def __init__(self) -> None:
        self.name: str | None = None
        self.saved: dict[int, object] = {}

    def __call__(self, signum: int, frame: object) -> None:
        if self.name is not None:
            os.write(2, b"\nasyncwm: second interrupt: exiting now\n")
            os._exit(130)
        self.name = signal.Signals(signum).name
        os.write(2, f"\nasyncwm: {self.name}: stopping (cancelling running jobs; again to exit at once)\n".encode())

    def install(self) -> StopSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.saved.setdefault(sig, signal.getsignal(sig))
                signal.signal(sig, self)
        return self

    def restore(self) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)
        self.saved = {}


def code_version() -> str:
    """The checkout's commit (`-dirty` with uncommitted changes); else `ASYNCWM_CODE_VERSION` (set at
    image build, where there is no .git); else the package version."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        if sha:
            return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    if baked := os.environ.get("ASYNCWM_CODE_VERSION", "").strip():
        return baked
    from importlib.metadata import version
    return "asyncwm-" + version("asyncwm")


def local_cpus(cfg: Profile) -> int:
    """The CPUs of a local cluster this driver starts (`ray.num_cpus`, else this machine's)."""
    return cfg.ray.num_cpus or os.cpu_count() or 1


def refuse(layout: Layout, job: Job, reason: str, summary: RunSummary, progress: Progress) -> None:
    """`job` can never start on this cluster: a failure recorded as `unschedulable` (no failed
    computation: every run checks it again against its own settings and cluster)."""
    ledger.record_failure(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                            "unschedulable": True}, reason, reason)
    summary.failed[job.key] = reason
    progress.finished(job, {"status": "failed", "reason": reason, "wall_s": 0.0})


def start_ray(cfg: Profile, address: str | None) -> bool:
    """Connect to a cluster or start a local one bound to 127.0.0.1. Returns True if we started it.

    Only a local cluster is made loopback-only (`RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`, read when Ray is first
    imported): with it, Ray takes 127.0.0.1 as this node's IP, and a driver on a host of a real multi-host
    cluster would then not find its own raylet, which registered with the host's address."""
    if not address:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # loopback-only local cluster
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, logging_level="WARNING", log_to_driver=False)   # job output: job.log
        return True
    n = local_cpus(cfg)
    # address="local": always a fresh local cluster, never one some other process started here
    ray.init(address="local", num_cpus=n, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    return True


def run_grid(cfg: Profile, jobs: list[Job], layout: Layout, address: str | None = None, tracking_uri: str | None = None,
             retry_failed: bool = False, out=sys.stderr, before_work: Callable[[], None] | None = None) -> RunSummary:
    """Run the jobs not committed yet; `before_work` is called once there is work (the CLI takes the root).

    Nothing under the root changes before `before_work` returns: damaged results are found first
    but moved to quarantine, and failure records cleared for `retry_failed`, only after it."""
    t_start = time.perf_counter()
    by_key = {j.key: j for j in jobs}
    seen = committed_keys(layout) & set(by_key)
    done, damaged = inspect_done(layout, jobs, seen)
    todo = [j for j in jobs if j.key not in done]
    if not todo:
        print(f"nothing to do: all {len(jobs)} jobs are committed under {layout.display}", file=out)
        return RunSummary(planned=len(jobs), skipped=len(done))
    if before_work is not None:
        before_work()
        # the root is ours only now: an `invalidate` (or another driver) may have changed it since it was read
        if (now := committed_keys(layout) & set(by_key)) != seen:
            done, damaged = inspect_done(layout, jobs, now)
            todo = [j for j in jobs if j.key not in done]
    summary = RunSummary(planned=len(jobs), skipped=len(done))
    set_aside(layout, jobs, damaged, out, by="this run")
    for f in ledger.failures(layout):   # committed after all (its MLflow finish failed): the commit is the truth
        if f["key"] in done:
            ledger.clear_failure(layout, f["key"])
    # a job refused for its resources (`Slots.never_fits`) is not a failed computation: every run checks
    # it again against its own settings and cluster (`--set resources...` as the refusal suggests)
    failed_before = {f["key"]: f for f in ledger.failures(layout)
                     if f["key"] in by_key and f["key"] not in done and not f.get("unschedulable")}
    if retry_failed:
        for key in failed_before:
            ledger.clear_failure(layout, key)
        failed_before = {}
    warn_if_short(layout, jobs, todo, out)
    stop = StopSignal().install()
    try:
        return _run(cfg, jobs, layout, address, tracking_uri, out, t_start, done, failed_before, todo, summary, stop)
    except Exception as exc:
        stop_if_store_error(exc, layout, jobs, out)
        raise
    finally:
        stop.restore()


def _run(cfg: Profile, jobs: list[Job], layout: Layout, address: str | None, tracking_uri: str | None, out,
         t_start: float, done: set[str], failed_before: dict, todo: list[Job], summary: RunSummary,
         stop: StopSignal) -> RunSummary:
    for key, f in failed_before.items():
        summary.failed[key] = f.get("reason", "?")
    runnable = [j for j in todo if j.key not in failed_before]
    blocked = {j.key for j in dependents(runnable, set(failed_before))}
    runnable = [j for j in runnable if j.key not in blocked]
    measured = measured_means(layout, jobs)   # mean walls of this plan's jobs committed by earlier runs
    progress = Progress(jobs, done, out=out, measured=measured, t0=t_start)   # its slots: once the cluster is up
    if address is None and runnable and not ("ray" in sys.modules and sys.modules["ray"].is_initialized()):
        # a local cluster's CPUs are known before it starts: a job asking for more is refused now, and
        # a run with nothing else to do starts no cluster (its GPUs are Ray's to detect: judged later)
        cpus_here = local_cpus(cfg)
        for j in runnable:
            if (reason := Slots.never_fits_local(j, cpus_here)) is not None:
                refuse(layout, j, reason, summary, progress)
        blocked |= {j.key for j in dependents(runnable, set(summary.failed))}
        runnable = [j for j in runnable if j.key not in summary.failed and j.key not in blocked]
    if not runnable:   # only failed or refused jobs and their dependents are left: no cluster to start
        summary.blocked = sorted(blocked)
        summary.wall_s = time.perf_counter() - t_start
        progress.close(summary)
        return summary
    tracking_uri = tracking_uri or layout.mlflow_uri
    provenance = {"profile": cfg.name, "config_hash": config_hash(cfg), "code_version": code_version(),
                  "device": cfg.device, "driver_host": socket.gethostname()}
    started_ray = start_ray(cfg, address)
    stop.install()   # ray.init may install its own handlers: a Ctrl-C while MLflow opens must reach ours
    import ray

    from workers.runner import execute, open_tracking, warm_up
    resources = ray.cluster_resources()
    cpus = float(resources.get("CPU", 1.0))
    per_job = max(1e-9, min(j.resources["num_cpus"] or 1.0 for j in runnable)) if runnable else 1.0
    # MLflow's experiments are opened by the run's first task, in a worker (the driver never imports
    # MLflow), while the other workers import torch and MLflow; the task is never larger than the
    # cluster (a job that is runs alone later; this one must not wait for it)
    tracking = ray.remote(open_tracking).options(num_cpus=min(per_job, cpus), max_retries=cfg.ray.max_retries,
                                                 retry_exceptions=False, name="open_tracking").remote(
        layout.location, tracking_uri, sorted({j.study for j in jobs}), sorted(committed_keys(layout)))
    # warm only the workers the jobs ready now can keep busy (a chain of single jobs needs one);
    # a worker first used later imports what its first job needs then
    ready_now = sum(1 for j in runnable if not j.resources["num_gpus"] and all(d in done for d in j.dep_keys()))
    for _ in range(int(min(ready_now, cpus // per_job)) - 1):   # never waited on: warm_up cannot fail
        ray.remote(warm_up).options(num_cpus=per_job, name="warm_up").remote()
    try:
        while not ray.wait([tracking], timeout=0.5)[0]:   # a Ctrl-C while MLflow opens (a slow server) stops here
            if stop.name:
                if started_ray:
                    ray.shutdown()
                summary.cancelled = stop.name
                summary.wall_s = time.perf_counter() - t_start
                progress.close(summary)
                return summary
        exp_ids = ray.get(tracking)
    except BaseException as exc:
        if started_ray:
            ray.shutdown()
        if isinstance(exc, ray.exceptions.RayTaskError) and isinstance(exc.cause, Exception):
            raise exc.cause from None   # the error as it was raised (Ray's wrapper adds its traceback text)
        raise
    stop.install()   # after ray.init, which may install its own handlers

    remote = ray.remote(execute)
    # a GPU task's worker process exits after it (a fresh CUDA context per job); `.options` cannot set
    # max_calls, so GPU tasks go through their own remote function
    remote_gpu = ray.remote(max_calls=1)(execute)
    progress.slots = max(1.0, cpus // per_job)
    pending: dict[ray.ObjectRef, Job] = {}
    # quick leaves, then most work downstream first (critical path), and only what fits now, so Ray's
    # queue keeps that order
    waiting = {j.key: j for j in submission_order(jobs, runnable, measured)}
    slots = Slots(cpus, float(resources.get("GPU", 0.0)))
    sized_at = time.monotonic()
    try:
        while (waiting or pending) and not stop.name:
            if address is not None and time.monotonic() - sized_at >= RESIZE_S:
                # a cluster joined with --address gains and loses nodes while the run goes on (its
                # workers may join after the driver started): what fits follows its size now
                sized_at = time.monotonic()
                now = ray.cluster_resources()
                if slots.resize(float(now.get("CPU", 0.0)), float(now.get("GPU", 0.0))):
                    progress.slots = max(1.0, slots.cpus // per_job)   # the ETA follows the cluster's size
                    print(f"asyncwm: the Ray cluster now has {slots.cpus:g} CPU and {slots.gpus:g} GPU",
                          file=out, flush=True)
            for key in list(waiting):
                j = waiting[key]
                if any(d in summary.failed or d in blocked for d in j.dep_keys()):
                    blocked.add(key)
                    del waiting[key]
                elif address is None and (reason := slots.never_fits(j)) is not None:
                    # this local cluster never grows, and Ray would hold the task forever (a cluster
                    # joined with --address may still gain the node it needs: there the task waits)
                    refuse(layout, j, reason, summary, progress)
                    del waiting[key]
                elif all(d in done for d in j.dep_keys()) and slots.fits(j, bool(pending)):
                    slots.take(j)
                    task = remote_gpu if j.resources["num_gpus"] else remote
                    ref = task.options(num_cpus=j.resources["num_cpus"], num_gpus=j.resources["num_gpus"],
                                       max_retries=cfg.ray.max_retries, retry_exceptions=False,
                                       name=j.name).remote(j.to_json(), layout.location, tracking_uri,
                                                           exp_ids[j.study], provenance)
                    pending[ref] = j
                    progress.started(j)
                    del waiting[key]
            if not pending:
                break
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in ready:
                if stop.name:
                    break   # a task that died of the same signal is no failure: cancel below
                j = pending.pop(ref)
                slots.give(j)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a system failure past Ray's retries
                    reason = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                    ledger.record_failure(layout, j.key, {"stage": j.stage, "study": j.study, "name": j.name},
                                          reason, str(exc))
                    res = {"status": "failed", "reason": reason, "wall_s": 0.0}
                raise_store_error(res)
                if res["status"] == "done":
                    done.add(j.key)
                    summary.done.append(j.key)
                else:
                    summary.failed[j.key] = redact(res["reason"])
                progress.finished(j, res)
            progress.tick(running=len(pending))
        if stop.name:
            summary.cancelled = stop.name
            started = cancel_pending(ray, pending, layout)
        else:   # what still waits depends, perhaps through other waiting jobs, on a failed or blocked one
            blocked |= {j.key for j in dependents(list(waiting.values()), set(summary.failed) | blocked)}
    finally:
        if started_ray:
            ray.shutdown()   # a local cluster's workers die with it; a remote one's with their owner
    if summary.cancelled:
        late = close_cancelled(pending, started, layout, tracking_uri, list(exp_ids.values()), out)
        summary.done += [j.key for j in pending.values() if j.key in late]
    summary.blocked = sorted(blocked)
    summary.wall_s = time.perf_counter() - t_start
    progress.close(summary)
    return summary


def cancel_pending(ray, pending: dict, layout: Layout) -> set[str]:
    """The submitted jobs that had started when the run was stopped. Nothing is `ray.cancel`ed: in Ray
    2.61 a cancel racing the task's own completion can abort the driver ("Tried to complete task that
    was not pending"), with or without `force`; the tasks die with `ray.shutdown()` instead (a local
    cluster's workers with the cluster, a remote cluster's tasks with their owner, this driver)."""
    return {r["key"] for r in ledger.running(layout)} & {j.key for j in pending.values()}


def close_cancelled(pending: dict, started: set[str], layout: Layout, tracking_uri: str, experiment_ids: list[str],
                    out) -> set[str]:
    """After the cluster is gone: clear the cancelled jobs' running records and close their MLflow runs
    KILLED. Returns the submitted keys that committed all the same (before their cancel landed).

    Every submitted job's running record goes, committed or not: a worker stopped between its
    commit and its own clean-up (`workers.runner.execute` clears the record last) leaves one
    behind for a job that is done."""
    from store.endpoints import tracking_server_down
    refs = list(pending)
    committed = committed_keys(layout)
    for job in pending.values():
        ledger.clear_running(layout, job.key)
    late = {j.key for j in pending.values()} & committed
    said = f"cancelled {len(refs) - len(late)} submitted jobs ({len(started - late)} had started)"
    # a dead server is not waited for (MLflow would retry for a while): the next run closes the runs
    if (down := tracking_server_down(tracking_uri)) is not None:
        why = f"no tracking server answers ({down})"
    else:
        from store.reconcile import reconcile_runs
        try:
            counts = reconcile_runs(tracking_uri, experiment_ids, committed=committed, root=layout.store_id)
        except Exception as exc:  # noqa: BLE001 - the cancel is done; MLflow's bookkeeping is the next run's
            why = redact(f"{type(exc).__name__}: {exc}")[:200]
        else:
            print(f"{said}; MLflow runs closed: {counts['killed']} KILLED, {counts['finished']} FINISHED", file=out,
                  flush=True)
            return late
    print(f"{said}; their MLflow runs stay open: {why}, and the next run closes them", file=out, flush=True)
    return late
