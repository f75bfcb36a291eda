"""What every stage shares: its context, its output, where it computes and its inputs' folders.

`place(job, setting)` decides where a job computes (`jobs.device.job_device`: a job reserving no GPU
on the CPU, one reserving a GPU on CUDA or `CudaUnavailableError` with the reason) and in what
precision (`precision: auto` resolved for that device); it returns the job with that precision in
its spec (its key unchanged: the key hashes the setting) and the provenance of the placement.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

from jobs.device import job_device, predictor, resolve_device, resolve_precision  # noqa: F401  (re-exported)
from jobs.hardware import cpu_model, hardware_label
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
    timing: dict = field(default_factory=dict)      # training stages: step_s, steps_wall_s (provenance)


@dataclass(frozen=True)
class Placement:
    device: str      # "cpu" or "cuda"
    precision: str   # the computing precision: "bf16" or "fp32" (stages without a world model: "fp32")
    hardware: str    # the CPU model, or the GPU model with torch's CUDA version and the driver

    def provenance(self) -> dict:
        """The result rows' provenance columns."""
        return dataclasses.asdict(self)

    def tags(self) -> dict:
        """The MLflow run's tags."""
        return {"asyncwm.device": self.device, "asyncwm.precision": self.precision,
                "asyncwm.hardware": self.hardware, "asyncwm.cpu": cpu_model()}


def place(job: Job, setting: str) -> tuple[Job, Placement]:
    """The job as its stage runs it (precision resolved) and where it computes, under the profile's `device`."""
    device = job_device(setting, job.resources.get("num_gpus", 0) or 0)
    precision = resolve_precision(job.spec.get("precision", "fp32"), device)
    if "precision" in job.spec and job.spec["precision"] != precision:
        job = dataclasses.replace(job, spec={**job.spec, "precision": precision})
    return job, Placement(device, precision, hardware_label(device))


def dep_dir(job: Job, layout: Layout, role: str):
    """The artifact folder of the job's input `role` (its own stage and key)."""
    dep = job.deps[role]
    return layout.artifacts_dir(dep.stage, dep.key, create=False)
