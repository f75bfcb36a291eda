"""Where and in what precision a world model runs: the job's device, its precision, one autocast, one predictor.

`job_device(setting, num_gpus)` is the device a job computes on: a job reserving no GPU runs on
"cpu" whatever it can see; one reserving a GPU runs on "cuda" and raises `CudaUnavailableError`
(torch's build, the driver, what torch sees) where CUDA is unusable; `device: cpu` keeps every job
on the CPU. `resolve_precision(setting, device)` turns "auto" into "bf16" where bf16 is faster
(CUDA with bf16 support; a CPU per `jobs.hardware.cpu_bf16_faster`), else "fp32".

A computing precision is "bf16" (matmuls autocast to bfloat16; the model's head and every loss
stay fp32) or "fp32" (no autocast). A predictor maps tokens (B, L, in) to fp32 predictions
(B, L, D) on the tokens' device; gradients flow unless the caller runs it under `torch.no_grad()`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from jobs import hardware
from jobs.names import PRECISION_SETTINGS, PRECISIONS, check

Predictor = Callable[[torch.Tensor], torch.Tensor]


class CudaUnavailableError(RuntimeError):
    """A job needs CUDA (it reserves a GPU or names a CUDA device) and this process cannot use it."""


def is_device_name(name: object) -> bool:
    """"auto", "cpu", "cuda" or "cuda:N"."""
    return isinstance(name, str) and (name in ("auto", "cpu") or name.startswith("cuda"))


def require_cuda(name: str = "cuda") -> str:
    """`name` when CUDA is usable here; else CudaUnavailableError with the reason."""
    if not torch.cuda.is_available():
        raise CudaUnavailableError(f"device={name} needs CUDA, which this process cannot use: "
                                   f"{hardware.cuda_missing_reason()}")
    return name


def resolve_device(name: str) -> str:
    """The concrete device of `name`: "auto" is "cuda" when a GPU is visible, else "cpu"."""
    if not is_device_name(name):
        raise ValueError(f'device must be "auto", "cpu", "cuda" or "cuda:N", got {name!r}')
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return require_cuda(name) if name.startswith("cuda") else name


def job_device(setting: str, num_gpus: float) -> str:
    """The device of a job reserving `num_gpus` under the profile's `device` setting (see the module doc)."""
    if not is_device_name(setting):
        raise ValueError(f'device must be "auto", "cpu", "cuda" or "cuda:N", got {setting!r}')
    if not num_gpus or setting == "cpu":
        return "cpu"
    return require_cuda("cuda" if setting == "auto" else setting)


def resolve_precision(setting: str, device: torch.device | str) -> str:
    """The computing precision of `setting` ("auto", "bf16", "fp32") on `device`."""
    check("precision", setting, PRECISION_SETTINGS)
    if setting != "auto":
        return setting
    if torch.device(device).type == "cuda":
        # native bf16 only (Ampere and later): torch also says True where it emulates bf16 (V100, T4),
        # where it runs slower than fp32
        return "bf16" if torch.cuda.is_bf16_supported(including_emulation=False) else "fp32"
    return "bf16" if hardware.cpu_bf16_faster() else "fp32"


def autocast(device: torch.device | str, precision: str) -> torch.autocast:
    """bfloat16 autocast on `device` under "bf16", a disabled one under "fp32" ("auto": resolve it first)."""
    check("precision", precision, PRECISIONS)
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bf16")


def predictor(model: nn.Module, precision: str) -> Predictor:
    """`model` called in `precision` on its own device; inputs from any device, outputs back on it.

    The function's `device` attribute names the model's device: a caller that builds its tokens
    there (`jobs.rollout.rollout(..., device=predict.device)`) moves nothing per call."""
    device = next(model.parameters()).device

    def predict(tokens: torch.Tensor) -> torch.Tensor:
        with autocast(device, precision):
            return model(tokens.to(device)).float().to(tokens.device)
    predict.device = device
    return predict


def device_of(predict: Predictor) -> torch.device:
    """Where `predict` computes (a `predictor`'s model device; the CPU for any other callable)."""
    return torch.device(getattr(predict, "device", "cpu"))
