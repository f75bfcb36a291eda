"""Critical-path order: priorities by hand on a small graph, slots, and the driver's submission order."""

from __future__ import annotations

from orchestrator.schedule import STAGE_WEIGHTS, Slots, priorities, quick_leaves, stage_weight, submission_order
from workers.job import Dep, Job


def job(key: str, study: str, stage: str, deps: tuple[str, ...] = (), cpus: float = 1.0, gpus: float = 0.0) -> Job:
    return Job(key, study, stage, {}, {}, {f"in{i}": Dep("x", d) for i, d in enumerate(deps)},
               {"num_cpus": cpus, "num_gpus": gpus})


def test_priorities_are_total_downstream_work_worked_by_hand():
    # weights: policy 10, collect 4, train 3, evaluate 1, toy 2, toy_train 15 (measured override every stage)
    measured = {("s", "policy"): 10.0, ("s", "collect"): 4.0, ("s", "train"): 3.0, ("s", "evaluate"): 1.0,
                ("s", "toy"): 2.0, ("s", "toy_train"): 15.0}
    jobs = [job("p", "s", "policy"), job("c", "s", "collect", ("p",)),
            job("t1", "s", "train", ("c",)), job("t2", "s", "train", ("c",)),
            job("e1", "s", "evaluate", ("t1",)), job("e2", "s", "evaluate", ("t1", "c")),
            job("toy", "s", "toy"), job("tt", "s", "toy_train", ("toy",))]
    prio = priorities(jobs, measured)
    assert prio["e1"] == prio["e2"] == 1.0
    assert prio["t1"] == 3.0 + 1.0 + 1.0 and prio["t2"] == 3.0
    assert prio["c"] == 4.0 + (3 + 3) + (1 + 1)     # e2 depends on c directly and through t1: counted once
    assert prio["p"] == 10.0 + 12.0
    assert prio["tt"] == 15.0 and prio["toy"] == 17.0
    assert prio["c"] < prio["toy"] < prio["p"]      # 12 < 17 < 22
    measured[("s", "toy_train")] = 5.0   # now the chain below c (4+3+1 = 8) is longer than below toy (2+5)
    assert priorities(jobs, measured)["c"] > priorities(jobs, measured)["toy"]


def test_quick_leaves_go_first_then_the_most_work_downstream():
    measured = {("s", "policy"): 100.0, ("s", "train"): 50.0, ("s", "probe"): 1.0, ("s", "control"): 10.0}
    jobs = [job("p", "s", "policy"), job("t1", "s", "train", ("p",)), job("t2", "s", "train", ("p",)),
            job("pr1", "s", "probe", ("t1",)), job("pr2", "s", "probe", ("t2",)), job("c", "s", "control", ("t1",))]
    # leaves: pr1, pr2 (1 s <= 1 % of the longest, 100 s) and c (10 s > 1 s); t1, t2, p have dependents
    assert quick_leaves(jobs, measured) == {"pr1", "pr2"}
    assert quick_leaves(jobs, measured, share=0.005) == set()
    assert quick_leaves(jobs, {**measured, ("s", "control"): 1.0}) == {"pr1", "pr2", "c"}
    assert quick_leaves(jobs, {**measured, ("s", "control"): 1.5}) == {"pr1", "pr2"}
    # then by priority: p 100 + 2 x 50 + 2 x 1 + 10 = 212, t1 50 + 1 + 10 = 61, t2 51, c 10
    assert [j.key for j in submission_order(jobs, jobs, measured)] == ["pr1", "pr2", "p", "t1", "t2", "c"]
    assert [j.key for j in submission_order(jobs, jobs[3:], measured)] == ["pr1", "pr2", "c"]
    assert quick_leaves([], measured) == set()


def test_local_probes_and_evaluations_are_quick_leaves_sac_and_control_are_not():
    from orchestrator.config import load_profile
    from orchestrator.grid import plan
    jobs = plan(load_profile("local"), "all")
    quick = {(j.study, j.stage) for j in jobs if j.key in quick_leaves(jobs)}   # table weights, longest SAC 856 s
    assert quick == {("act3", "probe"), ("act1", "evaluate"), ("finetune", "evaluate"), ("act2", "reference_control")}


def test_weights_fall_back_from_measured_to_table_to_default():
    assert stage_weight("act3", "train") == STAGE_WEIGHTS[("act3", "train")]
    assert stage_weight("act1", "train") == STAGE_WEIGHTS[("act1", "train")]
    assert stage_weight("act2", "control") == STAGE_WEIGHTS["control"]
    assert stage_weight("act2", "control", {("act2", "control"): 0.5}) == 0.5
    assert stage_weight("new", "unknown_stage") > 0


