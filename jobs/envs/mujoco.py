"""MuJoCo adapters of Act 1: env construction, observation layout, tier maps and async views.

Tier maps by sensor semantics (our choice). Index semantics, verified against the
gymnasium 1.4 sources (`gymnasium/envs/mujoco/*_v4.py`, `_get_obs`) with the default
`exclude_current_positions_from_observation=True` (and `use_contact_forces=False` for Ant):

- `Ant-v4` obs (27) = qpos[2:] (13: root z, root quaternion w,x,y,z, 8 hip/ankle angles) then
  qvel (14: root linear velocity x,y,z, root angular velocity x,y,z, 8 joint velocities).
  medium = obs 0-4 (height + orientation), slow = obs 13-18 (qvel[0:6]), fast = the rest.
- `HalfCheetah-v4` obs (17) = qpos[1:] (8: rootz, rooty, 6 joint angles) then qvel (9: rootx,
  rootz, rooty velocities, 6 joint velocities). medium = obs 0-1, slow = obs 8-10, fast = the rest.
- `Walker2d-v4`: the same layout as HalfCheetah, except that qvel is clipped to [-10, 10] in the
  observation (so the recorded slow channels are clipped velocities).

The state of the world model is the observation vector itself (s_t = obs_t).
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import mujoco
import numpy as np

from jobs.envs.spaces import ACT_DIM, OBS_DIM, TIER_RANGES  # noqa: F401  (re-exported)
from jobs.names import ENVS, SCHEDULES, check
from jobs.seeds import act1_schedule
from jobs.sensing.dataset import Dataset
from jobs.sensing.schedules import TIER_PERIODS, refresh_mask


def check_env(name: str) -> str:
    """Return `name` if it is a supported env, else raise ValueError naming the allowed values."""
    return check("env", name, ENVS)


def obs_from_state(env: str, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """The observation (the layout above, gymnasium v4 `_get_obs` with default flags) of batched
    qpos (N, nq) and qvel (N, nv) -> (N, obs_dim)."""
    check_env(env)
    if env == "Ant-v4":
        return np.concatenate([qpos[:, 2:], qvel], axis=1)
    if env == "Walker2d-v4":
        return np.concatenate([qpos[:, 1:], np.clip(qvel, -10, 10)], axis=1)
    return np.concatenate([qpos[:, 1:], qvel], axis=1)


def _mujoco_warning(message: str) -> None:
    category = DeprecationWarning if "deprecated" in message else RuntimeWarning
    warnings.warn(f"MuJoCo: {message.strip()}", category, stacklevel=2)


def route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to Python `warnings` instead of `MUJOCO_LOG.TXT` in the cwd.

    MuJoCo's default handler appends to that file wherever a job happens to run; a handler
    that someone else installed is left alone.
    """
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


HEALTH_TERMINATING = ("Ant-v4", "Walker2d-v4")  # envs with gymnasium's `terminate_when_unhealthy`


def make_env(name: str, seed: int, max_episode_steps: int | None = None,
             terminate_when_unhealthy: bool = True) -> gym.Env:
    """A gymnasium MuJoCo env, reset once with `seed` (and its action space seeded).

    `terminate_when_unhealthy=False` (Ant, Walker2d only) keeps tiny-budget policies' episodes
    long enough for 50-step rollouts; the smoke profile uses it, `local` and `paper` do not.

    Later `reset()` calls without a seed continue the env's own seeded stream. The v4
    deprecation warnings (gymnasium's and the v4 XML's `settotalmass`) are silenced: v4 is the
    version the paper uses.
    """
    check_env(name)
    route_mujoco_warnings()
    kwargs: dict = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    if not terminate_when_unhealthy and name in HEALTH_TERMINATING:
        kwargs["terminate_when_unhealthy"] = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gym.make(name, **kwargs)
        env.reset(seed=int(seed))
    env.action_space.seed(int(seed))
    return env


def tiers(env: str) -> tuple[str, ...]:
    """Tier name of every observation channel, length obs_dim."""
    check_env(env)
    out = ["fast"] * OBS_DIM[env]
    for tier, (lo, hi) in TIER_RANGES[env].items():
        out[lo:hi] = [tier] * (hi - lo)
    return tuple(out)


def periods(env: str) -> np.ndarray:
    """Nominal refresh period of every channel: (obs_dim,) int64."""
    return np.asarray([TIER_PERIODS[t] for t in tiers(env)], dtype=np.int64)


def async_view(raw: Dataset, schedule: str, seed: int) -> Dataset:
    """The full-rate dataset seen through `schedule`, seeded by `seed`.

    Episode e's refresh mask is `episode_refresh_mask(schedule, periods, T, entropy, e)` with
    `entropy = jobs.seeds.act1_schedule(seed, schedule)`: reproducible from (seed, episode) alone.
    """
    entropy = act1_schedule(seed, check("schedule", schedule, SCHEDULES))
    mask = refresh_mask(schedule, raw.periods, raw.n_steps, entropy, raw.n_episodes)
    return raw.with_refresh(mask, schedule=schedule, schedule_seed=int(seed), schedule_entropy=entropy)
