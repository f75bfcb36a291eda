"""The latched-actuator system of Act 3.

v_{t+1} = alpha v_t + u_{t+1},  p_{t+1} = p_t + dt v_{t+1}.
reveal: u_{t+1} = a_t (the command of the transition t -> t+1, the paper's a_{t+1}).
causal: u_{t+1} = a_t if the gating channel v[0] refreshes at t+1, else u_t.
Channels: u (fast), v (slow), p (slow); state vector [u (m), v (m), p (m)].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jobs.names import ACT3_WORLDS, check
from jobs.seeds import TOY_DYNAMICS, act3_schedule, rng
from jobs.sensing.dataset import Dataset
from jobs.sensing.schedules import TIER_PERIODS, refresh_mask


@dataclass(frozen=True)
class LatchedConfig:
    m: int                # state dimension of u, v and p
    alpha: float          # velocity decay (not the ttr rho)
    dt: float             # time step of the position update
    n_steps: int          # transitions per episode; the probe needs steps 5..86

    def __post_init__(self) -> None:
        if self.m < 1:
            raise ValueError(f"toy.m must be >= 1, got {self.m}")
        if self.n_steps < 87:
            raise ValueError(f"toy.steps must be >= 87 (the probe uses steps 5..86), got {self.n_steps}")


def check_world(world: str) -> str:
    return check("world", world, ACT3_WORLDS)


def tiers(cfg: LatchedConfig) -> tuple[str, ...]:
    return ("fast",) * cfg.m + ("slow",) * (2 * cfg.m)


def periods(cfg: LatchedConfig) -> np.ndarray:
    return np.asarray([TIER_PERIODS[t] for t in tiers(cfg)], dtype=np.int64)


def gate_channel(cfg: LatchedConfig) -> int:
    """Index of v[0], the channel whose refresh latches the command."""
    return cfg.m


def velocity_channels(cfg: LatchedConfig) -> slice:
    return slice(cfg.m, 2 * cfg.m)


def simulate(world: str, cfg: LatchedConfig, actions: np.ndarray, gate_refresh: np.ndarray,
             v0: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """One episode. actions (T, m), gate_refresh (>= T+1,) bool -> states (T+1, 3m) float64."""
    check_world(world)
    T, m = actions.shape
    s = np.zeros((T + 1, 3 * m))
    u, v, p = np.zeros(m), np.asarray(v0, float).copy(), np.asarray(p0, float).copy()
    s[0] = np.concatenate([u, v, p])
    for t in range(T):
        if world == "reveal" or gate_refresh[t + 1]:
            u = actions[t]
        v = cfg.alpha * v + u
        p = p + cfg.dt * v
        s[t + 1] = np.concatenate([u, v, p])
    return s


def toy_dataset(world: str, schedule: str, seed: int, n_episodes: int, cfg: LatchedConfig) -> Dataset:
    """Dataset of one (world, schedule, seed): commands i.i.d. U[-1, 1]^m, v0, p0 ~ N(0, 1), u0 = 0."""
    check_world(world)
    if n_episodes < 3:
        raise ValueError(f"toy.episodes must be >= 3, got {n_episodes}")
    per = periods(cfg)
    entropy = act3_schedule(seed, world, schedule)
    refresh = refresh_mask(schedule, per, cfg.n_steps, entropy, n_episodes)
    draws = rng(*entropy, TOY_DYNAMICS)
    states = np.zeros((n_episodes, cfg.n_steps + 1, 3 * cfg.m), np.float32)
    actions = draws.uniform(-1.0, 1.0, size=(n_episodes, cfg.n_steps, cfg.m)).astype(np.float32)
    init = draws.standard_normal(size=(n_episodes, 2, cfg.m))
    gate = gate_channel(cfg)
    for e in range(n_episodes):
        states[e] = simulate(world, cfg, actions[e].astype(np.float64), refresh[e, :, gate], init[e, 0], init[e, 1])
    lengths = np.full(n_episodes, cfg.n_steps, dtype=np.int64)
    meta = {"system": "latched", "world": world, "schedule": schedule, "seed": int(seed),
            "schedule_entropy": entropy, "m": cfg.m, "alpha": cfg.alpha, "dt": cfg.dt}
    return Dataset(states, actions, lengths, per, tiers(cfg), refresh, meta)
