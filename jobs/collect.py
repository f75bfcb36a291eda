"""Act 1 data: full-rate episodes of the trained SAC policy in the real MuJoCo env (SPEC §5).

The dataset records the full-rate state s_t = obs_t of every step and the action a_t that drives
s_t -> s_{t+1}; its refresh mask is all-True (full rate). The asynchronous views of the grid are
attached afterwards by `jobs.envs.mujoco.async_view`, so one collection serves every schedule.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jobs.envs.mujoco import check_env, make_env, periods, tiers
from jobs.policy import load_policy
from jobs.sensing.dataset import Dataset
from jobs.sensing.schedules import extra_steps


def episode_seeds(seed: int, episode: int) -> tuple[int, np.random.Generator]:
    """(env reset seed, action-noise generator) of one episode, from (seed, episode) alone."""
    ss = np.random.SeedSequence([int(seed), int(episode)])
    reset_ss, noise_ss = ss.spawn(2)
    return int(reset_ss.generate_state(1)[0]), np.random.default_rng(noise_ss)


def collect(env_name: str, policy_dir: Path, n_episodes: int, max_steps: int, seed: int,
            deterministic: bool = False, terminate_when_unhealthy: bool = True) -> Dataset:
    """Roll the exported SAC actor in `policy_dir` for `n_episodes` episodes of up to `max_steps`.

    Early terminations are kept (shorter `lengths`; padding repeats the last state, actions 0).

    Actions: `deterministic=False` (the default we use) samples SAC's own behaviour policy,
    a = tanh(mu + std * eps), with eps from a generator seeded by (seed, episode). Reasons: it is
    the distribution the policy was trained and evaluated on during learning ("data from that
    policy"), it stays on the control state-action distribution, and its action noise excites the
    dynamics around the mean action, so the world model sees how the next state depends on the
    action rather than one nearly repeated trajectory (MuJoCo is deterministic; with the mean
    action episodes differ only by the reset noise). That neighbourhood of pi(s) is also where
    Act 2's planner searches (residuals around pi). `deterministic=True` uses tanh(mu) instead.

    Every episode is reproducible from (seed, episode index): its reset seed and noise stream come
    from `episode_seeds`. Returns a Dataset with meta {env, seed, deterministic, max_steps,
    returns, mean_return, terminated, policy}.
    """
    check_env(env_name)
    if n_episodes < 1:
        raise ValueError(f"collect.episodes must be >= 1, got {n_episodes}")
    if max_steps < 1:
        raise ValueError(f"collect.max_steps must be >= 1, got {max_steps}")
    policy = load_policy(Path(policy_dir))
    if policy.meta["env"] != env_name:
        raise ValueError(f"policy in {policy_dir} was trained on {policy.meta['env']}, not {env_name}")
    env = make_env(env_name, seed, max_episode_steps=max_steps, terminate_when_unhealthy=terminate_when_unhealthy)
    episodes, returns, terminated = [], [], []
    for e in range(n_episodes):
        reset_seed, rng = episode_seeds(seed, e)
        obs, _ = env.reset(seed=reset_seed)
        states, actions, ret = [np.asarray(obs, np.float32)], [], 0.0
        while True:
            o = states[-1][None]
            a = (policy(o) if deterministic else policy.sample(o, rng))[0].astype(np.float32)
            obs, reward, term, trunc, _ = env.step(a)
            states.append(np.asarray(obs, np.float32))
            actions.append(a)
            ret += float(reward)
            if term or trunc:
                break
        episodes.append((np.stack(states), np.stack(actions)))
        returns.append(ret)
        terminated.append(bool(term))
    env.close()

    lengths = np.asarray([len(a) for _, a in episodes], dtype=np.int64)
    T, D, A = int(lengths.max()), episodes[0][0].shape[1], episodes[0][1].shape[1]
    S = np.empty((n_episodes, T + 1, D), np.float32)
    U = np.zeros((n_episodes, T, A), np.float32)
    for i, (s, a) in enumerate(episodes):
        S[i, : len(s)] = s
        S[i, len(s):] = s[-1]  # padding repeats the last valid state
        U[i, : len(a)] = a
    per = periods(env_name)
    refresh = np.ones((n_episodes, T + 1 + extra_steps(per, "periodic"), D), dtype=bool)
    meta = {
        "env": env_name, "seed": int(seed), "deterministic": bool(deterministic), "max_steps": int(max_steps),
        "schedule": "full_rate", "returns": returns, "mean_return": float(np.mean(returns)),
        "terminated": terminated,
        "policy": {k: policy.meta[k] for k in ("timesteps", "seed", "final_eval_return") if k in policy.meta},
    }
    return Dataset(S, U, lengths, per, tiers(env_name), refresh, meta)


def dataset_stats(ds: Dataset) -> dict[str, float]:
    """Summary for logging: episodes, transitions, length mean/min/max, mean return and, per tier,
    the mean over its channels of the channel std over valid states (`std_<tier>`)."""
    valid = np.arange(ds.n_steps + 1)[None, :] <= ds.lengths[:, None]  # (N, T+1): s_0..s_L exist
    x = ds.states[valid].astype(np.float64)  # (n_valid_states, D)
    std = x.std(axis=0)
    out: dict[str, float] = {
        "episodes": float(ds.n_episodes), "transitions": float(ds.lengths.sum()),
        "mean_length": float(ds.lengths.mean()), "min_length": float(ds.lengths.min()),
        "max_length": float(ds.lengths.max()),
    }
    if "mean_return" in ds.meta:
        out["mean_return"] = float(ds.meta["mean_return"])
    for tier in ("fast", "medium", "slow"):
        idx = [i for i, t in enumerate(ds.tiers) if t == tier]
        if idx:
            out[f"std_{tier}"] = float(std[idx].mean())
    return out
