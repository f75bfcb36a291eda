"""A scripted executor (`orchestrator.executor`'s seam) for tests of the driver's decisions without Ray.

`FakeExecutor` plays a cluster of `cpus` CPUs: each `wait` ends the oldest submitted task with the
next step its script names for that job (`short(job)`: "toy", "train A-ZOH", "probe F", ...),
default "done" (the worker's commit: a real result file, so a later run skips it); "fail" (the
job's own error, recorded as the worker records it), "raise" (a `RayTaskError`), "lost" (its
node died), "down" (the cluster died). `install(monkeypatch, ...)` makes every `asyncwm run` in
this process use fakes (their list is returned).
"""

from __future__ import annotations

from orchestrator.executor import ClusterDown, Outcome
from store import ledger
from store.layout import Layout
from store.results import write_result


def short(job) -> str:
    """`toy`, `train A-ZOH`, `probe F` ... (the job's stage and rung)."""
    rung = job.cell.get("rung")
    return "toy" if job.stage == "toy_data" else f"{job.stage} {rung}"


class FakeExecutor:
    """A scripted cluster (see the module docstring). `events`: start / restart / stop / cancel, in order."""

    def __init__(self, layout: Layout, cpus: float = 2, gpus: float = 0, local: bool = True,
                 script: dict[str, list[str]] | None = None, on_wait=None, fail_starts: int = 0) -> None:
        self.layout, self.cpus, self.gpus, self.local = layout, cpus, gpus, local
        self.script = {k: list(v) for k, v in (script or {}).items()}
        self.on_wait = on_wait or (lambda n: None)
        self.submitted: list[str] = []
        self.running: dict[int, object] = {}
        self.events: list[str] = []
        self.waits = 0
        self.max_running = 0
        self.fail_starts = fail_starts   # the first `fail_starts` starts find no cluster

    def start(self) -> None:
        self.events.append("start")
        if self.fail_starts:
            self.fail_starts -= 1
            raise ClusterDown("ConnectionError: the GCS did not answer")

    def capacity(self):
        return self.cpus, self.gpus

    def open_tracking(self, args, num_cpus, warm_ups, stopped):
        self.warm_ups = warm_ups
        return {study: "1" for study in args[2]}

    def submit(self, job, args):
        handle = len(self.submitted)
        self.submitted.append(short(job))
        self.running[handle] = job
        self.max_running = max(self.max_running, len(self.running))
        return handle

    def wait(self, handles, timeout):
        self.waits += 1
        self.on_wait(self.waits)
        handle = min(handles)
        job = self.running[handle]
        step = (self.script.get(short(job)) or ["done"]).pop(0)
        if step == "down":
            return [(handle, Outcome("down", reason="LocalRayletDiedError: The task's local raylet died."))]
        del self.running[handle]
        if step == "done":
            write_result(self.layout, job.study, job.stage, job.key, [{"metric": "m", "value": 1.0}])
            return [(handle, Outcome("result", result={"key": job.key, "status": "done", "wall_s": 0.1}))]
        if step == "fail":   # the job's own error, recorded by the worker (workers.runner._failed)
            ledger.record_failure(self.layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name},
                                  "FloatingPointError: loss is nan", "Traceback ...")
            return [(handle, Outcome("result", result={"key": job.key, "status": "failed",
                                                       "reason": "FloatingPointError: loss is nan", "wall_s": 0.1}))]
        if step == "raise":   # the task raised out of the job's code (a RayTaskError)
            return [(handle, Outcome("job", reason="KeyError: 'x'", detail="Traceback ... KeyError: 'x'"))]
        assert step == "lost", step
        return [(handle, Outcome("lost", reason="NodeDiedError: the node died"))]

    def cancel(self, handles):
        self.events.append(f"cancel {len(handles)}")

    def restart(self):
        self.events.append("restart")
        self.running.clear()

    def stop(self):
        self.events.append("stop")



def install(monkeypatch, **fake) -> list[FakeExecutor]:
    """`orchestrator.driver.RayExecutor` replaced: each run gets a fresh FakeExecutor(**fake) on its root."""
    from orchestrator import driver
    made: list[FakeExecutor] = []
    real_run_grid = driver.run_grid

    def run_grid(cfg, jobs, layout, *args, **kwargs):
        kwargs.pop("executor", None)   # the CLI's (--executor) gives way to the fake
        made.append(FakeExecutor(layout, **fake))
        return real_run_grid(cfg, jobs, layout, *args, executor=made[-1], **kwargs)
    monkeypatch.setattr(driver, "run_grid", run_grid)
    return made
