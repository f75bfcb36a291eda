"""Rollout evaluation (jobs.rollout, jobs.evaluate): protocols, scoring, ZOH baseline."""

import numpy as np
import pytest
import torch

from jobs.envs.latched import LatchedConfig, toy_dataset
from jobs.evaluate import evaluate, tier_scores
from jobs.rollout import Episodes, rollout, start_points
from jobs.sensing.dataset import Norm, split_episodes
from jobs.sensing.rungs import token_dim

CFG = LatchedConfig(m=2, alpha=0.9, dt=0.1, n_steps=100)   # the paper's latched system (configs/paper.yaml act3.toy)


@pytest.fixture(scope="module")
def data():
    ds = toy_dataset("causal", "jitter50", 1, 30, CFG)
    split = split_episodes(ds.n_episodes)
    return ds, Norm.fit(ds, split["train"]), split


class Oracle:
    """Returns the true next state: it knows the rows' episodes and start points and counts calls."""

    def __init__(self, ep: Episodes, t0: np.ndarray, horizon: int):
        self.ep, self.t0, self.h, self.k = ep, t0, horizon, 0

    def __call__(self, window: torch.Tensor) -> torch.Tensor:
        self.k = self.k % self.h + 1
        out = torch.zeros(window.shape[0], window.shape[1], self.ep.states_n.shape[-1])
        out[:, -1] = torch.from_numpy(self.ep.states_n[np.arange(len(self.t0)), self.t0 + self.k])
        return out


def held_value_model(n_channels: int):
    """Predicts 'no change': the held observation in its own last token (the first D inputs)."""
    return lambda window: window[..., :n_channels].clone()


def test_oracle_scores_skill_one_and_held_model_zero_under_cutoff(data):
    ds, norm, split = data
    ep_idx, t0 = start_points(ds.lengths, split["test"], stride=7, horizon=50)
    ep = Episodes.build(ds.states[ep_idx], ds.actions[ep_idx], ds.refresh[ep_idx], ds.periods, norm)
    for protocol in ("sensor_faithful", "cutoff"):
        preds = rollout(Oracle(ep, t0, 50), "F", ep, t0, 50, protocol).numpy()
        rows = tier_scores(preds, ep, t0, ds.tiers, protocol)
        skill = [r["value"] for r in rows if r["metric"] == "zoh_skill"]
        assert np.allclose(skill, 1.0)
        assert all(r["value"] > 0 for r in rows if r["metric"] == "mse_zoh" and r["horizon"] >= 2)
    for rung in ("A-ZOH", "F"):
        preds = rollout(held_value_model(ds.n_channels), rung, ep, t0, 50, "cutoff").numpy()
        rows = tier_scores(preds, ep, t0, ds.tiers, "cutoff")
        skill = np.array([r["value"] for r in rows if r["metric"] == "zoh_skill"])
        assert np.array_equal(skill, np.zeros_like(skill))          # exactly 0: it is the ZOH baseline


def test_sensor_faithful_writes_truth_only_on_refresh(data):
    ds, norm, split = data
    ep_idx, t0 = start_points(ds.lengths, split["test"][:2], stride=50, horizon=50)
    ep = Episodes.build(ds.states[ep_idx], ds.actions[ep_idx], ds.refresh[ep_idx], ds.periods, norm)
    # the held-value model under sensor_faithful predicts, for step t0+k, the buffer after step t0+k-1:
    # the true value of each channel at its latest refresh <= t0+k-1 (= the data's held value there)
    preds = rollout(held_value_model(ds.n_channels), "F", ep, t0, 50, "sensor_faithful").numpy()
    for b in range(len(t0)):
        for k in range(1, 51):
            assert np.allclose(preds[b, k - 1], ep.held_n[b, t0[b] + k - 1])


def test_scores_hand_worked():
    # one row, one slow channel, horizon 2: truth 1, 2; held at t0 = 0; predictions 1, 1
    states = np.array([[[0.0], [0.0], [1.0], [2.0]]], np.float32)
    refresh = np.zeros((1, 8, 1), bool)
    refresh[0, 0] = True
    refresh[0, 6] = True
    ep = Episodes.build(states, np.zeros((1, 3, 1), np.float32), refresh, np.array([10]), Norm(np.zeros(1), np.ones(1)))
    preds = np.array([[[1.0], [1.0]]], np.float32)
    rows = tier_scores(preds, ep, np.array([1]), ("slow",), "cutoff")
    by = {(r["metric"], r["horizon"]): r["value"] for r in rows}
    assert by[("mse_model", 1)] == 0.0 and by[("mse_model", 2)] == 1.0
    assert by[("mse_zoh", 1)] == 1.0 and by[("mse_zoh", 2)] == 4.0
    assert by[("zoh_skill", 1)] == 1.0 and by[("zoh_skill", 2)] == 0.75
    # transition entries: |truth - held at t0+k| > 0.25 -> both steps; errors 0 and 1
    assert by[("transition_mse", 1)] == 0.0 and by[("transition_mse", 2)] == 1.0


