"""When the store runs out: the free-space warning before a run, and the clean stop during one.

Estimate of what a run writes: per job to run, the mean bytes (result file + recorded
artifacts) of the stage's jobs already committed in this root, else :data:`STAGE_BYTES` (the
smoke profile's sizes, rounded up: a floor for bigger profiles), plus :data:`JOB_OVERHEAD`
(MLflow records, ledger, log), plus :data:`BASE_BYTES` once (a new MLflow database).
"""

from __future__ import annotations

import logging
import sys

from orchestrator.log import say
from store.integrity import committed_sizes
from store.space import free_bytes, store_error

STAGE_BYTES = {"toy_data": 200_000, "train": 350_000, "probe": 10_000, "train_policy": 4_000_000,
               "collect": 200_000, "evaluate": 20_000, "finetune": 350_000, "control": 15_000,
               "reference_control": 15_000}
JOB_OVERHEAD = 50_000
BASE_BYTES = 2_000_000


class StoreUnwritable(SystemExit):
    """The driver stops: the store is full or cannot be written (the one line is already printed)."""


class WorkerStoreError(OSError):
    """A worker's report that the store is full or unwritable (``args[0]`` says what and where)."""


def estimate_bytes(layout, todo, done_index: dict[str, tuple[str, str]]) -> int:
    """Rough bytes the jobs `todo` will write (see the module docstring)."""
    measured = committed_sizes(layout, done_index)
    total = 0 if layout.mlflow_db.exists() else BASE_BYTES
    for job in todo:
        seen = measured.get(job.stage)
        total += (sum(seen) // len(seen) if seen else STAGE_BYTES.get(job.stage, 100_000)) + JOB_OVERHEAD
    return total


def warn_if_short(layout, jobs, todo, out=sys.stderr) -> None:
    """One warning line when the root's file system has less free space than the run is estimated to write."""
    if not todo:
        return
    free = free_bytes(layout.root)   # artifacts are written here first (a URI root's: this node's cache)
    todo_keys = {t.key for t in todo}
    need = estimate_bytes(layout, todo, {j.key: (j.study, j.stage) for j in jobs if j.key not in todo_keys})
    if free is not None and free < need:
        say(out, f"{free / 1e6:.1f} MB free at {layout.root}, and the {len(todo)} jobs to run "
            f"are estimated to write about {need / 1e6:.1f} MB; the run stops cleanly (and resumes) if the disk "
            "fills", logging.WARNING)


def raise_store_error(result: dict) -> None:
    """A worker reported that the store is full or unwritable, or the tracking server gone: the driver must stop."""
    if result.get("store_error"):
        raise WorkerStoreError(result["store_error"])


def stop_if_store_error(exc: BaseException, layout, jobs, out=sys.stderr) -> None:
    """Return when `exc` is not about the store; else print one line and raise :class:`StoreUnwritable`."""
    what = str(exc.args[0]) if isinstance(exc, WorkerStoreError) else store_error(exc, layout.root)
    if what is None:
        return
    from store.results import committed_keys
    try:
        done = len(committed_keys(layout) & {j.key for j in jobs})
    except OSError:
        done = "?"
    remedy = ("free space" if what.startswith(("no space", "disk quota")) else
              "start the server again" if what.startswith("the MLflow tracking server") else "make the store writable")
    say(out, f"stopped: {what}; {done} of {len(jobs)} jobs done, committed results are intact; "
        f"{remedy}, then resume with: asyncwm run --root {layout.display}", logging.WARNING, tag=None)
    raise StoreUnwritable(1) from None
