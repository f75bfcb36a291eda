"""SAC policy training with periodic, resumable checkpoints (SPEC §5), and a pickle-free actor.

`train_policy` trains stable-baselines3 SAC in chunks of `checkpoint_every` env steps. After each
chunk it writes a resume point that holds no pickle (DESIGN: safetensors + JSON only):

    ckpt/step-<n>/model.safetensors          policy.state_dict() (actor, critic, critic_target) as
                                             `policy.*`, `log_ent_coef`, and the tensors of the
                                             actor / critic / entropy-coefficient Adam states
    ckpt/step-<n>/replay_buffer.safetensors  the filled rows of the buffer's arrays (observations,
                                             next_observations, actions, rewards, dones, timeouts)
    ckpt/step-<n>/state.json                 counters (num_timesteps, _n_updates, _episode_num,
                                             _current_progress_remaining), buffer pos/full, the
                                             optimizers' state-dict structure (tensors by name)
                                             and the settings `_new_model` was built from
    ckpt/progress.json                       timesteps, eval curve, wall time and the state folder

Both safetensors files carry their step in their metadata. The folder is written as
`step-<n>.tmp/` (files fsynced), renamed to `step-<n>/`, and only then committed by atomically
rewriting `progress.json` (temp name, fsync, `os.replace`) to name it; older folders are removed
after. A crash anywhere leaves `progress.json` naming one complete folder; a checkpoint whose
files disagree on the step (or that was written with other settings, or in the former SB3
`model.zip` + `replay_buffer.pkl` format) is ignored and training starts over. To resume,
`_load_checkpoint` builds a fresh `_new_model(...)` (same env, seed, SAC arguments) and loads all
of the above into it. Every chunk starts from a freshly reset training env and from RNGs
re-seeded from `(seed, chunk start)`, so no RNG state is saved and a run that is killed and
resumed at a chunk boundary produces exactly the same networks, optimizer states and replay
buffer as an uninterrupted one (cost: the training episode in progress is cut at each chunk
boundary; its last stored transition keeps its true next state, so no false bootstrap target
enters the buffer).

The final actor is exported as `policy.safetensors` + `policy.json`; `load_policy` rebuilds it
with plain torch modules from those files alone.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from jobs.envs.mujoco import check_env, make_env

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


def _derive(seed: int, *keys: int) -> int:
    """A 32-bit seed derived from (seed, keys...), for the libraries that want an int."""
    return int(np.random.SeedSequence([int(seed), *map(int, keys)]).generate_state(1)[0])


def _commit(tmp: Path, final: Path) -> None:
    """fsync `tmp` and rename it over `final` (atomic on POSIX)."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    _commit(tmp, path)


def evaluate_return(act: Callable[[np.ndarray], np.ndarray], env: gym.Env, episodes: int, seed: int) -> float:
    """Mean return of `episodes` deterministic episodes; episode i starts from reset seed (seed, i).

    The same start states at every evaluation step make the learning curve less noisy.
    `act` maps (N, obs) -> (N, act).
    """
    total = 0.0
    for i in range(episodes):
        obs, _ = env.reset(seed=_derive(seed, 2, i))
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


CKPT_STATE = "state.json"                     # counters, settings, optimizer structure, buffer pos/full
CKPT_MODEL = "model.safetensors"             # policy (actor, critic, critic_target) + optimizer tensors
CKPT_BUFFER = "replay_buffer.safetensors"    # the filled rows of the replay buffer's arrays
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
_STATE_DIR = re.compile(r"step-[0-9]+")
COUNTERS = ("num_timesteps", "_n_updates", "_episode_num", "_current_progress_remaining")  # SAC attributes
LEGACY = ("model.zip", "replay_buffer.pkl")  # the former, pickled resume files: deleted, never read


def _settings(env_name: str, seed: int, total_steps: int, sac_kwargs: dict | None) -> dict:
    """What `_new_model` is built from, as JSON: a checkpoint only resumes the same settings."""
    kwargs = {**_default_sac_kwargs(total_steps), **(sac_kwargs or {})}
    settings = {"env": env_name, "seed": int(seed), "sac_kwargs": kwargs}
    return json.loads(json.dumps(settings, sort_keys=True, default=repr))


