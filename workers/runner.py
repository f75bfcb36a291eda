"""Run one job inside a Ray worker: threads, MLflow run, stage function, atomic commit.

The function never raises for an application error: it records the failure (reason and
traceback) in the ledger and in MLflow and returns a failed status, so Ray does not retry it.
A worker killed mid-job is re-run by Ray (at-least-once); the job is idempotent because the
committed result file is checked first and long stages resume from their checkpoints.
"""

from __future__ import annotations

import os
import socket
import time
import traceback
from datetime import UTC, datetime

from store import ledger
from store.layout import Layout
from store.results import is_committed, write_result
from store.tracking import JobRun
from workers.job import Job

CURVE_FLUSH = 500  # buffered step metrics per MLflow batch


class CurveLogger:
    """Buffers (name, value, step) training-curve points and logs them in MLflow batches."""

    def __init__(self, run: JobRun) -> None:
        self.run, self.buf = run, []

    def __call__(self, name: str, value: float, step: int) -> None:
        self.buf.append((name, float(value), int(step)))
        if len(self.buf) >= CURVE_FLUSH:
            self.flush()

    def flush(self) -> None:
        by_name: dict[str, list[tuple[int, float]]] = {}
        for name, value, step in self.buf:
            by_name.setdefault(name, []).append((step, value))
        for name, points in by_name.items():
            self.run.log_curve(name, points)
        self.buf = []


def execute(job_json: dict, root: str, tracking_uri: str, experiment_id: str, provenance: dict) -> dict:
    """Run one job to a committed result. Returns {key, status, wall_s, reason?}."""
    import torch

    from workers.stages import STAGES, StageContext, resolve_device

    job = Job.from_json(job_json)
    layout = Layout(root)   # a path or a filesystem URI (store.remote)
    if is_committed(layout, job.study, job.stage, job.key):
        # a retry of an attempt killed between its commit and its MLflow finish: close that run
        from store.reconcile import reconcile_runs
        reconcile_runs(tracking_uri, [experiment_id], committed={job.key}, key=job.key)
        return {"key": job.key, "status": "done", "skipped": True, "wall_s": 0.0}
    threads = max(1, int(round(job.resources.get("num_cpus", 1) or 1)))
    torch.set_num_threads(threads)
    host = socket.gethostname()
    started = datetime.now(UTC)
    t0 = time.perf_counter()
    ledger.mark_running(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                          "pid": os.getpid(), "host": host})
    tags = {"asyncwm.key": job.key, "study": job.study, "stage": job.stage, "profile": provenance.get("profile", ""),
            **{k: str(v) for k, v in job.cell.items()}}
    run = JobRun.start(tracking_uri, experiment_id, job.key, job.name, tags, {"spec": job.spec, "deps": {r: d.key for r, d in job.deps.items()}})
    curves = CurveLogger(run)
    try:
        device = resolve_device(provenance.get("device", "cpu"))
        out = STAGES[job.stage](job, layout, StageContext(log_metric=curves, device=device))
        curves.flush()
        if out.metrics:
            run.log_metrics(out.metrics)
        wall = time.perf_counter() - t0
        rows = [{**job.cell, **r} for r in out.rows]
        layout.push_artifacts(job.stage, job.key)   # remote root: artifacts land before the result commits
        write_result(layout, job.study, job.stage, job.key, rows,
                     {**_prov(provenance), "started_at": started, "finished_at": datetime.now(UTC), "wall_s": wall,
                      "host": host})
        run.finish("FINISHED")
        ledger.clear_failure(layout, job.key)
        return {"key": job.key, "status": "done", "wall_s": wall}
    except Exception as exc:  # noqa: BLE001 - every application error is recorded, none retried
        reason = f"{type(exc).__name__}: {exc}"
        tb = traceback.format_exc()
        ledger.record_failure(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                                "host": host}, reason, tb)
        try:
            curves.flush()
        finally:
            run.finish("FAILED", error=f"{reason}\n{tb}")
        return {"key": job.key, "status": "failed", "reason": reason, "wall_s": time.perf_counter() - t0}
    finally:
        ledger.clear_running(layout, job.key)


def _prov(p: dict) -> dict:
    return {k: p[k] for k in ("profile", "config_hash", "code_version") if k in p}
