"""Critical-path order: priorities by hand on a small graph, slots, and the driver's submission order."""

from __future__ import annotations

from orchestrator.schedule import STAGE_WEIGHTS, Slots, priorities, stage_weight
from workers.job import Dep, Job


def job(key: str, study: str, stage: str, deps: tuple[str, ...] = (), cpus: float = 1.0, gpus: float = 0.0) -> Job:
    return Job(key, study, stage, {}, {}, {f"in{i}": Dep("x", d) for i, d in enumerate(deps)},
               {"num_cpus": cpus, "num_gpus": gpus})


def test_priorities_are_longest_downstream_chains_worked_by_hand():
    # weights: policy 10, collect 4, train 3, evaluate 1, toy 2 (measured override every stage)
    measured = {("s", "policy"): 10.0, ("s", "collect"): 4.0, ("s", "train"): 3.0, ("s", "evaluate"): 1.0,
                ("s", "toy"): 2.0}
    jobs = [job("p", "s", "policy"), job("c", "s", "collect", ("p",)),
            job("t1", "s", "train", ("c",)), job("t2", "s", "train", ("c",)),
            job("e1", "s", "evaluate", ("t1",)), job("e2", "s", "evaluate", ("t1", "c")),
            job("toy", "s", "toy")]
    prio = priorities(jobs, measured)
    assert prio["e1"] == prio["e2"] == 1.0
    assert prio["t1"] == 3.0 + 1.0 and prio["t2"] == 3.0
    assert prio["c"] == 4.0 + 4.0            # the longer branch: through t1
    assert prio["p"] == 10.0 + 8.0
    assert prio["toy"] == 2.0
    order = sorted(prio, key=lambda k: -prio[k])
    assert order[0] == "p" and order.index("toy") > order.index("t2")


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


def test_priorities_cover_the_whole_local_grid():
    from orchestrator.config import load_profile
    from orchestrator.grid import plan
    jobs = plan(load_profile("local"), "all")
    prio = priorities(jobs)
    assert set(prio) == {j.key for j in jobs}
    by_key = {j.key: j for j in jobs}
    for j in jobs:   # a job outranks each of its inputs' dependents: an input always ranks above its user
        for d in j.dep_keys():
            assert prio[d] > prio[j.key]
    policies = [j for j in jobs if j.stage == "train_policy"]
    act3 = [j for j in jobs if j.study == "act3" and j.stage == "train"]
    assert policies and act3
    assert min(prio[p.key] for p in policies) > max(prio[t.key] for t in act3)   # SAC first, then Act 3
    assert len(by_key) == len(jobs)
