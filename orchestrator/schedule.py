"""Which ready job the driver submits first: the one with the most work downstream (critical path).

A job's priority is its own expected wall plus the largest priority among the jobs that depend on
it, i.e. the length of the longest chain of work it starts. Expected walls per (study, stage) are
the mean walls of that stage's jobs already committed in this root, else :data:`STAGE_WEIGHTS`
(seconds measured on the `local` profile on a 2-core CPU; only their ratios matter). With these
priorities a long chain (SAC policy -> collection -> trainings -> evaluations and control) starts
before independent short jobs, and the driver only submits what the cluster can run now, so Ray's
own queue cannot reorder it.
"""

from __future__ import annotations

from collections import defaultdict

from workers.job import Job

#: Expected job wall in seconds per (study, stage), or per stage (any study); from a `local` run.
STAGE_WEIGHTS: dict[tuple[str, str] | str, float] = {
    ("act3", "train"): 110.0, "toy_data": 1.5, "probe": 1.0,
    "train_policy": 170.0, "collect": 15.0, ("act1", "train"): 7.0, "evaluate": 3.0,
    "control": 6.5, "reference_control": 11.0, "finetune": 5.5,
}
DEFAULT_WEIGHT = 5.0


def stage_weight(study: str, stage: str, measured: dict[tuple[str, str], float] | None = None) -> float:
    """Expected wall of one job of (study, stage): measured in this root, else the table's, else the default."""
    if measured and (study, stage) in measured:
        return measured[(study, stage)]
    return STAGE_WEIGHTS.get((study, stage), STAGE_WEIGHTS.get(stage, DEFAULT_WEIGHT))


def measured_means(layout, jobs: list[Job]) -> dict[tuple[str, str], float]:
    """Mean committed job wall per (study, stage) in this root ({} when nothing is committed yet)."""
    from store.results import read_results
    try:
        df = read_results(layout, columns=["key", "study", "stage", "wall_s"])
    except (FileNotFoundError, OSError, ValueError):
        return {}
    if df.empty:
        return {}
    df = df.drop_duplicates("key").dropna(subset=["wall_s"])
    df = df[df["wall_s"] > 0]
    return {(st, sg): float(g["wall_s"].mean()) for (st, sg), g in df.groupby(["study", "stage"])}


def priorities(jobs: list[Job], measured: dict[tuple[str, str], float] | None = None) -> dict[str, float]:
    """{key: own expected wall + the longest chain of expected walls downstream of it}."""
    by_key = {j.key: j for j in jobs}
    dependents: dict[str, list[str]] = defaultdict(list)
    for j in jobs:
        for d in j.dep_keys():
            if d in by_key:
                dependents[d].append(j.key)
    prio: dict[str, float] = {}
    # iterative post-order: a job's priority needs its dependents' first (the grid is a DAG)
    for root in by_key:
        if root in prio:
            continue
        stack = [(root, False)]
        while stack:
            key, expanded = stack.pop()
            if key in prio:
                continue
            if not expanded:
                stack.append((key, True))
                stack.extend((d, False) for d in dependents[key] if d not in prio)
                continue
            j = by_key[key]
            below = max((prio[d] for d in dependents[key]), default=0.0)
            prio[key] = stage_weight(j.study, j.stage, measured) + below
    return prio


class Slots:
    """What the cluster can run at once (CPUs and GPUs); a job is submitted only when it fits now."""

    def __init__(self, cpus: float, gpus: float) -> None:
        self.cpus, self.gpus = cpus, gpus
        self.used_cpus = self.used_gpus = 0.0

    def fits(self, job: Job, anything_running: bool) -> bool:
        """True when `job` fits beside what runs (always when nothing runs: a job larger than the cluster
        is Ray's to refuse or wait for, not the driver's to hold back forever)."""
        if not anything_running:
            return True
        cpu, gpu = float(job.resources.get("num_cpus") or 0), float(job.resources.get("num_gpus") or 0)
        return self.used_cpus + cpu <= self.cpus + 1e-9 and self.used_gpus + gpu <= self.gpus + 1e-9

    def take(self, job: Job) -> None:
        self.used_cpus += float(job.resources.get("num_cpus") or 0)
        self.used_gpus += float(job.resources.get("num_gpus") or 0)

    def give(self, job: Job) -> None:
        self.used_cpus -= float(job.resources.get("num_cpus") or 0)
        self.used_gpus -= float(job.resources.get("num_gpus") or 0)
