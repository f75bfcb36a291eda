"""Act 1 data: full-rate episodes of the exported SAC actor in the real MuJoCo env.

The dataset holds the state s_t = obs_t of every step and the action a_t that drives s_t -> s_{t+1},
with an all-True refresh mask; the asynchronous views are attached later (`jobs.envs.mujoco.async_view`).
Episode e is reproducible from (seed, e) alone.

A `Latch` makes the collection Act 1's positive control: the actuators take the policy's command a_t
only when the gate channel refreshes at t+1 under the given schedule realisation (the same one
`async_view(raw, schedule, schedule_seed)` later shows the model) and hold the last taken command in
between (0 before the first). The dataset records the commanded a_t, as Act 3's causal world does,
so only the refresh timing tells when a command takes effect.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jobs.envs.mujoco import check_env, make_env, periods, tiers
from jobs.names import SCHEDULES, check
from jobs.policy import load_policy
from jobs.seeds import act1_schedule, stream
from jobs.sensing.dataset import Dataset
from jobs.sensing.schedules import episode_refresh_mask, extra_steps


@dataclass(frozen=True)
class Latch:
    """A refresh-gated actuator latch: channel `gate_channel` under `schedule` seeded by `schedule_seed`."""

    schedule: str
    schedule_seed: int
    gate_channel: int

    def gate(self, periods: np.ndarray, max_steps: int, episode: int) -> np.ndarray:
        """bool (max_steps + 1 + E,): does the gate channel refresh at step t (the `async_view` mask's column)."""
        entropy = act1_schedule(self.schedule_seed, check("schedule", self.schedule, SCHEDULES))
        return episode_refresh_mask(self.schedule, periods, max_steps, entropy, episode)[:, self.gate_channel]


def episode_seeds(seed: int, episode: int) -> tuple[int, np.random.Generator]:
    """(env reset seed, action-noise generator) of one episode, from (seed, episode) alone."""
    reset_ss, noise_ss = stream(seed, episode).spawn(2)
    return int(reset_ss.generate_state(1)[0]), np.random.default_rng(noise_ss)


def collect(env_name: str, policy_dir: Path, n_episodes: int, max_steps: int, seed: int,
            deterministic: bool = False, terminate_when_unhealthy: bool = True, latch: Latch | None = None) -> Dataset:
    """Roll the exported SAC actor in `policy_dir` for `n_episodes` episodes of up to `max_steps`.

    Early terminations are kept (shorter `lengths`; padding repeats the last state, actions 0).
    Actions are SAC's behaviour policy tanh(mu + std * eps), eps from the episode's noise stream
    (`episode_seeds`), or tanh(mu) when `deterministic`. With `latch`, the env steps with the latched
    command (module docstring) and meta gains `latch` (its fields and the share of steps whose applied
    command changed). Returns a Dataset with meta {env, seed, deterministic, max_steps, schedule,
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
    env_periods = periods(env_name)
    if latch is not None and env_periods[latch.gate_channel] == 1:
        raise ValueError(f"latch.gate_channel {latch.gate_channel} of {env_name} refreshes every step (a fast channel)")
    env = make_env(env_name, seed, max_episode_steps=max_steps, terminate_when_unhealthy=terminate_when_unhealthy)
    episodes, returns, terminated, changes = [], [], [], 0
    for e in range(n_episodes):
        reset_seed, rng = episode_seeds(seed, e)
        obs, _ = env.reset(seed=reset_seed)
        gate = None if latch is None else latch.gate(env_periods, max_steps, e)
        states, actions, ret = [np.asarray(obs, np.float32)], [], 0.0
        applied = np.zeros(env.action_space.shape, np.float32)   # the latch holds 0 until its first refresh
        while True:
            state = states[-1][None]
            action = (policy(state) if deterministic else policy.sample(state, rng))[0].astype(np.float32)
            t = len(actions)
            if gate is None or gate[t + 1]:
                changes += gate is not None
                applied = action
            obs, reward, term, trunc, _ = env.step(applied)
            states.append(np.asarray(obs, np.float32))
            actions.append(action)      # the command, not the applied action (the latch is the model's to learn)
            ret += float(reward)
            if term or trunc:
                break
        episodes.append((np.stack(states), np.stack(actions)))
        returns.append(ret)
        terminated.append(bool(term))
    env.close()

    lengths = np.asarray([len(a) for _, a in episodes], dtype=np.int64)
    n_steps, state_dim, act_dim = int(lengths.max()), episodes[0][0].shape[1], episodes[0][1].shape[1]
    padded_states = np.empty((n_episodes, n_steps + 1, state_dim), np.float32)
    padded_actions = np.zeros((n_episodes, n_steps, act_dim), np.float32)
    for i, (s, a) in enumerate(episodes):
        padded_states[i, : len(s)] = s
        padded_states[i, len(s):] = s[-1]  # padding repeats the last valid state
        padded_actions[i, : len(a)] = a
    refresh = np.ones((n_episodes, n_steps + 1 + extra_steps(env_periods, "periodic"), state_dim), dtype=bool)
    meta = {
        "env": env_name, "seed": int(seed), "deterministic": bool(deterministic), "max_steps": int(max_steps),
        "schedule": "full_rate", "returns": returns, "mean_return": float(np.mean(returns)),
        "terminated": terminated,
        "policy": {k: policy.meta[k] for k in ("timesteps", "seed", "final_eval_return") if k in policy.meta},
    }
    if latch is not None:
        meta["latch"] = {"schedule": latch.schedule, "schedule_seed": int(latch.schedule_seed),
                         "gate_channel": int(latch.gate_channel), "taken_share": changes / float(lengths.sum())}
    return Dataset(padded_states, padded_actions, lengths, env_periods, tiers(env_name), refresh, meta)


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
