"""Paired-world probe of the refresh-gated study.

Worlds A and B share the initial state, the command stream, every other channel's schedule and the
gating channel v[0]'s refresh history up to and including its refresh at step 30 (periodic cells:
every P steps ending at 30; jitter50 cells: the jitter50 process conditioned on a refresh at 30).
They differ only in v[0]'s next refresh: 37 in A, 44 in B. From 30 on the gating times are the same
for both schedule kinds: 37 or 44, then intervals drawn once per pair under jitter50 and shared by
both worlds. Until step 37 the worlds agree in every observable (held values, staleness, true
states); only v[0]'s ttr differs, from step 30 on. The model sees the 32 real steps ending at 36
and rolls out 50 steps under a protocol. Metric: peak over the rollout of ||v_A - v_B|| of the
predicted velocities; target: the same on the true trajectories, one number for every causal cell
(exactly 0 under reveal). Physical units; averaged over K probe pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from jobs import seeds
from jobs.device import Predictor, device_of
from jobs.envs.latched import LatchedConfig, check_world, gate_channel, periods, simulate, velocity_channels
from jobs.names import PROBE_SCHEDULES, PROTOCOLS, check
from jobs.rollout import Episodes, rollout
from jobs.sensing.dataset import Norm
from jobs.sensing.schedules import episode_refresh_mask, extra_steps, interval_bounds, refresh_times

PREV_REFRESH, REFRESH_A, REFRESH_B = 30, 37, 44
T0, HORIZON, CONTEXT = 36, 50, 32   # context = steps 5..36, predictions of steps 37..86
GATE_KIND = "jitter50"              # the process the gate's draws come from, whatever the cell's schedule
CONSTRUCTION = "shared_history"     # recorded in the probe job's spec: the worlds share the gate's history
TRAJECTORIES = "trajectories.json"  # the probe stage saves `probe`'s trajectories under this name


@dataclass(frozen=True)
class ProbeConfig:
    pairs: int          # K probe pairs
    probe_seed: int     # fixed: every cell sees the same K pairs

    def __post_init__(self) -> None:
        if self.pairs < 1:
            raise ValueError(f"probe.pairs must be >= 1, got {self.pairs}")


def gate_schedules(schedule: str, period: int, horizon: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Refresh masks (horizon,) of the gating channel in worlds A and B.

    The draws are the same for both schedule kinds (a jitter50 history conditioned on a refresh at
    30, then the later intervals), so whatever `rng` draws next (the commands) is shared too; a
    periodic cell replaces the drawn history by 0, P, 2P, ..., 30.
    """
    check("probe schedule", schedule, PROBE_SCHEDULES)
    if PREV_REFRESH % period:
        raise ValueError(f"the gate's period {period} must divide {PREV_REFRESH}")
    while True:  # condition the genuine jitter50 process on a refresh at step 30
        history = refresh_times(GATE_KIND, period, PREV_REFRESH + 1, rng)
        if history[-1] == PREV_REFRESH:
            break
    lo, hi = interval_bounds(GATE_KIND, period)
    assert lo <= REFRESH_A - PREV_REFRESH <= hi and lo <= REFRESH_B - PREV_REFRESH <= hi
    later = np.cumsum(rng.integers(lo, hi, endpoint=True, size=horizon // lo + 1))
    if schedule == "periodic":
        history = np.arange(0, PREV_REFRESH + 1, period)
    out = []
    for times in ([*history, REFRESH_A, *(REFRESH_A + later)], [*history, REFRESH_B, *(REFRESH_B + later)]):
        mask = np.zeros(horizon, dtype=bool)
        mask[[t for t in times if t < horizon]] = True
        out.append(mask)
    return out[0], out[1]


def probe_pair(world: str, schedule: str, cfg: LatchedConfig, k: int, probe_seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pair k: states (2, T+1, D), actions (2, T, m), refresh (2, T_ext, D) for worlds A, B.

    T_ext is that of a jitter50 mask for both schedule kinds (the gate's later intervals are jitter50's).
    """
    check_world(world)
    rng = seeds.rng(*seeds.probe_pair(probe_seed, k))
    per = periods(cfg)
    pad = extra_steps(per, GATE_KIND) - extra_steps(per, schedule)   # 0 for jitter50
    refresh = episode_refresh_mask(schedule, per, cfg.n_steps + pad, seeds.probe_schedule(probe_seed), k)
    g = gate_channel(cfg)
    ga, gb = gate_schedules(schedule, int(per[g]), refresh.shape[0], rng)
    ref = np.stack([refresh, refresh.copy()])
    ref[0, :, g], ref[1, :, g] = ga, gb
    actions = rng.uniform(-1.0, 1.0, size=(cfg.n_steps, cfg.m))
    v0, p0 = rng.standard_normal(cfg.m), rng.standard_normal(cfg.m)
    states = np.stack([simulate(world, cfg, actions, ref[w, :, g], v0, p0) for w in (0, 1)])
    return states.astype(np.float32), np.stack([actions, actions]).astype(np.float32), ref


def probe(predict: Predictor, rung: str, norm: Norm, world: str, schedule: str, cfg: LatchedConfig,
          pcfg: ProbeConfig) -> tuple[list[dict], dict]:
    """(rows, trajectories).

    rows: per protocol, `peak_separation` (model) and `target_separation` (true worlds), means over K.
    trajectories: pair 0's gate velocity v[0] (physical units) per protocol, JSON-ready:
    {"protocols": {protocol: {"t", "true_A", "true_B", "pred_A", "pred_B"}}, "refresh": {"A": 37, "B": 44},
    "refresh_steps": [37, 44]}.
    """
    pairs = [probe_pair(world, schedule, cfg, k, pcfg.probe_seed) for k in range(pcfg.pairs)]
    states = np.concatenate([p[0] for p in pairs])     # (2K, T+1, D): rows A0, B0, A1, B1, ...
    actions = np.concatenate([p[1] for p in pairs])
    refresh = np.concatenate([p[2] for p in pairs])
    ep = Episodes.build(states, actions, refresh, periods(cfg), norm)
    vel, g = velocity_channels(cfg), gate_channel(cfg)
    steps = T0 + np.arange(1, HORIZON + 1)
    true_v = states[:, steps, vel].reshape(pcfg.pairs, 2, HORIZON, -1)
    target = np.linalg.norm(true_v[:, 0] - true_v[:, 1], axis=-1).max(axis=-1)     # (K,)
    rows, curves = [], {}
    for protocol in PROTOCOLS:
        with torch.no_grad():
            preds = norm.invert(rollout(predict, rung, ep, np.full(len(states), T0), HORIZON, protocol, CONTEXT,
                                         device=device_of(predict)).cpu().numpy())
        v = preds[:, :, vel].reshape(pcfg.pairs, 2, HORIZON, -1)
        peak = np.linalg.norm(v[:, 0] - v[:, 1], axis=-1).max(axis=-1)               # (K,)
        rows.append({"protocol": protocol, "metric": "peak_separation", "value": float(peak.mean())})
        rows.append({"protocol": protocol, "metric": "target_separation", "value": float(target.mean())})
        curves[protocol] = {"t": steps.tolist(), "true_A": states[0, steps, g].tolist(),
                            "true_B": states[1, steps, g].tolist(), "pred_A": preds[0, :, g].tolist(),
                            "pred_B": preds[1, :, g].tolist()}
    trajectories = {"protocols": curves, "pair": 0, "channel": "v[0]", "units": "physical",
                    "refresh": {"A": REFRESH_A, "B": REFRESH_B}, "refresh_steps": [REFRESH_A, REFRESH_B]}
    return rows, trajectories
