"""The SAC resume point: an SB3 SAC learner's full training state as safetensors + JSON (no pickle).

    ckpt/step-<n>/model.safetensors          `policy.*` (actor, critic, critic_target), `log_ent_coef`
                                             and the optimizers' tensors
    ckpt/step-<n>/replay_buffer.safetensors  the filled rows of the replay buffer's arrays
    ckpt/step-<n>/state.json                 step, settings, counters, buffer pos/full, optimizer structure
    ckpt/progress.json                       the caller's progress plus `state`: the folder it names

`save` writes `step-<n>.tmp/`, renames it to `step-<n>/` and commits it by rewriting `progress.json`;
`load` returns None unless `progress.json` names one complete folder of the same settings and step.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from jobs.atomic import atomic_write_bytes, atomic_write_json, fsync_dir

if TYPE_CHECKING:
    from stable_baselines3 import SAC

PROGRESS = "progress.json"                   # the commit marker: names the current state folder
STATE = "state.json"                         # counters, settings, optimizer structure, buffer pos/full
MODEL = "model.safetensors"                  # policy (actor, critic, critic_target) + optimizer tensors
BUFFER = "replay_buffer.safetensors"         # the filled rows of the replay buffer's arrays
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
COUNTERS = ("num_timesteps", "_n_updates", "_episode_num", "_current_progress_remaining")  # SAC attributes
STATE_DIR = re.compile(r"step-[0-9]+")


def encode(obj, name: str, tensors: dict[str, torch.Tensor]):
    """`obj` (an optimizer state dict: dicts, lists, tuples, tensors, scalars) as tagged JSON.

    Each tensor goes into `tensors` under a dotted name and is replaced by {"tensor": name};
    dicts keep their key types (the int parameter ids of an optimizer state) as [key, value] pairs.
    """
    if isinstance(obj, torch.Tensor):
        tensors[name] = obj.detach().cpu().clone().contiguous()
        return {"tensor": name}
    if isinstance(obj, dict):
        return {"dict": [[k, encode(v, f"{name}.{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        items = [encode(v, f"{name}.{i}", tensors) for i, v in enumerate(obj)]
        return {"tuple" if isinstance(obj, tuple) else "list": items}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot checkpoint {type(obj).__name__} at {name}")


def decode(obj, tensors: dict[str, torch.Tensor]):
    """Inverse of `encode`; only JSON values and the named safetensors tensors come back."""
    if not isinstance(obj, dict):
        return obj
    (tag, value), = obj.items()
    if tag == "tensor":
        return tensors[value]
    if tag == "dict":
        return {k: decode(v, tensors) for k, v in value}
    if tag in ("list", "tuple"):
        items = [decode(v, tensors) for v in value]
        return tuple(items) if tag == "tuple" else items
    raise ValueError(f"unknown checkpoint tag {tag!r}")


def optimizers(model: SAC) -> dict[str, torch.optim.Optimizer]:
    opts = {"actor_optimizer": model.actor.optimizer, "critic_optimizer": model.critic.optimizer}
    if model.ent_coef_optimizer is not None:
        opts["ent_coef_optimizer"] = model.ent_coef_optimizer
    return opts


def buffer_arrays(model: SAC) -> dict[str, np.ndarray]:
    from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer

    buf = model.replay_buffer
    if type(buf) not in (ReplayBuffer, NStepReplayBuffer):
        raise ValueError(f"cannot checkpoint a {type(buf).__name__} (only SB3's ReplayBuffer)")
    return {k: getattr(buf, k) for k in BUFFER_ARRAYS if getattr(buf, k, None) is not None}


def load(ckpt: Path, settings: dict, build: Callable[[], SAC]) -> tuple[SAC, dict] | None:
    """(model, progress) from a consistent resume point in `ckpt`, or None (none, torn, other settings).

    Reads JSON and safetensors only (safetensors refuses anything but its own header; nothing is
    unpickled). The model is a fresh `build()` with the saved networks, optimizers, entropy
    coefficient, counters and replay buffer loaded into it.
    """
    from safetensors import safe_open

    try:
        progress = json.loads((ckpt / PROGRESS).read_text())
    except FileNotFoundError:
        return None
    name = progress.get("state")
    if not isinstance(name, str) or not STATE_DIR.fullmatch(name):
        return None  # no pointer to a state folder
    folder = ckpt / name
    if not all((folder / f).is_file() for f in (STATE, MODEL, BUFFER)):
        return None
    state = json.loads((folder / STATE).read_text())
    if state.get("settings") != settings:
        return None  # written by a run with other settings: not a resume point of this one
    step = int(progress["timesteps"])
    loaded: dict[str, dict] = {}
    for fname, framework in ((MODEL, "pt"), (BUFFER, "np")):
        with safe_open(str(folder / fname), framework=framework) as f:
            if (f.metadata() or {}).get("num_timesteps") != str(step):
                return None  # every file names its step: files of two steps never mix
            loaded[fname] = {k: f.get_tensor(k) for k in f.keys()}
    if state["num_timesteps"] != step:
        return None

    model = build()
    tensors = loaded[MODEL]
    policy = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    model.policy.load_state_dict(policy, strict=True)
    opts = optimizers(model)
    if set(state["optimizers"]) != set(opts):
        raise ValueError(f"checkpoint optimizers {sorted(state['optimizers'])} != model's {sorted(opts)}")
    for key, opt in opts.items():
        opt.load_state_dict(decode(state["optimizers"][key], tensors))
    if model.log_ent_coef is not None:
        with torch.no_grad():
            model.log_ent_coef.copy_(tensors["log_ent_coef"])  # in place: the optimizer holds this tensor
    for key in COUNTERS:  # only these names: the file does not choose what it sets
        value = state["counters"][key]
        setattr(model, key, float(value) if key == "_current_progress_remaining" else int(value))

    buf, arrays, saved = model.replay_buffer, buffer_arrays(model), loaded[BUFFER]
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


def save(model: SAC, ckpt: Path, progress: dict, settings: dict) -> None:
    """Write the resume point of `model` at its step, then commit it by rewriting progress.json.

    The state files are written (each atomically, fsynced) into `ckpt/step-<n>.tmp/`, which is
    renamed to `ckpt/step-<n>/`; only then does `progress.json` switch to it, and the older folders
    are removed. A crash at any point leaves progress.json naming one complete folder.
    """
    from safetensors.numpy import save as arrays_to_bytes
    from safetensors.torch import save as tensors_to_bytes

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
    opt_states = {key: encode(opt.state_dict(), key, tensors) for key, opt in optimizers(model).items()}
    buf = model.replay_buffer
    stored = buf.buffer_size if buf.full else buf.pos
    arrays = {k: np.ascontiguousarray(v[:stored]) for k, v in buffer_arrays(model).items()}
    meta = {"num_timesteps": str(step)}
    atomic_write_bytes(tmp / MODEL, tensors_to_bytes(tensors, metadata=meta))
    atomic_write_bytes(tmp / BUFFER, arrays_to_bytes(arrays, metadata=meta))
    state = {"num_timesteps": step, "settings": settings, "counters": {k: getattr(model, k) for k in COUNTERS},
             "buffer": {"pos": int(buf.pos), "full": bool(buf.full)}, "optimizers": opt_states}
    atomic_write_json(tmp / STATE, state)
    os.replace(tmp, final)
    fsync_dir(ckpt)
    atomic_write_json(ckpt / PROGRESS, {**progress, "state": name}, indent=1)
    for old in ckpt.iterdir():  # superseded state folders
        if old.is_dir() and old.name != name and STATE_DIR.fullmatch(old.name.removesuffix(".tmp")):
            shutil.rmtree(old)
