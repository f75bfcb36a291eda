"""Fine-tuning appendix (SPEC §8, paper "Aligning the training objective to the evaluation horizon").

An Act 1 checkpoint is fine-tuned in one of two matched arms:

- `teacher_forced`: the ordinary one-step loss of `jobs.train` (windows from `epoch_windows`,
  `gather`, `train_step`), i.e. more of the original training;
- `aligned`: the loss is computed on the rollout itself: the MSE of the 50-step rollout
  predictions s^_{t0+1..t0+H} from a `context`-token window against the true states (normalized
  units, all channels, mean over k = 1..H and start points), under the sensor-faithful protocol,
  with gradients flowing through every step of the rollout into every parameter.

What "backpropagated through the rollout" means under sensor-faithful
--------------------------------------------------------------------
`differentiable_rollout` mirrors `jobs.evaluate.rollout` step for step (same buffer, same
protocols, staleness/ttr from the true schedule, window sliding over the last `context` tokens),
but keeps the autograd graph. Under `cutoff` a refresh writes the model's prediction into the
buffer, so predictions re-enter the token stream and the gradient of a late step flows back through
the earlier predictions (backpropagation through time). Under `sensor_faithful`, however, a refresh
writes the *true* value and a channel that does not refresh holds its previous buffer value, and the
buffer starts at the data's held values at t0. The buffer therefore equals the data's zero-order-held
reading at every step, the rollout's tokens are exactly the data's tokens, and **no prediction
ever feeds back into the model's input**. The sensor-faithful rollout is thus a set of H one-step
predictions, each from a full `context`-token window of data ending at t0+k-1 (tokens of steps
t0+k-context .. t0+k-1). "Through the rollout" then means: the loss is over all H rollout steps and
each step's gradient reaches every parameter (embedding included) through that step's forward
pass; there is no cross-step gradient path, because there is no cross-step data path. Consequences
the analysis should keep in mind: under sensor-faithful the aligned objective differs from the
teacher-forced one only in (i) scoring the full-context position alone (the rollout always predicts
from a full window, teacher forcing also trains positions 0..context-2 with shorter histories) and
(ii) weighting steps by rollout start points (steps t0+1..t0+H of start points with
context-1 <= t0 <= L-H). A context token (step <= t0) influences predictions k <= context only.
We implement the spec literally (protocol `sensor_faithful`, the default of
`FinetuneConfig.rollout_protocol`); `rollout_protocol="cutoff"` trains on the cut-off rollout
instead, where gradients do flow through the fed-back predictions (an option, not the paper's arm).
Because its inputs are data, the sensor-faithful rollout is computed as one batched forward pass
over the H windows (`loop=False`), which equals the step-by-step loop (tested).

Matching of the two arms (ours; the paper says "matched on base checkpoint, epochs, learning rate
and selection metric"):
- the same base checkpoint (rung, norm and the dataset split come from it; split by
  `split_episodes(n, split_seed)` with the base's split seed), a fresh AdamW for both arms (the base
  optimizer state is not carried over), the same weight decay and grad clip;
- the same number of epochs and the same number of optimizer steps per epoch, `steps_per_epoch`:
  by default the length of one teacher-forced epoch, ceil(training windows / `batch_size`), computed
  identically for both arms. A teacher-forced step takes `batch_size` windows, an aligned step
  `rollout_batch` start points (each an H-step rollout). Batches are drawn from a stream of shuffled
  passes over the arm's pool (training windows, resp. training start points every `stride` steps),
  indexed by the global step, so epochs continue the stream and a resumed run draws the same ones;
- the same learning-rate sequence (constant, or a cosine from `lr` to 0 over all steps);
- the same selection metric: validation slow-tier `zoh_skill` at k = `horizon` under
  sensor-faithful (`jobs.evaluate.evaluate` on the validation episodes, start points every
  `val_stride` steps), measured before fine-tuning (epoch 0 = the base model) and after every
  epoch. The best candidate is kept, **the base model included**: if no epoch beats the base, the
  kept checkpoint is the base weights with `epoch` 0. Ties keep the earlier candidate.

Outputs in `workdir`: `best.safetensors`/`best.json` in the format `jobs.models.checkpoint.
load_checkpoint` reads (the base metadata, with `epoch`, `step`, `val_loss` (one-step validation
MSE), `val_skill`, `selection_metric` and a `finetune` record), so a fine-tuned model is evaluated
exactly like an Act 1 model; `epoch.safetensors`/`epoch.json` after every epoch (epoch 0 included)
for resume, as in `jobs.train`.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from jobs.evaluate import Episodes, check_protocol, evaluate, start_points
from jobs.models.checkpoint import load_checkpoint, model_tensors, optimizer_tensors, save_tensors
from jobs.sensing.dataset import Dataset, Norm, split_episodes
from jobs.sensing.rungs import encode
from jobs.train import (
    PRECISIONS,
    NonFiniteLossError,
    TrainConfig,
    _resume,
    autocast,
    build_sequences,
    cosine_lr,
    epoch_windows,
    evaluate_loss,
    gather,
    make_optimizer,
    train_step,
    windows_per_episode,
)

__all__ = ["ARMS", "LR_SCHEDULES", "SELECTION_TIER", "BatchStream", "FinetuneConfig", "FinetuneOutcome",
           "differentiable_rollout", "finetune", "rollout_loss", "selection_metric_name", "selection_scores"]

ARMS: tuple[str, ...] = ("aligned", "teacher_forced")
LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")
SELECTION_TIER = "slow"
SELECTION_PROTOCOL = "sensor_faithful"
STREAM_KEY = 7101  # separates the fine-tuning batch stream from the base training's rng([seed, epoch])


@dataclass(frozen=True)
class FinetuneConfig:
    arm: str = "aligned"  # "aligned" (loss on the H-step rollout) or "teacher_forced" (one-step loss)
    epochs: int = 5  # ours (the paper gives none); the same for both arms
    lr: float = 1e-4  # ours; peak of the cosine, or the constant rate; the same for both arms
    lr_schedule: str = "cosine"  # "cosine": lr -> 0 over all steps (as jobs.train); "constant"
    weight_decay: float = 1e-2  # as Act 1
    grad_clip: float = 1.0  # as Act 1
    batch_size: int = 128  # teacher-forced arm: windows per optimizer step (Act 1's batch)
    rollout_batch: int = 32  # aligned arm: rollout start points per optimizer step (x horizon predictions)
    steps_per_epoch: int | None = None  # both arms; None = ceil(training windows / batch_size)
    horizon: int = 50  # rollout length H of the aligned loss and of the selection metric
    context: int = 32  # window length; must equal the base model's context
    stride: int = 1  # training start points every `stride` steps (aligned arm's pool)
    val_stride: int = 10  # validation start points every `val_stride` steps (selection metric)
    rollout_protocol: str = "sensor_faithful"  # protocol of the aligned loss; the paper's arm: sensor_faithful
    precision: str = "bf16"  # "bf16" autocast (loss and head in fp32) or "fp32"; training and selection
    device: str = "auto"  # "auto" (cuda if available, else cpu), "cpu", "cuda", "cuda:N"
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW, as jobs.train

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> ValueError:
            return ValueError(f"FinetuneConfig.{name} must be {rule}, got {getattr(self, name)!r}")

        if self.arm not in ARMS:
            raise bad("arm", f"one of {ARMS}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise bad("lr_schedule", f"one of {LR_SCHEDULES}")
        if self.rollout_protocol not in ("sensor_faithful", "cutoff"):
            raise bad("rollout_protocol", "one of ('sensor_faithful', 'cutoff')")
        if not (isinstance(self.lr, numbers.Real) and math.isfinite(self.lr) and self.lr > 0):
            raise bad("lr", "a finite number > 0")
        if not (isinstance(self.weight_decay, numbers.Real) and math.isfinite(self.weight_decay)
                and self.weight_decay >= 0):
            raise bad("weight_decay", "a finite number >= 0")
        if not (isinstance(self.grad_clip, numbers.Real) and math.isfinite(self.grad_clip) and self.grad_clip > 0):
            raise bad("grad_clip", "a finite number > 0")
        for name in ("epochs", "batch_size", "rollout_batch", "horizon", "context", "stride", "val_stride"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise bad(name, "an integer >= 1")
        spe = self.steps_per_epoch
        if spe is not None and (isinstance(spe, bool) or not isinstance(spe, numbers.Integral) or spe < 1):
            raise bad("steps_per_epoch", "None or an integer >= 1")
        if self.precision not in PRECISIONS:
            raise bad("precision", f"one of {PRECISIONS}")
        if not (self.device in ("auto", "cpu") or self.device.startswith("cuda")):
            raise bad("device", '"auto", "cpu", "cuda" or "cuda:N"')
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise bad("betas", "two numbers in [0, 1)")

    def resolve_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)

    def lr_at(self, step: int, total: int) -> float:
        """Learning rate of optimizer step `step` (0-based) of `total`."""
        return self.lr if self.lr_schedule == "constant" else cosine_lr(self.lr, step, total)

    def matched_fields(self) -> dict:
        """Every field but `arm` and `device`: what two matched arms must share."""
        return {k: v for k, v in asdict(self).items() if k not in ("arm", "device")}


@dataclass
class FinetuneOutcome:
    best_epoch: int  # 0 = the base model was kept
    best_val_skill: float  # selection metric of the kept checkpoint
    base_val_skill: float  # selection metric of the base checkpoint (epoch 0)
    epochs_run: int  # completed epochs, counting earlier (resumed) invocations
    steps: int  # optimizer steps in total
    wall_s: float  # wall time summed over all invocations
    history: list[dict] = field(default_factory=list)  # epoch 0 (base) then one row per epoch
    finished: bool = True  # False when `should_stop` ended the run early
    steps_per_epoch: int = 0


def selection_metric_name(horizon: int) -> str:
    return f"zoh_skill.{SELECTION_PROTOCOL}.{SELECTION_TIER}.k{horizon}"


# --------------------------------------------------------------------------------------------------
# differentiable rollout


def differentiable_rollout(model: nn.Module, rung: str, ep: Episodes, t0: np.ndarray, horizon: int, protocol: str,
                           context: int = 32, precision: str = "fp32", episode: np.ndarray | None = None,
                           loop: bool = False) -> torch.Tensor:
    """`jobs.evaluate.rollout` with gradients: predictions (B, H, D), fp32, on the model's device.

    Row b rolls out episode `episode[b]` of `ep` (default: row b) from its start point t0[b];
    [:, k-1] predicts s_{t0+k}. Under `cutoff` refreshing channels get the model's prediction (the
    graph is kept, so gradients flow through the fed-back predictions); under `sensor_faithful` the
    true value. Staleness/ttr follow the true schedule; the window slides over the last `context`
    tokens. Under sensor_faithful the tokens are the data's, so unless `loop` the H windows are
    evaluated in one batched forward pass (equal to the loop).
    """
    check_protocol(protocol)
    t0 = np.asarray(t0, dtype=np.int64).reshape(-1)
    B = t0.shape[0]
    e = np.arange(B) if episode is None else np.asarray(episode, dtype=np.int64).reshape(B)
    if (t0 < context - 1).any() or (t0 + horizon > ep.actions.shape[1]).any():
        raise ValueError("start points need context-1 <= t0 and t0 + horizon <= T")
    device = next(model.parameters()).device
    rows = e[:, None]

    def dev(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)

    def tok(held_n: torch.Tensor, t_idx: np.ndarray) -> torch.Tensor:  # (B, L, in) tokens of steps t_idx
        return encode(rung, held_n, dev(ep.stale[rows, t_idx]), dev(ep.ttr[rows, t_idx]), dev(ep.actions[rows, t_idx]))

    def forward(x: torch.Tensor) -> torch.Tensor:  # last-position prediction, fp32
        with autocast(device, precision):
            return model(x)[:, -1].float()

    if protocol == "sensor_faithful" and not loop:
        steps = t0[:, None] + np.arange(-context + 1, horizon)[None, :]          # (B, C+H-1)
        tokens = tok(dev(ep.held_n[rows, steps]), steps)                          # (B, C+H-1, in)
        windows = tokens.unfold(1, context, 1).transpose(2, 3)                    # (B, H, C, in)
        return forward(windows.reshape(B * horizon, context, -1)).view(B, horizon, -1)

    ctx = t0[:, None] + np.arange(-context + 1, 1)[None, :]                      # (B, C)
    window = tok(dev(ep.held_n[rows, ctx]), ctx)                                 # (B, C, in)
    buffer = dev(ep.held_n[e, t0])                                               # (B, D) held at t0
    preds = []
    for k in range(1, horizon + 1):
        pred = forward(window)                                                   # (B, D) = s^_{t0+k}
        preds.append(pred)
        if k == horizon:
            break
        t = t0 + k
        fresh = dev(ep.refresh[e, t])                                            # (B, D) refreshing now
        written = pred if protocol == "cutoff" else dev(ep.states_n[e, t])
        buffer = torch.where(fresh, written, buffer)
        window = torch.cat([window[:, 1:], tok(buffer[:, None, :], t[:, None])], dim=1)
    return torch.stack(preds, dim=1)


def rollout_loss(preds: torch.Tensor, ep: Episodes, t0: np.ndarray, episode: np.ndarray | None = None) -> torch.Tensor:
    """Mean over start points, k = 1..H and channels of (s^_{t0+k} - s_{t0+k})^2, normalized units."""
    t0 = np.asarray(t0, dtype=np.int64).reshape(-1)
    e = np.arange(len(t0)) if episode is None else np.asarray(episode, dtype=np.int64)
    steps = t0[:, None] + np.arange(1, preds.shape[1] + 1)[None, :]
    truth = torch.from_numpy(np.ascontiguousarray(ep.states_n[e[:, None], steps])).to(preds.device)
    return ((preds - truth) ** 2).mean()


# --------------------------------------------------------------------------------------------------
# batches


class BatchStream:
    """Rows of the global batch j: shuffled passes over the arm's pool, `size` rows per batch.

    Pool rows are (episode, start): training windows (`epoch_windows` with a random offset per
    episode) for `teacher_forced`, rollout start points (episode, t0) every `stride` steps for
    `aligned`. Pass p uses `default_rng([seed, STREAM_KEY, p])`; every pass keeps its last partial
    batch (as jobs.train does), so with the default `steps_per_epoch` a teacher-forced epoch is one
    pass. Deterministic in (pool, seed, j): resume draws the same batches.
    """

    def __init__(self, arm: str, lengths: np.ndarray, episodes: np.ndarray, cfg: FinetuneConfig, seed: int) -> None:
        self.arm, self.lengths, self.episodes, self.cfg, self.seed = arm, lengths, episodes, cfg, int(seed)
        self.size = cfg.rollout_batch if arm == "aligned" else cfg.batch_size
        if arm == "aligned":
            e, t0 = start_points(lengths, episodes, cfg.stride, cfg.horizon, cfg.context)
            self._starts = np.stack([e, t0], axis=1).reshape(-1, 2)
            n = len(self._starts)
        else:
            n = sum(windows_per_episode(int(lengths[x]), cfg.context) for x in episodes)
        if n == 0:
            what = "rollout start point (episodes shorter than context + horizon)" if arm == "aligned" else "window"
            raise ValueError(f"the training episodes contain no {what}")
        self.pool_size = n
        self.batches_per_pass = math.ceil(n / self.size)
        self._cache: tuple[int, np.ndarray] | None = None

    def _pass(self, p: int) -> np.ndarray:
        if self._cache is None or self._cache[0] != p:
            rng = np.random.default_rng([self.seed, STREAM_KEY, p])
            if self.arm == "aligned":
                pool = self._starts[rng.permutation(len(self._starts))]
            else:
                pool = epoch_windows(self.lengths, self.episodes, self.cfg.context, rng)
            self._cache = (p, pool)
        return self._cache[1]

    def rows(self, j: int) -> np.ndarray:
        p, i = divmod(int(j), self.batches_per_pass)
        return self._pass(p)[i * self.size:(i + 1) * self.size]


# --------------------------------------------------------------------------------------------------
# selection


def _predictor(model: nn.Module, precision: str, device: torch.device) -> Callable[[torch.Tensor], torch.Tensor]:
    def predict(window: torch.Tensor) -> torch.Tensor:
        with torch.no_grad(), autocast(device, precision):
            return model(window.to(device)).float().cpu()
    return predict


def selection_scores(model: nn.Module, rung: str, norm: Norm, ds: Dataset, episodes: np.ndarray,
                     cfg: FinetuneConfig) -> dict:
    """Slow-tier zoh_skill and transition_mse at k = horizon under sensor_faithful (jobs.evaluate.evaluate)."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    rows = evaluate(_predictor(model, cfg.precision, device), rung, norm, ds, episodes, cfg.val_stride,
                    cfg.horizon, cfg.context, protocols=(SELECTION_PROTOCOL,))
    model.train(was_training)
    pick = {r["metric"]: r["value"] for r in rows if r["tier"] == SELECTION_TIER and r["horizon"] == cfg.horizon}
    return {"val_skill": pick["zoh_skill"], "val_transition_mse": pick["transition_mse"]}


