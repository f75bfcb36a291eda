"""Rollout evaluation under asynchronous sensing (SPEC §4), generic over datasets.

From a start point t0 the model sees the 32 real context tokens ending at t0, then predicts
s_{t0+1}, ..., s_{t0+H} consuming its own outputs. At step t0+k every channel that the true
schedule refreshes is written into the held buffer: `cutoff` writes the model's prediction,
`sensor_faithful` the true value (after s_{t0+k} was scored). Staleness and ttr always follow the
true schedule. Everything is in normalized units.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from jobs.sensing.dataset import Dataset, Norm
from jobs.sensing.features import schedule_features
from jobs.sensing.rungs import encode

PROTOCOLS: tuple[str, ...] = ("cutoff", "sensor_faithful")
TIERS: tuple[str, ...] = ("fast", "medium", "slow")

Predictor = Callable[[torch.Tensor], torch.Tensor]  # tokens (B, L, in) -> next states (B, L, D)


@dataclass(frozen=True)
class Episodes:
    """Batched, normalized episode arrays a rollout indexes into (one row per rollout)."""

    states_n: np.ndarray  # (B, T+1, D) normalized true states
    actions: np.ndarray   # (B, T, A)
    refresh: np.ndarray   # (B, T_ext, D) bool
    stale: np.ndarray     # (B, T+1, D) staleness / P under the true schedule
    ttr: np.ndarray       # (B, T+1, D) ttr / P
    held_n: np.ndarray    # (B, T+1, D) normalized held values under the true schedule

    @staticmethod
    def build(states: np.ndarray, actions: np.ndarray, refresh: np.ndarray, periods: np.ndarray, norm: Norm) -> Episodes:
        tau, stale, ttr = schedule_features(refresh, periods, states.shape[1])
        states_n = norm.apply(states).astype(np.float32)
        held_n = np.take_along_axis(states_n, tau, axis=-2)
        return Episodes(states_n, actions.astype(np.float32), refresh, stale, ttr, held_n)


def check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; allowed: {', '.join(PROTOCOLS)}")
    return protocol


@torch.no_grad()
def rollout(predict: Predictor, rung: str, ep: Episodes, t0: np.ndarray, horizon: int, protocol: str,
            context: int = 32) -> np.ndarray:
    """Open-loop rollout of every row b from its own start point t0[b].

    Requires t0 >= context-1 and t0 + horizon <= T. Returns predictions (B, H, D), normalized,
    where [:, k-1] is the prediction of s_{t0+k}.
    """
    check_protocol(protocol)
    B = ep.states_n.shape[0]
    t0 = np.asarray(t0, dtype=np.int64).reshape(B)
    if (t0 < context - 1).any() or (t0 + horizon > ep.actions.shape[1]).any():
        raise ValueError("start points need context-1 <= t0 and t0 + horizon <= T")
    rows = np.arange(B)[:, None]
    ctx = t0[:, None] + np.arange(-context + 1, 1)[None, :]               # (B, L) context steps

    def tok(held_n, t_idx):  # token(s) of steps t_idx (B, L) with the given held values (B, L, D)
        return encode(rung, torch.from_numpy(np.ascontiguousarray(held_n)),
                      torch.from_numpy(ep.stale[rows, t_idx]), torch.from_numpy(ep.ttr[rows, t_idx]),
                      torch.from_numpy(ep.actions[rows, t_idx]))

    window = tok(ep.held_n[rows, ctx], ctx)                                # (B, L, in)
    buffer = ep.held_n[np.arange(B), t0].copy()                            # (B, D) held at t0
    preds = np.zeros((B, horizon, buffer.shape[1]), np.float32)
    for k in range(1, horizon + 1):
        pred = predict(window)[:, -1].float().numpy()                      # (B, D) = s_{t0+k}
        preds[:, k - 1] = pred
        if k == horizon:
            break
        t = t0 + k
        fresh = ep.refresh[np.arange(B), t]                                # (B, D) refreshing now
        written = pred if protocol == "cutoff" else ep.states_n[np.arange(B), t]
        buffer = np.where(fresh, written, buffer)
        new = tok(buffer[:, None, :], t[:, None])                          # (B, 1, in)
        window = torch.cat([window[:, 1:], new], dim=1)
    return preds


def start_points(lengths: np.ndarray, episodes: np.ndarray, stride: int, horizon: int, context: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(episode index, t0) of every start point: t0 = context-1, context-1+stride, ... with t0+H <= len."""
    if stride < 1:
        raise ValueError(f"eval stride must be >= 1, got {stride}")
    ep_idx, t0s = [], []
    for e in episodes:
        for t0 in range(context - 1, int(lengths[e]) - horizon + 1, stride):
            ep_idx.append(int(e))
            t0s.append(t0)
    return np.asarray(ep_idx, np.int64), np.asarray(t0s, np.int64)


