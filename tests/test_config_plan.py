"""Profiles, --set validation and the Act 3 grid."""

import json
import re
import subprocess
import sys

import pytest
import yaml

from orchestrator.config import ConfigError, load_profile
from orchestrator.grid import plan
from workers.job import job_key


def test_paper_act3_plan_is_full_crossing():
    jobs = plan(load_profile("paper"), "act3")
    by = {}
    for j in jobs:
        by.setdefault(j.stage, []).append(j)
    assert {k: len(v) for k, v in by.items()} == {"toy_data": 12, "train": 36, "probe": 36}
    cells = {(j.cell["rung"], j.cell["world"], j.cell["schedule"], j.cell["seed"]) for j in by["train"]}
    assert len(cells) == 36
    keys = {j.key for j in jobs}
    assert len(keys) == 84
    data_keys = {j.key for j in by["toy_data"]}
    assert all(j.deps["data"].key in data_keys for j in by["train"])
    train_keys = {j.key: j for j in by["train"]}
    for p in by["probe"]:
        assert train_keys[p.deps["model"].key].cell == p.cell


def test_latched_control_is_in_act1_only():
    """Act 1's positive control: 3 collections (one per seed, the latch of that seed's jitter50 realisation)
    from HalfCheetah's own policy job, and per rung train -> evaluate on them; neither fine-tuning nor
    control builds on it; `act1.latched=null` removes exactly these 21 jobs."""
    cfg = load_profile("paper")
    act1 = plan(cfg, "act1")
    latched = [j for j in act1 if j.cell.get("world") == "latched"]
    by = {}
    for j in latched:
        by.setdefault(j.stage, []).append(j)
    assert {k: len(v) for k, v in by.items()} == {"collect": 3, "train": 9, "evaluate": 9}
    policy = next(j for j in act1 if j.stage == "train_policy" and j.cell["env"] == "HalfCheetah-v4")
    assert {j.deps["policy"].key for j in by["collect"]} == {policy.key}
    assert {(j.cell["seed"], j.cell["schedule"]) for j in by["collect"]} == {(0, "jitter50"), (1, "jitter50"),
                                                                           (2, "jitter50")}
    assert all(j.spec["latch"] == {"gate_channel": 8} for j in by["collect"])
    assert all(j.deps["data"].key in {c.key for c in by["collect"]} and j.cell["schedule"] == "jitter50"
               for j in by["train"] + by["evaluate"])
    assert len({(j.cell["rung"], j.cell["seed"]) for j in by["train"]}) == 9
    assert len(plan(cfg, "all")) == 549 + 21
    assert not [j for s in ("act2", "finetune") for j in plan(cfg, s) if j.cell.get("world")]
    off = plan(load_profile("paper", ["act1.latched=null"]), "all")
    assert len(off) == 549 and {j.key for j in off} <= {j.key for j in plan(cfg, "all")}


def test_keys_are_content_addresses():
    a = plan(load_profile("smoke"), "act3")
    b = plan(load_profile("smoke"), "act3")
    assert [j.key for j in a] == [j.key for j in b]
    c = plan(load_profile("smoke", ["act3.toy.episodes=41"]), "act3")
    changed = {j.stage for j, k in zip(a, c, strict=True) if j.key != k.key}
    assert changed == {"toy_data", "train", "probe"}        # upstream change re-keys downstream
    d = plan(load_profile("smoke", ["act3.probe.pairs=3"]), "act3")
    assert {j.stage for j, k in zip(a, d, strict=True) if j.key != k.key} == {"probe"}
    assert job_key("x", {"a": 1, "b": 2}, {}) == job_key("x", {"b": 2, "a": 1}, {})


@pytest.mark.parametrize("sets,needle", [
    (["train.epochs=-1"], "train.epochs must be a positive integer"),
    (["train.nope=1"], "allowed: batch_size, epochs, grad_clip, lr, weight_decay"),
    (["rungs=[F, G]"], "allowed: A-ZOH, F-blind, F"),
    (["act3.schedules=[jitter30]"], "allowed: periodic, jitter50"),
    (["act3.worlds=[dream]"], "allowed: reveal, causal"),
    (["act3.toy.episodes=0"], "act3.toy.episodes"),
    (["train.lr=-0.1"], "train.lr must be a positive number"),
    (["act2.context_mode=cached"], "allowed: sliding, growing, recompute"),
    (["act2.eval_seeds.Ant-v4=0"], "act2.eval_seeds.Ant-v4 must be a positive integer"),
    (["act2.cem.elites=300"], "must be <= act2.cem.candidates"),
    (["act2.schedules=[jitter30]"], "allowed: periodic, jitter10, jitter50"),
    (["act2.envs=[Hopper-v4]"], "act2.envs: unknown value 'Hopper-v4'"),
    (["act3.worlds=[latched]"], "allowed: reveal, causal"),
    (["act1.latched.gate_channel=12"], "is a fast channel"),
    (["act1.latched.gate_channel=17"], "must be < 17"),
])
def test_bad_overrides_name_field_and_allowed_values(sets, needle):
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[").replace(".", r"\.")):
        load_profile("smoke", sets)


def test_cli_bad_input_exits_nonzero_before_any_job(tmp_path):
    for args in (["run", "--study", "act7"], ["run", "--profile", "huge"], ["run", "--set", "train.epochs=-3"],
                 ["run", "--set", "act3.schedules=[weekly]"], ["run", "--set", "rungs=[Z]"]):
        p = subprocess.run([sys.executable, "-m", "orchestrator.cli", *args, "--root", str(tmp_path / "r")],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, (args, p.stderr)
        assert "allowed" in p.stderr or "must be" in p.stderr
        assert not (tmp_path / "r").exists()                   # nothing started, nothing written


def test_cli_plan_json(tmp_path):
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", "plan", "--profile", "paper", "--study", "act3",
                        "--json", "--root", str(tmp_path / "r")], capture_output=True, text=True, timeout=60)
    d = json.loads(p.stdout)
    assert d["counts"] == {"act3": {"toy_data": 12, "train": 36, "probe": 36}}
    assert all(j["state"] == "pending" for j in d["jobs"])


