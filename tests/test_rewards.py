"""Reward and termination from observations (jobs.envs.rewards) against the real MuJoCo envs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from jobs.envs.mujoco import ENVS, make_env
from jobs.envs.rewards import SPECS, healthy, reward_terminated, trajectory_return

STEPS = 300
# Mean absolute reward error on 300 random-action transitions (measured: HalfCheetah 0.147 / 0.215,
# Ant 0.065 / 0.186, Walker2d 0.008 / 0.105 for "mean" / "next"; reward std 0.59 / 1.08 / 0.52).
# The gap is the finite-difference x-velocity of gymnasium vs the velocity channel read at the
# step's ends; the bounds leave ~30% headroom.
MAE_BOUND = {"mean": {"HalfCheetah-v4": 0.2, "Ant-v4": 0.09, "Walker2d-v4": 0.012},
             "next": {"HalfCheetah-v4": 0.28, "Ant-v4": 0.25, "Walker2d-v4": 0.14}}


def record(name: str) -> dict:
    """STEPS random-action transitions (resetting on termination) with the env's own reward."""
    env = make_env(name, 0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    rows = {k: [] for k in ("s", "a", "s2", "r", "term", "xvel")}
    for _ in range(STEPS):
        a = rng.uniform(-1, 1, env.action_space.shape)
        nxt, r, term, trunc, info = env.step(a)
        for k, v in zip(rows, (obs, a, nxt, r, term, info["x_velocity"]), strict=True):
            rows[k].append(v)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    env.close()
    return {k: torch.as_tensor(np.asarray(v)) for k, v in rows.items()}


@pytest.fixture(scope="module")
def transitions() -> dict:
    return {name: record(name) for name in ENVS}


@pytest.mark.parametrize("name", ENVS)
def test_exact_with_the_envs_finite_difference_velocity(transitions, name):
    """Swap the env's own x-velocity into the velocity channel: every other term must be exact."""
    d = transitions[name]
    s2 = d["s2"].clone()
    s2[:, SPECS[name].velocity_index] = d["xvel"]
    r, term = reward_terminated(name, d["s"], d["a"], s2, velocity="next")
    assert torch.allclose(r, d["r"], atol=1e-9, rtol=0)
    assert torch.equal(term, d["term"])


@pytest.mark.parametrize("name", ENVS)
@pytest.mark.parametrize("velocity", ["mean", "next"])
def test_reward_error_bound_and_termination_agreement(transitions, name, velocity):
    d = transitions[name]
    r, term = reward_terminated(name, d["s"], d["a"], d["s2"], velocity=velocity)
    mae = float((r - d["r"]).abs().mean())
    assert mae < MAE_BOUND[velocity][name], f"{name} {velocity}: mean abs error {mae:.4f}"
    assert torch.equal(term, d["term"])
    if name != "HalfCheetah-v4":
        assert d["term"].any(), "random actions should make the recording include terminations"


def test_health_ranges_hand_worked():
    w = torch.tensor([[0.8, 0.0], [0.81, 0.0], [1.99, -0.99], [2.0, 0.0], [1.0, 1.0], [1.0, -1.01]])
    walker = torch.zeros(6, 17)
    walker[:, :2] = w
    assert healthy("Walker2d-v4", walker).tolist() == [False, True, True, False, False, False]  # strict
    ant = torch.zeros(5, 27)
    ant[:, 0] = torch.tensor([0.2, 1.0, 0.19, 1.01, 0.5])
    ant[4, 20] = float("nan")
    assert healthy("Ant-v4", ant).tolist() == [True, True, False, False, False]  # inclusive, finite


def test_ant_has_no_contact_cost_by_default():
    env = make_env("Ant-v4", 0)
    assert env.observation_space.shape == (27,) and not env.unwrapped._use_contact_forces
    env.close()


def test_trajectory_return_stops_after_termination():
    # Walker2d: z = obs[0]; steps 0, 1 healthy, step 2 falls (paid, healthy reward included), 3 not paid
    H = 4
    states = torch.zeros(H + 1, 2, 17)
    states[..., 0] = 1.2
    states[3, 0, 0] = 0.5  # candidate 0 terminates on its third transition
    states[..., 8] = 1.0   # velocity 1 everywhere
    actions = torch.zeros(H, 2, 6)
    ret = trajectory_return("Walker2d-v4", states, actions)
    assert ret.tolist() == pytest.approx([3 * 2.0, 4 * 2.0])
    states[2, 1, 8] = float("nan")
    assert torch.isfinite(trajectory_return("Walker2d-v4", states, actions)).all()
