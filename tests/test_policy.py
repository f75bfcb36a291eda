"""SAC policy training (jobs.policy): chunked checkpoints, exact resume, pickle-free actor export."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file as load_arrays
from safetensors.torch import load_file

import jobs.sac_checkpoint as sac_checkpoint
from jobs.policy import PolicyOutcome, load_policy, load_resume_point, train_policy

ENV = "Walker2d-v4"  # an untrained walker falls within tens of steps: short episodes, fast evals
TINY = {"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 32}
ARGS = dict(total_steps=400, seed=0, checkpoint_every=200, eval_every=200, eval_episodes=2, sac_kwargs=TINY)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> tuple[Path, PolicyOutcome, list]:
    workdir = tmp_path_factory.mktemp("a")
    logs: list = []
    torch.set_num_threads(1)
    out = train_policy(ENV, workdir=workdir, log=lambda *x: logs.append(x), **ARGS)
    return workdir, out, logs


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> Path:
    """A workdir whose run was stopped at its first checkpoint (step 200 of 400)."""
    workdir = tmp_path_factory.mktemp("b")
    torch.set_num_threads(1)
    first = train_policy(ENV, workdir=workdir, should_stop=lambda step: True, **ARGS)
    assert not first.complete and first.timesteps == 200 and not (workdir / "policy.json").exists()
    return workdir


def copy_of(workdir: Path, tmp_path: Path) -> Path:
    shutil.copytree(workdir, tmp_path / "w")
    return tmp_path / "w"


def resume_state(workdir: Path) -> tuple[dict, dict, dict, dict]:
    """Everything the resume point holds: tensors, buffer arrays, state.json, progress.json."""
    progress = json.loads((workdir / "ckpt" / "progress.json").read_text())
    d = workdir / "ckpt" / progress["state"]
    return (load_file(str(d / "model.safetensors")), load_arrays(str(d / "replay_buffer.safetensors")),
            json.loads((d / "state.json").read_text()), progress)


def assert_same_training_state(a: Path, b: Path) -> None:
    """Networks, optimizer states, entropy coefficient, replay buffer and counters are bit-identical."""
    (ta, na, sa, pa), (tb, nb, sb, pb) = resume_state(a), resume_state(b)
    assert ta.keys() == tb.keys() and [k for k in ta if not torch.equal(ta[k], tb[k])] == []
    assert na.keys() == nb.keys() and [k for k in na if not np.array_equal(na[k], nb[k])] == []
    assert sa == sb and pa["curve"] == pb["curve"] and pa["timesteps"] == pb["timesteps"]
    pol_a, pol_b = load_file(str(a / "policy.safetensors")), load_file(str(b / "policy.safetensors"))
    assert pol_a.keys() == pol_b.keys() and all(torch.equal(pol_a[k], pol_b[k]) for k in pol_a)


def test_trains_logs_and_exports(uninterrupted):
    workdir, out, logs = uninterrupted
    assert out.timesteps == 400 and out.complete and out.wall_s > 0
    assert [s for s, _ in out.curve] == [200, 400] and out.final_eval_return == out.curve[-1][1]
    assert [(s, v) for name, v, s in logs if name == "eval_return"] == out.curve
    train_steps = [s for name, _, s in logs if name == "train_return"]
    assert train_steps and train_steps == sorted(train_steps)
    assert json.loads((workdir / "ckpt" / "progress.json").read_text())["timesteps"] == 400
    meta = json.loads((workdir / "policy.json").read_text())
    expected = {"env": ENV, "obs_dim": 17, "act_dim": 6, "net_arch": [32, 32], "timesteps": 400}
    assert {k: meta[k] for k in expected} == expected
    assert not list(workdir.rglob("*.tmp"))


def test_checkpoint_is_json_and_safetensors_only(uninterrupted):
    workdir, _, _ = uninterrupted
    ckpt = workdir / "ckpt"
    files = sorted(str(p.relative_to(ckpt)) for p in ckpt.rglob("*") if p.is_file())
    assert files == ["progress.json", "step-400/model.safetensors", "step-400/replay_buffer.safetensors",
                     "step-400/state.json"]                     # the step-200 folder was superseded
    tensors, arrays, state, progress = resume_state(workdir)
    assert progress["state"] == "step-400" and state["num_timesteps"] == 400
    assert {"policy.actor.mu.weight", "policy.critic.qf0.0.weight", "policy.critic_target.qf1.0.weight",
            "log_ent_coef"} <= tensors.keys()
    assert set(state["optimizers"]) == {"actor_optimizer", "critic_optimizer", "ent_coef_optimizer"}
    assert arrays["observations"].shape == (400, 1, 17) and arrays["actions"].shape == (400, 1, 6)
    assert state["buffer"] == {"pos": 0, "full": True} and state["counters"]["_n_updates"] == 400 - 40


def test_resume_continues_from_checkpoint_and_matches_uninterrupted(uninterrupted, stopped, tmp_path):
    ref_dir, ref, _ = uninterrupted
    workdir = copy_of(stopped, tmp_path)
    assert json.loads((workdir / "ckpt" / "progress.json").read_text())["timesteps"] == 200
    logs: list = []
    second = train_policy(ENV, workdir=workdir, log=lambda *x: logs.append(x), **ARGS)
    assert second.timesteps == 400 and second.complete
    assert min(s for _, _, s in logs) > 200                      # nothing before the saved step re-ran
    assert [(s, v) for name, v, s in logs if name == "eval_return"] == [ref.curve[1]]
    assert second.curve == ref.curve                              # curve restored from progress.json
    assert_same_training_state(ref_dir, workdir)                  # bit-identical to the uninterrupted run
    again = train_policy(ENV, workdir=workdir, **ARGS)            # done: idempotent, trains nothing
    assert again.timesteps == 400 and again.curve == ref.curve


STOP_EVERY = {  # (env, total_steps, eval_every, sac_kwargs, the buffer's pos/full at the end)
    # the buffer wraps (400 into 150); 2 env steps then 2 updates; learned entropy coefficient from 0.5
    "wrapping_buffer": ("HalfCheetah-v4", 400, 400, {"policy_kwargs": {"net_arch": [16]}, "batch_size": 16,
                                                     "buffer_size": 150, "learning_starts": 30, "train_freq": 2,
                                                     "gradient_steps": 2, "ent_coef": "auto_0.5"},
                        {"pos": 100, "full": True}),
    # a fixed entropy coefficient (no log_ent_coef, no third optimizer); target update every 2nd step
    "fixed_ent_coef": ("Walker2d-v4", 300, 150, {"policy_kwargs": {"net_arch": [16]}, "batch_size": 16,
                                                 "learning_starts": 20, "ent_coef": 0.1, "target_update_interval": 2,
                                                 "learning_rate": 1e-3},
                       {"pos": 0, "full": True}),
}


@pytest.mark.parametrize("case", STOP_EVERY)
def test_resume_at_every_checkpoint_is_exact(tmp_path, case):
    """Stopped at each checkpoint (every 100 steps) and resumed: the same state as one run."""
    env, total, eval_every, sac_kwargs, buffer = STOP_EVERY[case]
    args = dict(total_steps=total, seed=3, checkpoint_every=100, eval_every=eval_every, eval_episodes=1,
                sac_kwargs=sac_kwargs)
    train_policy(env, workdir=tmp_path / "a", **args)
    stops: list[int] = []
    calls = 0
    while not train_policy(env, workdir=tmp_path / "b", should_stop=lambda s: not stops.append(s), **args).complete:
        calls += 1
    assert stops == list(range(100, total, 100)) and calls == len(stops)
    state = resume_state(tmp_path / "a")[2]
    assert state["buffer"] == buffer and ("ent_coef_optimizer" in state["optimizers"]) == (case != "fixed_ent_coef")
    assert_same_training_state(tmp_path / "a", tmp_path / "b")


def test_crash_before_the_commit_resumes_from_the_previous_checkpoint(uninterrupted, stopped, tmp_path, monkeypatch):
    """Killed after writing step-400/ but before progress.json names it: the step-200 point is intact."""
    ref_dir, ref, _ = uninterrupted
    workdir = copy_of(stopped, tmp_path)
    write_json = sac_checkpoint.atomic_write_json

    def crash(path: Path, obj: dict, indent: int | None = None) -> None:
        if path.name == "progress.json" and obj["timesteps"] == 400:
            raise KeyboardInterrupt("killed")
        write_json(path, obj, indent=indent)

    monkeypatch.setattr(sac_checkpoint, "atomic_write_json", crash)
    with pytest.raises(KeyboardInterrupt):
        train_policy(ENV, workdir=workdir, **ARGS)
    monkeypatch.setattr(sac_checkpoint, "atomic_write_json", write_json)
    assert (workdir / "ckpt" / "step-400" / "state.json").exists()
    assert json.loads((workdir / "ckpt" / "progress.json").read_text())["state"] == "step-200"
    logs: list = []
    out = train_policy(ENV, workdir=workdir, log=lambda *x: logs.append(x), **ARGS)
    assert out.complete and out.curve == ref.curve and min(s for _, _, s in logs) > 200
    assert_same_training_state(ref_dir, workdir)
    assert sorted(p.name for p in (workdir / "ckpt").iterdir()) == ["progress.json", "step-400"]


def tear_buffer_from_another_step(ckpt: Path, other: Path) -> None:
    shutil.copy(other / "ckpt" / "step-400" / "replay_buffer.safetensors", ckpt / "step-200")


def tear_model_from_another_step(ckpt: Path, other: Path) -> None:
    shutil.copy(other / "ckpt" / "step-400" / "model.safetensors", ckpt / "step-200")


def tear_state_from_another_step(ckpt: Path, other: Path) -> None:
    shutil.copy(other / "ckpt" / "step-400" / "state.json", ckpt / "step-200")


def tear_missing_folder(ckpt: Path, other: Path) -> None:
    shutil.rmtree(ckpt / "step-200")


def tear_missing_file(ckpt: Path, other: Path) -> None:
    (ckpt / "step-200" / "replay_buffer.safetensors").unlink()


def tear_progress_ahead(ckpt: Path, other: Path) -> None:
    progress = json.loads((ckpt / "progress.json").read_text())
    (ckpt / "progress.json").write_text(json.dumps({**progress, "timesteps": 400}))


def tear_other_settings(ckpt: Path, other: Path) -> None:
    state = json.loads((ckpt / "step-200" / "state.json").read_text())
    state["settings"]["sac_kwargs"]["batch_size"] = 64
    (ckpt / "step-200" / "state.json").write_text(json.dumps(state))


TEARS = [tear_buffer_from_another_step, tear_model_from_another_step, tear_state_from_another_step,
         tear_missing_folder, tear_missing_file, tear_progress_ahead, tear_other_settings]


@pytest.mark.parametrize("tear", TEARS, ids=[t.__name__.removeprefix("tear_") for t in TEARS])
def test_torn_checkpoint_is_not_loaded(uninterrupted, stopped, tmp_path, tear):
    workdir = copy_of(stopped, tmp_path)
    ckpt = workdir / "ckpt"
    assert load_resume_point(ckpt, ENV, 0, 400, TINY) is not None
    tear(ckpt, uninterrupted[0])
    assert load_resume_point(ckpt, ENV, 0, 400, TINY) is None


def test_torn_checkpoint_starts_over(uninterrupted, stopped, tmp_path):
    ref_dir, ref, _ = uninterrupted
    workdir = copy_of(stopped, tmp_path)
    tear_buffer_from_another_step(workdir / "ckpt", ref_dir)
    logs: list = []
    out = train_policy(ENV, workdir=workdir, log=lambda *x: logs.append(x), **ARGS)
    assert out.complete and [(s, v) for name, v, s in logs if name == "eval_return"] == ref.curve  # from step 0
    assert_same_training_state(ref_dir, workdir)


def test_rebuilt_actor_matches_sb3_predict(uninterrupted):
    workdir, _, _ = uninterrupted
    model, progress = load_resume_point(workdir / "ckpt", ENV, 0, 400, TINY)  # our own resume point
    assert progress["timesteps"] == model.num_timesteps == 400
    policy = load_policy(workdir)
    obs = np.random.default_rng(0).standard_normal((64, 17)).astype(np.float32)
    np.testing.assert_allclose(policy(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    a1 = policy.sample(obs, np.random.default_rng(1))
    a2 = policy.sample(obs, np.random.default_rng(1))
    np.testing.assert_array_equal(a1, a2)
    assert np.abs(a1 - policy(obs)).max() > 1e-3 and np.abs(a1).max() <= 1.0


def test_bad_input_fails_naming_the_field(tmp_path):
    with pytest.raises(ValueError, match="allowed: Ant-v4"):
        train_policy("Hopper-v4", workdir=tmp_path, **ARGS)
    with pytest.raises(ValueError, match="policy.total_steps"):
        train_policy(ENV, workdir=tmp_path, **{**ARGS, "total_steps": 0})
