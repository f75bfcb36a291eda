"""Checkpoints as safetensors + JSON, never pickle.

A checkpoint file holds tensors plus its metadata JSON embedded in the safetensors header, so the
file alone is self-consistent (one atomic rename commits weights and metadata together). The
sibling `<name>.json` carries the same metadata for people and scripts.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import torch
from safetensors.torch import load, save

from jobs.atomic import atomic_write_bytes, atomic_write_text
from jobs.models.gpt import WorldModel, WorldModelConfig

META_KEY = "asyncwm.meta"  # safetensors header key holding the metadata JSON


def save_tensors(path: Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """Atomically write `path` (.safetensors, with `meta` embedded), then `path.with_suffix('.json')`."""
    text = json.dumps(meta, indent=1, sort_keys=True)
    cpu = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    atomic_write_bytes(path, save(cpu, metadata={META_KEY: text}))
    atomic_write_text(path.with_suffix(".json"), text)


def load_tensors(path: Path, device: torch.device | str = "cpu") -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors and embedded metadata of a file written by `save_tensors`.

    The file is read into memory whole (a few MB) rather than memory-mapped as `safe_open` does:
    the tensors then own their memory, whatever happens to the file or its file system afterwards.
    """
    data = Path(path).read_bytes()
    tensors = {k: v.to(device) for k, v in load(data).items()}   # safetensors refuses a foreign header
    (n,) = struct.unpack("<Q", data[:8])   # the format: an 8-byte little-endian header size, then its JSON
    header = json.loads(data[8:8 + n]).get("__metadata__") or {}
    if META_KEY not in header:
        raise ValueError(f"{path} has no {META_KEY!r} metadata; not an asyncwm checkpoint")
    return tensors, json.loads(header[META_KEY])


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """Flatten an optimizer state dict: tensors `optim.<param index>.<name>` + JSON param groups."""
    sd = optimizer.state_dict()
    tensors = {f"optim.{i}.{k}": v for i, state in sd["state"].items() for k, v in state.items()}
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, groups


def load_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: list[dict]) -> None:
    """Inverse of `optimizer_tensors`."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        _, idx, name = key.split(".", 2)
        state.setdefault(int(idx), {})[name] = value
    fixed = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in groups]
    optimizer.load_state_dict({"state": state, "param_groups": fixed})


def model_tensors(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {f"model.{k}": v for k, v in model.state_dict().items()}


def split_model_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}


def load_checkpoint(workdir_or_file: Path | str, device: torch.device | str = "cpu") -> tuple[WorldModel, dict]:
    """(model in eval mode, metadata) from `workdir/best.safetensors` or a given .safetensors file.

    The metadata holds `model` (WorldModelConfig fields), `rung`, `norm` (mean/std lists), `epoch`,
    `val_loss`, `tiers` and `periods`.
    """
    path = Path(workdir_or_file)
    if path.is_dir():
        path = path / "best.safetensors"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    tensors, meta = load_tensors(path, device)
    model = WorldModel(WorldModelConfig(**meta["model"]), torch.Generator())  # leaves the global RNG alone
    model.load_state_dict(split_model_tensors(tensors))
    return model.to(device).eval(), meta
