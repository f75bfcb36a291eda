"""The seam between the driver's scheduling logic and the cluster that runs its jobs.

The driver (`orchestrator.driver`) decides what runs when; an executor only runs it. An executor:

- ``start()`` brings the cluster up (a local one) or joins it (``--address``); ``local`` says which;
- ``capacity()`` is the cluster's (CPUs, GPUs) now;
- ``open_tracking(args, num_cpus, warm_ups, stopped)`` runs the run's first task (MLflow's
  experiments; their ids by study) and `warm_ups` = (n, CPUs each) fire-and-forget warm-up tasks
  beside it, or
  returns None when ``stopped()`` turns true first;
- ``submit(job, num_cpus, num_gpus, args)`` returns a handle;
- ``wait(handles, timeout)`` returns the ``(handle, Outcome)`` pairs that ended (at most one a call);
- ``cancel(handles)`` ends what was submitted (Ray: by shutting down, see `RayExecutor.cancel`);
- ``restart()`` a fresh local cluster after the old one died; ``stop()`` leaves the cluster.

Every way a task can end is one :class:`Outcome`, classified by :func:`classify` (the project's rule:
only the job's own exception is the job's failure):

- ``result``: the worker returned its dict (done; failed with the job's own reason, recorded by
  the worker; or a store / tracking-server error, after which the driver stops);
- ``job``: the task raised out of the job's code (`RayTaskError`), Ray's OOM killer ended it for
  its memory, or it can never be scheduled: a job failure;
- ``lost``: the task is gone but the cluster works (its node died, its worker crashed past Ray's
  retries, its result object was lost): the driver resubmits it, a bounded number of times;
- ``down``: the cluster itself is gone (this driver's raylet died, a system error): a local cluster
  is restarted, a joined one's run stops with the resume command.

:class:`ClusterDown` is raised by an executor call that finds the cluster gone.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass


@dataclass(frozen=True)
class Outcome:
    kind: str                   # "result" | "job" | "lost" | "down"
    result: dict | None = None  # kind "result": the worker's dict
    reason: str = ""            # one line (kinds other than "result")
    detail: str = ""            # the traceback / full text, for the failure record


class ClusterDown(RuntimeError):
    """The cluster no longer answers (its raylet or GCS died); ``args[0]`` is one line saying so."""


#: Ray's exceptions that mean the job's own fault (a fresh cluster would end it the same way)
JOB_FAULTS = ("RayTaskError", "OutOfMemoryError", "TaskUnschedulableError", "RuntimeEnvSetupError")
#: ... that mean the cluster is gone, not one task
CLUSTER_FAULTS = ("LocalRayletDiedError", "RaySystemError", "RpcError", "GcsPassiveError", "AuthenticationError")


def one_line(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}".rstrip(": ")


def classify(exc: BaseException) -> Outcome:
    """The outcome of a task whose `ray.get` raised `exc` (see the module docstring). By the class
    names along its MRO, so it holds for the subclasses Ray adds (`ObjectLostError`'s family)."""
    names = {cls.__name__ for cls in type(exc).__mro__}
    if names & set(JOB_FAULTS):
        cause = getattr(exc, "cause", None)
        shown = cause if isinstance(cause, Exception) and "RayTaskError" in names else exc
        return Outcome("job", reason=one_line(shown), detail=str(exc))
    if names & set(CLUSTER_FAULTS) or "RayError" not in names:
        return Outcome("down", reason=one_line(exc), detail=str(exc))
    return Outcome("lost", reason=one_line(exc), detail=str(exc))   # NodeDied, WorkerCrashed, ObjectLost, ...


@contextlib.contextmanager
def cluster_call():
    """A call to the cluster itself (its size, a submission, a wait) that raises Ray's error or loses its
    connection means the cluster is gone (any other error is a bug here, raised as it is)."""
    from ray.exceptions import RayError
    try:
        yield
    except (RayError, ConnectionError) as exc:
        raise ClusterDown(one_line(exc)) from None


def start_ray(cfg, address: str | None) -> bool:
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


def local_cpus(cfg) -> int:
    """The CPUs of a local cluster this driver starts (`ray.num_cpus`, else this machine's)."""
    return cfg.ray.num_cpus or os.cpu_count() or 1


class RayExecutor:
    """Jobs as Ray tasks (`workers.runner.execute`) on a local cluster it starts or one it joins."""

    def __init__(self, cfg, address: str | None) -> None:
        self.cfg, self.address = cfg, address
        self.local = address is None
        self.started = False
        self._remote = self._remote_gpu = None

    def start(self) -> None:
        try:
            self.started = start_ray(self.cfg, self.address)
        except ConnectionError as exc:
            raise ClusterDown(one_line(exc)) from None
        import ray

        from workers.runner import execute
        self._remote = ray.remote(execute)
        # a GPU task's worker process exits after it (a fresh CUDA context per job); `.options` cannot set
        # max_calls, so GPU tasks go through their own remote function
        self._remote_gpu = ray.remote(max_calls=1)(execute)

    def capacity(self) -> tuple[float, float]:
        import ray
        with cluster_call():
            res = ray.cluster_resources()
        return float(res.get("CPU", 0.0)), float(res.get("GPU", 0.0))

    def open_tracking(self, args: tuple, num_cpus: float, warm_ups: tuple[int, float], stopped) -> dict | None:
        """MLflow's experiments opened by the run's first task, in a worker (the driver never imports
        MLflow, which `warm_ups` other workers import meanwhile); None when `stopped()`
        turns true first (a Ctrl-C while a slow server answers). The task's own error is raised as it
        was raised (`TrackingUnavailable`), not Ray's wrapper."""
        import ray

        from workers.runner import open_tracking, warm_up
        ref = ray.remote(open_tracking).options(num_cpus=num_cpus, max_retries=self.cfg.ray.max_retries,
                                                retry_exceptions=False, name="open_tracking").remote(*args)
        for _ in range(warm_ups[0]):   # never waited on: warm_up cannot fail
            ray.remote(warm_up).options(num_cpus=warm_ups[1], name="warm_up").remote()
        while not ray.wait([ref], timeout=0.5)[0]:
            if stopped():
                return None
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            if isinstance(exc.cause, Exception):
                raise exc.cause from None   # the error as it was raised (Ray's wrapper adds its traceback text)
            raise
        except ray.exceptions.RayError as exc:
            raise ClusterDown(one_line(exc)) from None

    def submit(self, job, args: tuple):
        task = self._remote_gpu if job.resources["num_gpus"] else self._remote
        with cluster_call():
            return task.options(num_cpus=job.resources["num_cpus"], num_gpus=job.resources["num_gpus"],
                                max_retries=self.cfg.ray.max_retries, retry_exceptions=False,
                                name=job.name).remote(*args)

    def wait(self, handles: list, timeout: float) -> list[tuple[object, Outcome]]:
        import ray
        with cluster_call():
            ready, _ = ray.wait(handles, num_returns=1, timeout=timeout)
        out = []
        for ref in ready:
            try:
                out.append((ref, Outcome("result", result=ray.get(ref))))
            except Exception as exc:  # noqa: BLE001 - every way a task ends is one Outcome
                out.append((ref, classify(exc)))
        return out

    def cancel(self, handles: list) -> None:
        """Nothing is `ray.cancel`ed: in Ray 2.61 a cancel racing the task's own completion can abort the
        driver ("Tried to complete task that was not pending"), with or without `force`; the tasks die with
        `stop()` instead (a local cluster's workers with the cluster, a remote cluster's with their owner)."""
        self.stop()

    def restart(self) -> None:
        """A fresh local cluster (the old one's processes are ended first)."""
        self.stop()
        self.start()

    def stop(self) -> None:
        import ray
        if self.started:
            ray.shutdown()   # a local cluster's workers die with it; a remote one's with their owner
            self.started = False


class InlineExecutor:
    """Every job in the driver's own process, one at a time, without Ray (`asyncwm run --executor inline`).

    For stepping through a job with a debugger, and for what the store, MLflow and the report do with
    real jobs where starting a Ray cluster (about 10 s on 2 cores) would be most of the time. A job runs
    when the driver waits for it, the oldest submitted first, so the driver's order, blocking, failure
    records and resume are the ones a Ray run makes. The cluster is this machine (`ray.num_cpus`, no GPU)
    and never goes down; a Ctrl-C stops the run once the running job has ended (a job is not interrupted)."""

    local = True

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.queue: dict[int, tuple] = {}
        self.submitted = 0

    def start(self) -> None:
        pass

    def capacity(self) -> tuple[float, float]:
        return float(local_cpus(self.cfg)), 0.0

    def open_tracking(self, args: tuple, num_cpus: float, warm_ups: tuple[int, float], stopped) -> dict | None:
        from workers.runner import open_tracking
        return open_tracking(*args)

    def submit(self, job, args: tuple):
        self.submitted += 1
        self.queue[self.submitted] = args
        return self.submitted

    def wait(self, handles: list, timeout: float) -> list[tuple[object, Outcome]]:
        import traceback

        from workers.runner import execute
        handle = min(handles)
        args = self.queue.pop(handle)
        try:
            return [(handle, Outcome("result", result=execute(*args)))]
        except Exception as exc:  # noqa: BLE001 - out of the job's code: the job's failure, as a RayTaskError is
            return [(handle, Outcome("job", reason=one_line(exc), detail=traceback.format_exc()))]

    def cancel(self, handles: list) -> None:
        for handle in handles:
            self.queue.pop(handle, None)

    def restart(self) -> None:
        self.queue.clear()

    def stop(self) -> None:
        pass


EXECUTORS = ("ray", "inline")


def make_executor(name: str | None, cfg, address: str | None):
    """The executor `asyncwm run --executor NAME` runs its jobs on (no flag: `$ASYNCWM_EXECUTOR`, else ray):
    an `InlineExecutor`, or None for ray (the driver's default, `driver.RayExecutor`)."""
    if name is None:
        name = os.environ.get("ASYNCWM_EXECUTOR") or "ray"
        if name not in EXECUTORS:
            raise ValueError(f"ASYNCWM_EXECUTOR={name!r} is not an executor: choose from {', '.join(EXECUTORS)}")
    if name == "inline":
        if address:
            raise ValueError("--executor inline runs every job in this process: it takes no --address")
        return InlineExecutor(cfg)
    return None
