"""The driver: plan -> skip committed -> submit ready jobs to an executor -> collect their outcomes.

Committed result files are the ledger of "done" (tasks die with the driver); re-running the same
command resumes. The scheduling decisions are made here, against the `orchestrator.executor`
seam (submit / wait / cancel); `RayExecutor` runs them as Ray tasks, tests use a scripted fake.

A job's own failure (its exception, a NaN, bad input) is recorded by the worker and re-run only
with --retry-failed; its dependents are reported as blocked. A failure of the cluster is no job's
failure and records nothing: a local cluster that dies is restarted and its jobs submitted again
(`LOCAL_RESTARTS`), a task lost with its node or worker is submitted again (`LOST_RESUBMITS`), and
past those bounds, or when a joined cluster (--address) stops answering, the run stops with the
reason (`RunSummary.stopped`), after which a plain `asyncwm run` resumes it. The first
SIGINT/SIGTERM stops submitting, ends the submitted tasks (`Executor.cancel`) and marks their
MLflow runs KILLED (the summary says `cancelled`); a second one exits the process at once with
status 130. Workers' output goes to each job's log, not to this terminal.
"""

from __future__ import annotations

import logging
import socket
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from jobs.config import Profile
from orchestrator.config import config_hash
from orchestrator.executor import ClusterDown, RayExecutor, local_cpus, start_ray  # noqa: F401 - re-exported
from orchestrator.lifecycle import RunSummary, StopSignal, cancel_pending, close_cancelled, code_version, refuse  # noqa: F401 - re-exported
from orchestrator.log import say as tell
from orchestrator.progress import Progress
from orchestrator.resources import raise_store_error, stop_if_store_error, warn_if_short
from orchestrator.schedule import Slots, dependents, measured_means, submission_order
from orchestrator.verify import inspect_done, set_aside
from store import ledger
from store.layout import Layout
from store.redact import redact
from store.results import committed_keys
from workers.job import Job

RESIZE_S = 5.0       # a cluster joined with --address: how often the driver re-reads its size
LOCAL_RESTARTS = 2   # a local cluster that dies is started afresh at most this many times in one run
LOST_RESUBMITS = 2   # a task lost with its node or worker (past Ray's retries): submitted again this often


def run_grid(cfg: Profile, jobs: list[Job], layout: Layout, address: str | None = None, tracking_uri: str | None = None,
             retry_failed: bool = False, out=None, before_work: Callable[[], None] | None = None,
             executor=None) -> RunSummary:
    """Run the jobs not committed yet; `before_work` is called once there is work (the CLI takes the root).
    `executor`: what runs them (default a `RayExecutor` on `address`, else on a local cluster); `out`: the
    terminal (default stderr).

    Nothing under the root changes before `before_work` returns: damaged results are found first
    but moved to quarantine, and failure records cleared for `retry_failed`, only after it."""
    t_start = time.perf_counter()
    out = out or sys.stderr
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
        ctx = Context(cfg, jobs, layout, tracking_uri, out, stop, t_start)
        return _run(ctx, executor or RayExecutor(cfg, address), done, failed_before, todo, summary)
    except Exception as exc:
        stop_if_store_error(exc, layout, jobs, out)
        raise
    finally:
        stop.restore()


@dataclass
class Context:
    """What every phase of a run reads: the plan, the root, where it logs, the terminal and the stop signal."""
    cfg: Profile
    jobs: list[Job]
    layout: Layout
    tracking_uri: str | None
    out: object
    stop: StopSignal
    t_start: float


