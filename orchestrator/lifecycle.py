"""The edges of a run: its summary, the stop signal, the code version it records, a refused job, and the
clean-up of cancelled jobs (their running records, their MLflow runs). Used by `orchestrator.driver`.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

from orchestrator.log import say as tell
from orchestrator.progress import Progress
from store import ledger
from store.layout import Layout
from store.redact import redact
from store.results import committed_keys
from workers.job import Job


@dataclass
class RunSummary:
    planned: int
    skipped: int
    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    cancelled: str | None = None   # the signal's name when a SIGINT/SIGTERM stopped the run
    stopped: str | None = None     # why the cluster's fault stopped the run (no job failed of it)

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked and not self.cancelled and not self.stopped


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
        said = f"\nasyncwm: {self.name}: stopping (cancelling running jobs; again to exit at once)\n"
        if type(sys.stderr).__name__ == "FileProxy":   # the live progress view holds the terminal: above it
            sys.stderr.write(said.lstrip("\n"))
            sys.stderr.flush()
        else:
            os.write(2, said.encode())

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


def refuse(layout: Layout, job: Job, reason: str, summary: RunSummary, progress: Progress) -> None:
    """`job` can never start on this cluster: a failure recorded as `unschedulable` (no failed
    computation: every run checks it again against its own settings and cluster)."""
    ledger.record_failure(layout, job.key, {"stage": job.stage, "study": job.study, "name": job.name,
                                            "unschedulable": True}, reason, reason)
    summary.failed[job.key] = reason
    progress.finished(job, {"status": "failed", "reason": reason, "wall_s": 0.0})


def cancel_pending(pending: dict, layout: Layout) -> set[str]:
    """The submitted jobs that had started when the run was stopped (they end with the executor's
    `cancel`: `RayExecutor.cancel` says how)."""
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
            tell(out, f"{said}; MLflow runs closed: {counts['killed']} KILLED, {counts['finished']} FINISHED",
                 logging.WARNING, tag=None)
            return late
    tell(out, f"{said}; their MLflow runs stay open: {why}, and the next run closes them", logging.WARNING, tag=None)
    return late
