"""One-step world-model training: the rung's tokens of steps t..t+C-1 predict the true s_{t+1}.

Targets are normalized with training-episode statistics. Loss: MSE over the valid transitions
of a window (padding masked out), averaged over channels. The run goes through `jobs.fit.fit`
(AdamW, best-validation checkpoint, epoch resume); this module supplies its batches and loss.

- An epoch is every training episode cut into non-overlapping `context`-step windows starting at
  a random offset in [0, L mod context]; episodes shorter than `context` give one zero-padded,
  masked window. Windows are shuffled and batched (the last partial batch is kept).
- Validation and test losses use offset-0 windows plus the zero-padded tail, so every transition
  is scored once, in the training precision.
- Learning rate: a cosine from `lr` to 0 over the run's optimizer steps, no warmup.
- Randomness: `seeds.train_windows(seed, epoch)` for windows and order, a torch Generator seeded
  with `seed` for the initial weights; a resumed run equals an uninterrupted one bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from jobs import seeds
from jobs.device import autocast, resolve_device
from jobs.fit import (
    FitConfig,
    NonFiniteLossError,
    Objective,
    check_int,
    cosine_lr,
    fit,
    make_optimizer,
    optimizer_step,
)
from jobs.models.checkpoint import load_checkpoint
from jobs.models.gpt import WorldModel, WorldModelConfig
from jobs.sensing.dataset import Dataset, Norm, split_episodes, valid_mask
from jobs.sensing.rungs import check_rung, encode, token_dim

__all__ = ["NonFiniteLossError", "TrainConfig", "TrainOutcome", "load_checkpoint", "make_optimizer",
           "train", "train_step"]

EVAL_BATCH = 512  # windows per forward pass when scoring val/test (no gradients, so bigger is fine)


@dataclass(frozen=True, kw_only=True)
class TrainConfig(FitConfig):
    batch_size: int  # windows per optimizer step
    epochs: int
    context: int  # window length (= the model's context)
    split_seed: int = 0  # dataset-level split seed: the 80/10/10 split is fixed per dataset
    max_steps: int | None = None  # optional cap on optimizer steps (smoke budgets); None = epochs

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("batch_size", "epochs", "context"):
            check_int(self, name)
        check_int(self, "max_steps", optional=True)
        check_int(self, "split_seed", minimum=0)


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
    resumed_from_epoch: int = 0  # the resume point this call started from (0: none)
    step_s: float | None = None  # mean optimizer-step wall of this call (None: no step taken)
    steps_wall_s: float = 0.0  # wall of this call inside optimizer steps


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


def one_step_loss(model: nn.Module, batch: tuple[torch.Tensor, ...], precision: str) -> torch.Tensor:
    """Masked one-step MSE of batch (x, y, mask), forward pass in `precision`, loss in fp32."""
    x, y, mask = batch
    with autocast(x.device, precision):
        pred = model(x)  # (B, C, D)
    sse, n = masked_sse(pred, y, mask)
    return sse / n.clamp_min(1)


def train_step(model: nn.Module, optimizer: torch.optim.Optimizer, batch: tuple[torch.Tensor, ...], lr: float,
               grad_clip: float, precision: str, step: int) -> float:
    """One optimizer step on batch (x, y, mask); returns the loss. `step` (1-based) names a NaN."""
    return optimizer_step(model, optimizer, one_step_loss(model, batch, precision), lr, grad_clip, step)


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
    device = torch.device(resolve_device(cfg.device))
    mcfg = resolve_model_config(model_cfg, rung, dataset, cfg.context)

    split = split_episodes(dataset.n_episodes, cfg.split_seed)
    norm = Norm.fit(dataset, split["train"])
    seqs = build_sequences(dataset, rung, norm, cfg.context, device)
    val_windows = epoch_windows(seqs.lengths, split["val"], cfg.context, None)
    test_windows = epoch_windows(seqs.lengths, split["test"], cfg.context, None)
    n_train = sum(windows_per_episode(int(seqs.lengths[e]), cfg.context) for e in split["train"])
    if n_train == 0:
        raise ValueError("the training episodes contain no transitions")
    total_steps = cfg.epochs * math.ceil(n_train / cfg.batch_size)
    if cfg.max_steps is not None:
        total_steps = min(total_steps, int(cfg.max_steps))

    model = WorldModel(mcfg, torch.Generator().manual_seed(int(seed))).to(device)
    optimizer = make_optimizer(model, cfg)
    train_fields = {k: v for k, v in asdict(cfg).items() if k != "device"}
    fingerprint = {"rung": rung, "model": mcfg.to_dict(), "train": {**train_fields, "betas": list(cfg.betas)},
                   "seed": int(seed), "norm": norm.to_json(),
                   "data": [dataset.n_episodes, dataset.n_steps, dataset.n_channels, dataset.n_actions,
                            int(dataset.lengths.sum())]}
    best_meta = {"model": mcfg.to_dict(), "rung": rung, "norm": norm.to_json(), "tiers": list(dataset.tiers),
                 "periods": [int(p) for p in dataset.periods], "n_channels": dataset.n_channels,
                 "n_actions": dataset.n_actions, "seed": int(seed), "train": fingerprint["train"],
                 "dataset": dataset.meta}

    def batches(epoch: int, step: int):
        rng = seeds.rng(*seeds.train_windows(seed, epoch))
        windows = torch.from_numpy(epoch_windows(seqs.lengths, split["train"], cfg.context, rng)).to(device)
        return (windows[i:i + cfg.batch_size] for i in range(0, len(windows), cfg.batch_size))

    def validate(epoch: int) -> dict:
        val = evaluate_loss(model, seqs, val_windows, cfg.context, cfg.precision)
        if not math.isfinite(val):
            raise NonFiniteLossError(f"non-finite validation loss at epoch {epoch}")
        log("val_loss", val, epoch)
        return {"val_loss": val}

    objective = Objective(batches=batches, loss=lambda w: one_step_loss(model, gather(seqs, w, cfg.context),
                                                                        cfg.precision),
                          lr_at=lambda step: cosine_lr(cfg.lr, step, total_steps), validate=validate,
                          select="val_loss", maximize=False)
    run = fit(model, optimizer, cfg, objective, cfg.epochs, total_steps, workdir, fingerprint, best_meta,
              log=log, should_stop=should_stop)
    best_model, kept = load_checkpoint(workdir, device)  # report what the kept file really holds
    test = evaluate_loss(best_model, seqs, test_windows, cfg.context, cfg.precision)
    return TrainOutcome(best_val_loss=kept["val_loss"], best_epoch=kept["epoch"], test_loss=test,
                        epochs_run=run.epochs_run, steps=run.steps, wall_s=run.wall_s, history=run.history,
                        finished=run.finished, resumed_from_epoch=run.resumed_from_epoch, step_s=run.step_s,
                        steps_wall_s=run.steps_wall_s)
