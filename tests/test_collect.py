"""Act 1 data collection (jobs.collect) on the real MuJoCo envs with tiny budgets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jobs.collect import collect, dataset_stats, episode_seeds
from jobs.envs.mujoco import async_view, make_env, periods, tiers
from jobs.policy import export_policy, load_policy, train_policy


def _untrained(env: str, workdir: Path) -> Path:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", make_env(env, 0), seed=0, device="cpu", policy_kwargs={"net_arch": [32, 32]})
    export_policy(model, workdir, env)
    return workdir


@pytest.fixture(scope="module")
def policies(tmp_path_factory) -> dict[str, Path]:
    return {env: _untrained(env, tmp_path_factory.mktemp(env)) for env in ("HalfCheetah-v4", "Walker2d-v4")}


def test_collect_shapes_lengths_and_replay(policies):
    ds = collect("HalfCheetah-v4", policies["HalfCheetah-v4"], 3, 50, seed=0, deterministic=False)
    assert ds.states.shape == (3, 51, 17) and ds.actions.shape == (3, 50, 6)
    assert ds.states.dtype == np.float32 and ds.actions.dtype == np.float32
    assert ds.lengths.tolist() == [50, 50, 50]                    # HalfCheetah never terminates
    assert ds.tiers == tiers("HalfCheetah-v4") and ds.periods.tolist() == periods("HalfCheetah-v4").tolist()
    assert ds.refresh.all() and ds.refresh.shape[:2] == (3, 51 + 11)
    assert ds.meta["env"] == "HalfCheetah-v4" and len(ds.meta["returns"]) == 3 and not ds.meta["deterministic"]
    assert ds.meta["mean_return"] == pytest.approx(np.mean(ds.meta["returns"]))
    # actions[t] drives s_t -> s_{t+1}: replaying episode 1 from its reset seed gives the same states
    env = make_env("HalfCheetah-v4", 99)
    obs, _ = env.reset(seed=episode_seeds(0, 1)[0])
    np.testing.assert_array_equal(ds.states[1, 0], obs.astype(np.float32))
    ret = 0.0
    for t in range(50):
        obs, r, *_ = env.step(ds.actions[1, t])
        ret += r
        np.testing.assert_array_equal(ds.states[1, t + 1], obs.astype(np.float32))
    assert ret == pytest.approx(ds.meta["returns"][1])


def test_early_termination_kept_and_padded(policies):
    ds = collect("Walker2d-v4", policies["Walker2d-v4"], 3, 50, seed=0, deterministic=False)
    assert (ds.lengths < 50).all() and all(ds.meta["terminated"])  # an untrained walker falls
    T = ds.n_steps
    assert T == ds.lengths.max()
    for e, L in enumerate(ds.lengths):
        assert (ds.states[e, L:] == ds.states[e, L]).all()          # padding repeats the last state
        assert (ds.actions[e, L:] == 0).all()
    stats = dataset_stats(ds)
    assert stats["episodes"] == 3 and stats["transitions"] == ds.lengths.sum()
    assert stats["min_length"] == ds.lengths.min() and stats["max_length"] == T
    assert stats["mean_return"] == ds.meta["mean_return"]
    assert {"std_fast", "std_medium", "std_slow"} <= set(stats) and stats["std_slow"] > 0


def test_same_seed_same_dataset(policies):
    path = policies["Walker2d-v4"]
    a, b = (collect("Walker2d-v4", path, 3, 50, seed=5, deterministic=False) for _ in range(2))
    for name in ("states", "actions", "lengths", "refresh"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.meta == b.meta
    c = collect("Walker2d-v4", path, 3, 50, seed=6, deterministic=False)
    assert not np.array_equal(a.states[:, 0], c.states[:, 0])


def test_deterministic_actions_are_the_actor_mean(policies):
    path = policies["HalfCheetah-v4"]
    ds = collect("HalfCheetah-v4", path, 2, 20, seed=0, deterministic=True)
    policy = load_policy(path)
    np.testing.assert_allclose(ds.actions[0], policy(ds.states[0, :20]), atol=1e-6)
    sampled = collect("HalfCheetah-v4", path, 2, 20, seed=0, deterministic=False)
    np.testing.assert_array_equal(sampled.states[:, 0], ds.states[:, 0])  # same starts, other actions
    assert np.abs(sampled.actions - ds.actions).max() > 1e-2


def test_bad_input(policies):
    with pytest.raises(ValueError, match="trained on HalfCheetah-v4"):
        collect("Walker2d-v4", policies["HalfCheetah-v4"], 3, 50, seed=0)
    with pytest.raises(ValueError, match="collect.episodes"):
        collect("HalfCheetah-v4", policies["HalfCheetah-v4"], 0, 50, seed=0)


def test_trained_policy_to_async_view(tmp_path):
    out = train_policy("HalfCheetah-v4", 300, 0, tmp_path, checkpoint_every=300, eval_every=300, eval_episodes=1,
                       sac_kwargs={"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 32})
    assert out.timesteps == 300
    raw = collect("HalfCheetah-v4", tmp_path, 3, 40, seed=1, deterministic=False)
    assert raw.meta["policy"]["timesteps"] == 300
    view = async_view(raw, "jitter50", 1)
    held, stale, ttr = view.features()
    assert held.shape == stale.shape == ttr.shape == (3, 41, 17)
    assert (stale[:, :, 8:11] > 0).any() and (stale[:, :, 11:] == 0).all()


def test_latched_collection_takes_commands_only_at_gate_refreshes(policies):
    """The latch of Act 1's positive control: replaying the recorded commands through the latch built from
    `async_view`'s own refresh mask (the one the model sees) gives the recorded states exactly, and replaying
    them unlatched does not; the commands are the policy's, recorded whether or not they were taken."""
    from jobs.collect import Latch

    latch = Latch("jitter50", 1, 8)                        # obs 8: HalfCheetah's root x velocity (slow tier)
    ds = collect("HalfCheetah-v4", policies["HalfCheetah-v4"], 2, 60, seed=0, latch=latch)
    free = collect("HalfCheetah-v4", policies["HalfCheetah-v4"], 2, 60, seed=0)
    np.testing.assert_array_equal(ds.states[:, 0], free.states[:, 0])          # same resets
    assert not np.array_equal(ds.states, free.states)                          # the latch changed the dynamics
    gate = async_view(ds, "jitter50", 1).refresh[:, :, 8]                      # what the model will be shown
    taken = gate[:, 1:61]                                                      # the command of t is taken iff gate[t + 1]
    assert 0 < taken.mean() < 0.25                                             # a slow channel: about every 10th step
    assert ds.meta["latch"] == {"schedule": "jitter50", "schedule_seed": 1, "gate_channel": 8,
                                "taken_share": pytest.approx(taken.mean())}
    for e in range(2):
        env = make_env("HalfCheetah-v4", 99)
        obs, _ = env.reset(seed=episode_seeds(0, e)[0])
        applied, unlatched_differs = np.zeros(6, np.float32), False
        for t in range(60):
            if taken[e, t]:
                applied = ds.actions[e, t]
            unlatched_differs |= not np.array_equal(applied, ds.actions[e, t])
            obs, *_ = env.step(applied)
            np.testing.assert_array_equal(ds.states[e, t + 1], obs.astype(np.float32))
        assert unlatched_differs
    with pytest.raises(ValueError, match="fast channel"):
        collect("HalfCheetah-v4", policies["HalfCheetah-v4"], 2, 60, seed=0, latch=Latch("jitter50", 1, 12))
