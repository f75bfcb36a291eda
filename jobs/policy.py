"""SAC behaviour policy: resumable stable-baselines3 training and a pickle-free exported actor.

`train_policy` trains SAC in chunks of `checkpoint_every` env steps, saving a resume point
(`jobs.sac_checkpoint`) after each; every chunk starts from a reset env and RNGs re-seeded from
(seed, chunk start), so a run stopped and resumed at a chunk boundary equals an uninterrupted one.
The final actor is exported as `policy.safetensors` + `policy.json`; `load_policy` rebuilds it
with plain torch modules from those files alone.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from jobs import sac_checkpoint
from jobs.atomic import atomic_write_bytes, atomic_write_json
from jobs.envs.mujoco import check_env, make_env
from jobs.seeds import POLICY_EVAL, POLICY_TRAIN, seed_int

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3 import SAC

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3 sac/policies.py clamps log std to this range
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "ReLU": nn.ReLU, "Tanh": nn.Tanh, "ELU": nn.ELU, "LeakyReLU": nn.LeakyReLU, "GELU": nn.GELU, "SiLU": nn.SiLU,
}

Log = Callable[[str, float, int], None]


@dataclass(frozen=True)
class PolicyOutcome:
    final_eval_return: float                 # mean deterministic return at the last evaluation
    timesteps: int                           # env steps trained so far
    wall_s: float                            # training wall time, summed over resumed runs
    curve: list[tuple[int, float]] = field(default_factory=list)  # (step, mean eval return)
    complete: bool = True                    # False when `should_stop` ended the run early
    resumed_from_step: int = 0               # the resume point's step this call started from (0: none)


def evaluate_return(act: Callable[[np.ndarray], np.ndarray], env: gym.Env, episodes: int, seed: int) -> float:
    """Mean return of `episodes` deterministic episodes; episode i starts from reset seed (seed, i).

    The same start states at every evaluation step make the learning curve less noisy.
    `act` maps (N, obs) -> (N, act).
    """
    total = 0.0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed_int(seed, POLICY_EVAL, i))
        done = False
        while not done:
            action = act(np.asarray(obs, np.float32)[None])[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
    return total / max(episodes, 1)


def _default_sac_kwargs(total_steps: int) -> dict:
    # Random warm-up of 10k steps as in the rl-zoo MuJoCo SAC settings, shrunk for tiny budgets;
    # a buffer no larger than the budget keeps checkpoints small (it never wraps within the budget).
    return {"learning_starts": min(10_000, max(1, total_steps // 10)), "buffer_size": max(total_steps, 1)}


def _new_model(env_name: str, seed: int, total_steps: int, sac_kwargs: dict | None) -> SAC:
    from stable_baselines3 import SAC

    # a deep copy: SB3 writes into the policy_kwargs it is given (use_sde), and the caller's
    # settings must stay what `_settings` fingerprints
    kwargs = copy.deepcopy({**_default_sac_kwargs(total_steps), **(sac_kwargs or {})})
    if kwargs.get("use_sde"):
        raise ValueError("sac_kwargs.use_sde is not supported (the exported actor is a plain Gaussian head)")
    return SAC("MlpPolicy", make_env(env_name, seed), seed=int(seed), device="cpu", verbose=0, **kwargs)


def _settings(env_name: str, seed: int, total_steps: int, sac_kwargs: dict | None) -> dict:
    """What `_new_model` is built from, as JSON: a checkpoint only resumes the same settings."""
    kwargs = {**_default_sac_kwargs(total_steps), **(sac_kwargs or {})}
    settings = {"env": env_name, "seed": int(seed), "sac_kwargs": kwargs}
    return json.loads(json.dumps(settings, sort_keys=True, default=repr))


def load_resume_point(ckpt: Path, env_name: str, seed: int, total_steps: int,
                      sac_kwargs: dict | None) -> tuple[SAC, dict] | None:
    """(model, progress) from the resume point in `ckpt` of a run with these settings, or None."""
    return sac_checkpoint.load(ckpt, _settings(env_name, seed, total_steps, sac_kwargs),
                               lambda: _new_model(env_name, seed, total_steps, sac_kwargs))


def _episode_logger(log: Log):
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeLog(BaseCallback):
        """Logs the return of every finished training episode (from the Monitor's infos)."""

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    log("train_return", float(info["episode"]["r"]), int(self.num_timesteps))
            return True

    return EpisodeLog()


def train_policy(env_name: str, total_steps: int, seed: int, workdir: Path, checkpoint_every: int,
                 eval_every: int, eval_episodes: int, log: Log | None = None, sac_kwargs: dict | None = None,
                 should_stop: Callable[[int], bool] | None = None) -> PolicyOutcome:
    """Train SAC on `env_name` for `total_steps` env steps, resuming from `workdir/ckpt` if present.

    Evaluates every `eval_every` steps and at the end (`log("eval_return", mean, step)`), logs
    `train_return` per finished training episode, and finally exports `policy.safetensors` +
    `policy.json`. `should_stop(step)` is asked after every checkpoint; True ends the run early
    (a stand-in for a killed worker: the next call resumes). `sac_kwargs` override SB3 SAC
    arguments (constant learning rates only: chunked `learn` calls restart SB3's progress clock).
    A resume point of other settings, or a torn one, is ignored: training starts over.
    """
    check_env(env_name)
    for name, value in (("total_steps", total_steps), ("checkpoint_every", checkpoint_every),
                        ("eval_every", eval_every), ("eval_episodes", eval_episodes)):
        if value < 1:
            raise ValueError(f"policy.{name} must be >= 1, got {value}")
    log = log or (lambda name, value, step: None)
    workdir = Path(workdir)
    ckpt = workdir / "ckpt"
    settings = _settings(env_name, seed, total_steps, sac_kwargs)
    loaded = load_resume_point(ckpt, env_name, seed, total_steps, sac_kwargs)
    if loaded is None:
        model, progress = _new_model(env_name, seed, total_steps, sac_kwargs), {"timesteps": 0, "curve": [], "wall_s": 0.0}
    else:
        model, progress = loaded
    done, curve, wall = int(progress["timesteps"]), [tuple(p) for p in progress["curve"]], float(progress["wall_s"])
    resumed_from = done
    if done >= total_steps and (workdir / "policy.json").exists():  # already done: idempotent re-run
        return PolicyOutcome(curve[-1][1] if curve else math.nan, done, wall, curve, resumed_from_step=resumed_from)

    if resumed_from:
        print(f"resumed at step {resumed_from}/{total_steps}", flush=True)   # the job's log
    eval_env = make_env(env_name, seed_int(seed, POLICY_EVAL))
    act = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
    callback = _episode_logger(log)
    fresh_chunk = True  # a chunk starts here: reset the env and re-seed from (seed, step)
    from stable_baselines3.common.logger import Logger
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3 would otherwise litter /tmp with SB3-* dirs
    while done < total_steps:
        t0 = time.perf_counter()
        if fresh_chunk:
            model.set_random_seed(seed_int(seed, POLICY_TRAIN, done))
            model._last_obs = None  # forces the env reset (seeded above) at the start of `learn`
        next_ckpt = (done // checkpoint_every + 1) * checkpoint_every
        next_eval = (done // eval_every + 1) * eval_every
        end = min(next_ckpt, next_eval, total_steps)
        model.learn(end - done, callback=callback, reset_num_timesteps=False)
        done = int(model.num_timesteps)
        if done >= next_eval or done >= total_steps:  # SB3 may overshoot `end` when train_freq > 1
            value = evaluate_return(act, eval_env, eval_episodes, seed)
            curve.append((done, value))
            log("eval_return", value, done)
            print(f"step {done}/{total_steps}: eval return {value:.6g} over {eval_episodes} episodes, "
                  f"{wall + time.perf_counter() - t0:.1f} s", flush=True)   # the job's log
        wall += time.perf_counter() - t0
        fresh_chunk = done >= next_ckpt or done >= total_steps
        if fresh_chunk:
            sac_checkpoint.save(model, ckpt, {"timesteps": done, "curve": curve, "wall_s": wall}, settings)
            if done < total_steps and should_stop is not None and should_stop(done):
                return PolicyOutcome(curve[-1][1] if curve else math.nan, done, wall, curve, complete=False,
                                     resumed_from_step=resumed_from)
    final = curve[-1][1] if curve else math.nan
    export_policy(model, workdir, env_name, {"timesteps": done, "seed": int(seed), "final_eval_return": final})
    return PolicyOutcome(final, done, wall, curve, resumed_from_step=resumed_from)


# ---------------------------------------------------------------------------------------------
# Pickle-free actor: safetensors weights + JSON architecture, rebuilt with plain torch modules.


class ActorNet(nn.Module):
    """SB3's SAC actor without the distribution object: latent_pi MLP, mu and log_std heads.

    Parameter names match `model.actor.state_dict()` (latent_pi.0.weight, ..., mu.*, log_std.*).
    """

    def __init__(self, obs_dim: int, act_dim: int, net_arch: list[int], activation: str = "ReLU") -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = obs_dim
        for h in net_arch:
            layers += [nn.Linear(d, h), ACTIVATIONS[activation]()]
            d = h
        self.latent_pi = nn.Sequential(*layers)
        self.mu = nn.Linear(d, act_dim)
        self.log_std = nn.Linear(d, act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (N, obs) -> pre-tanh mean (N, act) and clamped log std (N, act)."""
        z = self.latent_pi(obs)
        return self.mu(z), self.log_std(z).clamp(LOG_STD_MIN, LOG_STD_MAX)


class Policy:
    """The exported SAC actor: `policy(obs)` is the deterministic action, `sample` the stochastic one."""

    def __init__(self, net: ActorNet, low: np.ndarray, high: np.ndarray, meta: dict) -> None:
        self.net, self.low, self.high, self.meta = net.eval(), low, high, meta

    def _unscale(self, squashed: torch.Tensor) -> np.ndarray:
        a = squashed.numpy()
        return self.low + 0.5 * (a + 1.0) * (self.high - self.low)  # SB3 unscale_action

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action tanh(mu(obs)), rescaled to the action bounds. (N, obs) -> (N, act)."""
        mean, _ = self.net(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        return self._unscale(torch.tanh(mean))

    @torch.no_grad()
    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """SAC's behaviour action tanh(mu + std * eps), eps ~ N(0, I) drawn from `rng`."""
        mean, log_std = self.net(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        eps = torch.from_numpy(rng.standard_normal(size=tuple(mean.shape)).astype(np.float32))
        return self._unscale(torch.tanh(mean + log_std.exp() * eps))


def export_policy(model: SAC, workdir: Path, env_name: str, extra: dict | None = None) -> None:
    """Write the actor of an SB3 SAC `model` as `policy.safetensors` + `policy.json` (atomically)."""
    from safetensors.torch import save as tensors_to_bytes

    actor = model.actor
    if actor.use_sde:
        raise ValueError("cannot export a gSDE actor")
    state = {k: v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}
    unknown = [k for k in state if not k.startswith(("latent_pi.", "mu.", "log_std."))]
    if unknown:
        raise ValueError(f"unexpected actor parameters {unknown}")
    space = model.action_space
    meta = {
        "env": env_name, "obs_dim": int(model.observation_space.shape[0]), "act_dim": int(space.shape[0]),
        "net_arch": [int(h) for h in actor.net_arch], "activation": actor.activation_fn.__name__,
        "action_low": space.low.tolist(), "action_high": space.high.tolist(), **(extra or {}),
    }
    if meta["activation"] not in ACTIVATIONS:
        raise ValueError(f"unsupported activation {meta['activation']}; allowed: {', '.join(ACTIVATIONS)}")
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(workdir / "policy.safetensors", tensors_to_bytes(state))
    atomic_write_json(workdir / "policy.json", meta, indent=1)


def load_policy(workdir: Path) -> Policy:
    """Rebuild the exported actor from `policy.safetensors` + `policy.json` (no unpickling).

    The result is callable: (N, obs) float -> (N, act) float32 deterministic actions, equal to
    SB3's `model.predict(obs, deterministic=True)`; `.sample(obs, rng)` draws behaviour actions.
    """
    from safetensors.torch import load_file

    workdir = Path(workdir)
    meta = json.loads((workdir / "policy.json").read_text())
    net = ActorNet(meta["obs_dim"], meta["act_dim"], meta["net_arch"], meta["activation"])
    net.load_state_dict(load_file(str(workdir / "policy.safetensors")), strict=True)
    low = np.asarray(meta["action_low"], np.float32)
    high = np.asarray(meta["action_high"], np.float32)
    return Policy(net, low, high, meta)
