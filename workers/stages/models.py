"""World-model stages: toy data, training, evaluation, the probe and fine-tuning."""

from __future__ import annotations

import numpy as np

from jobs.atomic import atomic_write_json
from jobs.device import predictor
from jobs.envs.latched import LatchedConfig, toy_dataset
from jobs.models.checkpoint import load_checkpoint
from jobs.probe import CONSTRUCTION, TRAJECTORIES, ProbeConfig, probe
from jobs.sensing.dataset import Dataset, Norm
from store.layout import Layout
from workers.job import Job
from workers.stages.common import StageContext, StageOutput, dep_dir


def toy_config(toy) -> LatchedConfig:
    """The latched system of a `jobs.config.ToySpec`."""
    return LatchedConfig(m=toy.m, alpha=toy.alpha, dt=toy.dt, n_steps=toy.steps)


def stage_toy_data(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    spec = job.typed_spec()
    c = spec.cell
    ds = toy_dataset(c.world, c.schedule, c.seed, spec.toy.episodes, toy_config(spec.toy))
    ds.save(layout.artifacts_dir(job.stage, job.key))
    gate_rate = float(ds.refresh[:, : ds.n_steps + 1, ds.meta["m"]].mean())
    metrics = {"episodes": ds.n_episodes, "transitions": int(ds.lengths.sum()), "gate_refresh_rate": gate_rate,
               "state_std_mean": float(ds.states.std(axis=(0, 1)).mean())}
    return StageOutput([{"metric": k, "value": float(v)} for k, v in metrics.items()], metrics)


def timing(out) -> dict:
    """A training outcome's step timing for the result provenance (this attempt only)."""
    return {"step_s": out.step_s, "steps_wall_s": out.steps_wall_s}


def load_model(job: Job, layout: Layout, ctx: StageContext, role: str = "model"):
    """The checkpoint of input `role` on the job's device; refuses one of another rung."""
    model, meta = load_checkpoint(dep_dir(job, layout, role), ctx.device)
    if meta["rung"] != job.cell["rung"]:
        raise RuntimeError(f"checkpoint {role} rung {meta['rung']} != job rung {job.cell['rung']}")
    return model, meta


def load_training_data(job: Job, layout: Layout) -> Dataset:
    """Act 3: the toy dataset as generated. Act 1: the raw collection seen through the cell's schedule."""
    if job.deps["data"].stage == "toy_data":
        return Dataset.load(dep_dir(job, layout, "data"))
    # act1 and finetune: the dependency "data" is the collect job
    from jobs.envs.mujoco import async_view
    raw = Dataset.load(dep_dir(job, layout, "data"))
    return async_view(raw, job.cell["schedule"], job.cell["seed"])


def stage_evaluate(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.evaluate import evaluate
    from jobs.rollout import start_points
    from jobs.sensing.dataset import split_episodes

    spec = job.typed_spec()
    model, meta = load_model(job, layout, ctx)
    ds = load_training_data(job, layout)
    test = split_episodes(ds.n_episodes, meta.get("train", {}).get("split_seed", 0))["test"]
    e = spec.eval
    rows = evaluate(predictor(model, spec.precision), spec.cell.rung, Norm.from_json(meta["norm"]),
                    ds, test, stride=e.stride, horizon=e.horizon, context=model.cfg.context)
    head = {f"{r['metric']}.{r['protocol']}.{r['tier']}.k{r['horizon']}": r["value"] for r in rows
            if r["horizon"] in (5, 15, 50) and r["metric"] in ("zoh_skill", "transition_mse")}
    n_start = len(start_points(ds.lengths, test, e.stride, e.horizon, model.cfg.context)[0])
    head["start_points"] = n_start    # test episodes shorter than context + horizon contribute none
    return StageOutput(rows + [{"metric": "start_points", "value": float(n_start)}], head)


def stage_train(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.train import TrainConfig, train

    spec = job.typed_spec()
    ds = load_training_data(job, layout)
    cfg = TrainConfig(**spec.train.model_dump(), context=spec.model.context, precision=spec.precision,
                      device=ctx.device)
    out = train(ds, spec.cell.rung, spec.model.model_dump(), cfg, spec.cell.seed,
                layout.artifacts_dir(job.stage, job.key), log=ctx.log_metric, should_stop=ctx.should_stop)
    metrics = {"resumed_from_epoch": out.resumed_from_epoch, "best_val_loss": out.best_val_loss,
               "best_epoch": out.best_epoch, "test_loss": out.test_loss, "epochs_run": out.epochs_run,
               "optimizer_steps": out.steps, "train_wall_s": out.wall_s}
    attempt_only = {"resumed_from_epoch", "train_wall_s"}   # MLflow only: results stay attempt-independent
    return StageOutput([{"metric": k, "value": float(v)} for k, v in metrics.items() if k not in attempt_only], metrics,
                       timing(out))


def stage_probe(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    spec = job.typed_spec()
    if spec.construction != CONSTRUCTION:
        raise ValueError(f"probe job spec has construction {spec.construction!r}; this code computes "
                         f"{CONSTRUCTION!r} (re-plan the job)")
    model, meta = load_model(job, layout, ctx)
    c, p = spec.cell, spec.probe
    rows, trajectories = probe(predictor(model, spec.precision), c.rung, Norm.from_json(meta["norm"]), c.world,
                               c.schedule, toy_config(spec.toy), ProbeConfig(pairs=p.pairs, probe_seed=p.probe_seed))
    if not all(np.isfinite(r["value"]) for r in rows):
        raise FloatingPointError("probe produced a non-finite separation (diverging rollout)")
    atomic_write_json(layout.artifacts_dir(job.stage, job.key) / TRAJECTORIES, trajectories)
    metrics = {f"{r['metric']}.{r['protocol']}": r["value"] for r in rows}
    return StageOutput(rows, metrics)


def stage_finetune(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.finetune import FinetuneConfig, finetune

    spec = job.typed_spec()
    f, t = spec.finetune, spec.train
    cfg = FinetuneConfig(arm=spec.cell.arm, epochs=f.epochs, lr=f.lr, weight_decay=t.weight_decay,
                         grad_clip=t.grad_clip, batch_size=t.batch_size, rollout_batch=f.rollout_batch,
                         steps_per_epoch=f.steps_per_epoch, precision=spec.precision, device=ctx.device)
    out = finetune(dep_dir(job, layout, "model"), load_training_data(job, layout), cfg, spec.cell.seed,
                   layout.artifacts_dir(job.stage, job.key), log=ctx.log_metric, should_stop=ctx.should_stop)
    metrics = {"best_epoch": out.best_epoch, "best_val_skill": out.best_val_skill, "base_val_skill": out.base_val_skill,
               "epochs_run": out.epochs_run, "optimizer_steps": out.steps}
    return StageOutput([{"metric": k, "value": float(v)} for k, v in metrics.items()], {**metrics, "ft_wall_s": out.wall_s},
                       timing(out))


