"""Per-channel refresh schedules.

Every channel refreshes at t=0. The first interval after t=0 is a random phase uniform in [1, P];
later intervals follow the schedule kind. Draws come from a `numpy.random.SeedSequence` keyed by
(schedule entropy..., episode, channel), so an episode's schedule is reproducible from its key
alone and no global RNG is touched.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from jobs import seeds
from jobs.names import SCHEDULES, check

TIER_PERIODS: dict[str, int] = {"fast": 1, "medium": 5, "slow": 10}  # the paper's `moderate` setting


def interval_bounds(kind: str, period: int) -> tuple[int, int]:
    """Inclusive integer bounds of a post-phase refresh interval.

    periodic: [P, P]; jitter10: [ceil(0.9P), floor(1.1P)]; jitter50: [ceil(P/2), floor(3P/2)].
    Fast channels (P=1) are never jittered.
    """
    check("schedule", kind, SCHEDULES)
    if period < 1:
        raise ValueError(f"period must be >= 1, got {period}")
    if period == 1 or kind == "periodic":
        return period, period
    if kind == "jitter10":
        # integer arithmetic avoids 0.9*10 = 8.999... style rounding
        return max(1, math.ceil(9 * period / 10)), (11 * period) // 10
    return max(1, math.ceil(period / 2)), (3 * period) // 2


def channel_rng(entropy: Sequence[int], episode: int, channel: int) -> np.random.Generator:
    """The generator of one channel's schedule in one episode."""
    return seeds.rng(*entropy, episode, channel)


def refresh_times(kind: str, period: int, horizon: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted refresh steps in [0, horizon) starting with 0. (n_refresh,) int64.

    t_1 = a random phase in [1, P], then t_{i+1} = t_i + an interval drawn in `interval_bounds`,
    one draw per refresh at or after t_1 (the last one lands past the horizon). The intervals are
    drawn in one call: numpy's `Generator.integers` yields the same values for `size=n` as for n
    calls in a row. `rng` is left where that loop would leave it (callers draw on from it), so the
    result and the stream equal the draw-per-interval loop; the tests check both against it.
    """
    lo, hi = interval_bounds(kind, period)
    first = int(rng.integers(1, period, endpoint=True)) if period > 1 else 1  # random phase in [1, P]
    if first >= horizon:
        return np.zeros(1, dtype=np.int64)
    n = 1 + (horizon - 1 - first) // lo  # at most this many refreshes from `first` on (each interval >= lo)
    if lo == hi:  # nothing to draw (a draw from a one-value range takes nothing from the stream)
        gaps = np.full(n, lo, dtype=np.int64)
    else:
        before = rng.bit_generator.state
        gaps = rng.integers(lo, hi, size=n, endpoint=True)
    after = first + np.concatenate([[0], np.cumsum(gaps[:-1], dtype=np.int64)])
    used = after[after < horizon]
    if lo != hi and len(used) < n:  # the loop drew one interval per refresh: rewind and take exactly that many
        rng.bit_generator.state = before
        rng.integers(lo, hi, size=len(used), endpoint=True)
    return np.concatenate([[0], used]).astype(np.int64)


def extra_steps(periods: np.ndarray, kind: str) -> int:
    """Steps past the episode end needed so that every step's next refresh is known."""
    return max(interval_bounds(kind, int(p))[1] for p in np.unique(periods)) + 1


def episode_refresh_mask(
    kind: str, periods: np.ndarray, n_steps: int, entropy: Sequence[int], episode: int
) -> np.ndarray:
    """Refresh mask of one episode: bool (n_steps + 1 + E, D), E = `extra_steps`.

    Row t says which channels refresh at step t; states exist for t = 0..n_steps.
    """
    periods = np.asarray(periods, dtype=np.int64)
    horizon = n_steps + 1 + extra_steps(periods, kind)
    mask = np.zeros((horizon, len(periods)), dtype=bool)
    for ch, p in enumerate(periods):
        mask[refresh_times(kind, int(p), horizon, channel_rng(entropy, episode, ch)), ch] = True
    return mask


def refresh_mask(kind: str, periods: np.ndarray, n_steps: int, entropy: Sequence[int], n_episodes: int) -> np.ndarray:
    """Refresh masks of episodes 0..n_episodes-1: bool (N, n_steps + 1 + E, D)."""
    return np.stack([episode_refresh_mask(kind, periods, n_steps, entropy, e) for e in range(n_episodes)])
