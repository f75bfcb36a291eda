"""SAC policy training (jobs.policy): chunked checkpoints, exact resume, pickle-free actor export."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from jobs.policy import PolicyOutcome, load_policy, train_policy

ENV = "Walker2d-v4"  # an untrained walker falls within tens of steps: short episodes, fast evals
TINY = {"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 32}
ARGS = dict(total_steps=400, seed=0, checkpoint_every=200, eval_every=200, eval_episodes=2, sac_kwargs=TINY)


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> tuple[Path, PolicyOutcome, list]:
    workdir = tmp_path_factory.mktemp("a")
    logs: list = []
    torch.set_num_threads(1)
    out = train_policy(ENV, workdir=workdir, log=lambda *x: logs.append(x), **ARGS)
    return workdir, out, logs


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


def test_resume_continues_from_checkpoint_and_matches_uninterrupted(uninterrupted, tmp_path):
    ref_dir, ref, _ = uninterrupted
    logs: list = []
    first = train_policy(ENV, workdir=tmp_path, log=lambda *x: logs.append(x), should_stop=lambda step: True, **ARGS)
    assert not first.complete and first.timesteps == 200 and not (tmp_path / "policy.json").exists()
    assert json.loads((tmp_path / "ckpt" / "progress.json").read_text())["timesteps"] == 200
    logs.clear()
    second = train_policy(ENV, workdir=tmp_path, log=lambda *x: logs.append(x), **ARGS)
    assert second.timesteps == 400 and second.complete
    assert min(s for _, _, s in logs) > 200                      # nothing before the saved step re-ran
    assert [(s, v) for name, v, s in logs if name == "eval_return"] == [ref.curve[1]]
    assert second.curve == ref.curve                              # curve restored from progress.json
    a, b = load_file(str(ref_dir / "policy.safetensors")), load_file(str(tmp_path / "policy.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)                # bit-identical to the uninterrupted run
    again = train_policy(ENV, workdir=tmp_path, **ARGS)           # done: idempotent, trains nothing
    assert again.timesteps == 400 and again.curve == ref.curve


def test_rebuilt_actor_matches_sb3_predict(uninterrupted):
    from stable_baselines3 import SAC

    workdir, _, _ = uninterrupted
    model = SAC.load(workdir / "ckpt" / "model.zip", device="cpu")  # our own checkpoint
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
