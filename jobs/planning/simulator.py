"""Imagined rollouts on the real env's cloned MuJoCo state: the reference planner's dynamics.

`SimulatorDynamics.begin(env) -> SimulatorDecision`, then `score(decision, residuals (H, N, A))
-> returns (N,)`. The full physics state of the env is cloned (`mj_getState(mjSTATE_FULLPHYSICS)`)
and every candidate is stepped with `mujoco.rollout` (thread pool), one env step (frame_skip
physics steps) per imagined step, since the policy feedback makes the controls state dependent.
The first step also gets the env's solver warm start; later ones start from a zero warm start
(differences ~1e-14, measured).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from jobs.envs.mujoco import check_env, obs_from_state
from jobs.envs.rewards import trajectory_return
from jobs.planning.dynamics import TorchActor


@dataclass(frozen=True, eq=False)
class SimulatorDecision:
    """The env's state at one decision (`SimulatorDynamics.begin`)."""

    physics: np.ndarray            # (mj_stateSize,) full physics state
    warmstart: np.ndarray          # (nv,) the solver's warm start
    state_estimate: torch.Tensor   # (D,) the observation of that state (exact)
    base_action: torch.Tensor      # (A,) pi(state_estimate)


class SimulatorDynamics:
    """Oracle imagined rollouts on cloned MuJoCo state (see the module docstring)."""

    SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS

    def __init__(self, env_name: str, env, policy, nthread: int = 0, velocity: str = "mean") -> None:
        self.env_name, self.velocity = check_env(env_name), velocity
        unwrapped = env.unwrapped
        self.model, self.frame_skip = unwrapped.model, int(unwrapped.frame_skip)
        self.nq, self.nv = self.model.nq, self.model.nv
        self.pool = mj_rollout.Rollout(nthread=int(nthread))
        self.datas = [mujoco.MjData(self.model) for _ in range(max(1, int(nthread)))]
        self.actor = TorchActor(policy)
        self.env = env

    def close(self) -> None:
        self.pool.close()

    def begin(self, env=None) -> SimulatorDecision:
        """Clone the env's (default: the one given at construction) full physics state and solver warm start."""
        data = (env or self.env).unwrapped.data
        physics = np.empty(mujoco.mj_stateSize(self.model, self.SPEC))
        mujoco.mj_getState(self.model, data, physics, self.SPEC)
        obs = obs_from_state(self.env_name, data.qpos[None].copy(), data.qvel[None].copy())[0]
        state_estimate = torch.as_tensor(obs, dtype=torch.float32)
        return SimulatorDecision(physics, data.qacc_warmstart.copy(), state_estimate, self.actor(state_estimate))

    def rollout(self, decision: SimulatorDecision,
                residuals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """states (H+1, N, D), actions (H, N, A), returns (N,)."""
        H, N, _ = residuals.shape
        r = residuals.float()
        physics = np.tile(decision.physics, (N, 1))
        warm = decision.warmstart[None]
        obs = decision.state_estimate.expand(N, -1)
        states, actions = [obs], []
        for k in range(H):
            a = self.actor.clip(self.actor(obs) + r[k])                         # (N, A)
            ctrl = np.repeat(a.double().numpy()[:, None, :], self.frame_skip, axis=1)
            out, _ = self.pool.rollout(self.model, self.datas, physics, ctrl, nstep=self.frame_skip,
                                       initial_warmstart=warm)
            warm = None
            physics = out[:, -1]
            qpos, qvel = physics[:, 1:1 + self.nq], physics[:, 1 + self.nq:1 + self.nq + self.nv]
            obs = torch.as_tensor(obs_from_state(self.env_name, qpos, qvel), dtype=torch.float32)
            states.append(obs)
            actions.append(a)
        state_path, action_path = torch.stack(states), torch.stack(actions)
        return state_path, action_path, trajectory_return(self.env_name, state_path, action_path, self.velocity)

    def score(self, decision: SimulatorDecision, residuals: torch.Tensor) -> torch.Tensor:
        return self.rollout(decision, residuals)[2]
