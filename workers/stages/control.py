"""Act 2 stages: CEM control on learned models and on the simulator, resumable per episode."""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np

from store.layout import Layout
from workers.job import Job
from workers.stages.common import StageContext, StageOutput, dep_dir


def control_config(job: Job, device: str, sim_threads: int = 0):
    """The job's `jobs.control.ControlConfig` (env horizon resolved by the planner)."""
    from jobs.control import ControlConfig
    from jobs.planning.cem import CEMConfig

    spec = job.typed_spec()
    c = spec.control
    return ControlConfig(cem=CEMConfig(**c.cem.model_dump()), max_steps=c.max_steps, episodes=c.episodes,
                         context_mode=c.context_mode or "sliding", precision=spec.precision, velocity=c.velocity,
                         device=device, sim_threads=sim_threads, terminate_when_unhealthy=c.terminate_when_unhealthy)


def _episodes(job: Job, layout: Layout, ctx: StageContext, run_episode: Callable[[int], dict]) -> StageOutput:
    """Run the job's episodes, committing each one's outcome to `episodes.json` in the job's
    folder, so a killed control job resumes at its first unfinished episode (each episode is a
    function of (eval_seed, episode) alone, so resumed and uninterrupted runs give equal rows)."""
    from store.atomic import atomic_write_text, read_json

    workdir = layout.artifacts_dir(job.stage, job.key)
    log_path = workdir / "episodes.json"
    done: list[dict] = read_json(log_path, [])
    resumed_from = len(done)
    if resumed_from:
        print(f"resumed after episode {resumed_from}", flush=True)
    episodes = job.typed_spec().control.episodes
    for e in range(len(done), episodes):
        out = run_episode(e)
        done.append({"episode": e, "return": float(out["return"]), "length": int(out["length"])})
        atomic_write_text(log_path, json.dumps(done))
        ctx.log_metric("episode_return", out["return"], e)
        ctx.log_metric("episode_length", out["length"], e)
        print(f"episode {e + 1}/{episodes}: return {float(out['return']):.6g}, "
              f"{int(out['length'])} steps", flush=True)   # the job's log
    rows = [{"metric": m, "value": float(d[m])} for d in done for m in ("return", "length")]
    returns = [d["return"] for d in done]
    return StageOutput(rows, {"mean_return": float(np.mean(returns)), "min_return": float(np.min(returns)),
                              "mean_length": float(np.mean([d["length"] for d in done])),
                              "resumed_from_episode": resumed_from})


def stage_control(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    """Act 2: CEM control with the cell's seed checkpoints as a pessimistic ensemble."""
    from jobs.control import control_episode
    from jobs.policy import load_policy
    from workers.stages.models import load_model

    c = job.cell
    models = [load_model(job, layout, ctx, role) for role in sorted(r for r in job.deps if r.startswith("model."))]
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


