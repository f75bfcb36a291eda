"""Schedules, features and rungs with hand-worked values (paper Figure 2)."""

import numpy as np
import pytest
import torch

from jobs.sensing.dataset import Norm, split_episodes
from jobs.sensing.features import hold, schedule_features
from jobs.sensing.rungs import RUNGS, encode, token_dim
from jobs.sensing.schedules import episode_refresh_mask, extra_steps, interval_bounds, refresh_mask, refresh_times


def test_figure2_period4_staleness_and_ttr():
    # slow channel with period 4 refreshing at 0, 4, 8, 12; fast channel every step
    T = 13
    refresh = np.zeros((T, 2), bool)
    refresh[:, 0] = True
    refresh[[0, 4, 8, 12], 1] = True
    periods = np.array([1, 4])
    tau, stale, ttr = schedule_features(refresh, periods, n_states=9)
    assert (stale[:, 1] * 4).tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0]
    assert (ttr[:, 1] * 4).tolist() == [4, 3, 2, 1, 4, 3, 2, 1, 4]
    assert stale[:, 0].tolist() == [0] * 9 and ttr[:, 0].tolist() == [1] * 9  # fast: delta 0, rho 1
    states = np.arange(T * 2, dtype=float).reshape(T, 2)
    held = hold(states[:9], tau)
    assert held[:, 1].tolist() == [states[t - t % 4, 1] for t in range(9)]  # zero-order hold
    assert held[:, 0].tolist() == states[:9, 0].tolist()


def test_interval_bounds_per_jitter_level():
    assert interval_bounds("periodic", 10) == (10, 10)
    assert interval_bounds("jitter10", 10) == (9, 11)      # slow tier varies by one step
    assert interval_bounds("jitter10", 5) == (5, 5)        # medium not at all
    assert interval_bounds("jitter50", 10) == (5, 15)
    assert interval_bounds("jitter50", 5) == (3, 7)
    for kind in ("periodic", "jitter10", "jitter50"):
        assert interval_bounds(kind, 1) == (1, 1)          # fast never jittered
    with pytest.raises(ValueError, match="allowed: periodic, jitter10, jitter50"):
        interval_bounds("jitter20", 10)


@pytest.mark.parametrize("kind", ["periodic", "jitter10", "jitter50"])
@pytest.mark.parametrize("period", [1, 5, 10])
def test_realized_intervals_within_bounds(kind, period):
    lo, hi = interval_bounds(kind, period)
    seen = set()
    for ep in range(200):
        t = refresh_times(kind, period, 400, np.random.default_rng(ep))
        assert t[0] == 0 and 1 <= t[1] <= period            # complete first obs, phase in [1, P]
        d = np.diff(t[1:])
        assert d.min() >= lo and d.max() <= hi
        seen.update(d.tolist())
    assert seen == set(range(lo, hi + 1))                    # every allowed interval occurs


def draw_per_interval(kind, period, horizon, rng):
    """The schedule written the plain way: one draw per interval (what refresh_times must equal)."""
    lo, hi = interval_bounds(kind, period)
    times = [0]
    t = int(rng.integers(1, period, endpoint=True)) if period > 1 else 1
    while t < horizon:
        times.append(t)
        t += int(rng.integers(lo, hi, endpoint=True))
    return times


@pytest.mark.parametrize("kind", ["periodic", "jitter10", "jitter50"])
def test_refresh_times_equal_one_draw_per_interval(kind):
    # the intervals are drawn in one call; the values and the stream must be those of the loop
    cases = 0
    for period in (1, 2, 3, 5, 10, 13, 50):
        for horizon in (1, 2, 9, 10, 11, 57, 412):
            for seed in range(6):
                rng, ref_rng = np.random.default_rng(seed), np.random.default_rng(seed)
                got = refresh_times(kind, period, horizon, rng)
                assert got.dtype == np.int64
                assert got.tolist() == draw_per_interval(kind, period, horizon, ref_rng)
                # the stream is left where the loop leaves it: a caller's next draws are the same
                assert rng.integers(0, 2**31, size=3).tolist() == ref_rng.integers(0, 2**31, size=3).tolist()
                cases += 1
    assert cases == 7 * 7 * 6
    assert refresh_times(kind, 10, 1, np.random.default_rng(0)).tolist() == [0]   # the phase lies past the horizon