@pytest.mark.parametrize("sets,needle", [
    (["train.lr=nan"], "train.lr must be a finite number"),
    (["train.lr=.inf"], "train.lr must be a finite number"),
    (["train.grad_clip=inf"], "train.grad_clip must be a finite number"),
    (["seeds=[&a 0, *a]"], "anchors and aliases"),
    (["act2.eval_seeds.Ant-v4=1000000000"], "act2.eval_seeds.Ant-v4 must be <= 1000"),
    (["act1.policy.steps=10000000000"], "act1.policy.steps must be <="),
    (["act2.cem.candidates=100000000"], "act2.cem.candidates must be <="),
    (["seeds=" + "[" * 2000 + "]" * 2000], "nested more than"),
    (["resources.train.num_cpus=1e-9"], "num_cpus must be 0 or >="),
    (["ray.num_cpus=1e-9"], "ray.num_cpus must be an integer"),
    (["act3.toy.alpha=abc"], "act3.toy.alpha must be a number"),
    (["act3.toy.alpha=[1]"], "act3.toy.alpha must be a number"),
    (["name=[1]"], "name must be a string"),
    (["train.epochs=true"], "train.epochs must be an integer"),
    (["train.epochs=2.5"], "train.epochs must be an integer"),
    (["seeds=[0, 0]"], "duplicates"),
    (["seeds=[]"], "seeds must be a list of at least 1 value, got []"),
    (["seeds=[{a: 1}]"], "seeds must be an integer"),
    (["act1.collect.deterministic=3"], "act1.collect.deterministic must be true or false"),
    (["train.lr=[unclosed"], "not valid YAML"),
    (["max_jobs=10"], "more than max_jobs=10 jobs"),
])
def test_hostile_values_are_refused_naming_the_field(sets, needle):
    with pytest.raises(ConfigError, match=re.escape(needle)):
        plan(load_profile("smoke", sets), "all")


def test_profile_file_is_a_delta_on_its_base(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("base: smoke\ntrain: {epochs: 3}\nact3:\n  probe: {pairs: 5}\n")
    mine, smoke = load_profile(str(f)).model_dump(), load_profile("smoke").model_dump()
    assert mine["name"] == "mine" and mine["train"]["epochs"] == 3 and mine["act3"]["probe"]["pairs"] == 5
    changed = {k for k in smoke if mine[k] != smoke[k]}
    assert changed == {"name", "train", "act3"}
    assert {k: v for k, v in mine["train"].items() if k != "epochs"} == \
        {k: v for k, v in smoke["train"].items() if k != "epochs"}
    g = tmp_path / "g.yaml"                               # a file may build on another file
    g.write_text("base: mine.yaml\nseeds: [0]\n")
    assert load_profile(str(g)).model_dump()["train"]["epochs"] == 3
    assert load_profile(str(g), ["train.epochs=4"]).train.epochs == 4   # --set applies last


@pytest.mark.parametrize("text,needle", [
    ("base: smoke\nact3:\n  toy: {episods: 50}\n", "unknown field 'act3.toy.episods'; allowed: alpha, dt, episodes"),
    ("base: smoke\ntrian: {epochs: 3}\n", "unknown field 'trian'"),
    ("base: tiny\n", "base must be one of local, paper, smoke"),
    ("train: {epochs: 3}\n", "needs `base:"),
    ("base: smoke\ntrain: {epochs: 0}\n", "train.epochs must be a positive integer"),
    ("base: smoke\nx: &a [1]\ny: *a\n", "anchors and aliases"),
    ("base: smoke\ntrain: {epochs: 2}\nact3: {}\ntrain: {lr: 0.001}\n", "key 'train' appears twice in one mapping (lines 2 and 4)"),
    ("base: smoke\ntrain: {epochs: 2, epochs: 3}\n", "key 'epochs' appears twice"),
    ("base: smoke\ntrain:\n  <<: {epochs: 2}\n", "line 3: YAML merge keys (<<) are not allowed"),
    ("- just\n- a list\n", "must be a mapping"),
])
def test_bad_profile_file_fails_naming_the_field(tmp_path, text, needle):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(needle)):
        load_profile(str(f))
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", "plan", "--profile", str(f), "--root",
                        str(tmp_path / "r")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and needle.split("'")[0] in p.stderr and "Traceback" not in p.stderr


def test_builtin_profiles_are_deltas_of_paper():
    from configs import CONFIG_DIR
    for name in ("local", "smoke"):
        assert yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())["base"] == "paper"
    local = load_profile("local")
    assert local.model.d_model == 128 and local.act1.model.d_model == 128 and local.finetune.steps_per_epoch == 40
    assert load_profile("paper").finetune.steps_per_epoch is None   # no sentinel: null = a full epoch


def test_profile_is_frozen():
    cfg = load_profile("smoke")
    with pytest.raises(Exception):    # noqa: B017  (pydantic's frozen-instance error)
        cfg.train.epochs = 5
