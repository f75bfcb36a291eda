"""The study DAGs: each `plan_<study>(cfg)` expands the profile into `workers.job.Job`s.

Keys never contain timestamps or profile names; a job shared by two studies is planned once.
"""

from __future__ import annotations

from collections.abc import Callable

from jobs.config import Profile
from jobs.names import LATCHED
from jobs.names import STUDIES as STUDY_NAMES
from orchestrator.config import ConfigError
from workers.job import Dep, Job, job_key

PROBE_CONSTRUCTION = "shared_history"   # = jobs.probe.CONSTRUCTION (keys hash specs, not code)


def make_job(cfg: Profile, study: str, stage: str, cell: dict, spec: dict, deps: dict[str, Job] | None = None) -> Job:
    """`deps` maps role -> the input Job; the new job records each as Dep(stage, key)."""
    deps = {role: Dep(d.stage, d.key) for role, d in (deps or {}).items()}
    spec = {**spec, "cell": cell}
    res = getattr(cfg.resources, stage).model_dump()
    return Job(job_key(stage, spec, deps), study, stage, cell, spec, deps, res)


def plan_act3(cfg: Profile) -> list[Job]:
    """12 toy_data (world x schedule x seed), 36 train and 36 probe jobs at the paper's grid."""
    a3 = cfg.act3
    jobs: list[Job] = []
    train_spec = {"model": cfg.model.model_dump(), "train": cfg.train.model_dump(), "precision": cfg.precision}
    for world in a3.worlds:
        for schedule in a3.schedules:
            for seed in cfg.seeds:
                data = make_job(cfg, "act3", "toy_data", {"world": world, "schedule": schedule, "seed": seed},
                                {"toy": cfg.act3.toy.model_dump()})
                jobs.append(data)
                for rung in cfg.rungs:
                    cell = {"world": world, "schedule": schedule, "rung": rung, "seed": seed}
                    tr = make_job(cfg, "act3", "train", cell, train_spec, {"data": data})
                    pr = make_job(cfg, "act3", "probe", cell,
                                  {"probe": cfg.act3.probe.model_dump(), "toy": cfg.act3.toy.model_dump(),
                                   "precision": cfg.precision, "construction": PROBE_CONSTRUCTION}, {"model": tr})
                    jobs += [tr, pr]
    return jobs


def act1_train_spec(cfg: Profile) -> dict:
    """The world-model spec of Act 1: the profile's model/optimizer with Act 1's overrides."""
    return {"model": {**cfg.model.model_dump(), **cfg.act1.model.model_dump()},
            "train": {**cfg.train.model_dump(), **cfg.act1.train.model_dump()}, "precision": cfg.precision}


def _train_evaluate(cfg: Profile, cell: dict, col: Job) -> list[Job]:
    """One Act 1 training on collection `col` and its rollout evaluation."""
    tr = make_job(cfg, "act1", "train", cell, act1_train_spec(cfg), {"data": col})
    ev = make_job(cfg, "act1", "evaluate", cell, {"eval": cfg.eval.model_dump(), "precision": cfg.precision},
                  {"model": tr, "data": col})
    return [tr, ev]


def policy_job(cfg: Profile, env: str) -> Job:
    return make_job(cfg, "act1", "train_policy", {"env": env}, {"policy": cfg.act1.policy.model_dump()})


def plan_act1(cfg: Profile) -> list[Job]:
    """Per env: train_policy -> collect; per (rung, schedule, seed): train -> evaluate (81 + 81). Then the
    latched control (`act1.latched`): per (schedule, seed) a collection of its env with the env's policy
    through the latch of that schedule realisation, and per rung train -> evaluate, as for any Act 1 cell
    (cell field world = latched; 3 + 9 + 9 jobs at one schedule)."""
    a1 = cfg.act1
    jobs: list[Job] = []
    for env in a1.envs:
        pol = policy_job(cfg, env)
        col = make_job(cfg, "act1", "collect", {"env": env}, {"collect": cfg.act1.collect.model_dump()},
                       {"policy": pol})
        jobs += [pol, col]
        for schedule in a1.schedules:
            for seed in cfg.seeds:
                for rung in cfg.rungs:
                    jobs += _train_evaluate(cfg, {"env": env, "schedule": schedule, "rung": rung, "seed": seed}, col)
    if a1.latched is not None:
        jobs += _plan_latched(cfg)
    return jobs


def _plan_latched(cfg: Profile) -> list[Job]:
    lat = cfg.act1.latched
    pol = policy_job(cfg, lat.env)   # the env's own policy: the same job (key) as its Act 1 cells'
    jobs: list[Job] = [pol]
    for schedule in lat.schedules:
        for seed in cfg.seeds:
            data_cell = {"env": lat.env, "world": LATCHED, "schedule": schedule, "seed": seed}
            col = make_job(cfg, "act1", "collect", data_cell,
                           {"collect": cfg.act1.collect.model_dump(), "latch": {"gate_channel": lat.gate_channel}},
                           {"policy": pol})
            jobs.append(col)
            for rung in cfg.rungs:
                jobs += _train_evaluate(cfg, {**data_cell, "rung": rung}, col)
    return jobs


