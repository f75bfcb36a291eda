"""Closed-loop control (jobs.control): real MuJoCo, tiny untrained ensembles, a tiny actor."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from jobs import control as control_mod
from jobs.control import ControlConfig, control_episode, reference_episode
from jobs.envs.mujoco import make_env, periods
from jobs.models.gpt import WorldModel, WorldModelConfig
from jobs.planning.cem import CEMConfig
from jobs.policy import ActorNet, Policy, load_policy
from jobs.seeds import CONTROL_RESET, control_schedule, seed_int
from jobs.sensing.features import hold, schedule_features
from jobs.sensing.rungs import token_dim
from jobs.sensing.schedules import episode_refresh_mask

ENV, D, A = "HalfCheetah-v4", 17, 6  # never terminates: every episode runs max_steps
TINY = ControlConfig(cem=CEMConfig(candidates=16, elites=4, iterations=2, horizon=4, beta=0.3), max_steps=20, episodes=1)


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_models(rung: str = "F") -> list:
    cfg = WorldModelConfig(in_dim=token_dim(rung, D, A), out_dim=D, d_model=16, n_layer=1, n_head=2, context=8)
    return [(WorldModel(cfg, torch.Generator().manual_seed(i)).eval(),
             {"rung": rung, "norm": {"mean": [0.0] * D, "std": [1.0] * D}, "periods": periods(ENV).tolist()})
            for i in range(3)]


def tiny_policy() -> Policy:
    torch.manual_seed(0)
    return Policy(ActorNet(D, A, [16]).requires_grad_(False), -np.ones(A, np.float32), np.ones(A, np.float32),
                  {"env": ENV})


def test_runs_with_an_actor_in_jobs_policy_export_format(tmp_path):
    """A hand-built actor written in `export_policy`'s file format and read back by `load_policy`."""
    net = tiny_policy().net
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp_path / "policy.safetensors"))
    meta = {"env": ENV, "obs_dim": D, "act_dim": A, "net_arch": [16], "activation": "ReLU",
            "action_low": [-1.0] * A, "action_high": [1.0] * A}
    (tmp_path / "policy.json").write_text(json.dumps(meta))
    policy = load_policy(tmp_path)
    cfg = replace(TINY, max_steps=5)
    assert control_episode(ENV, "F", tiny_models(), policy, "periodic", 0, 0, cfg) == \
        control_episode(ENV, "F", tiny_models(), tiny_policy(), "periodic", 0, 0, cfg)


@pytest.mark.parametrize("rung", ["F", "A-ZOH"])
def test_control_episode_runs_and_is_deterministic(rung):
    models, policy = tiny_models(rung), tiny_policy()
    a = control_episode(ENV, rung, models, policy, "jitter50", 0, 0, TINY)
    b = control_episode(ENV, rung, models, policy, "jitter50", 0, 0, TINY)
    assert a["length"] == 20 and np.isfinite(a["return"])
    assert a == b
    c = control_episode(ENV, rung, models, policy, "jitter50", 0, 1, TINY)  # another episode: another start
    assert c["return"] != a["return"]


def test_agent_sees_only_the_async_buffer_under_the_eval_seeded_schedule(monkeypatch):
    seen = []

    class Recording(control_mod.EnsembleDynamics):
        def begin(self, ctx):
            seen.append(ctx)
            return super().begin(ctx)

    monkeypatch.setattr(control_mod, "EnsembleDynamics", Recording)
    cfg = replace(TINY, max_steps=12)
    models, policy = tiny_models(), tiny_policy()
    control_episode(ENV, "F", models, policy, "jitter50", 7, 2, cfg)
    # replay the executed actions in a fresh env from the same reset seed: the true full-rate states
    env = make_env(ENV, seed_int(7, CONTROL_RESET, 2))
    states = [env.reset(seed=seed_int(7, CONTROL_RESET, 2))[0]]
    actions = np.stack([ctx.actions[-1] for ctx in seen[1:]] + [np.zeros(A)])
    for a in actions[:-1]:
        states.append(env.step(a)[0])
    states = np.asarray(states, np.float32)  # (12, D): steps 0..11
    H = cfg.cem.horizon
    mask = episode_refresh_mask("jitter50", periods(ENV), 12 + H, control_schedule(7, "jitter50"), 2)
    tau, stale, ttr = schedule_features(mask, periods(ENV), 12 + H + 1)
    held = hold(states, tau[:12])
    assert not np.array_equal(held, states)  # the slow channels really are stale
    for t, ctx in enumerate(seen):
        assert np.allclose(ctx.now_held, held[t])
        assert np.array_equal(ctx.refresh, mask[t:t + H]) and np.array_equal(ctx.ttr_ahead, ttr[t:t + H])
        lo = max(0, t - 8)
        assert np.allclose(ctx.held, held[lo:t]) and np.array_equal(ctx.stale, stale[lo:t])
        assert np.array_equal(ctx.actions, actions[lo:t])


def test_control_episodes_of_one_eval_seed():
    cfg = replace(TINY, max_steps=5)
    outs = [control_episode(ENV, "F-blind", tiny_models("F-blind"), tiny_policy(), "periodic", 3, e, cfg)
            for e in range(2)]
    assert all(o["length"] == 5 and np.isfinite(o["return"]) for o in outs)


def test_reference_episode_short_and_deterministic():
    cfg = replace(TINY, max_steps=8)
    out = reference_episode(ENV, tiny_policy(), 0, 0, cfg)
    assert out["length"] == 8 and np.isfinite(out["return"])
    assert reference_episode(ENV, tiny_policy(), 0, 0, cfg) == out


def test_bad_inputs_fail_early():
    with pytest.raises(ValueError, match="rung"):
        control_episode(ENV, "F", tiny_models("A-ZOH"), tiny_policy(), "periodic", 0, 0, TINY)
    with pytest.raises(ValueError, match="trained on"):
        control_episode("Walker2d-v4", "F", tiny_models(), tiny_policy(), "periodic", 0, 0, TINY)
    with pytest.raises(ValueError, match="context_mode"):
        ControlConfig(cem=TINY.cem, max_steps=20, episodes=1, context_mode="kv")
