"""What every stage shares: its context, its output, the device and its inputs' folders."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from jobs.device import predictor, resolve_device  # noqa: F401  (re-exported: the one resolver and predictor)
from store.layout import Layout
from workers.job import Job


@dataclass
class StageContext:
    log_metric: Callable[[str, float, int], None]   # training curves -> MLflow step metrics
    device: str = "cpu"
    should_stop: Callable[[], bool] | None = None


@dataclass
class StageOutput:
    rows: list[dict]
    metrics: dict = field(default_factory=dict)     # summary metrics for MLflow


def dep_dir(job: Job, layout: Layout, role: str):
    """The artifact folder of the job's input `role` (its own stage and key)."""
    dep = job.deps[role]
    return layout.artifacts_dir(dep.stage, dep.key, create=False)


