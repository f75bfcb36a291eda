"""The paired-world probe is one construction for both schedule kinds.

Worlds A and B share the gating channel's history up to its refresh at 30 and differ only in its
next refresh (37 / 44). Observables = what the sensors report: refresh masks, held values,
staleness (plus the commands and the true states). They agree before step 37 under periodic and
jitter50. ttr is not an observable in this sense: it looks ahead to the next refresh, so the gate's
ttr differs from step 30 on (7 vs 14 steps at 30), and it alone separates the worlds; every other
channel's ttr agrees throughout.
"""

import numpy as np
import pytest
import torch

from jobs.envs.latched import LatchedConfig, gate_channel, periods
from jobs.probe import PREV_REFRESH, REFRESH_A, REFRESH_B, T0, probe_pair
from jobs.sensing.features import hold, schedule_features
from jobs.sensing.rungs import encode

CFG = LatchedConfig(m=2, alpha=0.9, dt=0.1, n_steps=100)   # the paper's latched system (configs/paper.yaml act3.toy)
G = gate_channel(CFG)
PAIRS = range(5)
SEED = 12345


def features(states, ref):
    tau, stale, ttr = schedule_features(ref, periods(CFG), states.shape[1])
    return hold(states, tau), stale, ttr


@pytest.mark.parametrize("schedule", ["periodic", "jitter50"])
@pytest.mark.parametrize("world", ["reveal", "causal"])
def test_worlds_agree_in_every_observable_before_37(world, schedule):
    for k in PAIRS:
        states, actions, ref = probe_pair(world, schedule, CFG, k, SEED)
        held, stale, ttr = features(states, ref)
        assert np.array_equal(actions[0], actions[1])
        assert np.array_equal(ref[0, :REFRESH_A], ref[1, :REFRESH_A])
        assert np.array_equal(states[0, :REFRESH_A], states[1, :REFRESH_A])
        assert np.array_equal(held[0, :REFRESH_A], held[1, :REFRESH_A])
        assert np.array_equal(stale[0, :REFRESH_A], stale[1, :REFRESH_A])
        # ttr: equal before the refresh at 30 and in every channel but the gate; the gate's differs from 30
        others = [c for c in range(states.shape[-1]) if c != G]
        assert np.array_equal(ttr[0, :PREV_REFRESH], ttr[1, :PREV_REFRESH])
        assert np.array_equal(ttr[0][:, others], ttr[1][:, others])
        assert ttr[0, PREV_REFRESH, G] * 10 == 7 and ttr[1, PREV_REFRESH, G] * 10 == 14
        assert ttr[0, T0, G] * 10 == 1 and ttr[1, T0, G] * 10 == 8
        # the context tokens (steps 5..36) of F-blind (ttr zeroed) are identical in both worlds
        ctx = np.arange(T0 - 31, T0 + 1)
        tok = [encode("F-blind", *(torch.from_numpy(np.ascontiguousarray(x[w, ctx])) for x in (held, stale, ttr, actions)))
               for w in (0, 1)]
        assert torch.equal(tok[0], tok[1])


@pytest.mark.parametrize("schedule", ["periodic", "jitter50"])
def test_gate_history_and_next_refresh(schedule):
    for k in PAIRS:
        _, _, ref = probe_pair("causal", schedule, CFG, k, SEED)
        times = [np.flatnonzero(ref[w, :, G]) for w in (0, 1)]
        history = times[0][times[0] <= PREV_REFRESH]
        assert history[0] == 0 and history[-1] == PREV_REFRESH
        if schedule == "periodic":
            assert history.tolist() == [0, 10, 20, 30]            # every P steps ending at 30
        else:
            assert (np.diff(history[1:]) >= 5).all() and (np.diff(history[1:]) <= 15).all()
        assert times[0][len(history)] == REFRESH_A and times[1][len(history)] == REFRESH_B
        # later intervals are shared by both worlds (B's are A's shifted by 7)
        n = min(len(times[0]), len(times[1])) - len(history)
        assert np.array_equal(np.diff(times[0][len(history):][:n]), np.diff(times[1][len(history):][:n]))


def test_gating_times_from_30_and_commands_shared_by_both_schedule_kinds():
    for world in ("reveal", "causal"):
        for k in PAIRS:
            sp, ap, rp = probe_pair(world, "periodic", CFG, k, SEED)
            sj, aj, rj = probe_pair(world, "jitter50", CFG, k, SEED)
            assert np.array_equal(ap, aj) and rp.shape == rj.shape
            assert np.array_equal(rp[:, PREV_REFRESH:, G], rj[:, PREV_REFRESH:, G])
            assert np.array_equal(sp[:, 0], sj[:, 0])                 # same initial state


def target(world, schedule, k):
    states, _, _ = probe_pair(world, schedule, CFG, k, SEED)
    v = states[:, T0 + 1:T0 + 51, CFG.m:2 * CFG.m]
    return float(np.linalg.norm(v[0] - v[1], axis=-1).max())


def test_causal_target_is_one_number_for_every_causal_cell():
    """Within a schedule kind the pairs are the same for every rung and seed (bit for bit); across kinds the
    true states differ before 30, so the separation agrees up to the float32 rounding of the states."""
    for k in PAIRS:
        per, jit = target("causal", "periodic", k), target("causal", "jitter50", k)
        assert per > 0.1 and per == pytest.approx(jit, rel=1e-5, abs=1e-6)
        assert target("reveal", "periodic", k) == 0.0 and target("reveal", "jitter50", k) == 0.0
    means = [np.mean([target("causal", s, k) for k in range(8)]) for s in ("periodic", "jitter50")]
    assert means[0] == pytest.approx(means[1], rel=1e-5)


def test_planned_probe_jobs_name_this_construction():
    from jobs.probe import CONSTRUCTION
    from orchestrator.config import load_profile
    from orchestrator.grid import plan

    probes = [j for j in plan(load_profile("smoke"), "act3") if j.stage == "probe"]
    assert len(probes) == 36 and all(j.spec["construction"] == CONSTRUCTION for j in probes)
    assert all(j.typed_spec().construction == CONSTRUCTION for j in probes)
