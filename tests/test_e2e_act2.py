"""Act 2 through every layer: the paper grid's shape, then the smoke grid to the control table."""

import json
import os

import numpy as np
import pandas as pd
from conftest import SMOKE_ACT1_SEEDS, assert_no_null_holds, copy_root, run_here
from mlflow import MlflowClient

from orchestrator.config import load_profile
from orchestrator.grid import plan
from store.layout import Layout
from store.results import read_results
from workers.stages import STAGES, StageContext

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver (no Ray: not the subject)


def test_paper_act2_plan_72_control_9_reference_on_three_seed_checkpoints():
    cfg = load_profile("paper")
    jobs = plan(cfg, "act2")
    by = {}
    for j in jobs:
        by.setdefault((j.study, j.stage), []).append(j)
    assert {k: len(v) for k, v in by.items()} == {("act1", "train_policy"): 3, ("act1", "collect"): 3,
                                                   ("act1", "train"): 54, ("act2", "control"): 72,
                                                   ("act2", "reference_control"): 9}
    control = by[("act2", "control")]
    cells = {(j.cell["env"], j.cell["schedule"], j.cell["rung"], j.cell["eval_seed"]) for j in control}
    assert len(cells) == 72
    for env, n in (("Ant-v4", 6), ("HalfCheetah-v4", 3), ("Walker2d-v4", 3)):
        assert {c[3] for c in cells if c[0] == env} == set(range(n))
        assert sum(c[0] == env for c in cells) == n * 3 * 2
    trains = {j.key: j for j in by[("act1", "train")]}
    policies = {j.key: j.cell["env"] for j in by[("act1", "train_policy")]}
    for j in control:
        assert sorted(j.deps) == ["model.0", "model.1", "model.2", "policy"]
        assert policies[j.deps["policy"].key] == j.cell["env"]
        for seed in (0, 1, 2):
            t = trains[j.deps[f"model.{seed}"].key]
            assert t.cell == {"env": j.cell["env"], "schedule": j.cell["schedule"], "rung": j.cell["rung"],
                              "seed": seed}
        assert j.spec["control"]["cem"]["horizon"] == (25 if j.cell["env"] == "HalfCheetah-v4" else 12)
        assert j.resources["num_gpus"] > 0          # planning with the learned models gets a GPU share
    ref = by[("act2", "reference_control")]
    assert sorted((j.cell["env"], j.cell["eval_seed"]) for j in ref) == \
        sorted((e, s) for e in ("Ant-v4", "HalfCheetah-v4", "Walker2d-v4") for s in range(3))
    assert all(list(j.deps) == ["policy"] and policies[j.deps["policy"].key] == j.cell["env"] for j in ref)
    # the checkpoints are Act 1's own train jobs: planned once when both studies run
    act1_train = {j.key for j in plan(cfg, "act1") if j.stage == "train"}
    assert set(trains) <= act1_train
    both = plan(cfg, "all")
    assert len({j.key for j in both}) == len(both)


def test_smoke_act2_to_control_table_and_episode_resume(tmp_path, smoke_act1):
    root = copy_root(smoke_act1[0], tmp_path / "a2")     # Act 1's jobs committed: Act 2 reuses their keys
    for args in (["run"], ["report"]):
        run_here(*args, "--profile", "smoke", "--study", "act2", "--root", str(root), *SMOKE_ACT1_SEEDS, env=ENV)
    cfg = load_profile("smoke", [SMOKE_ACT1_SEEDS[1]])
    t = pd.read_csv(root / "report" / "tables" / "act2_control.csv")
    assert list(t.columns) == ["env", "schedule", "A-ZOH", "F-blind", "F", "delta", "half_width", "n", "reference"]
    assert len(t) == 3 * 2 + 2                                       # env x schedule + pooled per schedule
    n = t.set_index(["env", "schedule"])["n"].to_dict()
    assert n[("Ant-v4", "periodic")] == 2 and n[("Walker2d-v4", "jitter50")] == 1 and n[("pooled", "jitter50")] == 4
    assert t[t.env != "pooled"]["reference"].notna().all() and t[t.env == "pooled"]["reference"].isna().all()
    for name in ("act2_control.md", "act2_control.tex"):
        assert (root / "report" / "tables" / name).exists()
    assert "Act 2 — closed-loop CEM control" in (root / "report" / "report.md").read_text()
    assert_no_null_holds(root, "Act 2")   # at smoke budgets no Act 2 null holds

    # the table recomputed by hand from the committed Parquet rows
    layout = Layout(root)
    df = read_results(layout, study="act2", stage="control")
    ret = df[df.metric == "return"]
    assert (ret.groupby("key").size() == cfg.act2.episodes).all()
    ant = ret[(ret.env == "Ant-v4") & (ret.schedule == "periodic")]
    per_seed = ant.groupby(["rung", "eval_seed"])["value"].mean()
    row = t[(t.env == "Ant-v4") & (t.schedule == "periodic")].iloc[0]
    assert np.isclose(row["F"], per_seed["F"].mean()) and np.isclose(row["A-ZOH"], per_seed["A-ZOH"].mean())
    assert np.isclose(row["delta"], (per_seed["F"] - per_seed["F-blind"]).mean())
    ref = read_results(layout, study="act2", stage="reference_control")
    ref_ant = ref[(ref.env == "Ant-v4") & (ref.metric == "return")]["value"].mean()   # one reference seed in smoke
    assert np.isclose(row["reference"], ref_ant)

    # MLflow: one FINISHED run per job, none in Default
    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    runs = {}
    for e in client.search_experiments():
        for r in client.search_runs([e.experiment_id], max_results=5000):
            assert e.name != "Default"
            runs.setdefault(r.data.tags["asyncwm.key"], []).append(r.info.status)
    jobs = plan(cfg, "act2")
    assert all(runs[j.key] == ["FINISHED"] for j in jobs)

    # a control job killed after its first episode resumes there and gives the committed rows
    job = next(j for j in jobs if j.stage == "control" and j.cell["env"] == "Walker2d-v4")
    log = layout.artifacts_dir("control", job.key) / "episodes.json"
    episodes = json.loads(log.read_text())
    assert [e["episode"] for e in episodes] == list(range(cfg.act2.episodes))
    log.write_text(json.dumps(episodes[:1]))
    curves = []
    out = STAGES["control"](job, layout, StageContext(log_metric=lambda *a: curves.append(a)))
    assert out.metrics["resumed_from_episode"] == 1 and [c[2] for c in curves] == [1, 1]
    committed = df[df.key == job.key].sort_values(["metric"], kind="stable")[["metric", "value"]]
    again = pd.DataFrame(out.rows).sort_values(["metric"], kind="stable")[["metric", "value"]]
    assert committed["value"].tolist() == again["value"].tolist()
    log.unlink()                                   # from scratch: the same numbers (determinism)
    fresh = pd.DataFrame(STAGES["control"](job, layout, StageContext(log_metric=lambda *a: None)).rows)
    assert fresh["value"].tolist() == pd.DataFrame(out.rows)["value"].tolist()
