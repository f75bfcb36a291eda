"""What every stage shares: its context, its output, the device and its inputs' folders."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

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


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device=cuda requested but no CUDA device is visible to this worker")
    return name


def predictor(model: torch.nn.Module, precision: str, device: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """Batched model call in the profile's precision; inputs and outputs on the CPU in fp32."""
    model.eval().to(device)

    def predict(window: torch.Tensor) -> torch.Tensor:
        ctx = torch.autocast(device_type=device, dtype=torch.bfloat16) if precision == "bf16" else contextlib.nullcontext()
        with torch.no_grad(), ctx:
            return model(window.to(device)).float().cpu()
    return predict


def dep_dir(job: Job, layout: Layout, role: str):
    """The artifact folder of the job's input `role` (its own stage and key)."""
    dep = job.deps[role]
    return layout.artifacts_dir(dep.stage, dep.key, create=False)