def test_schedule_features_equal_int64_float64_arithmetic():
    # int32 indices and float32 division must give exactly what int64 / float64 gives
    per = np.array([1, 3, 5, 7, 10, 13, 50])
    for kind in ("periodic", "jitter10", "jitter50"):
        mask = refresh_mask(kind, per, 300, [11, 2], 4)                      # (4, 301 + E, 7)
        tau, stale, ttr = schedule_features(mask, per, 301)
        T = mask.shape[1]
        steps = np.arange(T)
        ref_tau = np.stack([[[steps[:t + 1][mask[e, :t + 1, d]].max() for d in range(len(per))]
                             for t in range(301)] for e in range(4)])
        ref_nu = np.stack([[[steps[t + 1:][mask[e, t + 1:, d]].min() for d in range(len(per))]
                            for t in range(301)] for e in range(4)])
        t = np.arange(301)[:, None]
        assert tau.dtype == np.int64 and stale.dtype == ttr.dtype == np.float32
        assert np.array_equal(tau, ref_tau)
        assert np.array_equal(stale, ((t - ref_tau) / per.astype(np.float64)).astype(np.float32))
        assert np.array_equal(ttr, ((ref_nu - t) / per.astype(np.float64)).astype(np.float32))
    with pytest.raises(ValueError, match="refresh at t=0"):
        schedule_features(np.zeros((5, 1), bool), np.array([1]), 4)
    with pytest.raises(ValueError, match="too short"):
        schedule_features(np.ones((5, 1), bool), np.array([1]), 5)


def test_schedule_is_deterministic_from_key_and_channels_differ():
    per = np.array([1, 5, 10, 10])
    a = episode_refresh_mask("jitter50", per, 100, [3, 0], 7)
    b = episode_refresh_mask("jitter50", per, 100, [3, 0], 7)
    c = episode_refresh_mask("jitter50", per, 100, [3, 0], 8)
    assert (a == b).all() and not (a == c).all()
    assert not (a[:, 2] == a[:, 3]).all()                   # channels drawn independently
    assert a.shape == (100 + 1 + extra_steps(per, "jitter50"), 4)
    full = refresh_mask("jitter50", per, 100, [3, 0], 9)
    assert (full[7] == a).all()
    _, _, ttr = schedule_features(full, per, 101)           # ttr defined at every state step
    assert np.isfinite(ttr).all() and (ttr > 0).all()


def test_rung_widths_and_ftblind_zeroes_ttr():
    D, A = 4, 2
    assert token_dim("A-ZOH", D, A) == 6
    assert token_dim("F-blind", D, A) == token_dim("F", D, A) == 14
    h, s, r, a = (torch.full((1, 3, D), v) for v in (1.0, 2.0, 3.0)), None, None, torch.full((1, 3, A), 9.0)
    h, s, r = [torch.full((1, 3, D), v) for v in (1.0, 2.0, 3.0)]
    f = encode("F", h, s, r, a)
    fb = encode("F-blind", h, s, r, a)
    az = encode("A-ZOH", h, s, r, a)
    assert f.shape[-1] == 14 and az.shape[-1] == 6
    assert (fb[..., 2 * D:3 * D] == 0).all() and (f[..., 2 * D:3 * D] == 3).all()
    assert torch.equal(fb[..., :2 * D], f[..., :2 * D]) and torch.equal(fb[..., 3 * D:], f[..., 3 * D:])
    with pytest.raises(ValueError, match="allowed: A-ZOH, F-blind, F"):
        token_dim("G", D, A)
    assert RUNGS == ("A-ZOH", "F-blind", "F")


def test_split_fixed_disjoint_80_10_10():
    s = split_episodes(2000, seed=0)
    assert [len(s[k]) for k in ("train", "val", "test")] == [1600, 200, 200]
    allidx = np.concatenate(list(s.values()))
    assert len(np.unique(allidx)) == 2000
    s2 = split_episodes(2000, seed=0)
    assert all((s[k] == s2[k]).all() for k in s)


def test_norm_roundtrip():
    n = Norm(np.array([1.0, -2.0], np.float32), np.array([2.0, 0.5], np.float32))
    x = np.array([[3.0, -1.0]], np.float32)
    assert np.allclose(n.apply(x), [[1.0, 2.0]])
    assert np.allclose(n.invert(n.apply(x)), x)