def tier_scores(preds: np.ndarray, ep: Episodes, t0: np.ndarray, tiers: tuple[str, ...], protocol: str,
                transition_threshold: float = 0.25) -> list[dict]:
    """Rows (protocol, tier, horizon, metric, value) for k = 1..H.

    mse_model(k) and mse_zoh(k): mean over start points and the tier's channels of the squared
    error of the prediction / of the held value at t0 (never refreshed). zoh_skill = 1 - ratio.
    transition_mse(k): squared error restricted to (start point, channel) entries where
    |truth - held value| > threshold x the channel's training std (= threshold in normalized
    units), the held value being the data's zero-order-held reading at step t0+k under the true
    schedule (the sensor is stale there); NaN where no entry qualifies.
    """
    B, H, D = preds.shape
    steps = t0[:, None] + np.arange(1, H + 1)[None, :]                      # (B, H)
    truth = ep.states_n[np.arange(B)[:, None], steps]                       # (B, H, D)
    zoh = ep.held_n[np.arange(B), t0][:, None, :]                            # (B, 1, D)
    err_m = (preds - truth) ** 2
    err_z = np.broadcast_to((zoh - truth) ** 2, err_m.shape)
    held_k = ep.held_n[np.arange(B)[:, None], steps]                        # (B, H, D)
    moving = np.abs(truth - held_k) > transition_threshold                  # (B, H, D)
    rows: list[dict] = []
    tier_arr = np.asarray(tiers)
    for tier in TIERS:
        ch = np.flatnonzero(tier_arr == tier)
        if ch.size == 0:
            continue
        mse_m = err_m[:, :, ch].mean(axis=(0, 2)).astype(np.float64)
        mse_z = err_z[:, :, ch].mean(axis=(0, 2)).astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            skill = 1.0 - mse_m / mse_z
            mv = moving[:, :, ch]
            trans = np.where(mv.any(axis=(0, 2)), (err_m[:, :, ch] * mv).sum(axis=(0, 2)) / mv.sum(axis=(0, 2)), np.nan)
        for k in range(H):
            for metric, arr in (("mse_model", mse_m), ("mse_zoh", mse_z), ("zoh_skill", skill), ("transition_mse", trans)):
                rows.append({"protocol": protocol, "tier": tier, "horizon": k + 1, "metric": metric, "value": float(arr[k])})
    return rows


def evaluate(predict: Predictor, rung: str, norm: Norm, ds: Dataset, episodes: np.ndarray, stride: int,
             horizon: int = 50, context: int = 32, batch: int = 1024,
             protocols: tuple[str, ...] = PROTOCOLS) -> list[dict]:
    """Every protocol (default both), every tier, horizons 1..H on the given (test) episodes."""
    for protocol in protocols:
        check_protocol(protocol)
    ep_idx, t0 = start_points(ds.lengths, episodes, stride, horizon, context)
    if ep_idx.size == 0:
        raise ValueError("no rollout start point fits: episodes shorter than context + horizon")
    ep = Episodes.build(ds.states, ds.actions, ds.refresh, ds.periods, norm)
    rows: list[dict] = []
    for protocol in protocols:
        preds = np.concatenate([
            rollout(predict, rung, _take(ep, ep_idx[i:i + batch]), t0[i:i + batch], horizon, protocol, context)
            for i in range(0, len(ep_idx), batch)])
        rows += tier_scores(preds, _take(ep, ep_idx), t0, ds.tiers, protocol)
    return rows


def _take(ep: Episodes, idx: np.ndarray) -> Episodes:
    return Episodes(ep.states_n[idx], ep.actions[idx], ep.refresh[idx], ep.stale[idx], ep.ttr[idx], ep.held_n[idx])