# --------------------------------------------------------------------------------------------------
# fine-tuning


def _optimize(model: nn.Module, optimizer: torch.optim.Optimizer, loss: torch.Tensor, lr: float, grad_clip: float,
              step: int) -> float:
    """train_step's update for a precomputed loss (NaN guard, clip, AdamW step)."""
    for group in optimizer.param_groups:
        group["lr"] = lr
    value = float(loss.detach())
    if not math.isfinite(value):
        raise NonFiniteLossError(f"non-finite training loss at step {step}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.parameters(), grad_clip, foreach=True)
    optimizer.step()
    return value


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def finetune(base_dir: Path, dataset: Dataset, cfg: FinetuneConfig, seed: int, workdir: Path,
             log: Callable[[str, float, int], None] | None = None,
             should_stop: Callable[[], bool] | None = None) -> FinetuneOutcome:
    """Fine-tune the Act 1 checkpoint in `base_dir` (a workdir or a .safetensors file) in `cfg.arm`.

    `dataset` is the base's training data (the same asynchronous view). `seed` fixes the batch
    stream. `log(name, value, step)` gets `train_loss` and `lr` each step and `val_skill`,
    `val_transition_mse`, `val_loss` each epoch (step = epoch, 0 = base). Resumes from
    `workdir/epoch.safetensors` when present; `should_stop()` is asked after each committed epoch.
    """
    if int(seed) < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    log = log or (lambda name, value, step: None)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    device = cfg.resolve_device()
    base_file = Path(base_dir) / "best.safetensors" if Path(base_dir).is_dir() else Path(base_dir)
    model, base_meta = load_checkpoint(base_file, device)
    rung, norm = base_meta["rung"], Norm.from_json(base_meta["norm"])
    split_seed = int(base_meta.get("train", {}).get("split_seed", 0))
    if model.cfg.context != cfg.context:
        raise ValueError(f"FinetuneConfig.context ({cfg.context}) differs from the base model's ({model.cfg.context})")
    if (dataset.n_channels, dataset.n_actions) != (base_meta["n_channels"], base_meta["n_actions"]) \
            or list(dataset.tiers) != list(base_meta["tiers"]):
        raise ValueError("the dataset's channels/actions/tiers differ from the base checkpoint's")
    if SELECTION_TIER not in dataset.tiers:
        raise ValueError(f"the selection metric needs a {SELECTION_TIER!r} tier; tiers: {sorted(set(dataset.tiers))}")
    C, H = cfg.context, cfg.horizon

    split = split_episodes(dataset.n_episodes, split_seed)
    seqs = build_sequences(dataset, rung, norm, C, device)
    val_windows = epoch_windows(seqs.lengths, split["val"], C, None)
    episodes = Episodes.build(dataset.states, dataset.actions, dataset.refresh, dataset.periods, norm) \
        if cfg.arm == "aligned" else None
    n_train_windows = sum(windows_per_episode(int(seqs.lengths[x]), C) for x in split["train"])
    if n_train_windows == 0:
        raise ValueError("the training episodes contain no transitions")
    steps_per_epoch = cfg.steps_per_epoch or math.ceil(n_train_windows / cfg.batch_size)
    total_steps = cfg.epochs * steps_per_epoch
    stream = BatchStream(cfg.arm, dataset.lengths, split["train"], cfg, seed)

    optimizer = make_optimizer(model, TrainConfig(lr=cfg.lr, weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip,
                                                  betas=tuple(cfg.betas), context=C))
    metric = selection_metric_name(H)
    record = {**{k: v for k, v in asdict(cfg).items() if k != "device"}, "betas": list(cfg.betas),
              "seed": int(seed), "base_sha256": _file_sha256(base_file), "base_epoch": base_meta.get("epoch"),
              "steps_per_epoch": steps_per_epoch, "total_steps": total_steps, "selection_metric": metric}
    fingerprint = json.loads(json.dumps({
        "finetune": record, "rung": rung,
        "data": [dataset.n_episodes, dataset.n_steps, dataset.n_channels, dataset.n_actions,
                 int(dataset.lengths.sum())]}))

    def save_best(epoch: int, step: int, scores: dict, val_loss: float) -> None:
        save_tensors(workdir / "best.safetensors", model_tensors(model),
                     {**base_meta, "epoch": epoch, "step": step, "val_loss": val_loss, **scores,
                      "selection_metric": metric, "finetune": fingerprint["finetune"],
                      "base": {k: base_meta.get(k) for k in ("epoch", "step", "val_loss")}})

    def save_epoch(progress: dict) -> None:
        opt_tensors, groups = optimizer_tensors(optimizer)
        save_tensors(workdir / "epoch.safetensors", {**model_tensors(model), **opt_tensors},
                     {"fingerprint": fingerprint, **progress, "param_groups": groups})

    def validate(epoch: int, step: int) -> tuple[dict, float]:
        scores = selection_scores(model, rung, norm, dataset, split["val"], cfg)
        val_loss = evaluate_loss(model, seqs, val_windows, C, cfg.precision)
        if not math.isfinite(scores["val_skill"]):
            raise NonFiniteLossError(f"non-finite validation {metric} at epoch {epoch}")
        for name, value in (*scores.items(), ("val_loss", val_loss)):
            log(name, value, epoch)
        return scores, val_loss

    t_start = time.perf_counter()
    progress = _resume(workdir, fingerprint, model, optimizer)
    if progress is None:  # epoch 0: the base model is the first candidate
        scores, val_loss = validate(0, 0)
        save_best(0, 0, scores, val_loss)
        progress = {"epoch": 0, "step": 0, "best_val_skill": scores["val_skill"], "best_epoch": 0,
                    "base_val_skill": scores["val_skill"], "wall_s": time.perf_counter() - t_start,
                    "history": [{"epoch": 0, "step": 0, "train_loss": None, "lr": None, "val_metric": metric,
                                 **scores, "val_loss": val_loss, "wall_s": time.perf_counter() - t_start}]}
        save_epoch(progress)
        wall_before, t_start = progress["wall_s"], time.perf_counter()
    else:
        wall_before = float(progress["wall_s"])
    epoch, step = int(progress["epoch"]), int(progress["step"])
    best_skill, best_epoch, history = float(progress["best_val_skill"]), int(progress["best_epoch"]), progress["history"]
    base_skill = float(progress["base_val_skill"])
    finished = epoch >= cfg.epochs

    model.train()
    while not finished:
        epoch += 1
        losses, lr = [], cfg.lr
        for _ in range(steps_per_epoch):
            lr = cfg.lr_at(step, total_steps)
            rows = stream.rows(step)
            step += 1
            if cfg.arm == "teacher_forced":
                batch = gather(seqs, torch.from_numpy(rows).to(device), C)
                value = train_step(model, optimizer, batch, lr, cfg.grad_clip, cfg.precision, step)
            else:
                preds = differentiable_rollout(model, rung, episodes, rows[:, 1], H, cfg.rollout_protocol, C,
                                               cfg.precision, episode=rows[:, 0])
                loss = rollout_loss(preds, episodes, rows[:, 1], rows[:, 0])
                value = _optimize(model, optimizer, loss, lr, cfg.grad_clip, step)
            losses.append(value)
            log("train_loss", value, step)
            log("lr", lr, step)
        scores, val_loss = validate(epoch, step)
        if scores["val_skill"] > best_skill:
            best_skill, best_epoch = scores["val_skill"], epoch
            save_best(epoch, step, scores, val_loss)
        wall = wall_before + time.perf_counter() - t_start
        history.append({"epoch": epoch, "step": step, "train_loss": float(np.mean(losses)), "lr": lr,
                        "val_metric": metric, **scores, "val_loss": val_loss, "wall_s": wall})
        save_epoch({"epoch": epoch, "step": step, "best_val_skill": best_skill, "best_epoch": best_epoch,
                    "base_val_skill": base_skill, "wall_s": wall, "history": history})
        finished = epoch >= cfg.epochs
        if not finished and should_stop is not None and should_stop():
            break

    _, kept = load_checkpoint(workdir, "cpu")  # report what the kept file really holds
    return FinetuneOutcome(best_epoch=int(kept["epoch"]), best_val_skill=float(kept["val_skill"]),
                           base_val_skill=base_skill, epochs_run=epoch, steps=step,
                           wall_s=wall_before + time.perf_counter() - t_start, history=history,
                           finished=finished, steps_per_epoch=steps_per_epoch)
