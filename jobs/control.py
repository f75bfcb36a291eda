"""Act 2: closed-loop CEM control with learned ensembles and with the simulator (SPEC §6).

The real env runs at full rate; the agent sees only the asynchronous buffer of its rung: held
observations (zero-order hold of the last refresh of each channel) and the rung's staleness/ttr,
under the cell's schedule realized from the evaluation seed. Every step the CEM planner
(`jobs.planning.cem`) replans over residuals around the SAC policy, warm-started from the shifted
previous plan, scoring candidates with the pessimistic ensemble (`jobs.planning.dynamics`); the
executed action is clip(pi(s_hat_t) + r_0, -1, 1) with s_hat_t the ensemble's state estimate.

Seeding (ours), all from (eval_seed, episode) alone, distinct streams:
- schedule: `episode_refresh_mask(schedule, periods, max_steps + H, [eval_seed, 3, schedule index],
  episode)`. Tag 3 because Act 1 views use tag 0 and Act 3 datasets tags 1 and 2 (1 + world).
- env reset: `SeedSequence([eval_seed, 4, episode])`, shared with `reference_control`, so the
  learned and the reference planner start from the same initial states.
- CEM noise: a torch.Generator seeded by `SeedSequence([eval_seed, 5, episode])`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from jobs.envs.mujoco import check_env, check_schedule, make_env, periods
from jobs.envs.rewards import VELOCITY_MODES
from jobs.models.gpt import WorldModel
from jobs.planning.cem import PAPER_HORIZON, CEMConfig, cem_plan
from jobs.planning.dynamics import CONTEXT_MODES, PRECISIONS, AsyncContext, EnsembleDynamics, SimulatorDynamics
from jobs.sensing.features import schedule_features
from jobs.sensing.rungs import check_rung
from jobs.sensing.schedules import SCHEDULES, episode_refresh_mask

Models = list[tuple[WorldModel, dict]]


@dataclass(frozen=True)
class ControlConfig:
    cem: CEMConfig = field(default_factory=CEMConfig)
    max_steps: int = 500  # paper: episodes of up to 500 steps
    episodes: int = 5  # paper: 5 episodes per evaluation seed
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

    @staticmethod
    def paper(env: str, **overrides) -> ControlConfig:
        """Paper settings for `env` (horizon 12 Ant/Walker2d, 25 HalfCheetah); `overrides` replace fields."""
        cfg = ControlConfig(cem=CEMConfig(horizon=PAPER_HORIZON[check_env(env)]))
        return replace(cfg, **overrides)

    def to_dict(self) -> dict:
        return asdict(self)


def _seed(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


def schedule_entropy(eval_seed: int, schedule: str) -> list[int]:
    """Schedule stream of a control episode: `[eval_seed, 3, schedule index]` (see module docstring)."""
    return [int(eval_seed), 3, SCHEDULES.index(check_schedule(schedule))]


def reset_seed(eval_seed: int, episode: int) -> int:
    return _seed(eval_seed, 4, episode)


def _generator(eval_seed: int, episode: int, device: str) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(_seed(eval_seed, 5, episode))


def _check_policy(policy, env_name: str) -> None:
    trained_on = getattr(policy, "meta", {}).get("env")
    if trained_on is not None and trained_on != env_name:
        raise ValueError(f"policy was trained on {trained_on}, not {env_name}")


def control_episode(env_name: str, rung: str, models: Models, policy, schedule: str, eval_seed: int, episode: int,
                    cfg: ControlConfig) -> dict:
    """One closed-loop episode with the learned ensemble as planner dynamics -> {return, length}."""
    check_env(env_name)
    check_rung(rung)
    check_schedule(schedule)
    _check_policy(policy, env_name)
    if any(meta["rung"] != rung for _, meta in models):
        raise ValueError(f"models are not all of rung {rung!r}: {[meta['rung'] for _, meta in models]}")
    per = periods(env_name)
    for _, meta in models:
        if "periods" in meta and list(meta["periods"]) != per.tolist():
            raise ValueError(f"model periods {meta['periods']} differ from {env_name}'s {per.tolist()}")
    H, n = cfg.cem.horizon, cfg.max_steps
    mask = episode_refresh_mask(schedule, per, n + H, schedule_entropy(eval_seed, schedule), episode)
    _, stale, ttr = schedule_features(mask, per, n + H + 1)  # (n+H+1, D): the schedule is known ahead
    dyn = EnsembleDynamics(env_name, models, policy, H, cfg.context_mode, cfg.precision, cfg.velocity, cfg.device)
    context = models[0][0].cfg.context
    seed = reset_seed(eval_seed, episode)
    env = make_env(env_name, seed, max_episode_steps=n, terminate_when_unhealthy=cfg.terminate_when_unhealthy)
    obs, _ = env.reset(seed=seed)
    gen = _generator(eval_seed, episode, cfg.device)
    D, A = len(per), env.action_space.shape[0]
    held = np.zeros((n + 1, D), np.float32)
    actions = np.zeros((n, A), np.float32)
    held[0] = obs  # every channel refreshes at t=0
    mean = torch.zeros(H, A, device=cfg.device)
    total, length = 0.0, 0
    for t in range(n):
        dyn.begin(AsyncContext.from_episode(t, held, actions, mask, stale, ttr, context, H))
        r0, mean = cem_plan(dyn, mean, cfg.cem, gen)
        a = dyn.actor.clip(dyn.base_action + r0).cpu().numpy()
        obs, reward, terminated, truncated, _ = env.step(a)
        actions[t] = a
        held[t + 1] = np.where(mask[t + 1], obs, held[t])  # zero-order hold of the refreshed channels
        total, length = total + float(reward), t + 1
        if terminated or truncated:
            break
    env.close()
    return {"return": total, "length": length}


def control(env_name: str, rung: str, models: Models, policy, schedule: str, eval_seed: int,
            cfg: ControlConfig) -> list[dict]:
    """`cfg.episodes` episodes of one evaluation seed: rows {metric "return", value, eval_seed, episode}."""
    return [{"metric": "return", "value": control_episode(env_name, rung, models, policy, schedule, eval_seed, e,
                                                          cfg)["return"],
             "eval_seed": int(eval_seed), "episode": e} for e in range(cfg.episodes)]


def reference_episode(env_name: str, policy, eval_seed: int, episode: int, cfg: ControlConfig) -> dict:
    """One episode of the same controller with the MuJoCo simulator (cloned full state) as dynamics."""
    check_env(env_name)
    _check_policy(policy, env_name)
    H, n = cfg.cem.horizon, cfg.max_steps
    seed = reset_seed(eval_seed, episode)
    env = make_env(env_name, seed, max_episode_steps=n, terminate_when_unhealthy=cfg.terminate_when_unhealthy)
    env.reset(seed=seed)
    sim = SimulatorDynamics(env_name, env, policy, cfg.sim_threads, cfg.velocity)
    gen = _generator(eval_seed, episode, "cpu")
    mean = torch.zeros(H, env.action_space.shape[0])
    total, length = 0.0, 0
    try:
        for t in range(n):
            sim.begin()
            r0, mean = cem_plan(sim, mean, cfg.cem, gen)
            a = sim.actor.clip(sim.base_action + r0).numpy()
            _, reward, terminated, truncated, _ = env.step(a)
            total, length = total + float(reward), t + 1
            if terminated or truncated:
                break
    finally:
        sim.close()
        env.close()
    return {"return": total, "length": length}


def reference_control(env_name: str, policy, eval_seed: int, cfg: ControlConfig) -> list[dict]:
    """`cfg.episodes` reference episodes of one evaluation seed, rows as in `control`."""
    return [{"metric": "return", "value": reference_episode(env_name, policy, eval_seed, e, cfg)["return"],
             "eval_seed": int(eval_seed), "episode": e} for e in range(cfg.episodes)]
