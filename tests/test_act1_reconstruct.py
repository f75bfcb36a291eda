"""An Act 1 episode's schedule is reproducible from (seed, episode index) alone and matches the
features the training consumed (no hidden global RNG)."""

import numpy as np
import torch

from jobs.envs.mujoco import async_view, periods, tiers
from jobs.sensing.dataset import Dataset, Norm
from jobs.sensing.features import hold, schedule_features
from jobs.sensing.rungs import encode
from jobs.sensing.schedules import episode_refresh_mask
from jobs.train import build_sequences


def raw_halfcheetah(n=6, T=90):
    rng = np.random.default_rng(0)
    D, A = 17, 6
    states = rng.standard_normal((n, T + 1, D)).astype(np.float32)
    actions = rng.uniform(-1, 1, (n, T, A)).astype(np.float32)
    per = periods("HalfCheetah-v4")
    return Dataset(states, actions, np.full(n, T), per, tiers("HalfCheetah-v4"), np.ones((n, T + 30, D), bool),
                   {"env": "HalfCheetah-v4"})


def test_training_tokens_rebuilt_from_seed_and_episode_index():
    raw = raw_halfcheetah()
    view = async_view(raw, "jitter50", seed=2)
    norm = Norm.fit(view, np.arange(4))
    seqs = build_sequences(view, "F", norm, 32, torch.device("cpu"))
    for e in (0, 3, 5):
        # rebuild episode e from nothing but (seed=2, schedule, e) and the raw states/actions
        mask = episode_refresh_mask("jitter50", raw.periods, raw.n_steps, [2, 0, 2], e)
        tau, stale, ttr = schedule_features(mask, raw.periods, raw.n_steps + 1)
        held = hold(raw.states[e], tau)
        tok = encode("F", torch.from_numpy(norm.apply(held[:-1]).astype(np.float32)), torch.from_numpy(stale[:-1]),
                     torch.from_numpy(ttr[:-1]), torch.from_numpy(raw.actions[e]))
        assert torch.equal(seqs.x[e, : raw.n_steps], tok)
    slow = [i for i, t in enumerate(view.tiers) if t == "slow"]
    assert slow == [8, 9, 10]
    assert not np.array_equal(view.refresh[0][:, 8], view.refresh[1][:, 8])   # episodes differ
