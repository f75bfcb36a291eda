"""The one optimizer step and the one fit loop every world-model training run goes through.

`fit` owns the epochs, the resume point (`epoch.safetensors`/`epoch.json` after every epoch: model,
optimizer, progress, and the device kind and precision it was computed on: one written on another
device kind or precision starts the run over, logged as `restarted_other_device`), the kept checkpoint (`best.safetensors`/`best.json`: the best validation
score so far, ties keep the earlier) and the history. A caller hands it its batches and its
loss. The optimizer is AdamW (fused) with weight decay on >= 2-D weights only (nanoGPT); each
step guards against a non-finite loss, clips the global gradient norm and steps.
"""

from __future__ import annotations

import json
import math
import numbers
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from jobs.device import is_device_name
from jobs.models.checkpoint import (
    load_optimizer,
    load_tensors,
    model_tensors,
    optimizer_tensors,
    save_tensors,
    split_model_tensors,
)
from jobs.names import PRECISIONS

Log = Callable[[str, float, int], None]


class NonFiniteLossError(FloatingPointError):
    """A training or validation loss became NaN or infinite; the job fails with this reason."""


def invalid(cfg: object, name: str, rule: str) -> ValueError:
    """The error naming a bad config field: `<Config>.<name> must be <rule>, got <value>`."""
    return ValueError(f"{type(cfg).__name__}.{name} must be {rule}, got {getattr(cfg, name)!r}")


def check_choice(cfg: object, name: str, allowed: tuple[str, ...]) -> None:
    """Field `name` is one of `allowed`."""
    if getattr(cfg, name) not in allowed:
        raise invalid(cfg, name, f"one of {allowed}")


def check_int(cfg: object, name: str, minimum: int = 1, optional: bool = False) -> None:
    """Field `name` is an integer >= `minimum` (or None when `optional`)."""
    value = getattr(cfg, name)
    if optional and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise invalid(cfg, name, f"{'None or ' if optional else ''}an integer >= {minimum}")


@dataclass(frozen=True, kw_only=True)
class FitConfig:
    """What every fit shares: AdamW and its step, precision, device. Training configs extend it."""

    lr: float  # peak learning rate (a profile's train.lr; the profile holds the values)
    weight_decay: float  # AdamW weight decay, applied to >= 2-D weights only
    grad_clip: float  # global grad-norm clip
    betas: tuple[float, float] = (0.9, 0.999)  # torch's AdamW defaults (the paper gives none)
    precision: str  # "bf16": autocast matmuls to bfloat16 (loss and head in fp32); "fp32": none
    device: str = "auto"  # "auto" (cuda if available, else cpu), "cpu", "cuda", "cuda:N"

    def __post_init__(self) -> None:
        def finite(name: str) -> bool:
            value = getattr(self, name)
            return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)

        if not (finite("lr") and self.lr > 0):
            raise invalid(self, "lr", "a finite number > 0")
        if not (finite("weight_decay") and self.weight_decay >= 0):
            raise invalid(self, "weight_decay", "a finite number >= 0")
        if not (finite("grad_clip") and self.grad_clip > 0):
            raise invalid(self, "grad_clip", "a finite number > 0")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise invalid(self, "betas", "two numbers in [0, 1)")
        check_choice(self, "precision", PRECISIONS)
        if not is_device_name(self.device):
            raise invalid(self, "device", '"auto", "cpu", "cuda" or "cuda:N"')