def _encode(obj, name: str, tensors: dict[str, torch.Tensor]):
    """`obj` (an optimizer state dict: dicts, lists, tuples, tensors, scalars) as tagged JSON.

    Each tensor goes into `tensors` under a dotted name and is replaced by {"tensor": name};
    dicts keep their key types (the int parameter ids of an optimizer state) as [key, value] pairs.
    """
    if isinstance(obj, torch.Tensor):
        tensors[name] = obj.detach().cpu().clone().contiguous()
        return {"tensor": name}
    if isinstance(obj, dict):
        return {"dict": [[k, _encode(v, f"{name}.{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        items = [_encode(v, f"{name}.{i}", tensors) for i, v in enumerate(obj)]
        return {"tuple" if isinstance(obj, tuple) else "list": items}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot checkpoint {type(obj).__name__} at {name}")


def _decode(obj, tensors: dict[str, torch.Tensor]):
    """Inverse of `_encode`; only JSON values and the named safetensors tensors come back."""
    if not isinstance(obj, dict):
        return obj
    (tag, value), = obj.items()
    if tag == "tensor":
        return tensors[value]
    if tag == "dict":
        return {k: _decode(v, tensors) for k, v in value}
    if tag in ("list", "tuple"):
        items = [_decode(v, tensors) for v in value]
        return tuple(items) if tag == "tuple" else items
    raise ValueError(f"unknown checkpoint tag {tag!r}")


def _optimizers(model: SAC) -> dict[str, torch.optim.Optimizer]:
    opts = {"actor_optimizer": model.actor.optimizer, "critic_optimizer": model.critic.optimizer}
    if model.ent_coef_optimizer is not None:
        opts["ent_coef_optimizer"] = model.ent_coef_optimizer
    return opts


def _buffer_arrays(model: SAC) -> dict[str, np.ndarray]:
    from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer

    buf = model.replay_buffer
    if type(buf) not in (ReplayBuffer, NStepReplayBuffer):
        raise ValueError(f"cannot checkpoint a {type(buf).__name__} (only SB3's ReplayBuffer)")
    return {k: getattr(buf, k) for k in BUFFER_ARRAYS if getattr(buf, k, None) is not None}


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _load_checkpoint(ckpt: Path, env_name: str, seed: int, total_steps: int,
                     sac_kwargs: dict | None) -> tuple[SAC, dict] | None:
    """(model, progress) from a consistent checkpoint, or None when there is none (or it is torn).

    Reads JSON and safetensors only: a file that is not what its name says raises (safetensors
    refuses anything but its own header), nothing is ever unpickled. The model is a fresh
    `_new_model(...)` with the saved networks, optimizers, entropy coefficient, counters and
    replay buffer loaded into it.
    """
    from safetensors import safe_open

    try:
        progress = json.loads((ckpt / "progress.json").read_text())
    except FileNotFoundError:
        return None
    name = progress.get("state")
    if not isinstance(name, str) or not _STATE_DIR.fullmatch(name):
        return None  # no pointer to a state folder (e.g. a checkpoint of the former SB3-zip format)
    folder = ckpt / name
    if not all((folder / f).is_file() for f in (CKPT_STATE, CKPT_MODEL, CKPT_BUFFER)):
        return None
    state = json.loads((folder / CKPT_STATE).read_text())
    if state.get("settings") != _settings(env_name, seed, total_steps, sac_kwargs):
        return None  # written by a run with other settings: not a resume point of this one
    step = int(progress["timesteps"])
    loaded: dict[str, dict] = {}
    for fname, framework in ((CKPT_MODEL, "pt"), (CKPT_BUFFER, "np")):
        with safe_open(str(folder / fname), framework=framework) as f:
            if (f.metadata() or {}).get("num_timesteps") != str(step):
                return None  # every file names its step: files of two steps never mix
            loaded[fname] = {k: f.get_tensor(k) for k in f.keys()}
    if state["num_timesteps"] != step:
        return None

    model = _new_model(env_name, seed, total_steps, sac_kwargs)
    tensors = loaded[CKPT_MODEL]
    policy = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    model.policy.load_state_dict(policy, strict=True)
    opts = _optimizers(model)
    if set(state["optimizers"]) != set(opts):
        raise ValueError(f"checkpoint optimizers {sorted(state['optimizers'])} != model's {sorted(opts)}")
    for key, opt in opts.items():
        opt.load_state_dict(_decode(state["optimizers"][key], tensors))
    if model.log_ent_coef is not None:
        with torch.no_grad():
            model.log_ent_coef.copy_(tensors["log_ent_coef"])  # in place: the optimizer holds this tensor
    for key in COUNTERS:  # only these names: the file does not choose what it sets
        value = state["counters"][key]
        setattr(model, key, float(value) if key == "_current_progress_remaining" else int(value))

    buf, arrays, saved = model.replay_buffer, _buffer_arrays(model), loaded[CKPT_BUFFER]
    if set(saved) != set(arrays):
        raise ValueError(f"checkpoint buffer arrays {sorted(saved)} != model's {sorted(arrays)}")
    stored = buf.buffer_size if state["buffer"]["full"] else int(state["buffer"]["pos"])
    for key, target in arrays.items():
        a = saved[key]
        if a.dtype != target.dtype or a.shape != (stored, *target.shape[1:]):
            raise ValueError(f"checkpoint buffer {key}: {a.dtype}{a.shape} does not fit {target.dtype}{target.shape}")
        target[:stored] = a
    buf.pos, buf.full = int(state["buffer"]["pos"]), bool(state["buffer"]["full"])
    if model.num_timesteps != step or stored != min(model.num_timesteps, buf.buffer_size):
        return None
    return model, progress



def _save_checkpoint(model: SAC, ckpt: Path, progress: dict, settings: dict) -> None:
    """Write the resume point of `model` at its step, then commit it by rewriting progress.json.

    All state files go into `ckpt/step-<n>.tmp/` (each fsynced), which is renamed to `ckpt/step-<n>/`;
    only then does `progress.json` (atomic, naming the folder) switch to it, and the older folders
    are removed. A crash at any point leaves progress.json naming one complete folder.
    """
    from safetensors.numpy import save_file as save_arrays
    from safetensors.torch import save_file

    step = int(model.num_timesteps)
    name = f"step-{step}"
    tmp, final = ckpt / f"{name}.tmp", ckpt / name
    for stale in (tmp, final):
        if stale.exists():
            shutil.rmtree(stale)
    tmp.mkdir(parents=True)
    tensors = {f"policy.{k}": v.detach().cpu().clone().contiguous() for k, v in model.policy.state_dict().items()}
    if model.log_ent_coef is not None:
        tensors["log_ent_coef"] = model.log_ent_coef.detach().cpu().clone()
    optimizers = {key: _encode(opt.state_dict(), key, tensors) for key, opt in _optimizers(model).items()}
    buf = model.replay_buffer
    stored = buf.buffer_size if buf.full else buf.pos
    arrays = {k: np.ascontiguousarray(v[:stored]) for k, v in _buffer_arrays(model).items()}
    meta = {"num_timesteps": str(step)}
    save_file(tensors, str(tmp / CKPT_MODEL), metadata=meta)
    save_arrays(arrays, str(tmp / CKPT_BUFFER), metadata=meta)
    state = {"num_timesteps": step, "settings": settings, "counters": {k: getattr(model, k) for k in COUNTERS},
             "buffer": {"pos": int(buf.pos), "full": bool(buf.full)}, "optimizers": optimizers}
    (tmp / CKPT_STATE).write_text(json.dumps(state))
    for f in (CKPT_MODEL, CKPT_BUFFER, CKPT_STATE):
        with open(tmp / f, "rb+") as fh:
            os.fsync(fh.fileno())
    _fsync_dir(tmp)
    os.replace(tmp, final)
    _fsync_dir(ckpt)
    _write_json(ckpt / "progress.json", {**progress, "state": name})
    for old in ckpt.iterdir():  # superseded state folders and the former format's pickled files
        if old.is_dir() and old.name != name and _STATE_DIR.fullmatch(old.name.removesuffix(".tmp")):
            shutil.rmtree(old)
        elif old.is_file() and old.name in LEGACY:
            old.unlink()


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
    loaded = _load_checkpoint(ckpt, env_name, seed, total_steps, sac_kwargs)
    if loaded is None:
        model, progress = _new_model(env_name, seed, total_steps, sac_kwargs), {"timesteps": 0, "curve": [], "wall_s": 0.0}
    else:
        model, progress = loaded
    done, curve, wall = int(progress["timesteps"]), [tuple(p) for p in progress["curve"]], float(progress["wall_s"])
    if done >= total_steps and (workdir / "policy.json").exists():  # already done: idempotent re-run
        return PolicyOutcome(curve[-1][1] if curve else math.nan, done, wall, curve)

    eval_env = make_env(env_name, _derive(seed, 2))
    act = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
    callback = _episode_logger(log)
    fresh_chunk = True  # a chunk starts here: reset the env and re-seed from (seed, step)
    from stable_baselines3.common.logger import Logger
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3 would otherwise litter /tmp with SB3-* dirs
    while done < total_steps:
        t0 = time.perf_counter()
        if fresh_chunk:
            model.set_random_seed(_derive(seed, 1, done))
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
        wall += time.perf_counter() - t0
        fresh_chunk = done >= next_ckpt or done >= total_steps
        if fresh_chunk:
            _save_checkpoint(model, ckpt, {"timesteps": done, "curve": curve, "wall_s": wall}, settings)
            if done < total_steps and should_stop is not None and should_stop(done):
                return PolicyOutcome(curve[-1][1] if curve else math.nan, done, wall, curve, complete=False)
    final = curve[-1][1] if curve else math.nan
    export_policy(model, workdir, env_name, {"timesteps": done, "seed": int(seed), "final_eval_return": final})
    return PolicyOutcome(final, done, wall, curve)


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
    from safetensors.torch import save_file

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
    tmp = workdir / "policy.safetensors.tmp"
    save_file(state, str(tmp))
    _commit(tmp, workdir / "policy.safetensors")
    _write_json(workdir / "policy.json", meta)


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
