"""Which ready job the driver submits first: the one with the most work downstream.

A job's priority is its own expected wall plus the expected walls of every job that depends on it,
directly or through others (each counted once). Expected walls per (study, stage) are the mean
walls of that stage's jobs of this plan already committed in the root, else :data:`STAGE_WEIGHTS` (seconds
measured on the `local` profile on a 2-core CPU; only their ratios matter). So a SAC policy and
its collection, which feed dozens of trainings, evaluations, control and fine-tuning jobs, start
before Act 3's trainings, whose one probe each is all that waits on them; ties keep the plan's
order. The driver submits only what the cluster can run now, so Ray's own queue cannot reorder it.
(The longest chain alone would rank a collection, with short jobs below it, behind an Act 3
training; total downstream work does not.)

One exception to that order (`submission_order`): a *quick leaf*, a job nothing depends on whose
expected wall is at most :data:`QUICK_LEAF_SHARE` of the plan's longest expected job (a probe, an
evaluation), goes first once its inputs are done. By priority alone it would run last, so a cell's
results (Act 3's probe table on `local`) would appear only in the run's final minutes; run early,
each delays the others by a second or two.
"""

from __future__ import annotations

from collections import defaultdict

from workers.job import Job

#: Expected job wall in seconds per (study, stage), or per stage (any study); from a `local` run.
#: (The means of the whole `local` run of 531e5ac on the 2-core EPYC AVX512-BF16 kind, rounded.)
STAGE_WEIGHTS: dict[tuple[str, str] | str, float] = {
    ("act3", "train"): 90.0, "toy_data": 1.3, "probe": 0.9,
    "train_policy": 856.0, "collect": 10.0, ("act1", "train"): 26.0, "evaluate": 5.0,
    "control": 14.0, "reference_control": 6.0, "finetune": 22.0,
}
DEFAULT_WEIGHT = 5.0
#: A job nothing depends on, expected to take at most this share of the plan's longest job, is submitted first
#: (on `local`: at most about 9 s against SAC's 856 s, so a probe, an evaluation or a reference-control job, not
#: a 14 s control job).
QUICK_LEAF_SHARE = 0.01


def stage_weight(study: str, stage: str, measured: dict[tuple[str, str], float] | None = None) -> float:
    """Expected wall of one job of (study, stage): measured in this root, else the table's, else the default."""
    if measured and (study, stage) in measured:
        return measured[(study, stage)]
    return STAGE_WEIGHTS.get((study, stage), STAGE_WEIGHTS.get(stage, DEFAULT_WEIGHT))


def stage_durations(layout, jobs) -> dict[tuple[str, str], dict]:
    """{(study, stage): {n, total_s, mean_s, max_s[, step_s, outside]}} from the committed results' provenance.

    Training stages add `step_s` (mean optimizer step) and `outside` (the mean share of a job's
    wall spent outside optimizer steps: data, validation, checkpoints, MLflow)."""
    keys = {j.key for j in jobs}
    from store.results import read_results
    try:
        df = read_results(layout, columns=["key", "study", "stage", "wall_s", "step_s", "steps_wall_s"])
    except FileNotFoundError:
        return {}
    if df.empty:
        return {}
    df = df[df["key"].isin(keys)].drop_duplicates("key")
    out = {}
    for (st, sg), g in df.groupby(["study", "stage"]):
        w = g["wall_s"].astype(float)
        out[(st, sg)] = {"n": int(len(g)), "total_s": float(w.sum()), "mean_s": float(w.mean()), "max_s": float(w.max())}
        if "step_s" in g and g["step_s"].notna().any():
            t = g[g["step_s"].notna() & (w > 0)]
            out[(st, sg)]["step_s"] = float(t["step_s"].astype(float).mean())
            out[(st, sg)]["outside"] = float((1 - t["steps_wall_s"].astype(float) / t["wall_s"].astype(float)).mean())
    return out


def measured_means(layout, jobs: list[Job]) -> dict[tuple[str, str], float]:
    """Mean job wall per (study, stage) over this plan's committed jobs ({} when none is committed)."""
    try:
        return {stage: d["mean_s"] for stage, d in stage_durations(layout, jobs).items() if d["mean_s"] > 0}
    except (OSError, ValueError):
        return {}


def dependents(jobs: list[Job], keys: set[str]) -> list[Job]:
    """The jobs that depend on `keys`, directly or through others (plan order)."""
    found = set(keys)
    out: list[Job] = []
    grew = True
    while grew:
        grew = False
        for job in jobs:
            if job.key not in found and any(d in found for d in job.dep_keys()):
                found.add(job.key)
                out.append(job)
                grew = True
    order = {j.key: i for i, j in enumerate(jobs)}
    return sorted(out, key=lambda j: order[j.key])


