"""Where and in what precision a world model runs: one device resolver, one autocast, one predictor.

`precision` is "bf16" (matmuls autocast to bfloat16; the model's head and every loss stay fp32) or
"fp32" (no autocast). A predictor maps tokens (B, L, in) to fp32 predictions (B, L, D) on the
tokens' device; gradients flow unless the caller runs it under `torch.no_grad()`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from jobs.names import PRECISIONS, check

Predictor = Callable[[torch.Tensor], torch.Tensor]


def is_device_name(name: object) -> bool:
    """"auto", "cpu", "cuda" or "cuda:N"."""
    return isinstance(name, str) and (name in ("auto", "cpu") or name.startswith("cuda"))


def resolve_device(name: str) -> str:
    """The concrete device of `name`: "auto" is "cuda" when a GPU is visible, else "cpu"."""
    if not is_device_name(name):
        raise ValueError(f'device must be "auto", "cpu", "cuda" or "cuda:N", got {name!r}')
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device={name} requested but no CUDA device is visible to this process")
    return name


def autocast(device: torch.device | str, precision: str) -> torch.autocast:
    """bfloat16 autocast on `device` under "bf16", a disabled one under "fp32"."""
    check("precision", precision, PRECISIONS)
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bf16")


def predictor(model: nn.Module, precision: str) -> Predictor:
    """`model` called in `precision` on its own device; inputs from any device, outputs back on it."""
    device = next(model.parameters()).device

    def predict(tokens: torch.Tensor) -> torch.Tensor:
        with autocast(device, precision):
            return model(tokens.to(device)).float().to(tokens.device)
    return predict
