"""One-step world-model training with best-validation selection and epoch resume (SPEC §3).

The model reads the rung's token of steps t..t+C-1 of an episode and predicts the true next state
s_{t+1} of every channel (normalized with training-episode statistics). Loss: MSE over the valid
transitions of a window (padding masked out), averaged over channels.

Choices the paper leaves open (ours, configurable where it matters):
- An epoch is every training episode cut into non-overlapping `context`-step windows starting at
  a random offset in [0, L mod context]; the L mod context transitions outside the windows (a
  different set each epoch) are skipped that epoch. Episodes shorter than `context` give one
  zero-padded, masked window. Windows are shuffled and batched (the last partial batch is kept).
- Validation and test losses use offset-0 windows plus the zero-padded tail, so every transition
  is scored once; they run in the training precision.
- AdamW (fused) with weight decay on >= 2-D weights only (nanoGPT), no warmup, learning rate annealed by a
  cosine from `lr` to 0 over the run's total number of optimizer steps (lr after the last step = 0).
- No dropout; randomness is explicit: `default_rng([seed, epoch])` for windows and order, a torch
  Generator seeded with `seed` for the initial weights. Hence a resumed run equals an
  uninterrupted one bit for bit on CPU fp32.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from jobs.models.checkpoint import (
    load_checkpoint,
    load_optimizer,
    load_tensors,
    model_tensors,
    optimizer_tensors,
    save_tensors,
    split_model_tensors,
)
from jobs.models.gpt import WorldModel, WorldModelConfig
from jobs.sensing.dataset import Dataset, Norm, split_episodes, valid_mask
from jobs.sensing.rungs import check_rung, encode, token_dim

__all__ = ["NonFiniteLossError", "TrainConfig", "TrainOutcome", "load_checkpoint", "make_optimizer",
           "train", "train_step"]

PRECISIONS: tuple[str, ...] = ("bf16", "fp32")
EVAL_BATCH = 512  # windows per forward pass when scoring val/test (no gradients, so bigger is fine)


class NonFiniteLossError(FloatingPointError):
    """A training or validation loss became NaN or infinite; the job fails with this reason."""


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 3e-4  # paper: AdamW 3e-4, peak of the cosine schedule
    weight_decay: float = 1e-2  # paper: 1e-2, applied to >= 2-D weights only
    grad_clip: float = 1.0  # paper: global grad-norm clip 1.0
    batch_size: int = 128  # paper: 128 windows per optimizer step
    epochs: int = 15  # paper: 15
    context: int = 32  # paper: 32-step windows (= the model's context)
    precision: str = "bf16"  # "bf16": autocast matmuls to bfloat16 (loss in fp32); "fp32": none
    device: str = "auto"  # "auto" (cuda if available, else cpu), "cpu", "cuda", "cuda:N"
    split_seed: int = 0  # dataset-level split seed: the 80/10/10 split is fixed per dataset
    max_steps: int | None = None  # optional cap on optimizer steps (smoke budgets); None = epochs
    betas: tuple[float, float] = (0.9, 0.999)  # torch's AdamW defaults (the paper gives none)

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> ValueError:
            return ValueError(f"TrainConfig.{name} must be {rule}, got {getattr(self, name)!r}")

        if not (math.isfinite(self.lr) and self.lr > 0):
            raise bad("lr", "a finite number > 0")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise bad("weight_decay", "a finite number >= 0")
        if not (math.isfinite(self.grad_clip) and self.grad_clip > 0):
            raise bad("grad_clip", "a finite number > 0")
        for name in ("batch_size", "epochs", "context"):
            if int(getattr(self, name)) < 1:
                raise bad(name, "an integer >= 1")
        if self.max_steps is not None and int(self.max_steps) < 1:
            raise bad("max_steps", "None or an integer >= 1")
        if int(self.split_seed) < 0:
            raise bad("split_seed", "an integer >= 0")
        if self.precision not in PRECISIONS:
            raise bad("precision", f"one of {PRECISIONS}")
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda")):
            raise bad("device", '"auto", "cpu", "cuda" or "cuda:N"')
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise bad("betas", "two numbers in [0, 1)")

    def resolve_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)


@dataclass
class TrainOutcome:
    best_val_loss: float  # validation MSE (normalized units) of the kept checkpoint
    best_epoch: int  # 1-based epoch that produced it
    test_loss: float  # one-step MSE of the kept checkpoint on the test episodes
    epochs_run: int  # completed epochs, counting those of earlier (resumed) invocations
    steps: int  # optimizer steps taken in total
    wall_s: float  # training wall time summed over all invocations
    history: list[dict] = field(default_factory=list)  # per epoch: epoch, step, train_loss, val_loss, lr, wall_s
    finished: bool = True  # False when `should_stop` ended the run before its budget


@dataclass(frozen=True)
class Sequences:
    """Model inputs and targets of every episode, padded in time by `context` zero steps."""

    x: torch.Tensor  # (N, T + C, in_dim) tokens, zero at invalid steps
    y: torch.Tensor  # (N, T + C, D) normalized true next states
    mask: torch.Tensor  # (N, T + C) bool, transition exists
    lengths: np.ndarray  # (N,) transitions per episode


def build_sequences(ds: Dataset, rung: str, norm: Norm, context: int, device: torch.device) -> Sequences:
    """Tokens `encode(rung, norm(held), stale, ttr, actions)` and targets `norm(states[:, 1:])`."""
    T = ds.n_steps
    held, stale, ttr = ds.features()  # (N, T+1, D) each
    x = encode(rung, torch.from_numpy(norm.apply(held[:, :T]).astype(np.float32)),
               torch.from_numpy(stale[:, :T]), torch.from_numpy(ttr[:, :T]),
               torch.from_numpy(ds.actions.astype(np.float32)))  # (N, T, in_dim)
    y = torch.from_numpy(norm.apply(ds.states[:, 1:]).astype(np.float32))  # (N, T, D)
    mask = torch.from_numpy(valid_mask(ds))  # (N, T)
    x = torch.where(mask[..., None], x, 0.0)
    y = torch.where(mask[..., None], y, 0.0)
    pad = lambda a: torch.cat([a, a.new_zeros((a.shape[0], context, *a.shape[2:]))], dim=1)  # noqa: E731
    return Sequences(pad(x).to(device), pad(y).to(device), pad(mask).to(device), ds.lengths.astype(np.int64))


def windows_per_episode(length: int, context: int) -> int:
    """Training windows of one episode per epoch (the same for every offset)."""
    return 0 if length == 0 else max(1, length // context)


def epoch_windows(lengths: np.ndarray, episodes: np.ndarray, context: int,
                  rng: np.random.Generator | None) -> np.ndarray:
    """(W, 2) int64 rows (episode, start). With `rng`: a random offset per episode and a shuffle
    (training); without: offset 0 plus the padded tail so every transition is covered (scoring)."""
    rows = []
    for e in episodes:
        L = int(lengths[e])
        if L == 0:
            continue
        if L < context:
            rows.append((e, 0))
            continue
        offset = int(rng.integers(0, L % context, endpoint=True)) if rng is not None else 0
        rows.extend((e, offset + k * context) for k in range(L // context))
        if rng is None and L % context:
            rows.append((e, (L // context) * context))
    windows = np.asarray(rows, dtype=np.int64).reshape(-1, 2)
    return windows[rng.permutation(len(windows))] if rng is not None else windows


def gather(seqs: Sequences, windows: torch.Tensor, context: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batch of windows (B, 2) -> x (B, C, in_dim), y (B, C, D), mask (B, C)."""
    t = windows[:, 1:2] + torch.arange(context, device=windows.device)  # (B, C)
    e = windows[:, 0:1]  # (B, 1)
    return seqs.x[e, t], seqs.y[e, t], seqs.mask[e, t]


