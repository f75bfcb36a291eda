"""The open-loop rollout under asynchronous sensing: evaluation, the probe and fine-tuning share it.

From a start point t0 the model sees the `context` real tokens ending at t0, then predicts
s_{t0+1}, ..., s_{t0+H} consuming its own outputs. At step t0+k every channel the true schedule
refreshes is written into the held buffer: `cutoff` writes the model's prediction,
`sensor_faithful` the true value. Staleness and ttr always follow the true schedule. Everything
is in normalized units. Gradients flow through the rollout unless it runs under `torch.no_grad()`.

Under sensor_faithful nothing the model predicts is fed back: every token is the data's (the held
buffer at t is the data's held value at t), so the prediction of s_{t+1} depends on the episode
and t alone. `faithful_predictions` uses that to score each distinct window once, however many
start points' horizons cover it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from jobs.device import Predictor
from jobs.names import PROTOCOLS, check
from jobs.sensing.dataset import Norm
from jobs.sensing.features import schedule_features
from jobs.sensing.rungs import encode


@dataclass(frozen=True)
class Episodes:
    """Batched, normalized episode arrays a rollout indexes into."""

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

    def take(self, idx: np.ndarray) -> Episodes:
        """The episodes `idx`, in that order."""
        return Episodes(self.states_n[idx], self.actions[idx], self.refresh[idx], self.stale[idx], self.ttr[idx],
                        self.held_n[idx])


def start_points(lengths: np.ndarray, episodes: np.ndarray, stride: int, horizon: int,
                 context: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(episode index, t0) of every start point: t0 = context-1, context-1+stride, ... with t0+H <= len."""
    if stride < 1:
        raise ValueError(f"eval stride must be >= 1, got {stride}")
    ep_idx, t0s = [], []
    for e in episodes:
        for t0 in range(context - 1, int(lengths[e]) - horizon + 1, stride):
            ep_idx.append(int(e))
            t0s.append(t0)
    return np.asarray(ep_idx, np.int64), np.asarray(t0s, np.int64)


def _start_rows(ep: Episodes, t0: np.ndarray, episode: np.ndarray | None, context: int,
                horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(t0, episode row) per start point as int64 (rows default to 0..B-1), checked to fit the episodes."""
    t0 = np.asarray(t0, dtype=np.int64).reshape(-1)
    e = np.arange(t0.shape[0]) if episode is None else np.asarray(episode, dtype=np.int64).reshape(t0.shape[0])
    if (t0 < context - 1).any() or (t0 + horizon > ep.actions.shape[1]).any():
        raise ValueError("start points need context-1 <= t0 and t0 + horizon <= T")
    return t0, e


def _on(device: torch.device | str, a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


def rollout(predict: Predictor, rung: str, ep: Episodes, t0: np.ndarray, horizon: int, protocol: str,
            context: int = 32, episode: np.ndarray | None = None, device: torch.device | str = "cpu",
            one_pass: bool = False) -> torch.Tensor:
    """Predictions (B, H, D), fp32 on `device`; [:, k-1] predicts s_{t0+k}.

    Row b rolls out episode `episode[b]` of `ep` (default: row b) from its own t0[b]; requires
    context-1 <= t0 and t0 + horizon <= T. `predict` gets tokens on `device`. Under
    sensor_faithful the tokens are the data's, so `one_pass` scores the H windows in one batched
    forward pass instead of H steps (equal up to floating-point reassociation).
    """
    check("protocol", protocol, PROTOCOLS)
    t0, e = _start_rows(ep, t0, episode, context, horizon)
    B = t0.shape[0]
    rows = e[:, None]

    dev = functools.partial(_on, device)

    def tok(held_n: torch.Tensor, t_idx: np.ndarray) -> torch.Tensor:  # (B, L, in) tokens of steps t_idx
        return encode(rung, held_n, dev(ep.stale[rows, t_idx]), dev(ep.ttr[rows, t_idx]), dev(ep.actions[rows, t_idx]))

    if one_pass and protocol == "sensor_faithful":
        steps = t0[:, None] + np.arange(-context + 1, horizon)[None, :]          # (B, C+H-1)
        tokens = tok(dev(ep.held_n[rows, steps]), steps)                          # (B, C+H-1, in)
        windows = tokens.unfold(1, context, 1).transpose(2, 3)                    # (B, H, C, in)
        return predict(windows.reshape(B * horizon, context, -1))[:, -1].float().view(B, horizon, -1)

    ctx = t0[:, None] + np.arange(-context + 1, 1)[None, :]                      # (B, C)
    window = tok(dev(ep.held_n[rows, ctx]), ctx)                                 # (B, C, in)
    buffer = dev(ep.held_n[e, t0])                                               # (B, D) held at t0
    preds = []
    for k in range(1, horizon + 1):
        pred = predict(window)[:, -1].float()                                    # (B, D) = s^_{t0+k}
        preds.append(pred)
        if k == horizon:
            break
        t = t0 + k
        fresh = dev(ep.refresh[e, t])                                            # (B, D) refreshing now
        written = pred if protocol == "cutoff" else dev(ep.states_n[e, t])
        buffer = torch.where(fresh, written, buffer)
        window = torch.cat([window[:, 1:], tok(buffer[:, None, :], t[:, None])], dim=1)
    return torch.stack(preds, dim=1)


def faithful_predictions(predict: Predictor, rung: str, ep: Episodes, t0: np.ndarray, horizon: int,
                         context: int = 32, episode: np.ndarray | None = None, device: torch.device | str = "cpu",
                         batch: int = 1024) -> torch.Tensor:
    """The sensor_faithful `rollout`'s predictions (B, H, D), each distinct window scored once.

    Row b's step k predicts s_{t0+k} from the data window ending at t0+k-1, the same window for
    every start point whose horizon covers that step; with start points every `stride` < H steps
    an evaluation holds about H / stride copies of each. The distinct (episode, end) windows are
    scored `batch` at a time and their predictions copied to every row that uses them. The same
    tokens and the same per-window forward pass as the step loop; the values are the loop's bit
    for bit where a window's forward pass does not depend on how many windows share the batch
    (on the CPU, tested in fp32 and bf16; CUDA kernels chosen by batch size may round
    differently, as the loop's own chunks may). For evaluation: no gradients are needed.
    """
    t0, e = _start_rows(ep, t0, episode, context, horizon)
    B = t0.shape[0]
    span = ep.actions.shape[1] + 1
    ends = (e[:, None] * span + t0[:, None] + np.arange(horizon)[None, :]).reshape(-1)   # (B*H,) window ends
    unique, inverse = np.unique(ends, return_inverse=True)
    ue, us = np.divmod(unique, span)                                                      # (U,) episode, end step

    dev = functools.partial(_on, device)

    out = []
    for i in range(0, len(unique), batch):
        rows = ue[i:i + batch, None]
        steps = us[i:i + batch, None] + np.arange(-context + 1, 1)[None, :]               # (n, C)
        tokens = encode(rung, dev(ep.held_n[rows, steps]), dev(ep.stale[rows, steps]), dev(ep.ttr[rows, steps]),
                        dev(ep.actions[rows, steps]))
        out.append(predict(tokens)[:, -1].float())                                        # (n, D)
    return torch.cat(out)[torch.from_numpy(inverse).to(device)].view(B, horizon, -1)