def _runnable(ctx: Context, todo: list[Job], failed_before: dict, summary: RunSummary, progress: Progress,
              local: bool) -> tuple[list[Job], set[str]]:
    """The jobs this run submits, and those blocked before it starts: a job failed before (and what
    depends on it) waits for --retry-failed; on a local cluster, whose CPUs are known before it starts,
    a job asking for more is refused now (its GPUs are Ray's to detect: judged once it is up)."""
    for key, f in failed_before.items():
        summary.failed[key] = f.get("reason", "?")
    runnable = [j for j in todo if j.key not in failed_before]
    blocked = {j.key for j in dependents(runnable, set(failed_before))}
    runnable = [j for j in runnable if j.key not in blocked]
    if local and runnable and not ("ray" in sys.modules and sys.modules["ray"].is_initialized()):
        cpus_here = local_cpus(ctx.cfg)
        for j in runnable:
            if (reason := Slots.never_fits_local(j, cpus_here)) is not None:
                refuse(ctx.layout, j, reason, summary, progress)
        blocked |= {j.key for j in dependents(runnable, set(summary.failed))}
        runnable = [j for j in runnable if j.key not in summary.failed and j.key not in blocked]
    return runnable, blocked


def _run(ctx: Context, executor, done: set[str], failed_before: dict, todo: list[Job],
         summary: RunSummary) -> RunSummary:
    measured = measured_means(ctx.layout, ctx.jobs)   # mean walls of this plan's jobs committed by earlier runs
    from orchestrator.estimates import estimates
    shipped, said = estimates(ctx.cfg.name)   # the first run's ETA: job times measured on this CPU kind
    progress = Progress(ctx.jobs, done, out=ctx.out, measured=measured, t0=ctx.t_start, estimates=shipped,
                        estimated=said)   # its slots: once the cluster is up
    runnable, blocked = _runnable(ctx, todo, failed_before, summary, progress, executor.local)
    if not runnable:   # only failed or refused jobs and their dependents are left: no cluster to start
        summary.blocked = sorted(blocked)
        summary.wall_s = time.perf_counter() - ctx.t_start
        progress.close(summary)
        return summary
    try:
        return Run(ctx, executor, summary, progress, done, runnable, blocked, measured).execute()
    finally:
        progress.abandon()   # after `close` nothing is left to give back


