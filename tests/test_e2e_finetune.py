"""The fine-tuning appendix through every layer (tiny budgets, one env, one seed)."""

import os

import pandas as pd
from conftest import assert_no_null_holds, copy_root, run_here

from orchestrator.config import load_profile
from orchestrator.grid import plan

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver (no Ray: not the subject)
SMALL = ["--set", "act1.envs=[HalfCheetah-v4]", "--set", "seeds=[0, 1]", "--set", "rungs=[F-blind, F]"]


def test_paper_finetune_plan_each_on_its_own_base():
    jobs = plan(load_profile("paper"), "finetune")
    ft = [j for j in jobs if j.stage == "finetune"]
    trains = {j.key: j for j in jobs if j.stage == "train"}
    assert len(ft) == 108
    assert {j.cell["schedule"] for j in ft} == {"periodic", "jitter50"}
    for j in ft:
        base = trains[j.deps["model"].key]
        assert {k: v for k, v in j.cell.items() if k != "arm"} == base.cell
    bases = [j.deps["model"].key for j in ft]
    assert len(set(bases)) == 54 and all(bases.count(b) == 2 for b in set(bases))   # both arms share a base
    assert {j.cell["arm"] for j in ft} == {"aligned", "teacher_forced"}             # the third arm is off in paper


def test_local_finetune_plan_adds_the_cutoff_arm_on_the_same_bases():
    paper = {j.key for j in plan(load_profile("paper"), "finetune")}
    jobs = plan(load_profile("local"), "finetune")
    ft = [j for j in jobs if j.stage == "finetune"]
    assert len(ft) == 81 and sum(j.cell["arm"] == "aligned_cutoff" for j in ft) == 27   # jitter50 only in local
    bases = [j.deps["model"].key for j in ft]
    assert len(set(bases)) == 27 and all(bases.count(b) == 3 for b in set(bases))
    assert paper.isdisjoint(j.key for j in ft if j.cell["arm"] == "aligned_cutoff")


def test_smoke_finetune_to_table(tmp_path, smoke_act1):
    root = copy_root(smoke_act1[0], tmp_path / "ft")     # the base checkpoints: Act 1's committed jobs
    for args in (["run"], ["report"]):
        run_here(*args, "--profile", "smoke", "--study", "finetune", "--root", str(root), *SMALL, env=ENV)
    t = pd.read_csv(root / "report" / "tables" / "finetune.csv")
    assert len(t) == 2 * 2 * 2 * 2                              # metric x protocol x arm x (env, pooled)
    assert list(dict.fromkeys(t["arm"])) == ["aligned", "aligned_cutoff"]   # smoke runs the third arm
    assert (t[t.env == "HalfCheetah-v4"]["gate_n"] == 8).all()   # 2 rungs x 2 schedules x 2 seeds
    assert (t["dttr_jitter50_n"] == 2).all() and (t["dttr_before_n"] == 4).all()
    assert (t["dttr_after_n"] == 4).all()                       # both schedules x 2 seeds
    assert "Fine-tuning appendix" in (root / "report" / "report.md").read_text()
    assert_no_null_holds(root, "fine-tuning")   # at smoke budgets no fine-tuning null holds