def without_control(cfg: Profile, **act1) -> Profile:
    """`cfg` with Act 1 restricted by `act1` (e.g. envs, schedules) and no latched control: the base grid
    fine-tuning and control build on."""
    return cfg.model_copy(update={"act1": cfg.act1.model_copy(update={**act1, "latched": None})})


def plan_finetune(cfg: Profile) -> list[Job]:
    """Per Act 1 (rung, env, schedule in finetune.schedules, seed) x arm: finetune -> evaluate,
    each finetune on its own base `train` job (the Act 1 job itself: same key, trained once)."""
    base = plan_act1(without_control(cfg, schedules=cfg.finetune.schedules))
    ft_spec = {"finetune": cfg.finetune.model_dump(exclude={"schedules", "arms"}),
               "train": act1_train_spec(cfg)["train"], "precision": cfg.precision}
    jobs: list[Job] = list(base)
    for tr in (j for j in base if j.stage == "train"):
        for arm in cfg.finetune.arms:
            cell = {**tr.cell, "arm": arm}
            ft = make_job(cfg, "finetune", "finetune", cell, ft_spec, {"model": tr, "data": tr.deps["data"]})
            ev = make_job(cfg, "finetune", "evaluate", cell, {"eval": cfg.eval.model_dump(), "precision": cfg.precision},
                          {"model": ft, "data": tr.deps["data"]})
            jobs += [ft, ev]
    return jobs


def control_spec(cfg: Profile, env: str) -> dict:
    """What a control or reference job of `env` computes with (the env's horizon resolved)."""
    a2 = cfg.act2
    return {"cem": {**a2.cem.model_dump(), "horizon": a2.horizon[env]}, "episodes": a2.episodes,
            "max_steps": a2.max_steps, "velocity": a2.velocity, "terminate_when_unhealthy": a2.terminate_when_unhealthy}


def plan_act2(cfg: Profile) -> list[Job]:
    """Per (env, schedule, rung) x evaluation seed: one control job on the cell's three seed
    checkpoints (Act 1's `train` jobs, trained once) and the env's policy; per env x reference
    seed: one reference_control job on the simulator. Paper: 72 control + 9 reference."""
    a2 = cfg.act2
    base = plan_act1(without_control(cfg, envs=a2.envs, schedules=a2.schedules))
    base = [j for j in base if j.stage != "evaluate"]   # control needs the policy and checkpoints only
    jobs: list[Job] = list(base)
    policy = {j.cell["env"]: j for j in base if j.stage == "train_policy"}
    trains = {(j.cell["env"], j.cell["schedule"], j.cell["rung"], j.cell["seed"]): j
              for j in base if j.stage == "train"}
    for env in a2.envs:
        spec = control_spec(cfg, env)
        for schedule in a2.schedules:
            for rung in cfg.rungs:
                models = {f"model.{seed}": trains[(env, schedule, rung, seed)] for seed in cfg.seeds}
                for eval_seed in range(a2.eval_seeds[env]):
                    cell = {"env": env, "schedule": schedule, "rung": rung, "eval_seed": eval_seed}
                    jobs.append(make_job(cfg, "act2", "control", cell,
                                         {"control": {**spec, "context_mode": a2.context_mode},
                                          "precision": cfg.precision},
                                         {"policy": policy[env], **models}))
        for eval_seed in range(a2.reference_seeds):
            jobs.append(make_job(cfg, "act2", "reference_control", {"env": env, "eval_seed": eval_seed},
                                 {"control": spec}, {"policy": policy[env]}))
    return jobs


STUDIES: dict[str, Callable[[Profile], list[Job]]] = {"act1": plan_act1, "act2": plan_act2, "act3": plan_act3,
                                                      "finetune": plan_finetune}
assert tuple(sorted(STUDIES)) == tuple(sorted(STUDY_NAMES))
STUDY_CHOICES: tuple[str, ...] = (*STUDIES, "all")


def plan(cfg: Profile, study: str) -> list[Job]:
    """Every job of the study (or of all studies), dependencies before dependents, keys unique."""
    if study not in STUDY_CHOICES:
        raise ConfigError(f"unknown study {study!r}; allowed: {', '.join(STUDY_CHOICES)}")
    names = list(STUDIES) if study == "all" else [study]
    seen: dict[str, Job] = {}
    for s in names:
        for j in STUDIES[s](cfg):
            seen.setdefault(j.key, j)    # a job shared by two studies is planned once
            if len(seen) > cfg.max_jobs:
                raise ConfigError(f"the plan has more than max_jobs={cfg.max_jobs} jobs; raise max_jobs "
                                  "(--set max_jobs=N) to run a grid this large")
    return list(seen.values())
