"""MuJoCo adapters (jobs.envs.mujoco): tier maps against the real envs, async views."""

from __future__ import annotations

import numpy as np
import pytest

from jobs.envs.mujoco import ENVS, OBS_DIM, async_view, check_env, make_env, obs_from_state, periods, tiers
from jobs.seeds import act1_schedule
from jobs.sensing.dataset import Dataset
from jobs.sensing.schedules import SCHEDULES, TIER_PERIODS, episode_refresh_mask, extra_steps


def test_check_env_names_allowed_values():
    assert check_env("Ant-v4") == "Ant-v4"
    with pytest.raises(ValueError, match="allowed: Ant-v4, HalfCheetah-v4, Walker2d-v4"):
        check_env("Hopper-v4")


def test_slow_tier_is_root_velocity():
    ant = tiers("Ant-v4")
    assert [i for i, t in enumerate(ant) if t == "slow"] == list(range(13, 19))
    assert [i for i, t in enumerate(ant) if t == "medium"] == list(range(0, 5))
    for env in ("HalfCheetah-v4", "Walker2d-v4"):
        tier = tiers(env)
        assert [i for i, t in enumerate(tier) if t == "slow"] == [8, 9, 10]
        assert [i for i, t in enumerate(tier) if t == "medium"] == [0, 1]


@pytest.mark.parametrize("env", ENVS)
def test_tier_map_covers_obs_dim(env):
    e = make_env(env, 0)
    obs, _ = e.reset(seed=0)
    assert len(tiers(env)) == obs.shape[0] == OBS_DIM[env] == e.observation_space.shape[0]
    assert set(tiers(env)) == {"fast", "medium", "slow"}
    assert periods(env).tolist() == [TIER_PERIODS[t] for t in tiers(env)]
    e.close()


def _stepped(env: str, n: int = 20):
    e = make_env(env, 0)
    for _ in range(n):
        obs, *_ = e.step(e.action_space.sample())
    return obs, e.unwrapped.data


def test_index_semantics_against_simulator_state():
    obs, data = _stepped("HalfCheetah-v4")
    assert obs[8] == pytest.approx(data.qvel[0])            # root forward velocity
    np.testing.assert_allclose(obs[8:11], data.qvel[0:3])   # rootx, rootz, rooty velocities
    np.testing.assert_allclose(obs[0:2], data.qpos[1:3])    # rootz, rooty
    obs, data = _stepped("Ant-v4")
    np.testing.assert_allclose(obs[13:16], data.qvel[0:3])  # root linear velocity
    np.testing.assert_allclose(obs[13:19], data.qvel[0:6])  # + root angular velocity
    np.testing.assert_allclose(obs[0:5], data.qpos[2:7])    # height + quaternion
    obs, data = _stepped("Walker2d-v4", 5)
    np.testing.assert_allclose(obs[8:11], np.clip(data.qvel[0:3], -10, 10))


@pytest.mark.parametrize("env", ENVS)
def test_obs_from_state_is_the_env_observation(env):
    obs, data = _stepped(env, 5)
    np.testing.assert_array_equal(obs_from_state(env, data.qpos[None], data.qvel[None])[0], obs)


def test_schedule_entropy():
    assert act1_schedule(2, "jitter50") == [2, 0, 2]
    assert act1_schedule(0, "periodic") == [0, 0, 0]
    with pytest.raises(ValueError, match="allowed: periodic, jitter10, jitter50"):
        async_view(_raw(), "jitter20", 0)


def _raw(env: str = "Ant-v4", n: int = 4, T: int = 40) -> Dataset:
    rng = np.random.default_rng(0)
    D = OBS_DIM[env]
    per = periods(env)
    return Dataset(rng.standard_normal((n, T + 1, D)).astype(np.float32),
                   rng.standard_normal((n, T, 8)).astype(np.float32), np.full(n, T, np.int64), per,
                   tiers(env), np.ones((n, T + 1 + extra_steps(per, "periodic"), D), bool), {"env": env})


def _features_by_hand(states: np.ndarray, mask: np.ndarray, per: np.ndarray):
    T1, D = states.shape
    held, stale, ttr = (np.zeros((T1, D), np.float32) for _ in range(3))
    for i in range(D):
        times = np.flatnonzero(mask[:, i])
        for t in range(T1):
            last = times[times <= t].max()
            nxt = times[times > t].min()
            held[t, i], stale[t, i], ttr[t, i] = states[last, i], (t - last) / per[i], (nxt - t) / per[i]
    return held, stale, ttr


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_schedule_reconstructed_from_seed_and_episode(schedule):
    raw = _raw()
    view = async_view(raw, schedule, 2)
    assert view.meta["schedule"] == schedule and view.meta["schedule_entropy"] == act1_schedule(2, schedule)
    assert view.states is raw.states and view.meta["env"] == "Ant-v4"
    held, stale, ttr = view.features()
    for e in range(raw.n_episodes):
        mask = episode_refresh_mask(schedule, raw.periods, raw.n_steps, act1_schedule(2, schedule), e)
        np.testing.assert_array_equal(view.refresh[e], mask)
        h, s, r = _features_by_hand(raw.states[e], mask, raw.periods)
        np.testing.assert_array_equal(held[e], h)
        np.testing.assert_allclose(stale[e], s, rtol=1e-6)
        np.testing.assert_allclose(ttr[e], r, rtol=1e-6)
    assert (view.refresh[:, 0]).all()                                   # complete first observation
    assert (view.refresh[:, :, [i for i, t in enumerate(raw.tiers) if t == "fast"]]).all()
    assert not np.array_equal(async_view(raw, schedule, 3).refresh, view.refresh)  # seed matters


def test_mujoco_warnings_do_not_litter_the_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    make_env("HalfCheetah-v4", 0).close()  # its v4 XML triggers MuJoCo's `settotalmass` warning
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
