"""Run one job inside a Ray worker: threads, MLflow run, stage function, atomic commit.

The function never raises for an application error: it records the failure (reason and
traceback) in the ledger and in MLflow and returns a failed status, so Ray does not retry it.
A failure before the job starts (the store or MLflow unreachable) is recorded in the ledger
when the store opened. Reasons are scrubbed of credentials (the ledger and MLflow scrub too).
A worker killed mid-job is re-run by Ray (at-least-once); the job is idempotent because the
committed result file is checked first and long stages resume from their checkpoints. A job
computes where it says (`workers.stages.common.place`); its device, precision and hardware go
into its MLflow tags and every result row.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import traceback
from datetime import UTC, datetime
from typing import TYPE_CHECKING

from store import ledger
from store.integrity import artifact_folder, checksum_folder
from store.joblog import LOG_NAME, capture
from store.layout import Layout
from store.redact import display_uri, redact
from store.results import is_committed, write_result
from store.space import store_error
from workers.job import Job

if TYPE_CHECKING:   # MLflow (through store.tracking) is imported where a job runs, never by the driver
    from store.tracking import JobRun

CURVE_FLUSH = 500  # buffered step metrics per MLflow batch
PER_STEP = ("train_loss", "train_return", "lr")   # streams logged every step; any other point ends an epoch
SMALL_ARTIFACT = 256 * 1024   # JSON files of a job's folder up to this size are copied into its MLflow run


class CurveLogger:
    """Buffers (name, value, step) training-curve points and logs them in MLflow batches: every
    `CURVE_FLUSH` points and at every epoch-level point (a validation score, an evaluation), the
    boundary where the job also writes its resume point, so a killed attempt's run holds its curve up
    to where the next attempt resumes (`store.curves.step_metrics` joins the two)."""

    def __init__(self, run: JobRun) -> None:
        self.run, self.buf = run, []

    def __call__(self, name: str, value: float, step: int) -> None:
        self.buf.append((name, float(value), int(step)))
        if len(self.buf) >= CURVE_FLUSH or name not in PER_STEP:
            self.flush()

    def flush(self) -> None:
        by_name: dict[str, list[tuple[int, float]]] = {}
        for name, value, step in self.buf:
            by_name.setdefault(name, []).append((step, value))
        for name, points in by_name.items():
            self.run.log_curve(name, points)
        self.buf = []


def warm_up() -> int:
    """Import what every job imports (torch, the stages, MLflow's SQL store, and `torch._dynamo`,
    which the first optimizer of a process imports: about 1.5 s) so the first jobs do not wait for
    it. The driver starts one per slot as soon as the cluster is up. Returns the worker's pid."""
    try:
        import torch  # noqa: F401
        import torch._dynamo  # noqa: F401

        import workers.stages  # noqa: F401
        from store.tracking import warm_imports
        warm_imports()
    except Exception:  # noqa: BLE001 - a broken import fails the first real job, with its reason
        pass
    return os.getpid()


class TrackingUnavailable(RuntimeError):
    """The MLflow tracking store cannot be opened (a server that does not answer, a broken database)."""


def open_tracking(root: str, tracking_uri: str, studies: list[str], committed: list[str]) -> dict[str, str]:
    """Create (or open) the studies' MLflow experiments and close runs left RUNNING (`committed`: the
    keys with results); their ids by study. A run's first task: the driver then never imports MLflow
    (≈ 4 s of CPU per run), which its workers import for their jobs anyway. Any failure is one
    `TrackingUnavailable` line naming the store (credentials scrubbed)."""
    from store.reconcile import reconcile_runs
    from store.tracking import init_tracking

    layout = Layout(root)
    # with a tracking server, artifacts go through the server (--serve-artifacts); locally under <root>
    artifact_root = None if tracking_uri.startswith(("http://", "https://")) else layout.mlartifacts_uri
    try:
        exp_ids = init_tracking(tracking_uri, artifact_root, studies, own_db=tracking_uri == layout.mlflow_uri)
        reconcile_runs(tracking_uri, list(exp_ids.values()), committed=set(committed), root=layout.store_id)
    except Exception as exc:  # noqa: BLE001 - MLflow's errors come in many types; the user needs one line
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise TrackingUnavailable(redact(f"cannot open the MLflow tracking store {display_uri(tracking_uri)}: "
                                         f"{first}")) from None
    return exp_ids


