"""SAC stages: the behaviour policy and the Act 1 collection."""

from __future__ import annotations

from store.layout import Layout
from workers.job import Job
from workers.stages.common import StageContext, StageOutput, dep_dir


def stage_train_policy(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.policy import train_policy

    spec = job.typed_spec()
    p = spec.policy
    out = train_policy(spec.cell.env, p.steps, p.seed, layout.artifacts_dir(job.stage, job.key),
                       p.checkpoint_every, p.eval_every, p.eval_episodes, log=ctx.log_metric)
    metrics = {"final_eval_return": out.final_eval_return, "timesteps": out.timesteps}
    rows = [{"metric": k, "value": float(v)} for k, v in metrics.items()]
    return StageOutput(rows, {**metrics, "policy_wall_s": out.wall_s, "resumed_from_step": out.resumed_from_step})


def stage_collect(job: Job, layout: Layout, ctx: StageContext) -> StageOutput:
    from jobs.collect import Latch, collect, dataset_stats

    spec = job.typed_spec()
    c, cell = spec.collect, spec.cell
    latch = None if spec.latch is None else Latch(cell.schedule, cell.seed, spec.latch.gate_channel)
    ds = collect(cell.env, dep_dir(job, layout, "policy"), c.episodes, c.max_steps, c.seed,
                 deterministic=c.deterministic, terminate_when_unhealthy=c.terminate_when_unhealthy, latch=latch)
    ds.save(layout.artifacts_dir(job.stage, job.key))
    stats = dataset_stats(ds)
    if latch is not None:
        stats["latch_taken_share"] = ds.meta["latch"]["taken_share"]
    return StageOutput([{"metric": k, "value": float(v)} for k, v in stats.items()], stats)