class Run:
    """One run from its cluster's start to its end, in named phases: `start` (the cluster, MLflow's
    experiments, warm workers), `submit` (what is ready and fits, in `submission_order`), `collect`
    (each ended task's `Outcome`), `stop` (cancel on a signal, else the blocked jobs; the cluster
    left). A cluster that fails (`ClusterDown`) is not a job's failure: `recover` restarts a local
    one (at most LOCAL_RESTARTS times) and resubmits its jobs; a joined one's run stops with the
    resume command (`RunSummary.stopped`). A task lost with its node or worker, the cluster still
    up, is submitted again (at most LOST_RESUBMITS times per job; after that the run stops)."""

    def __init__(self, ctx: Context, executor, summary: RunSummary, progress: Progress, done: set[str],
                 runnable: list[Job], blocked: set[str], measured: dict) -> None:
        self.ctx, self.executor, self.summary, self.progress = ctx, executor, summary, progress
        self.done, self.blocked = done, blocked
        ordered = submission_order(ctx.jobs, runnable, measured)
        self.rank = {j.key: i for i, j in enumerate(ordered)}
        self.waiting = {j.key: j for j in ordered}
        self.pending: dict[object, Job] = {}
        self.tracking_uri = ctx.tracking_uri or ctx.layout.mlflow_uri
        self.provenance = {"profile": ctx.cfg.name, "config_hash": config_hash(ctx.cfg),
                           "code_version": code_version(), "device": ctx.cfg.device,
                           "driver_host": socket.gethostname()}
        self.exp_ids: dict | None = None
        self.slots = Slots(0.0, 0.0)
        self.per_job = max(1e-9, min(j.resources["num_cpus"] or 1.0 for j in runnable))
        self.sized_at = time.monotonic()
        self.restarts, self.lost = 0, Counter()
        self.halt: str | None = None   # why the run stops before its end (no job's fault)

    def execute(self) -> RunSummary:
        try:
            while True:
                try:
                    if self.exp_ids is None and not self.start():
                        break   # a signal while MLflow opened
                    self.loop()
                    break
                except ClusterDown as exc:
                    if not self.recover(str(exc.args[0])):
                        break
            return self.stop()
        except BaseException:
            self.executor.stop()
            raise

    # -- start ----------------------------------------------------------------------------------------------
    def start(self) -> bool:
        """The cluster up, MLflow's experiments open (the run's first task), one warm worker per slot the
        jobs ready now can use. False when a signal came first."""
        self.executor.start()
        self.ctx.stop.install()   # ray.init may install its own handlers: a Ctrl-C while MLflow opens must reach ours
        cpus, gpus = self.executor.capacity()
        self.resized(cpus, gpus, say=False)
        # the tracking task is never larger than the cluster (a job that is runs alone later; this one must not
        # wait for it); warm only the workers the jobs ready now can keep busy (a chain of single jobs needs one)
        ready_now = sum(1 for j in self.waiting.values()
                        if not j.resources["num_gpus"] and all(d in self.done for d in j.dep_keys()))
        args = (self.ctx.layout.location, self.tracking_uri, sorted({j.study for j in self.ctx.jobs}),
                sorted(committed_keys(self.ctx.layout)))
        self.exp_ids = self.executor.open_tracking(args, min(self.per_job, max(cpus, 1e-9)),
                                                   (int(min(ready_now, cpus // self.per_job)) - 1, self.per_job),
                                                   lambda: self.ctx.stop.name is not None)
        self.ctx.stop.install()   # after ray.init, which may install its own handlers
        return self.exp_ids is not None

    def resized(self, cpus: float, gpus: float, say: bool = True) -> None:
        if self.slots.resize(cpus, gpus):
            self.progress.slots = max(1.0, cpus // self.per_job)   # the ETA follows the cluster's size
            if say:
                tell(self.ctx.out, f"the Ray cluster now has {cpus:g} CPU and {gpus:g} GPU", logging.INFO)

    def resize(self) -> None:
        """A cluster joined with --address gains and loses nodes while the run goes on (its workers may
        join after the driver started): what fits follows its size, read every RESIZE_S."""
        if self.executor.local or time.monotonic() - self.sized_at < RESIZE_S:
            return
        self.sized_at = time.monotonic()
        self.resized(*self.executor.capacity())

    # -- submit ---------------------------------------------------------------------------------------------
    def loop(self) -> None:
        while (self.waiting or self.pending) and not self.ctx.stop.name and self.halt is None:
            self.resize()
            self.submit()
            if not self.pending:
                break
            self.collect()
            self.progress.tick(running=len(self.pending))

    def submit(self) -> None:
        """Block what waits on a failed job, refuse what never fits a local cluster, submit what is ready
        and fits now (so Ray's own queue cannot reorder `submission_order`)."""
        failed = self.summary.failed
        for key in list(self.waiting):
            j = self.waiting[key]
            if any(d in failed or d in self.blocked for d in j.dep_keys()):
                self.blocked.add(key)
                del self.waiting[key]
            elif self.executor.local and (reason := self.slots.never_fits(j)) is not None:
                # this local cluster never grows, and Ray would hold the task forever (a cluster
                # joined with --address may still gain the node it needs: there the task waits)
                refuse(self.ctx.layout, j, reason, self.summary, self.progress)
                del self.waiting[key]
            elif all(d in self.done for d in j.dep_keys()) and self.slots.fits(j, bool(self.pending)):
                self.slots.take(j)
                args = (j.to_json(), self.ctx.layout.location, self.tracking_uri, self.exp_ids[j.study],
                        self.provenance)
                self.pending[self.executor.submit(j, args)] = j
                self.progress.started(j)
                del self.waiting[key]

    # -- collect --------------------------------------------------------------------------------------------
    def collect(self) -> None:
        for handle, outcome in self.executor.wait(list(self.pending), 0.5):
            if self.ctx.stop.name:
                break   # a task that died of the same signal is no failure: cancelled in `stop`
            if outcome.kind == "down":
                raise ClusterDown(outcome.reason)   # every submitted task went with the cluster: `recover`
            j = self.pending.pop(handle)
            self.slots.give(j)
            if outcome.kind == "lost":
                self.resubmit(j, outcome.reason)
                continue
            if outcome.kind == "job":
                ledger.record_failure(self.ctx.layout, j.key, {"stage": j.stage, "study": j.study, "name": j.name},
                                      outcome.reason, outcome.detail)
                res = {"status": "failed", "reason": outcome.reason, "wall_s": 0.0}
            else:
                res = outcome.result
                raise_store_error(res)
            if res["status"] == "done":
                self.done.add(j.key)
                self.summary.done.append(j.key)
            else:
                self.summary.failed[j.key] = redact(res["reason"])
            self.progress.finished(j, res)

    def requeue(self, jobs: list[Job]) -> None:
        """`jobs` wait to be submitted again, in their submission order; their tasks' running records go
        (their workers are gone; a worker that still commits makes the next attempt a skip)."""
        for j in jobs:
            ledger.clear_running(self.ctx.layout, j.key)
            self.progress.requeued(j)
            self.waiting[j.key] = j
        self.waiting = dict(sorted(self.waiting.items(), key=lambda kv: self.rank[kv[0]]))

    def resubmit(self, job: Job, reason: str) -> None:
        self.lost[job.key] += 1
        if self.lost[job.key] > LOST_RESUBMITS:
            self.halt = f"{job.name} lost its task {self.lost[job.key]} times ({reason})"
            self.requeue([job])
            return
        tell(self.ctx.out, f"{job.name}: its task was lost with its worker or node ({reason}), not a failure of the "
             f"job: submitting it again ({self.lost[job.key]} of {LOST_RESUBMITS})", logging.WARNING, tag=None)
        self.requeue([job])

    def recover(self, reason: str) -> bool:
        """The cluster failed: the submitted jobs wait again; a local cluster is started afresh (bounded,
        said on the terminal) and True returned; else the run stops (`halt`) and False."""
        lost = list(self.pending.values())
        for j in lost:
            self.slots.give(j)
        self.pending.clear()
        self.requeue(lost)
        where = "the local Ray cluster" if self.executor.local else "the Ray cluster"
        if not self.executor.local or self.restarts >= LOCAL_RESTARTS:
            self.halt = f"{where} failed ({reason})" + (f" {self.restarts + 1} times" if self.restarts else "")
            return False
        self.restarts += 1
        tell(self.ctx.out, f"{where} failed ({reason}), not a failure of any job: starting a new one (restart "
             f"{self.restarts} of {LOCAL_RESTARTS}) and submitting its {len(lost)} jobs again", logging.WARNING, tag=None)
        if self.exp_ids is None:   # it failed while starting: `start` starts it again
            self.executor.stop()
            return True
        self.executor.restart()
        self.resized(*self.executor.capacity(), say=False)
        return True

    # -- stop -----------------------------------------------------------------------------------------------
    def stop(self) -> RunSummary:
        """Cancel what was submitted (a signal) or leave the cluster; the blocked jobs; the closing line."""
        summary, pending = self.summary, self.pending
        if self.ctx.stop.name:
            summary.cancelled = self.ctx.stop.name
            started = cancel_pending(pending, self.ctx.layout)
            self.executor.cancel(list(pending))
            if self.exp_ids is not None:
                late = close_cancelled(pending, started, self.ctx.layout, self.tracking_uri,
                                       list(self.exp_ids.values()), self.ctx.out)
                summary.done += [j.key for j in pending.values() if j.key in late]
        else:   # what still waits depends, perhaps through other waiting jobs, on a failed or blocked one
            self.executor.stop()
            self.blocked |= {j.key for j in dependents(list(self.waiting.values()), set(summary.failed) | self.blocked)}
            summary.stopped = self.halt
        summary.blocked = sorted(self.blocked)
        summary.wall_s = time.perf_counter() - self.ctx.t_start
        self.progress.close(summary)
        return summary