def make_optimizer(model: nn.Module, cfg: FitConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices and embeddings (>= 2-D) only, as in nanoGPT."""
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [{"params": [p for p in params if p.dim() >= 2], "weight_decay": cfg.weight_decay},
              {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0}]
    # fused: one kernel for the whole update (CPU and CUDA); a little faster than foreach here
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), fused=True)


def cosine_lr(peak: float, step: int, total: int) -> float:
    """Learning rate of optimizer step `step` (0-based) of `total`: peak * (1 + cos(pi step/total)) / 2."""
    return peak * 0.5 * (1.0 + math.cos(math.pi * step / total))


def optimizer_step(model: nn.Module, optimizer: torch.optim.Optimizer, loss: torch.Tensor, lr: float,
                   grad_clip: float, step: int) -> float:
    """One update on `loss` at learning rate `lr`; returns the loss. `step` (1-based) names a NaN."""
    for group in optimizer.param_groups:
        group["lr"] = lr
    value = float(loss.detach())  # the one host sync per step: logging and the NaN guard
    if not math.isfinite(value):
        raise NonFiniteLossError(f"non-finite training loss at step {step}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.parameters(), grad_clip, foreach=True)
    optimizer.step()
    return value


def written_on(model: nn.Module, precision: str) -> dict:
    """What a resume point records of where it was computed: the device kind and the precision."""
    return {"device": next(model.parameters()).device.type, "precision": precision}


def resume(workdir: Path, fingerprint: dict, model: nn.Module, optimizer: torch.optim.Optimizer,
           where: dict | None = None) -> dict | None:
    """Load `workdir/epoch.safetensors` into model and optimizer; its progress record, or None if absent.

    A resume point written on another device kind or precision than `where` (CPU and CUDA draw
    different random streams and round differently) is not resumed: None, and the run starts over
    (said on stderr, i.e. in the job's log). One of another run raises ValueError.
    """
    path = Path(workdir) / "epoch.safetensors"
    if not path.is_file():
        return None
    tensors, meta = load_tensors(path)
    before = meta.get("written_on")
    if where is not None and before is not None and before != where:
        print(f"asyncwm: {path} was written on {before}, this run computes on {where}: not resuming it, "
              f"starting over from epoch 0 (its epoch {meta.get('epoch')} is discarded)", file=sys.stderr, flush=True)
        return None
    if meta["fingerprint"] != fingerprint:
        diff = sorted(k for k in fingerprint if meta["fingerprint"].get(k) != fingerprint[k])
        raise ValueError(f"{workdir} holds a checkpoint of a different run (differs in: {', '.join(diff)})")
    model.load_state_dict(split_model_tensors(tensors))
    load_optimizer(optimizer, {k: v for k, v in tensors.items() if k.startswith("optim.")}, meta["param_groups"])
    return meta


@dataclass(frozen=True)
class Objective:
    """What a training run hands to `fit`: its batches, its loss and how it is judged."""

    batches: Callable[[int, int], Iterable[Any]]  # (epoch, steps done before it) -> that epoch's batches
    loss: Callable[[Any], torch.Tensor]  # batch -> scalar training loss, graph attached
    lr_at: Callable[[int], float]  # 0-based optimizer step -> learning rate
    validate: Callable[[int], dict]  # epoch -> scores; checks and logs them itself (step = epoch)
    select: str  # the score that picks the kept checkpoint
    maximize: bool  # higher `select` is better
    score_start: bool = False  # epoch 0 (the initial model) is scored and is a candidate
    lr_each_step: bool = False  # log `lr` every step (else once per epoch, step = epoch)
    row_tags: dict = field(default_factory=dict)  # constant fields of every history row


@dataclass
class FitOutcome:
    epochs_run: int  # completed epochs, counting those of earlier (resumed) invocations
    steps: int  # optimizer steps taken in total
    wall_s: float  # wall time summed over all invocations
    history: list[dict]  # per epoch: epoch, step, train_loss, lr, the row tags, the scores, wall_s
    finished: bool  # False when `should_stop` ended the run before its budget
    resumed_from_epoch: int  # the resume point this invocation started from (0: none)
    step_s: float | None = None  # mean wall of one optimizer step of this invocation (batch, loss, update)
    steps_wall_s: float = 0.0  # wall inside the step loops of this invocation (the rest: data, validation, I/O)


def fit(model: nn.Module, optimizer: torch.optim.Optimizer, cfg: FitConfig, objective: Objective, epochs: int,
        total_steps: int, workdir: Path, fingerprint: dict, best_meta: dict, log: Log | None = None,
        should_stop: Callable[[], bool] | None = None) -> FitOutcome:
    """Train until `epochs` epochs or `total_steps` steps, resuming from `workdir` when it holds this run.

    `fingerprint` identifies the run (a resume point of another run is refused); `best_meta`
    (plus `epoch`, `step` and the scores) is the kept checkpoint's metadata. `log(name, value,
    step)` gets `train_loss` each step. `should_stop()` is asked after each committed epoch.
    """
    log = log or (lambda name, value, step: None)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    fingerprint = json.loads(json.dumps(fingerprint))  # the form it takes in epoch.json
    best_key = f"best_{objective.select}"
    where = written_on(model, cfg.precision)
    t_start = time.perf_counter()

    def save_best(epoch: int, step: int, scores: dict) -> None:
        save_tensors(workdir / "best.safetensors", model_tensors(model), {**best_meta, "epoch": epoch, "step": step,
                                                                           **scores})

    def save_epoch(progress: dict) -> None:
        opt_tensors, groups = optimizer_tensors(optimizer)
        save_tensors(workdir / "epoch.safetensors", {**model_tensors(model), **opt_tensors},
                     {"fingerprint": fingerprint, "written_on": where, **progress, "param_groups": groups})

    def is_better(score: float, best: float) -> bool:
        return score > best if objective.maximize else score < best

    had_resume_point = (workdir / "epoch.safetensors").is_file()
    progress = resume(workdir, fingerprint, model, optimizer, where)
    if progress is None and had_resume_point:
        log("restarted_other_device", 1.0, 0)   # the MLflow run says the resume point was discarded
    resumed_from = 0 if progress is None else int(progress["epoch"])
    # progress lines go to stdout: the job's log (`asyncwm logs KEY`); the curves go to MLflow. A resume
    # point of epoch 0 (fine-tuning's score before training) is a resume too; a discarded one `resume` says.
    if progress is not None:
        print(f"resumed after epoch {resumed_from} (step {int(progress['step'])})", flush=True)
    if progress is None:
        progress = {"epoch": 0, "step": 0, best_key: -math.inf if objective.maximize else math.inf,
                    "best_epoch": 0, "history": [], "wall_s": 0.0}
        if objective.score_start:
            scores = objective.validate(0)
            print(f"epoch 0 (before training): {objective.select} {scores[objective.select]:.6g}", flush=True)
            save_best(0, 0, scores)
            wall = time.perf_counter() - t_start
            progress = {**progress, best_key: scores[objective.select], "wall_s": wall,
                        "history": [{"epoch": 0, "step": 0, "train_loss": None, "lr": None, **objective.row_tags,
                                     **scores, "wall_s": wall}]}
            save_epoch(progress)
            t_start = time.perf_counter()
    epoch, step = int(progress["epoch"]), int(progress["step"])
    best, best_epoch, history = float(progress[best_key]), int(progress["best_epoch"]), progress["history"]
    wall_before = float(progress["wall_s"])
    finished = epoch >= epochs or step >= total_steps
    step_wall, steps_here = 0.0, 0   # time inside the step loop of this invocation, and its steps

    while not finished:
        epoch += 1
        model.train()
        losses, lr = [], cfg.lr
        t_loop = time.perf_counter()
        for batch in objective.batches(epoch, step):
            if step >= total_steps:
                break
            lr = objective.lr_at(step)
            step += 1
            losses.append(optimizer_step(model, optimizer, objective.loss(batch), lr, cfg.grad_clip, step))
            log("train_loss", losses[-1], step)
            if objective.lr_each_step:
                log("lr", lr, step)
        step_wall += time.perf_counter() - t_loop
        steps_here += len(losses)
        scores = objective.validate(epoch)
        if is_better(scores[objective.select], best):
            best, best_epoch = scores[objective.select], epoch
            save_best(epoch, step, scores)
        wall = wall_before + time.perf_counter() - t_start
        history.append({"epoch": epoch, "step": step, "train_loss": float(np.mean(losses)), "lr": lr,
                        **objective.row_tags, **scores, "wall_s": wall})
        save_epoch({"epoch": epoch, "step": step, best_key: best, "best_epoch": best_epoch, "history": history,
                    "wall_s": wall})
        if not objective.lr_each_step:
            log("lr", lr, epoch)
        print(f"epoch {epoch}/{epochs}: step {step}/{total_steps}, train loss {np.mean(losses):.6g}, "
              f"{objective.select} {scores[objective.select]:.6g}" + (" (best so far)" if best_epoch == epoch else "")
              + f", {wall:.1f} s", flush=True)
        finished = epoch >= epochs or step >= total_steps
        if not finished and should_stop is not None and should_stop():
            break
    return FitOutcome(epochs_run=epoch, steps=step, wall_s=wall_before + time.perf_counter() - t_start,
                      history=history, finished=finished, resumed_from_epoch=resumed_from,
                      step_s=step_wall / steps_here if steps_here else None, steps_wall_s=step_wall)