def test_evaluate_rows_cover_protocols_tiers_horizons(data):
    ds, norm, split = data
    rows = evaluate(held_value_model(ds.n_channels), "A-ZOH", norm, ds, split["test"], stride=10, horizon=50)
    keys = {(r["protocol"], r["tier"], r["horizon"], r["metric"]) for r in rows}
    assert len(keys) == len(rows) == 2 * 2 * 50 * 4     # toy has fast + slow tiers
    assert token_dim("A-ZOH", 6, 2) == 8


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_faithful_predictions_equal_the_step_loop(data, precision):
    """Each distinct data window scored once gives exactly the step loop's sensor_faithful predictions,
    for overlapping horizons (stride < H), any chunking, and start points in any order."""
    from jobs.device import predictor
    from jobs.models.gpt import WorldModel, WorldModelConfig
    from jobs.rollout import faithful_predictions

    ds, norm, split = data
    model = WorldModel(WorldModelConfig(token_dim("F", ds.n_channels, ds.n_actions), ds.n_channels, 32, 2, 2, 32),
                       torch.Generator().manual_seed(3)).eval()
    predict = predictor(model, precision)
    ep = Episodes.build(ds.states, ds.actions, ds.refresh, ds.periods, norm)
    for stride, horizon in ((7, 20), (20, 20), (3, 12)):
        ep_idx, t0 = start_points(ds.lengths, split["test"], stride=stride, horizon=horizon)
        order = np.random.default_rng(stride).permutation(len(t0))            # rows need not be sorted
        ep_idx, t0 = ep_idx[order], t0[order]
        with torch.no_grad():
            loop = rollout(predict, "F", ep.take(ep_idx), t0, horizon, "sensor_faithful")
            for batch in (1, 37, 256, 10_000):
                got = faithful_predictions(predict, "F", ep, t0, horizon, episode=ep_idx, batch=batch)
                assert got.shape == loop.shape == (len(t0), horizon, ds.n_channels)
                assert torch.equal(got, loop), (stride, horizon, batch)
    # episodes of different usable lengths (start points end earlier in some) and a 16-step context
    small = WorldModel(WorldModelConfig(token_dim("F", ds.n_channels, ds.n_actions), ds.n_channels, 16, 1, 2, 16),
                       torch.Generator().manual_seed(5)).eval()
    lengths = ds.lengths - (np.arange(ds.n_episodes) * 7) % 40
    ep_idx, t0 = start_points(lengths, split["test"], stride=6, horizon=15, context=16)
    assert len(set(lengths[split["test"]])) > 1 and t0.min() == 15
    with torch.no_grad():
        loop = rollout(predictor(small, precision), "F", ep.take(ep_idx), t0, 15, "sensor_faithful", 16)
        got = faithful_predictions(predictor(small, precision), "F", ep, t0, 15, 16, episode=ep_idx, batch=50)
    assert torch.equal(got, loop)
    calls = []
    def counting(window):
        calls.append(window.shape[0])
        return predict(window)
    ep_idx, t0 = start_points(ds.lengths, split["test"], stride=5, horizon=20)
    faithful_predictions(counting, "F", ep, t0, 20, episode=ep_idx, batch=10_000)
    # hand count: per episode the windows end at t0..t0+19 for t0 = 31, 36, ..., i.e. 31..last t0 + 19
    expected = sum(len(range(31, int(ds.lengths[e]) - 20 + 1, 5)) and
                   (max(range(31, int(ds.lengths[e]) - 20 + 1, 5)) + 20 - 31) for e in split["test"])
    assert calls == [expected] and expected < len(t0) * 20
    with pytest.raises(ValueError, match="start points"):
        faithful_predictions(predict, "F", ep, np.array([5]), 20, episode=np.array([0]))


def test_evaluate_sensor_faithful_rows_equal_the_step_loop(data):
    """`evaluate` (faithful windows once) gives the rows tier_scores gives on the step loop's predictions."""
    from jobs.device import predictor
    from jobs.models.gpt import WorldModel, WorldModelConfig

    ds, norm, split = data
    model = WorldModel(WorldModelConfig(token_dim("F-blind", ds.n_channels, ds.n_actions), ds.n_channels, 32, 2, 2, 32),
                       torch.Generator().manual_seed(4)).eval()
    predict = predictor(model, "bf16")
    rows = evaluate(predict, "F-blind", norm, ds, split["test"], stride=10, horizon=30, protocols=("sensor_faithful",))
    ep_idx, t0 = start_points(ds.lengths, split["test"], 10, 30)
    ep = Episodes.build(ds.states, ds.actions, ds.refresh, ds.periods, norm).take(ep_idx)
    with torch.no_grad():
        loop = rollout(predict, "F-blind", ep, t0, 30, "sensor_faithful").numpy()
    want = tier_scores(loop, ep, t0, ds.tiers, "sensor_faithful")
    strip = lambda rs: [{k: v for k, v in r.items() if k != "value"} for r in rs]   # noqa: E731
    assert strip(rows) == strip(want)
    np.testing.assert_array_equal([r["value"] for r in rows], [r["value"] for r in want])   # NaN == NaN here
