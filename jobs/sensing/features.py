"""Zero-order-hold features: held value, staleness and time-to-refresh."""

from __future__ import annotations

import numpy as np


def last_refresh_index(refresh: np.ndarray) -> np.ndarray:
    """tau(t): index of the latest refresh at or before t. refresh (..., T, D) bool -> (..., T, D) int64.

    Requires refresh at t=0 for every channel.
    """
    T = refresh.shape[-2]
    steps = np.arange(T).reshape((T, 1))
    idx = np.where(refresh, steps, -1)
    tau = np.maximum.accumulate(idx, axis=-2)
    if (tau < 0).any():
        raise ValueError("every channel must refresh at t=0")
    return tau


def next_refresh_index(refresh: np.ndarray) -> np.ndarray:
    """nu(t): index of the first refresh strictly after t; (..., T, D) int64, T (=beyond) if none."""
    T = refresh.shape[-2]
    steps = np.arange(T).reshape((T, 1))
    idx = np.where(refresh, steps, T)
    # first refresh at or after t, then shift by one to get strictly after t
    at_or_after = np.flip(np.minimum.accumulate(np.flip(idx, axis=-2), axis=-2), axis=-2)
    nxt = np.concatenate([at_or_after[..., 1:, :], np.full_like(at_or_after[..., :1, :], T)], axis=-2)
    return nxt


def schedule_features(refresh: np.ndarray, periods: np.ndarray, n_states: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tau, staleness/P, ttr/P) for the first n_states steps.

    refresh (..., T_ext, D) bool with T_ext > n_states so that every ttr is defined.
    Returns tau int64 (..., n_states, D), stale and ttr float32 (..., n_states, D).
    """
    tau = last_refresh_index(refresh)[..., :n_states, :]
    nu = next_refresh_index(refresh)[..., :n_states, :]
    if (nu >= refresh.shape[-2]).any():
        raise ValueError("refresh mask too short: a next refresh is undefined")
    t = np.arange(n_states).reshape((n_states, 1))
    period = np.asarray(periods, dtype=np.float32)
    stale = ((t - tau) / period).astype(np.float32)
    ttr = ((nu - t) / period).astype(np.float32)
    return tau, stale, ttr


def hold(states: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Zero-order-held values o_t = s[tau(t)] per channel. states (..., T, D), tau (..., T, D)."""
    return np.take_along_axis(states, tau, axis=-2)
