"""Stage dispatch: resolve a job's inputs from the store, call the pure job function, return rows.

Each stage function gets (job, layout, ctx) and returns a `StageOutput`. It reads its inputs
from the artifact folders of its dependencies and writes its own artifacts into its folder.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from jobs.envs.latched import LatchedConfig, toy_dataset
from jobs.probe import ProbeConfig, probe
from jobs.sensing.dataset import Dataset, Norm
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


def load_training_data(job: Job, layout: Layout) -> Dataset:
    """Act 3: the toy dataset as generated. Act 1: the raw collection seen through the cell's schedule."""
    if job.deps["data"].stage == "toy_data":
        return Dataset.load(dep_dir(job, layout, "data"))
    # act1 and finetune: the dependency "data" is the collect job
    from jobs.envs.mujoco import async_view
    raw = Dataset.load(dep_dir(job, layout, "data"))
    return async_view(raw, job.cell["schedule"], job.cell["seed"])


def stage_train_policy(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.policy import train_policy

    p = job.spec["policy"]
    workdir = layout.artifacts_dir(job.stage, job.key)
    resume_point = workdir / "ckpt" / "progress.json"
    resumed_from = json.loads(resume_point.read_text())["timesteps"] if resume_point.exists() else 0
    out = train_policy(job.cell["env"], p["steps"], p["seed"], workdir,
                       p["checkpoint_every"], p["eval_every"], p["eval_episodes"], log=ctx.log_metric)
    metrics = {"final_eval_return": out.final_eval_return, "timesteps": out.timesteps}
    rows = [{"metric": k, "value": float(v)} for k, v in metrics.items()]
    return StageOutput(rows, {**metrics, "policy_wall_s": out.wall_s, "resumed_from_step": resumed_from})


def stage_collect(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.collect import collect, dataset_stats

    c = job.spec["collect"]
    ds = collect(job.cell["env"], dep_dir(job, layout, "policy"),
                 c["episodes"], c["max_steps"], c["seed"], deterministic=c["deterministic"],
                 terminate_when_unhealthy=c["terminate_when_unhealthy"])
    ds.save(layout.artifacts_dir(job.stage, job.key))
    stats = dataset_stats(ds)
    return StageOutput([{"metric": k, "value": float(v)} for k, v in stats.items()], stats)


def stage_evaluate(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.evaluate import evaluate
    from jobs.sensing.dataset import split_episodes
    from jobs.train import load_checkpoint

    model, meta = load_checkpoint(dep_dir(job, layout, "model"))
    if meta["rung"] != job.cell["rung"]:
        raise RuntimeError(f"checkpoint rung {meta['rung']} != job rung {job.cell['rung']}")
    ds = load_training_data(job, layout)
    test = split_episodes(ds.n_episodes, meta.get("train", {}).get("split_seed", 0))["test"]
    e = job.spec["eval"]
    rows = evaluate(predictor(model, job.spec["precision"], ctx.device), job.cell["rung"], Norm.from_json(meta["norm"]),
                    ds, test, stride=e["stride"], horizon=e["horizon"], context=model.cfg.context)
    head = {f"{r['metric']}.{r['protocol']}.{r['tier']}.k{r['horizon']}": r["value"] for r in rows
            if r["horizon"] in (5, 15, 50) and r["metric"] in ("zoh_skill", "transition_mse")}
    from jobs.evaluate import start_points
    n_start = len(start_points(ds.lengths, test, e["stride"], e["horizon"], model.cfg.context)[0])
    head["start_points"] = n_start    # test episodes shorter than context + horizon contribute none
    return StageOutput(rows + [{"metric": "start_points", "value": float(n_start)}], head)


def stage_train(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.train import TrainConfig, train

    ds = load_training_data(job, layout)
    t = job.spec["train"]
    cfg = TrainConfig(lr=t["lr"], weight_decay=t["weight_decay"], grad_clip=t["grad_clip"], batch_size=t["batch_size"],
                      epochs=t["epochs"], context=job.spec["model"]["context"], precision=job.spec["precision"],
                      device=ctx.device)
    workdir = layout.artifacts_dir(job.stage, job.key)
    resume_point = workdir / "epoch.json"
    resumed_from = json.loads(resume_point.read_text())["epoch"] if resume_point.exists() else 0
    out = train(ds, job.cell["rung"], job.spec["model"], cfg, job.cell["seed"], workdir,
                log=ctx.log_metric, should_stop=ctx.should_stop)
    metrics = {"resumed_from_epoch": resumed_from, "best_val_loss": out.best_val_loss, "best_epoch": out.best_epoch, "test_loss": out.test_loss,
               "epochs_run": out.epochs_run, "optimizer_steps": out.steps, "train_wall_s": out.wall_s}
    attempt_only = {"resumed_from_epoch", "train_wall_s"}   # MLflow only: results stay attempt-independent
    return StageOutput([{"metric": k, "value": float(v)} for k, v in metrics.items() if k not in attempt_only], metrics)


def stage_probe(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.train import load_checkpoint

    model, meta = load_checkpoint(dep_dir(job, layout, "model"))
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


def stage_finetune(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.finetune import FinetuneConfig, finetune

    f, t = job.spec["finetune"], job.spec["train"]
    cfg = FinetuneConfig(arm=job.cell["arm"], epochs=f["epochs"], lr=f["lr"], weight_decay=t["weight_decay"],
                         grad_clip=t["grad_clip"], batch_size=t["batch_size"], rollout_batch=f["rollout_batch"],
                         steps_per_epoch=f["steps_per_epoch"] or None, precision=job.spec["precision"], device=ctx.device)
    out = finetune(dep_dir(job, layout, "model"), load_training_data(job, layout), cfg,
                   job.cell["seed"], layout.artifacts_dir(job.stage, job.key), log=ctx.log_metric,
                   should_stop=ctx.should_stop)
    metrics = {"best_epoch": out.best_epoch, "best_val_skill": out.best_val_skill, "base_val_skill": out.base_val_skill,
               "epochs_run": out.epochs_run, "optimizer_steps": out.steps}
    return StageOutput([{"metric": k, "value": float(v)} for k, v in metrics.items()], {**metrics, "ft_wall_s": out.wall_s})


def control_config(job: Job, device: str, sim_threads: int = 0):
    """The job's `jobs.control.ControlConfig` (env horizon resolved by the planner)."""
    from jobs.control import ControlConfig
    from jobs.planning.cem import CEMConfig

    c = job.spec["control"]
    return ControlConfig(cem=CEMConfig(**c["cem"]), max_steps=c["max_steps"], episodes=c["episodes"],
                         context_mode=c.get("context_mode", "sliding"), precision=job.spec.get("precision", "fp32"),
                         velocity=c["velocity"], device=device, sim_threads=sim_threads,
                         terminate_when_unhealthy=c["terminate_when_unhealthy"])


def _episodes(job: Job, layout: Layout, ctx: StageContext, run_episode: Callable[[int], dict]) -> StageOutput:
    """Run the job's episodes, committing each one's outcome to `episodes.json` in the job's
    folder, so a killed control job resumes at its first unfinished episode (each episode is a
    function of (eval_seed, episode) alone, so resumed and uninterrupted runs give equal rows)."""
    from store.atomic import atomic_write_text

    workdir = layout.artifacts_dir(job.stage, job.key)
    log_path = workdir / "episodes.json"
    done: list[dict] = json.loads(log_path.read_text()) if log_path.exists() else []
    resumed_from = len(done)
    for e in range(len(done), job.spec["control"]["episodes"]):
        out = run_episode(e)
        done.append({"episode": e, "return": float(out["return"]), "length": int(out["length"])})
        atomic_write_text(log_path, json.dumps(done))
        ctx.log_metric("episode_return", out["return"], e)
        ctx.log_metric("episode_length", out["length"], e)
    rows = [{"metric": m, "value": float(d[m])} for d in done for m in ("return", "length")]
    returns = [d["return"] for d in done]
    return StageOutput(rows, {"mean_return": float(np.mean(returns)), "min_return": float(np.min(returns)),
                              "mean_length": float(np.mean([d["length"] for d in done])),
                              "resumed_from_episode": resumed_from})


def stage_control(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    """Act 2: CEM control with the cell's seed checkpoints as a pessimistic ensemble."""
    from jobs.control import control_episode
    from jobs.policy import load_policy
    from jobs.train import load_checkpoint

    c = job.cell
    models = []
    for role in sorted(r for r in job.deps if r.startswith("model.")):
        model, meta = load_checkpoint(dep_dir(job, layout, role), ctx.device)
        if meta["rung"] != c["rung"]:
            raise RuntimeError(f"checkpoint {role} rung {meta['rung']} != job rung {c['rung']}")
        models.append((model, meta))
    policy = load_policy(dep_dir(job, layout, "policy"))
    cfg = control_config(job, ctx.device)
    return _episodes(job, layout, ctx, lambda e: control_episode(c["env"], c["rung"], models, policy, c["schedule"],
                                                                   c["eval_seed"], e, cfg))


def stage_reference_control(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    """Act 2 reference: the same controller with the MuJoCo simulator as dynamics."""
    from jobs.control import reference_episode
    from jobs.policy import load_policy

    c = job.cell
    policy = load_policy(dep_dir(job, layout, "policy"))
    threads = int(job.resources.get("num_cpus", 1) or 1)
    cfg = control_config(job, "cpu", sim_threads=threads if threads > 1 else 0)
    return _episodes(job, layout, ctx, lambda e: reference_episode(c["env"], policy, c["eval_seed"], e, cfg))


STAGES: dict[str, Callable[[Job, Layout, StageContext], StageOutput]] = {
    "control": stage_control,
    "reference_control": stage_reference_control,
    "finetune": stage_finetune,
    "train_policy": stage_train_policy,
    "collect": stage_collect,
    "evaluate": stage_evaluate,
    "toy_data": stage_toy_data,
    "train": stage_train,
    "probe": stage_probe,
}