def execute(job_json: dict, root: str, tracking_uri: str, experiment_id: str, provenance: dict) -> dict:
    """Run one job to a committed result. Returns {key, status, wall_s, reason?}."""
    import torch

    from store.tracking import JobRun
    from workers.stages import STAGES, StageContext
    from workers.stages.common import place

    job = Job.from_json(job_json)
    host = socket.gethostname()
    t0 = time.perf_counter()
    layout: Layout | None = None
    try:
        layout = Layout(root)   # a path or a filesystem URI (store.remote)
        if is_committed(layout, job.study, job.stage, job.key):
            # a retry of an attempt killed between its commit and its MLflow finish: close that run
            from store.reconcile import reconcile_runs
            reconcile_runs(tracking_uri, [experiment_id], committed={job.key}, key=job.key, root=layout.store_id)
            return {"key": job.key, "status": "done", "skipped": True, "wall_s": 0.0}
        threads = max(1, int(round(job.resources.get("num_cpus", 1) or 1)))
        torch.set_num_threads(threads)
        started = datetime.now(UTC)
        ledger.mark_running(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                              "pid": os.getpid(), "host": host})
        tags = {"asyncwm.key": job.key, "asyncwm.root": layout.store_id, "study": job.study, "stage": job.stage,
                "profile": provenance.get("profile", ""), **{k: str(v) for k, v in job.cell.items()}}
        run = JobRun.start(tracking_uri, experiment_id, job.key, job.name, tags,
                           {"spec": job.spec, "deps": {r: d.key for r, d in job.deps.items()}})
    except Exception as exc:  # noqa: BLE001 - the store or MLflow is unreachable: report, never raise raw text
        if layout is not None and (full := store_error(exc, layout.root)) is not None:
            return _store_ran_out(job, None, full, t0)
        if (gone := tracking_gone(exc, tracking_uri)) is not None:
            if layout is not None:
                ledger.clear_running(layout, job.key)   # never started: not an interrupted job either
            return _store_ran_out(job, None, gone, t0, finish=False)
        reason = redact(f"{type(exc).__name__}: {exc}")
        if layout is not None:
            ledger.record_failure(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                                    "host": host}, reason, traceback.format_exc())
        return {"key": job.key, "status": "failed", "reason": reason, "wall_s": time.perf_counter() - t0}
    curves = CurveLogger(run)
    log_path = None
    try:
        log_path = layout.artifacts_dir(job.stage, job.key) / LOG_NAME
        # the job's device (CUDA when it reserves a GPU, else the CPU; CudaUnavailableError with its
        # reason) and precision ("auto" resolved into the spec the stage sees; the key is unchanged)
        job, where = place(job, provenance.get("device", "cpu"))
        run.set_tags(where.tags())
        with capture(log_path, job.name):   # fds 1/2 -> job.log (closed before the commit)
            try:
                out = STAGES[job.stage](job, layout, StageContext(log_metric=curves, device=where.device))
            except Exception:
                traceback.print_exc()
                raise
        curves.flush()
        _log_artifact(run, log_path)
        if out.metrics:
            run.log_metrics(out.metrics)
        wall = time.perf_counter() - t0
        rows = [{**job.cell, **r} for r in out.rows]
        layout.push_artifacts(job.stage, job.key)   # remote root: artifacts land before the result commits
        write_result(layout, job.study, job.stage, job.key, rows,
                     {**_prov(provenance), "started_at": started, "finished_at": datetime.now(UTC), "wall_s": wall,
                      "host": host, **where.provenance(), **out.timing}, artifacts=checksum_folder(artifact_folder(layout, job.stage, job.key)))
        ledger.clear_failure(layout, job.key)
    except Exception as exc:  # noqa: BLE001 - every application error is recorded, none retried
        return _failed(job, layout, run, curves, log_path, exc, host, t0, tracking_uri)
    finally:
        ledger.clear_running(layout, job.key)
    # committed: the job is done whatever MLflow says now. A run that cannot be finished (the server
    # went away) stays RUNNING, and the next `run` closes it as FINISHED (`store.reconcile`)
    try:
        run.finish("FINISHED")
    except Exception as exc:  # noqa: BLE001 - the result is the truth of "done"
        print(f"asyncwm: {job.name}: committed, but its MLflow run could not be marked FINISHED "
              f"({redact(f'{type(exc).__name__}: {exc}')}); the next run closes it", file=sys.stderr)
        return {"key": job.key, "status": "done", "wall_s": wall, "note": "MLflow run left RUNNING"}
    return {"key": job.key, "status": "done", "wall_s": wall}


