"""Paired-world probe of the refresh-gated study.

Worlds A and B share the initial state, the command stream and every channel's schedule except
the gating channel v[0]'s next refresh after step 30: 37 in A, 44 in B (later intervals shared).
Periodic cells use phase-shifted periodic gating schedules that hit 37 (A) and 44 (B). The model
sees the 32 real steps ending at 36 and rolls out 50 steps under a protocol. Metric: peak over
the rollout of ||v_A - v_B|| of the predicted velocities; target: the same on the true
trajectories. Both in physical units; averaged over K probe pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from jobs import seeds
from jobs.device import Predictor
from jobs.envs.latched import LatchedConfig, check_world, gate_channel, periods, simulate, velocity_channels
from jobs.names import PROBE_SCHEDULES, PROTOCOLS, check
from jobs.rollout import Episodes, rollout
from jobs.sensing.dataset import Norm
from jobs.sensing.schedules import episode_refresh_mask, interval_bounds, refresh_times

PREV_REFRESH, REFRESH_A, REFRESH_B = 30, 37, 44
T0, HORIZON, CONTEXT = 36, 50, 32   # context = steps 5..36, predictions of steps 37..86


@dataclass(frozen=True)
class ProbeConfig:
    pairs: int = 8          # K probe pairs
    probe_seed: int = 12345  # fixed: every cell sees the same K pairs

    def __post_init__(self) -> None:
        if self.pairs < 1:
            raise ValueError(f"probe.pairs must be >= 1, got {self.pairs}")


def gate_schedules(schedule: str, horizon: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Refresh masks (horizon,) of the gating channel in worlds A and B."""
    check("probe schedule", schedule, PROBE_SCHEDULES)
    period = 10
    if schedule == "periodic":
        times_a = [0, *range(REFRESH_A % period, horizon, period)]
        times_b = [0, *range(REFRESH_B % period, horizon, period)]
    else:
        while True:  # condition the genuine jitter50 process on a refresh at step 30
            hist = refresh_times(schedule, period, PREV_REFRESH + 1, rng)
            if hist[-1] == PREV_REFRESH:
                break
        lo, hi = interval_bounds(schedule, period)
        assert lo <= REFRESH_A - PREV_REFRESH <= hi and lo <= REFRESH_B - PREV_REFRESH <= hi
        later = np.cumsum(rng.integers(lo, hi, endpoint=True, size=horizon // lo + 1))
        times_a = [*hist, REFRESH_A, *(REFRESH_A + later)]
        times_b = [*hist, REFRESH_B, *(REFRESH_B + later)]
    out = []
    for times in (times_a, times_b):
        m = np.zeros(horizon, dtype=bool)
        m[[t for t in times if t < horizon]] = True
        out.append(m)
    return out[0], out[1]


def probe_pair(world: str, schedule: str, cfg: LatchedConfig, k: int, probe_seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pair k: states (2, T+1, D), actions (2, T, m), refresh (2, T_ext, D) for worlds A, B."""
    check_world(world)
    rng = seeds.rng(*seeds.probe_pair(probe_seed, k))
    per = periods(cfg)
    refresh = episode_refresh_mask(schedule, per, cfg.n_steps, seeds.probe_schedule(probe_seed), k)
    g = gate_channel(cfg)
    ga, gb = gate_schedules(schedule, refresh.shape[0], rng)
    ref = np.stack([refresh, refresh.copy()])
    ref[0, :, g], ref[1, :, g] = ga, gb
    actions = rng.uniform(-1.0, 1.0, size=(cfg.n_steps, cfg.m))
    v0, p0 = rng.standard_normal(cfg.m), rng.standard_normal(cfg.m)
    states = np.stack([simulate(world, cfg, actions, ref[w, :, g], v0, p0) for w in (0, 1)])
    return states.astype(np.float32), np.stack([actions, actions]).astype(np.float32), ref


def probe(predict: Predictor, rung: str, norm: Norm, world: str, schedule: str, cfg: LatchedConfig,
          pcfg: ProbeConfig) -> list[dict]:
    """Rows: per protocol, `peak_separation` (model) and `target_separation` (true worlds), means over K."""
    pairs = [probe_pair(world, schedule, cfg, k, pcfg.probe_seed) for k in range(pcfg.pairs)]
    states = np.concatenate([p[0] for p in pairs])     # (2K, T+1, D): rows A0, B0, A1, B1, ...
    actions = np.concatenate([p[1] for p in pairs])
    refresh = np.concatenate([p[2] for p in pairs])
    ep = Episodes.build(states, actions, refresh, periods(cfg), norm)
    vel = velocity_channels(cfg)
    steps = T0 + np.arange(1, HORIZON + 1)
    true_v = states[:, steps, vel].reshape(pcfg.pairs, 2, HORIZON, -1)
    target = np.linalg.norm(true_v[:, 0] - true_v[:, 1], axis=-1).max(axis=-1)     # (K,)
    rows = []
    for protocol in PROTOCOLS:
        with torch.no_grad():
            preds = norm.invert(rollout(predict, rung, ep, np.full(len(states), T0), HORIZON, protocol, CONTEXT).numpy())
        v = preds[:, :, vel].reshape(pcfg.pairs, 2, HORIZON, -1)
        peak = np.linalg.norm(v[:, 0] - v[:, 1], axis=-1).max(axis=-1)               # (K,)
        rows.append({"protocol": protocol, "metric": "peak_separation", "value": float(peak.mean())})
        rows.append({"protocol": protocol, "metric": "target_separation", "value": float(target.mean())})
    return rows
