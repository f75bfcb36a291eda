"""Rollout evaluation under asynchronous sensing: every protocol, tier and horizon, generic over datasets.

Scores `jobs.rollout.rollout` predictions against the truth and against the zero-order-hold
baseline (the held value at t0, never refreshed), in normalized units. The sensor_faithful
protocol is scored by `jobs.rollout.faithful_predictions` (each distinct data window once: the
step loop's values, bit for bit on the CPU, tested; up to H / stride times fewer forward rows, about
1.9x at stride 25 and H = 50 on 400-step episodes, 4.4x at stride 10).
"""

from __future__ import annotations

import numpy as np
import torch

from jobs.device import Predictor, device_of
from jobs.names import PROTOCOLS, TIERS, check
from jobs.rollout import Episodes, faithful_predictions, rollout, start_points
from jobs.sensing.dataset import Dataset, Norm

# windows per forward pass of the sensor_faithful scoring (`batch` counts start points of the step
# loop); tuned on a 2-core CPU, where 256 ran faster than 1024 in both precisions (not measured on CUDA)
FAITHFUL_BATCH = 256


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
        check("protocol", protocol, PROTOCOLS)
    ep_idx, t0 = start_points(ds.lengths, episodes, stride, horizon, context)
    if ep_idx.size == 0:
        raise ValueError("no rollout start point fits: episodes shorter than context + horizon")
    ep = Episodes.build(ds.states, ds.actions, ds.refresh, ds.periods, norm)
    scored = ep.take(ep_idx)   # row b: the episode of start point b (what tier_scores compares against)
    rows: list[dict] = []
    device = device_of(predict)
    with torch.no_grad():
        for protocol in protocols:
            # tokens built on the model's device, one copy of the predictions at the end
            if protocol == "sensor_faithful":   # nothing fed back: each distinct data window once
                preds = faithful_predictions(predict, rung, ep, t0, horizon, context, episode=ep_idx, device=device,
                                             batch=FAITHFUL_BATCH).cpu().numpy()
            else:   # per step only the last prediction is used
                preds = torch.cat([
                    rollout(predict, rung, scored, t0[i:i + batch], horizon, protocol, context,
                            episode=np.arange(i, min(i + batch, len(t0))), device=device)
                    for i in range(0, len(t0), batch)]).cpu().numpy()
            rows += tier_scores(preds, scored, t0, ds.tiers, protocol)
    return rows