def priorities(jobs: list[Job], measured: dict[tuple[str, str], float] | None = None) -> dict[str, float]:
    """{key: own expected wall + the expected walls of all its descendants (each once)}."""
    by_key = {j.key: j for j in jobs}
    dependents: dict[str, list[str]] = defaultdict(list)
    for j in jobs:
        for d in j.dep_keys():
            if d in by_key:
                dependents[d].append(j.key)
    below: dict[str, frozenset[str]] = {}   # descendants of each job
    for root in by_key:   # iterative post-order: a job's descendants need its dependents' first
        stack = [(root, False)]
        while stack:
            key, expanded = stack.pop()
            if key in below:
                continue
            if not expanded:
                stack.append((key, True))
                stack.extend((d, False) for d in dependents[key] if d not in below)
                continue
            below[key] = frozenset().union(*(below[d] | {d} for d in dependents[key]))
    weight = {k: stage_weight(j.study, j.stage, measured) for k, j in by_key.items()}
    return {k: weight[k] + sum(weight[d] for d in below[k]) for k in by_key}


def quick_leaves(jobs: list[Job], measured: dict[tuple[str, str], float] | None = None,
                 share: float = QUICK_LEAF_SHARE) -> set[str]:
    """Keys of the jobs no job of `jobs` depends on whose expected wall is at most `share` x the
    longest expected wall in `jobs`."""
    if not jobs:
        return set()
    inputs = {d for j in jobs for d in j.dep_keys()}
    weight = {j.key: stage_weight(j.study, j.stage, measured) for j in jobs}
    cap = share * max(weight.values())
    return {j.key for j in jobs if j.key not in inputs and weight[j.key] <= cap}


def submission_order(jobs: list[Job], runnable: list[Job],
                     measured: dict[tuple[str, str], float] | None = None) -> list[Job]:
    """`runnable` in the order the driver submits them as their inputs complete: quick leaves of the
    plan `jobs` first, then the most work downstream first (`priorities`); ties keep the plan order."""
    prio, quick = priorities(jobs, measured), quick_leaves(jobs, measured)
    return sorted(runnable, key=lambda j: (j.key not in quick, -prio[j.key]))


class Slots:
    """What the cluster can run at once (CPUs and GPUs); a job is submitted only when it fits now."""

    def __init__(self, cpus: float, gpus: float) -> None:
        self.cpus, self.gpus = cpus, gpus
        self.used_cpus = self.used_gpus = 0.0

    def fits(self, job: Job, anything_running: bool) -> bool:
        """True when `job` fits beside what runs (always when nothing runs: a job larger than a free
        cluster waits for nothing; one larger than the whole cluster is failed first, `never_fits`)."""
        if not anything_running:
            return True
        cpu, gpu = float(job.resources.get("num_cpus") or 0), float(job.resources.get("num_gpus") or 0)
        return self.used_cpus + cpu <= self.cpus + 1e-9 and self.used_gpus + gpu <= self.gpus + 1e-9

    def never_fits(self, job: Job) -> str | None:
        """Why `job` can never start on this cluster (it asks for more CPUs or GPUs than the whole
        cluster has: Ray would hold it forever), or None. The reason names the profile field."""
        cpu, gpu = float(job.resources.get("num_cpus") or 0), float(job.resources.get("num_gpus") or 0)
        if cpu <= self.cpus + 1e-9 and gpu <= self.gpus + 1e-9:
            return None
        fix = (f"--set resources.{job.stage}.num_gpus=0 runs it on CPU" if gpu > self.gpus + 1e-9
               else f"lower resources.{job.stage}.num_cpus or add CPUs (ray.num_cpus, or a larger cluster)")
        return (f"needs {cpu:g} CPU and {gpu:g} GPU (resources.{job.stage}) but the Ray cluster has "
                f"{self.cpus:g} CPU and {self.gpus:g} GPU in all, so it could never start; {fix}")

    @staticmethod
    def never_fits_local(job: Job, cpus: float) -> str | None:
        """Why `job` can never start on a local cluster of `cpus` CPUs (known before it starts; its
        GPUs are Ray's to detect, so only the CPUs are judged here), or None."""
        cpu = float(job.resources.get("num_cpus") or 0)
        if cpu <= cpus + 1e-9:
            return None
        return (f"needs {cpu:g} CPU (resources.{job.stage}) but the local Ray cluster has {cpus:g} CPU in all "
                f"(ray.num_cpus, else this machine's), so it could never start; lower resources.{job.stage}.num_cpus "
                f"or run on a larger cluster (--address)")

    def resize(self, cpus: float, gpus: float) -> bool:
        """The cluster's size now (nodes joined or left); what runs keeps its share. True if it changed."""
        changed = (cpus, gpus) != (self.cpus, self.gpus)
        self.cpus, self.gpus = cpus, gpus
        return changed

    def take(self, job: Job) -> None:
        self.used_cpus += float(job.resources.get("num_cpus") or 0)
        self.used_gpus += float(job.resources.get("num_gpus") or 0)

    def give(self, job: Job) -> None:
        self.used_cpus -= float(job.resources.get("num_cpus") or 0)
        self.used_gpus -= float(job.resources.get("num_gpus") or 0)
