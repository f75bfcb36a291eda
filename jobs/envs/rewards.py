"""Each MuJoCo env's own reward and termination from observations, batched in torch.

`reward_terminated(env, state, action, next_state)` takes observation vectors before and after a
transition, `(..., obs)`, and the applied action `(..., act)`, and returns the reward and the
termination flag, both `(...)`. The weights and ranges are gymnasium 1.4's `*_v4.py` defaults:

- `HalfCheetah-v4`: forward_reward_weight 1.0 x x-velocity - ctrl_cost_weight 0.1 x ||a||^2;
  never terminates.
- `Ant-v4`: x-velocity + healthy_reward 1.0 - ctrl_cost_weight 0.5 x ||a||^2; healthy iff every
  state entry is finite and root z in [0.2, 1.0] (inclusive, `healthy_z_range`); terminates when
  unhealthy. The contact cost (weight 5e-4) is charged only with `use_contact_forces=True`, whose
  default in v4 is False (the 27-dim observation has no contact forces), so it is absent here as
  it is from the env's reward.
- `Walker2d-v4`: forward_reward_weight 1.0 x x-velocity + healthy_reward 1.0 - ctrl_cost_weight
  1e-3 x ||a||^2; healthy iff 0.8 < z < 2.0 and -1 < angle < 1 (strict), terminates when unhealthy.

With `terminate_when_unhealthy=True` (the default) gymnasium pays the healthy reward on every
step, including the one that terminates; that is reproduced (`healthy_always_paid`).

The one approximation: gymnasium's forward velocity is a finite difference of the root x
position, `(x_after - x_before) / dt` (Ant: of the torso centre of mass), and x is not in the
observation (`exclude_current_positions_from_observation=True`). We use the root x-velocity
channel instead, qvel[0]: obs[8] for HalfCheetah and Walker2d (Walker2d's observation clips qvel
to [-10, 10]), obs[13] for Ant. MuJoCo's semi-implicit Euler makes the finite difference exactly
the mean of the per-substep velocities over the frame_skip substeps, so any reading of the
velocity at the step's ends misses the change within the step. `velocity="mean"` (default)
averages the before and after readings (trapezoid rule over the step); `velocity="next"` reads
the next state's channel alone (the instantaneous velocity at the end of the step). On 300
random-action transitions per env (`tests/test_rewards.py`) the mean absolute reward error is,
mean / next: HalfCheetah 0.15 / 0.21, Ant 0.065 / 0.19, Walker2d 0.008 / 0.10 (reward std
0.59, 1.08, 0.52), so "mean" is the default. Every other term is exact (the test swaps in the
env's own finite-difference velocity and matches to 1e-9), and termination agrees on every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from jobs.envs.mujoco import check_env
from jobs.names import VELOCITY_MODES, check


@dataclass(frozen=True)
class RewardSpec:
    """Reward weights and health ranges of one env (gymnasium 1.4 v4 defaults)."""

    velocity_index: int                      # obs channel holding the root x-velocity qvel[0]
    forward_weight: float = 1.0
    ctrl_weight: float = 0.1
    healthy_reward: float = 0.0              # 0: the env has no health terms
    z_index: int | None = None               # obs channel of the root height
    z_range: tuple[float, float] | None = None
    angle_index: int | None = None           # obs channel of the root pitch angle
    angle_range: tuple[float, float] | None = None
    inclusive: bool = False                  # Ant's `min_z <= z <= max_z`; Walker2d uses strict <
    finite_check: bool = False               # Ant also requires a finite state vector


SPECS: dict[str, RewardSpec] = {
    "HalfCheetah-v4": RewardSpec(velocity_index=8, forward_weight=1.0, ctrl_weight=0.1),
    "Ant-v4": RewardSpec(velocity_index=13, forward_weight=1.0, ctrl_weight=0.5, healthy_reward=1.0,
                         z_index=0, z_range=(0.2, 1.0), inclusive=True, finite_check=True),
    "Walker2d-v4": RewardSpec(velocity_index=8, forward_weight=1.0, ctrl_weight=1e-3, healthy_reward=1.0,
                              z_index=0, z_range=(0.8, 2.0), angle_index=1, angle_range=(-1.0, 1.0)),
}


def _in_range(x: torch.Tensor, lo: float, hi: float, inclusive: bool) -> torch.Tensor:
    return (x >= lo) & (x <= hi) if inclusive else (x > lo) & (x < hi)


def healthy(env: str, state: torch.Tensor) -> torch.Tensor:
    """(..., obs) -> bool (...): gymnasium's `is_healthy` of that state (always True for HalfCheetah)."""
    spec = SPECS[check_env(env)]
    ok = torch.ones(state.shape[:-1], dtype=torch.bool, device=state.device)
    if spec.z_range is not None:
        ok = ok & _in_range(state[..., spec.z_index], *spec.z_range, spec.inclusive)
    if spec.angle_range is not None:
        ok = ok & _in_range(state[..., spec.angle_index], *spec.angle_range, spec.inclusive)
    if spec.finite_check:
        ok = ok & torch.isfinite(state).all(dim=-1)
    return ok


def reward_terminated(env: str, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor,
                      velocity: str = "mean", healthy_always_paid: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Reward (...) and terminated (...) bool of transitions state (..., obs) --action (..., act)--> next_state.

    `healthy_always_paid=False` reproduces `terminate_when_unhealthy=False` (healthy reward only
    while healthy, never terminated).
    """
    spec = SPECS[check_env(env)]
    check("velocity mode", velocity, VELOCITY_MODES)
    v = next_state[..., spec.velocity_index]
    if velocity == "mean":
        v = 0.5 * (v + state[..., spec.velocity_index])
    r = spec.forward_weight * v - spec.ctrl_weight * action.square().sum(dim=-1)
    ok = healthy(env, next_state)
    if spec.healthy_reward:
        paid = torch.ones_like(v) if healthy_always_paid else ok.to(v.dtype)
        r = r + spec.healthy_reward * paid
    terminated = ~ok if healthy_always_paid else torch.zeros_like(ok)
    return r, terminated


def reward(env: str, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor,
           velocity: str = "mean") -> torch.Tensor:
    """The reward alone, (...)."""
    return reward_terminated(env, state, action, next_state, velocity)[0]


def trajectory_return(env: str, states: torch.Tensor, actions: torch.Tensor, velocity: str = "mean") -> torch.Tensor:
    """Sum of rewards of an imagined trajectory, stopping at the first termination.

    states (H+1, ..., obs) time-major, actions (H, ..., act) -> returns (...). The step that
    terminates is still paid (as in gymnasium); later steps are not. Non-finite predicted states
    count as terminal (their reward is taken as 0).
    """
    r, term = reward_terminated(env, states[:-1], actions, states[1:], velocity)  # (H, ...)
    r = torch.nan_to_num(r, nan=0.0, posinf=0.0, neginf=0.0)
    # alive before step k: no termination at any earlier step
    done_before = torch.cumsum(term.to(torch.int32), dim=0) - term.to(torch.int32)
    return (r * (done_before == 0).to(r.dtype)).sum(dim=0)
