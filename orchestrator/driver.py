"""The driver: plan -> skip committed -> submit ready jobs as Ray tasks -> ray.wait loop.

Committed result files are the ledger of "done" (tasks die with the driver); re-running the same
command resumes. Application failures are recorded by the worker and re-run only with
--retry-failed; their dependents are reported as blocked.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from jobs.config import Profile
from orchestrator.config import config_hash
from orchestrator.progress import Progress
from store import ledger
from store.layout import Layout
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

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked


def code_version() -> str:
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
    from importlib.metadata import version
    return "asyncwm-" + version("asyncwm")


def start_ray(cfg: Profile, address: str | None) -> bool:
    """Connect to a cluster or start a local one bound to 127.0.0.1. Returns True if we started it."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # loopback-only local cluster
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, logging_level="WARNING", log_to_driver=True)
        return True
    n = cfg.ray.num_cpus or os.cpu_count() or 1
    # address="local": always a fresh local cluster, never one some other process started here
    ray.init(address="local", num_cpus=n, include_dashboard=False, logging_level="WARNING", log_to_driver=True)
    return True


def run_grid(cfg: Profile, jobs: list[Job], layout: Layout, address: str | None = None, tracking_uri: str | None = None,
             retry_failed: bool = False, out=sys.stderr) -> RunSummary:
    t_start = time.perf_counter()
    by_key = {j.key: j for j in jobs}
    done = committed_keys(layout) & set(by_key)
    failed_before = {f["key"]: f for f in ledger.failures(layout) if f["key"] in by_key and f["key"] not in done}
    summary = RunSummary(planned=len(jobs), skipped=len(done))
    if retry_failed:
        for key in failed_before:
            ledger.clear_failure(layout, key)
        failed_before = {}
    todo = [j for j in jobs if j.key not in done]
    if not todo:
        print(f"nothing to do: all {len(jobs)} jobs are committed under {layout.display}", file=out)
        return summary
    for key, f in failed_before.items():
        summary.failed[key] = f.get("reason", "?")
    runnable = [j for j in todo if j.key not in failed_before]
    from store.reconcile import reconcile_runs  # MLflow is imported only when there is work to do
    from store.tracking import init_tracking
    tracking_uri = tracking_uri or layout.mlflow_uri
    studies = sorted({j.study for j in jobs})
    # with a tracking server, artifacts go through the server (--serve-artifacts); locally under <root>
    artifact_root = None if tracking_uri.startswith(("http://", "https://")) else layout.mlartifacts_uri
    exp_ids = init_tracking(tracking_uri, artifact_root, studies)
    reconcile_runs(tracking_uri, list(exp_ids.values()), committed=committed_keys(layout))
    provenance = {"profile": cfg.name, "config_hash": config_hash(cfg), "code_version": code_version(),
                  "device": cfg.device, "driver_host": socket.gethostname()}
    started_ray = start_ray(cfg, address)
    import ray

    from workers.runner import execute
    remote = ray.remote(execute)
    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    per_job = max(1e-9, min(j.resources["num_cpus"] or 1.0 for j in runnable)) if runnable else 1.0
    progress = Progress(jobs, done, out=out, slots=max(1.0, cpus // per_job))
    pending: dict[ray.ObjectRef, Job] = {}
    waiting = {j.key: j for j in runnable}
    blocked: set[str] = set()
    try:
        while waiting or pending:
            for key in list(waiting):
                j = waiting[key]
                if any(d in summary.failed or d in blocked for d in j.dep_keys()):
                    blocked.add(key)
                    del waiting[key]
                elif all(d in done for d in j.dep_keys()):
                    ref = remote.options(num_cpus=j.resources["num_cpus"], num_gpus=j.resources["num_gpus"],
                                         max_retries=cfg.ray.max_retries, retry_exceptions=False,
                                         name=j.name).remote(j.to_json(), layout.location, tracking_uri,
                                                             exp_ids[j.study], provenance)
                    pending[ref] = j
                    progress.started(j)
                    del waiting[key]
            if not pending:
                break
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=2.0)
            for ref in ready:
                j = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a system failure past Ray's retries
                    reason = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                    ledger.record_failure(layout, j.key, {"stage": j.stage, "study": j.study, "name": j.name},
                                          reason, str(exc))
                    res = {"status": "failed", "reason": reason, "wall_s": 0.0}
                if res["status"] == "done":
                    done.add(j.key)
                    summary.done.append(j.key)
                else:
                    summary.failed[j.key] = res["reason"]
                progress.finished(j, res)
            progress.tick(running=len(pending))
    finally:
        if started_ray:
            ray.shutdown()
    summary.blocked = sorted(blocked)
    summary.wall_s = time.perf_counter() - t_start
    progress.close(summary)
    return summary