def tracking_gone(exc: BaseException, tracking_uri: str) -> str | None:
    """One line when `exc` is MLflow (or its HTTP client) failing because the tracking server no longer answers
    a TCP connect; else None (the job's own error, or a server that answers: its error is the job's)."""
    chain, seen = [], exc
    while seen is not None and len(chain) < 8:   # the causes as Python prints them (`from None` hides context)
        chain.append(seen)
        seen = seen.__cause__ if seen.__cause__ is not None or seen.__suppress_context__ else seen.__context__
    if not any(type(e).__module__.split(".")[0] in ("mlflow", "requests", "urllib3") for e in chain):
        return None
    from store.endpoints import tracking_server_down
    if (why := tracking_server_down(tracking_uri)) is None:
        return None
    return f"the MLflow tracking server {display_uri(tracking_uri)} stopped answering ({why})"


def _failed(job: Job, layout: Layout, run: JobRun, curves: CurveLogger, log_path, exc: Exception, host: str,
            t0: float, tracking_uri: str = "") -> dict:
    """A job whose stage raised: its failure recorded (reason and traceback) and its MLflow run FAILED (when
    MLflow answers: an outage must not replace the job's own reason with the tracking error). A full store
    or a tracking server gone is not the job's failure: nothing is recorded and the driver stops."""
    if (full := store_error(exc, layout.root)) is not None:
        return _store_ran_out(job, run, full, t0)
    if (gone := tracking_gone(exc, tracking_uri)) is not None:
        return _store_ran_out(job, run, gone, t0, finish=False)
    reason = redact(f"{type(exc).__name__}: {exc}")
    tb = "".join(traceback.format_exception(exc))
    ledger.record_failure(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                            "host": host}, reason, tb)
    try:
        curves.flush()
        _log_artifact(run, log_path)
        run.finish("FAILED", error=f"{reason}\n{tb}")
    except Exception as mlflow_exc:  # noqa: BLE001 - the run stays RUNNING; the next `run` marks it KILLED
        print(f"asyncwm: {job.name}: its MLflow run could not be marked FAILED "
              f"({redact(f'{type(mlflow_exc).__name__}: {mlflow_exc}')})", file=sys.stderr)
    return {"key": job.key, "status": "failed", "reason": reason, "wall_s": time.perf_counter() - t0}


def _store_ran_out(job: Job, run: JobRun | None, what: str, t0: float, finish: bool = True) -> dict:
    """The store is full or unwritable, or the tracking server gone (`finish` False: no MLflow call, which would
    only wait for it): no failure record (the job is not at fault); the driver stops."""
    if run is not None and finish:
        try:
            run.finish("KILLED")
        except Exception:  # noqa: BLE001 - MLflow's database may live on the same full disk
            pass
    return {"key": job.key, "status": "failed", "reason": what, "store_error": what, "wall_s": time.perf_counter() - t0}


def _log_artifact(run: JobRun, path) -> None:
    """The job's log and the small JSON files of its artifact folder (best.json, ...) into its MLflow run (best
    effort: they also stay in the store)."""
    if path is None:
        return
    small = sorted(p for p in path.parent.glob("*.json") if p.is_file() and p.stat().st_size <= SMALL_ARTIFACT)
    for file in [path, *small]:
        if file.is_file():
            try:
                run.log_artifact(file)
            except Exception:  # noqa: BLE001 - a missing log artifact must not fail the job
                pass


def _prov(p: dict) -> dict:
    return {k: p[k] for k in ("profile", "config_hash", "code_version") if k in p}
