"""Zero-order-hold features: held value, staleness and time-to-refresh."""

from __future__ import annotations

import numpy as np


def last_refresh_index(refresh: np.ndarray) -> np.ndarray:
    """tau(t): index of the latest refresh at or before t. refresh (..., T, D) bool -> (..., T, D) int32.

    Requires refresh at t=0 for every channel.
    """
    T = refresh.shape[-2]
    steps = np.arange(T, dtype=np.int32).reshape((T, 1))
    tau = np.maximum.accumulate(np.where(refresh, steps, np.int32(-1)), axis=-2)
    if (tau[..., :1, :] < 0).any():  # a channel without a refresh at t=0 stays -1 from there on
        raise ValueError("every channel must refresh at t=0")
    return tau


def next_refresh_index(refresh: np.ndarray) -> np.ndarray:
    """nu(t): index of the first refresh strictly after t; (..., T, D) int32, T (=beyond) if none."""
    T = refresh.shape[-2]
    steps = np.arange(T, dtype=np.int32).reshape((T, 1))
    # first refresh at or after t (a running minimum from the end), then shifted by one: strictly after t
    at_or_after = np.minimum.accumulate(np.where(refresh, steps, np.int32(T))[..., ::-1, :], axis=-2)[..., ::-1, :]
    return np.concatenate([at_or_after[..., 1:, :], np.full_like(at_or_after[..., :1, :], T)], axis=-2)


def schedule_features(refresh: np.ndarray, periods: np.ndarray, n_states: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tau, staleness/P, ttr/P) for the first n_states steps.

    refresh (..., T_ext, D) bool with T_ext > n_states so that every ttr is defined.
    Returns tau int64 (..., n_states, D), stale and ttr float32 (..., n_states, D).

    Indices are int32 and the ratios are divided in float32: every staleness and ttr is a small
    integer, exact in float32, and a float32 quotient equals the float64 one rounded to float32
    (double rounding is harmless for division from binary64 to binary32), so the values are
    those of int64 / float64 arithmetic at a fraction of the memory traffic (a test checks it).
    """
    tau = last_refresh_index(refresh)[..., :n_states, :]
    nu = next_refresh_index(refresh)[..., :n_states, :]
    if (nu >= refresh.shape[-2]).any():
        raise ValueError("refresh mask too short: a next refresh is undefined")
    t = np.arange(n_states, dtype=np.int32).reshape((n_states, 1))
    period = np.asarray(periods, dtype=np.float32)
    stale = (t - tau).astype(np.float32) / period
    ttr = (nu - t).astype(np.float32) / period
    return tau.astype(np.int64), stale, ttr


def hold(states: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Zero-order-held values o_t = s[tau(t)] per channel. states (..., T, D), tau (..., T, D)."""
    return np.take_along_axis(states, tau, axis=-2)
