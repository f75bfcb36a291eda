"""Profiles, --set validation and the Act 3 grid."""

import json
import subprocess
import sys

import pytest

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