def test_slots_admit_only_what_fits_but_never_block_an_idle_cluster():
    s = Slots(cpus=2.0, gpus=0.0)
    a, b, c = job("a", "s", "x"), job("b", "s", "x"), job("c", "s", "x")
    assert s.fits(a, anything_running=False)
    s.take(a)
    assert s.fits(b, anything_running=True)
    s.take(b)
    assert not s.fits(c, anything_running=True)
    s.give(a)
    assert s.fits(c, anything_running=True)
    big = job("big", "s", "x", cpus=4.0)
    assert not s.fits(big, anything_running=True) and s.fits(big, anything_running=False)
    gpu = job("g", "s", "x", gpus=0.5)
    assert not s.fits(gpu, anything_running=True)   # no GPU in this cluster: waits until it runs alone


def test_a_job_larger_than_the_whole_cluster_is_named_not_held():
    """Ray holds a task larger than every node forever; the driver fails it with this reason instead."""
    s = Slots(cpus=2.0, gpus=0.0)
    assert s.never_fits(job("a", "s", "x", cpus=2.0)) is None
    big = s.never_fits(job("big", "s", "train", cpus=3.0))
    assert big == ("needs 3 CPU and 0 GPU (resources.train) but the Ray cluster has 2 CPU and 0 GPU in all, so it "
                   "could never start; lower resources.train.num_cpus or add CPUs (ray.num_cpus, or a larger cluster)")
    gpu = s.never_fits(job("g", "s", "probe", gpus=0.25))
    assert "needs 1 CPU and 0.25 GPU (resources.probe)" in gpu and "--set resources.probe.num_gpus=0" in gpu
    assert Slots(cpus=2.0, gpus=1.0).never_fits(job("g", "s", "probe", gpus=0.25)) is None
    # a local cluster's CPUs are known before it starts (its GPUs are not: they are not judged then)
    assert Slots.never_fits_local(job("a", "s", "x", cpus=2.0), 2) is None
    assert Slots.never_fits_local(job("g", "s", "probe", gpus=4.0), 2) is None
    assert Slots.never_fits_local(job("big", "s", "train", cpus=2.5), 2) == (
        "needs 2.5 CPU (resources.train) but the local Ray cluster has 2 CPU in all (ray.num_cpus, else this "
        "machine's), so it could never start; lower resources.train.num_cpus or run on a larger cluster (--address)")


def test_priorities_cover_the_whole_local_grid():
    from orchestrator.config import load_profile
    from orchestrator.grid import plan
    jobs = plan(load_profile("local"), "all")
    prio = priorities(jobs)
    assert set(prio) == {j.key for j in jobs}
    for j in jobs:   # an input always ranks above each job that uses it
        for d in j.dep_keys():
            assert prio[d] > prio[j.key]
    first = lambda stage, study=None: [prio[j.key] for j in jobs if j.stage == stage and study in (None, j.study)]  # noqa: E731
    # SAC policies and collections before any Act 3 job; an Act 3 training after every collection. The latched
    # control's collections are the exception: each feeds only 9 short Act 1 trainings and their evaluations
    # (no control or fine-tuning), so they rank by that small downstream, below Act 3's long trainings
    latched = {j.key for j in jobs if j.stage == "collect" and j.cell.get("world") == "latched"}
    collect = [prio[j.key] for j in jobs if j.stage == "collect" and j.key not in latched]
    assert len(latched) == 3 and len(collect) == 3
    assert min(first("train_policy")) > max(first("toy_data")) and min(collect) > max(first("toy_data"))
    assert min(collect) > max(first("train", "act3"))
    assert all(prio[k] < min(collect) for k in latched)


def test_blocked_by_follows_dependencies_transitively():
    # the driver blocks the dependents of failed jobs (`orchestrator.schedule.dependents`)
    from orchestrator.schedule import dependents

    def blocked_by(jobs, failed):
        return {j.key for j in dependents(jobs, failed)}

    # listed leaves first, so one pass over the list is not enough: the fixpoint must iterate
    jobs = [job("e1", "s", "evaluate", ("t1",)), job("t1", "s", "train", ("c",)), job("c", "s", "collect", ("p",)),
            job("t2", "s", "train", ("c2",)), job("e2", "s", "evaluate", ("t2", "c"))]
    assert blocked_by(jobs, {"p"}) == {"c", "t1", "e1", "e2"}
    assert blocked_by(jobs, {"c2"}) == {"t2", "e2"}
    assert blocked_by(jobs, set()) == set()
