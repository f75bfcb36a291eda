"""The latched-actuator system and its paired-world probe."""

import numpy as np
import torch

from jobs.envs.latched import LatchedConfig, gate_channel, simulate, toy_dataset
from jobs.probe import REFRESH_A, REFRESH_B, T0, ProbeConfig, probe, probe_pair
from jobs.rollout import Episodes, rollout
from jobs.sensing.dataset import Norm
from jobs.sensing.features import hold, schedule_features

CFG = LatchedConfig(m=2, alpha=0.9, dt=0.1, n_steps=100)   # the paper's latched system (configs/paper.yaml act3.toy)


def test_dynamics_hand_worked():
    cfg = LatchedConfig(m=1, alpha=0.9, dt=0.1, n_steps=87)
    a = np.zeros((87, 1))
    a[0], a[1], a[2] = 1.0, -1.0, 0.5
    gate = np.zeros(100, bool)
    gate[[0, 2]] = True                                # refresh at t=2 only (after 0)
    s_c = simulate("causal", cfg, a, gate, v0=[0.0], p0=[0.0])
    s_r = simulate("reveal", cfg, a, gate, v0=[0.0], p0=[0.0])
    # reveal: u1 = a0 = 1, v1 = 1, p1 = 0.1; u2 = a1 = -1, v2 = 0.9 - 1 = -0.1, p2 = 0.09
    assert np.allclose(s_r[1], [1.0, 1.0, 0.1]) and np.allclose(s_r[2], [-1.0, -0.1, 0.09])
    # causal: no refresh at 1 -> u1 = u0 = 0; refresh at 2 -> u2 = a1 = -1, v2 = -1, p2 = -0.1
    assert np.allclose(s_c[1], [0.0, 0.0, 0.0]) and np.allclose(s_c[2], [-1.0, -1.0, -0.1])
    assert np.allclose(s_c[3], [-1.0, -1.9, -0.29])    # held command carried forward


def test_toy_dataset_deterministic_and_own_realization():
    a = toy_dataset("causal", "jitter50", 0, 5, CFG)
    b = toy_dataset("causal", "jitter50", 0, 5, CFG)
    c = toy_dataset("reveal", "jitter50", 0, 5, CFG)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.refresh, b.refresh)
    assert not np.array_equal(a.refresh, c.refresh)     # each (world, schedule, seed) its own schedule
    assert a.states.shape == (5, 101, 6) and a.tiers == ("fast",) * 2 + ("slow",) * 4


def test_reveal_worlds_bit_identical_target_zero():
    for sched in ("periodic", "jitter50"):
        for k in range(4):
            states, _, _ = probe_pair("reveal", sched, CFG, k, 12345)
            assert np.array_equal(states[0], states[1])


def test_causal_target_positive_and_gate_refreshes():
    for sched in ("periodic", "jitter50"):
        states, _, ref = probe_pair("causal", sched, CFG, 0, 12345)
        g = gate_channel(CFG)
        assert ref[1, REFRESH_B, g] and not ref[1, REFRESH_A:REFRESH_B, g].any()
        assert ref[0, REFRESH_A, g] and not ref[0, 31:REFRESH_A, g].any()
        v = states[:, T0 + 1:T0 + 51, CFG.m:2 * CFG.m]
        assert np.linalg.norm(v[0] - v[1], axis=-1).max() > 0.1


def test_jitter50_worlds_agree_in_every_observable_before_37():
    for k in range(6):
        states, actions, ref = probe_pair("causal", "jitter50", CFG, k, 12345)
        g = gate_channel(CFG)
        assert ref[0, 30, g] and ref[1, 30, g]
        per = np.array([1, 1, 10, 10, 10, 10])
        tau, stale, ttr = schedule_features(ref, per, states.shape[1])
        held = hold(states, tau)
        assert np.array_equal(held[0, :REFRESH_A], held[1, :REFRESH_A])
        assert np.array_equal(stale[0, :REFRESH_A], stale[1, :REFRESH_A])
        assert np.array_equal(actions[0], actions[1])
        assert np.array_equal(ref[0, :REFRESH_A], ref[1, :REFRESH_A])
        # ... but ttr of the gating channel differs: it alone separates the worlds
        assert ttr[0, 36, g] * 10 == 1 and ttr[1, 36, g] * 10 == 8
        assert not np.array_equal(states[0, REFRESH_A], states[1, REFRESH_A])


def _truth_predictor(ep: Episodes, t0: np.ndarray):
    """Oracle that returns the true next state (it knows the episode and counts its calls)."""
    calls = {"k": 0}

    def predict(window: torch.Tensor) -> torch.Tensor:
        calls["k"] += 1
        out = torch.zeros(window.shape[0], window.shape[1], ep.states_n.shape[-1])
        out[:, -1] = torch.from_numpy(ep.states_n[np.arange(len(t0)), t0 + calls["k"]])
        return out
    return predict


def test_probe_oracle_recovers_target_exactly():
    ds = toy_dataset("causal", "jitter50", 0, 20, CFG)
    norm = Norm.fit(ds, np.arange(16))
    pcfg = ProbeConfig(pairs=3, probe_seed=12345)
    pairs = [probe_pair("causal", "jitter50", CFG, k, pcfg.probe_seed) for k in range(3)]
    st = np.concatenate([p[0] for p in pairs])
    ep = Episodes.build(st, np.concatenate([p[1] for p in pairs]), np.concatenate([p[2] for p in pairs]),
                        ds.periods, norm)
    t0 = np.full(len(st), T0)
    calls = {"n": 0}
    oracles = {}

    def predict(window):
        # one fresh oracle per protocol (each rollout calls 50 times)
        key = calls["n"] // 50
        calls["n"] += 1
        if key not in oracles:
            oracles[key] = _truth_predictor(ep, t0)
        return oracles[key](window)

    rows, traj = probe(predict, "F", norm, "causal", "jitter50", CFG, pcfg)
    by = {(r["protocol"], r["metric"]): r["value"] for r in rows}
    for prot in ("cutoff", "sensor_faithful"):
        assert by[(prot, "target_separation")] > 0.1
        assert np.isclose(by[(prot, "peak_separation")], by[(prot, "target_separation")], rtol=1e-4)
        # trajectories of pair 0, gate velocity v[0] in physical units: the oracle predicts the truth
        tr = traj["protocols"][prot]
        g = gate_channel(CFG)
        assert tr["t"] == list(range(T0 + 1, T0 + 51))
        assert np.allclose(tr["true_A"], pairs[0][0][0, T0 + 1:T0 + 51, g]) and len(tr["pred_B"]) == 50
        assert np.allclose(tr["pred_A"], tr["true_A"], atol=1e-4) and np.allclose(tr["pred_B"], tr["true_B"], atol=1e-4)
    assert traj["refresh_steps"] == [REFRESH_A, REFRESH_B] and traj["refresh"] == {"A": REFRESH_A, "B": REFRESH_B}
    _ = rollout  # imported for API presence
