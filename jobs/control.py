"""Act 2: closed-loop CEM control with learned ensembles and with the simulator, one episode a call.

The real env runs at full rate; the agent sees only the asynchronous buffer of its rung: held
observations (zero-order hold of the last refresh of each channel) and the rung's staleness/ttr,
under the cell's schedule realized from the evaluation seed. Every step the CEM planner
(`jobs.planning.cem`) replans over residuals around the SAC policy, warm-started from the shifted
previous plan, scoring candidates with the pessimistic ensemble (`jobs.planning.ensemble`); the
executed action is clip(pi(s_hat_t) + r_0, -1, 1) with s_hat_t the ensemble's state estimate.
`reference_episode` runs the same controller on the simulator (`jobs.planning.simulator`).

Streams (`jobs.seeds`), all from (eval_seed, episode) alone: the schedule
`control_schedule(eval_seed, schedule)`, the env reset `[eval_seed, CONTROL_RESET, episode]`
(shared by both episodes, so the learned and the reference planner start from the same initial
states) and the CEM noise `[eval_seed, CONTROL_CEM, episode]`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
import torch

from jobs.envs.mujoco import check_env, make_env, periods
from jobs.models.gpt import WorldModel
from jobs.names import CONTEXT_MODES, PRECISIONS, SCHEDULES, VELOCITY_MODES, check
from jobs.planning.cem import CEMConfig, cem_plan
from jobs.planning.dynamics import AsyncContext
from jobs.planning.ensemble import EnsembleDynamics
from jobs.planning.simulator import SimulatorDynamics
from jobs.seeds import CONTROL_CEM, CONTROL_RESET, control_schedule, seed_int
from jobs.sensing.features import schedule_features
from jobs.sensing.rungs import check_rung
from jobs.sensing.schedules import episode_refresh_mask

Models = list[tuple[WorldModel, dict]]


@dataclass(frozen=True)
class ControlConfig:
    cem: CEMConfig
    max_steps: int  # steps per episode at most
    episodes: int  # episodes per evaluation seed
    context_mode: str = "sliding"  # exact 32-token sliding window; "growing" = KV-cached, shorter real context
    precision: str = "fp32"  # or "bf16" matmuls for the learned ensemble
    velocity: str = "mean"  # forward-velocity reading of the reward (jobs.envs.rewards)
    device: str = "cpu"
    sim_threads: int = 0  # mujoco.rollout thread pool of the reference planner (0: calling thread)
    terminate_when_unhealthy: bool = True

    def __post_init__(self) -> None:
        for name in ("max_steps", "episodes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ControlConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name, allowed in (("context_mode", CONTEXT_MODES), ("precision", PRECISIONS), ("velocity", VELOCITY_MODES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"ControlConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.sim_threads < 0:
            raise ValueError(f"ControlConfig.sim_threads must be >= 0, got {self.sim_threads}")


def _check_policy(policy, env_name: str) -> None:
    trained_on = getattr(policy, "meta", {}).get("env")
    if trained_on is not None and trained_on != env_name:
        raise ValueError(f"policy was trained on {trained_on}, not {env_name}")


def _cem_generator(eval_seed: int, episode: int, device: str) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed_int(eval_seed, CONTROL_CEM, episode))


def control_episode(env_name: str, rung: str, models: Models, policy, schedule: str, eval_seed: int, episode: int,
                    cfg: ControlConfig) -> dict:
    """One closed-loop episode with the learned ensemble as planner dynamics -> {return, length}."""
    check_env(env_name)
    check_rung(rung)
    check("schedule", schedule, SCHEDULES)
    _check_policy(policy, env_name)
    if any(meta["rung"] != rung for _, meta in models):
        raise ValueError(f"models are not all of rung {rung!r}: {[meta['rung'] for _, meta in models]}")
    per = periods(env_name)
    for _, meta in models:
        if "periods" in meta and list(meta["periods"]) != per.tolist():
            raise ValueError(f"model periods {meta['periods']} differ from {env_name}'s {per.tolist()}")
    H, n = cfg.cem.horizon, cfg.max_steps
    mask = episode_refresh_mask(schedule, per, n + H, control_schedule(eval_seed, schedule), episode)
    _, stale, ttr = schedule_features(mask, per, n + H + 1)  # (n+H+1, D): the schedule is known ahead
    dyn = EnsembleDynamics(env_name, models, policy, H, cfg.context_mode, cfg.precision, cfg.velocity, cfg.device)
    context = models[0][0].cfg.context
    seed = seed_int(eval_seed, CONTROL_RESET, episode)
    env = make_env(env_name, seed, max_episode_steps=n, terminate_when_unhealthy=cfg.terminate_when_unhealthy)
    obs, _ = env.reset(seed=seed)
    gen = _cem_generator(eval_seed, episode, cfg.device)
    D, A = len(per), env.action_space.shape[0]
    held = np.zeros((n + 1, D), np.float32)
    actions = np.zeros((n, A), np.float32)
    held[0] = obs  # every channel refreshes at t=0
    mean = torch.zeros(H, A, device=cfg.device)
    total, length = 0.0, 0
    for t in range(n):
        decision = dyn.begin(AsyncContext.from_episode(t, held, actions, mask, stale, ttr, context, H))
        r0, mean = cem_plan(partial(dyn.score, decision), mean, cfg.cem, gen)
        a = dyn.actor.clip(decision.base_action + r0).cpu().numpy()
        obs, reward, terminated, truncated, _ = env.step(a)
        actions[t] = a
        held[t + 1] = np.where(mask[t + 1], obs, held[t])  # zero-order hold of the refreshed channels
        total, length = total + float(reward), t + 1
        if terminated or truncated:
            break
    env.close()
    return {"return": total, "length": length}


def reference_episode(env_name: str, policy, eval_seed: int, episode: int, cfg: ControlConfig) -> dict:
    """One episode of the same controller with the MuJoCo simulator (cloned full state) as dynamics."""
    check_env(env_name)
    _check_policy(policy, env_name)
    H, n = cfg.cem.horizon, cfg.max_steps
    seed = seed_int(eval_seed, CONTROL_RESET, episode)
    env = make_env(env_name, seed, max_episode_steps=n, terminate_when_unhealthy=cfg.terminate_when_unhealthy)
    env.reset(seed=seed)
    sim = SimulatorDynamics(env_name, env, policy, cfg.sim_threads, cfg.velocity)
    gen = _cem_generator(eval_seed, episode, "cpu")
    mean = torch.zeros(H, env.action_space.shape[0])
    total, length = 0.0, 0
    try:
        for t in range(n):
            decision = sim.begin()
            r0, mean = cem_plan(partial(sim.score, decision), mean, cfg.cem, gen)
            a = sim.actor.clip(decision.base_action + r0).numpy()
            _, reward, terminated, truncated, _ = env.step(a)
            total, length = total + float(reward), t + 1
            if terminated or truncated:
                break
    finally:
        sim.close()
        env.close()
    return {"return": total, "length": length}
