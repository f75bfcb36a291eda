"""Stage dispatch: resolve a job's inputs from the store, call the pure job function, return rows.

Each stage function gets (job, layout, ctx) and returns a `StageOutput`. It reads its inputs
from the artifact folders of its dependencies and writes its own artifacts into its folder.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from jobs.envs.latched import LatchedConfig, toy_dataset
from jobs.probe import ProbeConfig, probe
from jobs.sensing.dataset import Dataset, Norm
from orchestrator.grid import Job
from store.layout import Layout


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


def toy_config(spec: dict) -> LatchedConfig:
    t = spec["toy"]
    return LatchedConfig(m=t["m"], alpha=t["alpha"], dt=t["dt"], n_steps=t["steps"])


def stage_toy_data(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    c = job.cell
    ds = toy_dataset(c["world"], c["schedule"], c["seed"], job.spec["toy"]["episodes"], toy_config(job.spec))
    ds.save(layout.artifacts_dir(job.stage, job.key))
    gate_rate = float(ds.refresh[:, : ds.n_steps + 1, ds.meta["m"]].mean())
    metrics = {"episodes": ds.n_episodes, "transitions": int(ds.lengths.sum()), "gate_refresh_rate": gate_rate,
               "state_std_mean": float(ds.states.std(axis=(0, 1)).mean())}
    return StageOutput([{"metric": k, "value": float(v)} for k, v in metrics.items()], metrics)


def stage_train(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.train import TrainConfig, train

    ds = Dataset.load(layout.artifacts_dir("toy_data" if job.study == "act3" else "view", job.deps["data"]))
    t = job.spec["train"]
    cfg = TrainConfig(lr=t["lr"], weight_decay=t["weight_decay"], grad_clip=t["grad_clip"], batch_size=t["batch_size"],
                      epochs=t["epochs"], context=job.spec["model"]["context"], precision=job.spec["precision"],
                      device=ctx.device)
    out = train(ds, job.cell["rung"], job.spec["model"], cfg, job.cell["seed"], layout.artifacts_dir(job.stage, job.key),
                log=ctx.log_metric, should_stop=ctx.should_stop)
    metrics = {"best_val_loss": out.best_val_loss, "best_epoch": out.best_epoch, "test_loss": out.test_loss,
               "epochs_run": out.epochs_run, "optimizer_steps": out.steps, "train_wall_s": out.wall_s}
    return StageOutput([{"metric": k, "value": float(v)} for k, v in metrics.items()], metrics)


def stage_probe(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.train import load_checkpoint

    model, meta = load_checkpoint(layout.artifacts_dir("train", job.deps["model"]))
    if meta["rung"] != job.cell["rung"]:
        raise RuntimeError(f"checkpoint rung {meta['rung']} != job rung {job.cell['rung']}")
    norm = Norm.from_json(meta["norm"])
    p = job.spec["probe"]
    rows = probe(predictor(model, job.spec["precision"], ctx.device), job.cell["rung"], norm, job.cell["world"],
                 job.cell["schedule"], toy_config(job.spec), ProbeConfig(pairs=p["pairs"], probe_seed=p["probe_seed"]))
    if not all(np.isfinite(r["value"]) for r in rows):
        raise FloatingPointError("probe produced a non-finite separation (diverging rollout)")
    metrics = {f"{r['metric']}.{r['protocol']}": r["value"] for r in rows}
    return StageOutput(rows, metrics)


STAGES: dict[str, Callable[[Job, Layout, StageContext], StageOutput]] = {
    "toy_data": stage_toy_data,
    "train": stage_train,
    "probe": stage_probe,
}