def masked_sse(pred: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum over valid transitions of the channel-mean squared error, number of valid transitions)."""
    se = ((pred.float() - y) ** 2).mean(dim=-1)  # (B, C)
    return torch.where(mask, se, 0.0).sum(), mask.sum()


def autocast(device: torch.device, precision: str) -> torch.autocast:
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices and embeddings (>= 2-D) only, as in nanoGPT."""
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [{"params": [p for p in params if p.dim() >= 2], "weight_decay": cfg.weight_decay},
              {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0}]
    # fused: one kernel for the whole update (CPU and CUDA); a little faster than foreach here
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), fused=True)


def cosine_lr(peak: float, step: int, total: int) -> float:
    """Learning rate of optimizer step `step` (0-based) of `total`: peak * (1 + cos(pi step/total)) / 2."""
    return peak * 0.5 * (1.0 + math.cos(math.pi * step / total))


def train_step(model: nn.Module, optimizer: torch.optim.Optimizer, batch: tuple[torch.Tensor, ...], lr: float,
               grad_clip: float, precision: str, step: int) -> float:
    """One optimizer step on batch (x, y, mask); returns the loss. `step` (1-based) names a NaN."""
    x, y, mask = batch
    for group in optimizer.param_groups:
        group["lr"] = lr
    with autocast(x.device, precision):
        pred = model(x)  # (B, C, D)
    sse, n = masked_sse(pred, y, mask)
    loss = sse / n.clamp_min(1)
    value = float(loss.detach())  # the one host sync per step: logging and the NaN guard
    if not math.isfinite(value):
        raise NonFiniteLossError(f"non-finite training loss at step {step}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.parameters(), grad_clip, foreach=True)
    optimizer.step()
    return value


@torch.no_grad()
def evaluate_loss(model: nn.Module, seqs: Sequences, windows: np.ndarray, context: int, precision: str) -> float:
    """One-step MSE over every valid transition of the given windows (transition-weighted)."""
    model.eval()
    device = seqs.x.device
    total, count = 0.0, 0
    w = torch.from_numpy(windows).to(device)
    for i in range(0, len(w), EVAL_BATCH):
        x, y, mask = gather(seqs, w[i:i + EVAL_BATCH], context)
        with autocast(device, precision):
            pred = model(x)
        sse, n = masked_sse(pred, y, mask)
        total += float(sse)
        count += int(n)
    model.train()
    return total / max(count, 1)


def resolve_model_config(model_cfg: dict, rung: str, ds: Dataset, context: int) -> WorldModelConfig:
    """WorldModelConfig from user fields; in_dim/out_dim follow the rung and data, context the training."""
    allowed = set(WorldModelConfig.__dataclass_fields__)
    unknown = set(model_cfg) - allowed
    if unknown:
        raise ValueError(f"unknown model field(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    derived = {"in_dim": token_dim(rung, ds.n_channels, ds.n_actions), "out_dim": ds.n_channels,
               "context": context}
    for name, value in derived.items():
        if name in model_cfg and int(model_cfg[name]) != value:
            raise ValueError(f"model field {name}={model_cfg[name]} contradicts the data/training ({value})")
    return WorldModelConfig(**{**model_cfg, **derived})


def _resume(workdir: Path, fingerprint: dict, model: nn.Module, optimizer: torch.optim.Optimizer) -> dict | None:
    """Load the epoch checkpoint into model and optimizer; its progress record, or None if absent."""
    path = workdir / "epoch.safetensors"
    if not path.is_file():
        return None
    tensors, meta = load_tensors(path)
    if meta["fingerprint"] != fingerprint:
        diff = sorted(k for k in fingerprint if meta["fingerprint"].get(k) != fingerprint[k])
        raise ValueError(f"{workdir} holds a checkpoint of a different run (differs in: {', '.join(diff)})")
    model.load_state_dict(split_model_tensors(tensors))
    load_optimizer(optimizer, {k: v for k, v in tensors.items() if k.startswith("optim.")}, meta["param_groups"])
    return meta


def train(dataset: Dataset, rung: str, model_cfg: dict, cfg: TrainConfig, seed: int, workdir: Path,
          log: Callable[[str, float, int], None] | None = None,
          should_stop: Callable[[], bool] | None = None) -> TrainOutcome:
    """Train one world model; resumes from `workdir/epoch.safetensors` when present.

    Writes `best.safetensors`/`best.json` (kept model) and `epoch.safetensors`/`epoch.json` (resume
    point, every epoch). `log(name, value, step)` gets `train_loss` each step and `lr`, `val_loss`
    each epoch (step = epoch). `should_stop()` is asked after each committed epoch.
    """
    check_rung(rung)
    if int(seed) < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    log = log or (lambda name, value, step: None)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    device = cfg.resolve_device()
    mcfg = resolve_model_config(model_cfg, rung, dataset, cfg.context)

    split = split_episodes(dataset.n_episodes, cfg.split_seed)
    norm = Norm.fit(dataset, split["train"])
    seqs = build_sequences(dataset, rung, norm, cfg.context, device)
    val_windows = epoch_windows(seqs.lengths, split["val"], cfg.context, None)
    test_windows = epoch_windows(seqs.lengths, split["test"], cfg.context, None)
    n_train = sum(windows_per_episode(int(seqs.lengths[e]), cfg.context) for e in split["train"])
    if n_train == 0:
        raise ValueError("the training episodes contain no transitions")
    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    total_steps = cfg.epochs * steps_per_epoch if cfg.max_steps is None else min(cfg.epochs * steps_per_epoch,
                                                                                 int(cfg.max_steps))

    model = WorldModel(mcfg, torch.Generator().manual_seed(int(seed))).to(device)
    optimizer = make_optimizer(model, cfg)
    train_fields = {k: v for k, v in asdict(cfg).items() if k != "device"}
    fingerprint = {"rung": rung, "model": mcfg.to_dict(), "train": {**train_fields, "betas": list(cfg.betas)},
                   "seed": int(seed), "norm": norm.to_json(),
                   "data": [dataset.n_episodes, dataset.n_steps, dataset.n_channels, dataset.n_actions,
                            int(dataset.lengths.sum())]}
    fingerprint = json.loads(json.dumps(fingerprint))  # the form it takes in epoch.json
    best_meta = {"model": mcfg.to_dict(), "rung": rung, "norm": norm.to_json(), "tiers": list(dataset.tiers),
                 "periods": [int(p) for p in dataset.periods], "n_channels": dataset.n_channels,
                 "n_actions": dataset.n_actions, "seed": int(seed), "train": fingerprint["train"],
                 "dataset": dataset.meta}

    progress = _resume(workdir, fingerprint, model, optimizer) or {
        "epoch": 0, "step": 0, "best_val_loss": math.inf, "best_epoch": 0, "history": [], "wall_s": 0.0}
    epoch, step = int(progress["epoch"]), int(progress["step"])
    best_val, best_epoch, history = float(progress["best_val_loss"]), int(progress["best_epoch"]), progress["history"]
    wall_before, t0 = float(progress["wall_s"]), time.perf_counter()
    finished = epoch >= cfg.epochs or step >= total_steps

    while not finished:
        epoch += 1
        rng = np.random.default_rng([int(seed), epoch])
        windows = torch.from_numpy(epoch_windows(seqs.lengths, split["train"], cfg.context, rng)).to(device)
        model.train()
        losses, lr = [], cfg.lr
        for i in range(0, len(windows), cfg.batch_size):
            if step >= total_steps:
                break
            lr = cosine_lr(cfg.lr, step, total_steps)
            batch = gather(seqs, windows[i:i + cfg.batch_size], cfg.context)
            step += 1
            losses.append(train_step(model, optimizer, batch, lr, cfg.grad_clip, cfg.precision, step))
            log("train_loss", losses[-1], step)
        val = evaluate_loss(model, seqs, val_windows, cfg.context, cfg.precision)
        if not math.isfinite(val):
            raise NonFiniteLossError(f"non-finite validation loss at epoch {epoch}")
        if val < best_val:
            best_val, best_epoch = val, epoch
            save_tensors(workdir / "best.safetensors", model_tensors(model),
                         {**best_meta, "epoch": epoch, "step": step, "val_loss": val})
        wall = wall_before + time.perf_counter() - t0
        history.append({"epoch": epoch, "step": step, "train_loss": float(np.mean(losses)), "val_loss": val,
                        "lr": lr, "wall_s": wall})
        opt_tensors, groups = optimizer_tensors(optimizer)
        save_tensors(workdir / "epoch.safetensors", {**model_tensors(model), **opt_tensors},
                     {"fingerprint": fingerprint, "epoch": epoch, "step": step, "best_val_loss": best_val,
                      "best_epoch": best_epoch, "history": history, "wall_s": wall, "param_groups": groups})
        log("lr", lr, epoch)
        log("val_loss", val, epoch)
        finished = epoch >= cfg.epochs or step >= total_steps
        if not finished and should_stop is not None and should_stop():
            break

    best_model, kept = load_checkpoint(workdir, device)  # report what the kept file really holds
    test = evaluate_loss(best_model, seqs, test_windows, cfg.context, cfg.precision)
    return TrainOutcome(best_val_loss=kept["val_loss"], best_epoch=kept["epoch"], test_loss=test,
                        epochs_run=epoch, steps=step, wall_s=wall_before + time.perf_counter() - t0,
                        history=history, finished=finished)
