"""Fine-tuning appendix: an Act 1 checkpoint fine-tuned in one of three matched arms.

- `teacher_forced`: the one-step loss of `jobs.train` on its training windows (more of the
  original training);
- `aligned`: the MSE of the H-step rollout's predictions (`jobs.rollout.rollout`, protocol
  `rollout_protocol`, default sensor_faithful, with gradients) against the true states, over all
  channels, k = 1..H and start points;
- `aligned_cutoff`: the same loss on the cutoff rollout, where refreshes write the model's own
  predictions into the held buffer, so gradients also flow from one step's prediction into later
  steps' inputs (under sensor_faithful the buffer holds true values and no such path exists).

All arms start from the same base (its rung, norm and data split), a fresh AdamW, and share the
epochs, the optimizer steps per epoch (`steps_per_epoch`, default one teacher-forced epoch of
windows), the learning-rate sequence and the selection metric: validation slow-tier `zoh_skill`
at k = H under the protocol the arm trains for (`selection_protocol`: cutoff for `aligned_cutoff`,
sensor_faithful for the two paper arms), scored for the base (epoch 0) and after every epoch; the best
candidate is kept, the base included (ties keep the earlier). Batches come from `BatchStream`,
indexed by the global step. The run goes through `jobs.fit.fit`: `best.safetensors`/`best.json`
load with `jobs.models.checkpoint.load_checkpoint` like an Act 1 model, with `val_skill`,
`selection_metric`, a `finetune` record and the `base`'s epoch, step and val_loss added.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from jobs import seeds
from jobs.device import predictor, resolve_device
from jobs.evaluate import evaluate
from jobs.fit import FitConfig, NonFiniteLossError, Objective, check_choice, check_int, cosine_lr, fit, make_optimizer
from jobs.models.checkpoint import load_checkpoint
from jobs.names import ARMS, PROTOCOLS
from jobs.rollout import Episodes, rollout, start_points
from jobs.sensing.dataset import Dataset, Norm, split_episodes
from jobs.train import build_sequences, epoch_windows, evaluate_loss, gather, one_step_loss, windows_per_episode

__all__ = ["ARMS", "LR_SCHEDULES", "ROLLOUT_ARMS", "SELECTION_TIER", "BatchStream", "FinetuneConfig", "FinetuneOutcome",
           "finetune", "loss_protocol", "rollout_loss", "selection_metric_name", "selection_protocol",
           "selection_scores"]

LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")
SELECTION_TIER = "slow"
SELECTION_PROTOCOL = "sensor_faithful"
ROLLOUT_ARMS: tuple[str, ...] = ("aligned", "aligned_cutoff")   # arms whose loss is the H-step rollout's


@dataclass(frozen=True, kw_only=True)
class FinetuneConfig(FitConfig):
    arm: str = "aligned"  # "aligned" / "aligned_cutoff" (loss on the H-step rollout) or "teacher_forced" (one-step)
    epochs: int  # the same for both arms
    lr: float  # peak of the cosine, or the constant rate; the same for both arms
    lr_schedule: str = "cosine"  # "cosine": lr -> 0 over all steps (as jobs.train); "constant"
    batch_size: int  # teacher-forced arm: windows per optimizer step (Act 1's batch)
    rollout_batch: int  # aligned arms: rollout start points per optimizer step (x horizon predictions)
    steps_per_epoch: int | None = None  # both arms; None = ceil(training windows / batch_size)
    horizon: int = 50  # rollout length H of the aligned loss and of the selection metric
    context: int = 32  # window length; must equal the base model's context
    stride: int = 1  # training start points every `stride` steps (aligned arms' pool)
    val_stride: int = 10  # validation start points every `val_stride` steps (selection metric)
    rollout_protocol: str = "sensor_faithful"  # protocol of the `aligned` arm's loss (the paper's: sensor_faithful)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice(self, "arm", ARMS)
        check_choice(self, "lr_schedule", LR_SCHEDULES)
        check_choice(self, "rollout_protocol", PROTOCOLS)
        for name in ("epochs", "batch_size", "rollout_batch", "horizon", "context", "stride", "val_stride"):
            check_int(self, name)
        check_int(self, "steps_per_epoch", optional=True)

    def lr_at(self, step: int, total: int) -> float:
        """Learning rate of optimizer step `step` (0-based) of `total`."""
        return self.lr if self.lr_schedule == "constant" else cosine_lr(self.lr, step, total)


@dataclass
class FinetuneOutcome:
    best_epoch: int  # 0 = the base model was kept
    best_val_skill: float  # selection metric of the kept checkpoint
    base_val_skill: float  # selection metric of the base checkpoint (epoch 0)
    epochs_run: int  # completed epochs, counting earlier (resumed) invocations
    steps: int  # optimizer steps in total
    wall_s: float  # wall time summed over all invocations
    steps_per_epoch: int
    history: list[dict] = field(default_factory=list)  # epoch 0 (base) then one row per epoch
    finished: bool = True  # False when `should_stop` ended the run early
    resumed_from_epoch: int = 0  # the resume point this call started from (0: none)
    step_s: float | None = None  # mean optimizer-step wall of this call (None: no step taken)
    steps_wall_s: float = 0.0  # wall of this call inside optimizer steps


def loss_protocol(cfg: FinetuneConfig) -> str | None:
    """The rollout protocol of the arm's loss (None: the teacher-forced one-step loss)."""
    return {"aligned": cfg.rollout_protocol, "aligned_cutoff": "cutoff"}.get(cfg.arm)


def selection_protocol(cfg: FinetuneConfig) -> str:
    """The protocol an arm's checkpoint is selected on: the one its loss rolls out under (cutoff for
    `aligned_cutoff`, which is trained for it), else the paper's sensor_faithful."""
    return "cutoff" if cfg.arm == "aligned_cutoff" else SELECTION_PROTOCOL


def selection_metric_name(horizon: int, protocol: str = SELECTION_PROTOCOL) -> str:
    return f"zoh_skill.{protocol}.{SELECTION_TIER}.k{horizon}"


def rollout_loss(preds: torch.Tensor, ep: Episodes, t0: np.ndarray, episode: np.ndarray | None = None) -> torch.Tensor:
    """Mean over start points, k = 1..H and channels of (s^_{t0+k} - s_{t0+k})^2, normalized units."""
    t0 = np.asarray(t0, dtype=np.int64).reshape(-1)
    e = np.arange(len(t0)) if episode is None else np.asarray(episode, dtype=np.int64)
    steps = t0[:, None] + np.arange(1, preds.shape[1] + 1)[None, :]
    truth = torch.from_numpy(np.ascontiguousarray(ep.states_n[e[:, None], steps])).to(preds.device)
    return ((preds - truth) ** 2).mean()


class BatchStream:
    """Rows of the global batch j: shuffled passes over the arm's pool, `size` rows per batch.

    Pool rows are (episode, start): training windows (`epoch_windows` with a random offset per
    episode) for `teacher_forced`, rollout start points (episode, t0) every `stride` steps for
    the aligned arms (the same batches for both). Pass p uses `seeds.rng(seed, FINETUNE_BATCHES,
    p)`; every pass keeps its last partial batch (as jobs.train does), so with the default
    `steps_per_epoch` a teacher-forced epoch is one pass. Deterministic in (pool, seed, j): resume draws the same batches.
    """

    def __init__(self, arm: str, lengths: np.ndarray, episodes: np.ndarray, cfg: FinetuneConfig, seed: int) -> None:
        self.arm, self.lengths, self.episodes, self.cfg, self.seed = arm, lengths, episodes, cfg, int(seed)
        self.size = cfg.rollout_batch if arm in ROLLOUT_ARMS else cfg.batch_size
        if arm in ROLLOUT_ARMS:
            e, t0 = start_points(lengths, episodes, cfg.stride, cfg.horizon, cfg.context)
            self._starts = np.stack([e, t0], axis=1).reshape(-1, 2)
            n = len(self._starts)
        else:
            n = sum(windows_per_episode(int(lengths[x]), cfg.context) for x in episodes)
        if n == 0:
            what = "rollout start point (episodes shorter than context + horizon)" if arm in ROLLOUT_ARMS else "window"
            raise ValueError(f"the training episodes contain no {what}")
        self.batches_per_pass = math.ceil(n / self.size)
        self._cache: tuple[int, np.ndarray] | None = None

    def _pass(self, p: int) -> np.ndarray:
        if self._cache is None or self._cache[0] != p:
            rng = seeds.rng(self.seed, seeds.FINETUNE_BATCHES, p)
            if self.arm in ROLLOUT_ARMS:
                pool = self._starts[rng.permutation(len(self._starts))]
            else:
                pool = epoch_windows(self.lengths, self.episodes, self.cfg.context, rng)
            self._cache = (p, pool)
        return self._cache[1]

    def rows(self, j: int) -> np.ndarray:
        p, i = divmod(int(j), self.batches_per_pass)
        return self._pass(p)[i * self.size:(i + 1) * self.size]


def selection_scores(model: nn.Module, rung: str, norm: Norm, ds: Dataset, episodes: np.ndarray,
                     cfg: FinetuneConfig) -> dict:
    """Slow-tier zoh_skill and transition_mse at k = horizon under the arm's `selection_protocol`
    (jobs.evaluate.evaluate)."""
    was_training = model.training
    model.eval()
    rows = evaluate(predictor(model, cfg.precision), rung, norm, ds, episodes, cfg.val_stride, cfg.horizon,
                    cfg.context, protocols=(selection_protocol(cfg),))
    model.train(was_training)
    pick = {r["metric"]: r["value"] for r in rows if r["tier"] == SELECTION_TIER and r["horizon"] == cfg.horizon}
    return {"val_skill": pick["zoh_skill"], "val_transition_mse": pick["transition_mse"]}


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
    device = torch.device(resolve_device(cfg.device))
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
    n_train_windows = sum(windows_per_episode(int(seqs.lengths[x]), C) for x in split["train"])
    if n_train_windows == 0:
        raise ValueError("the training episodes contain no transitions")
    steps_per_epoch = cfg.steps_per_epoch or math.ceil(n_train_windows / cfg.batch_size)
    total_steps = cfg.epochs * steps_per_epoch
    stream = BatchStream(cfg.arm, dataset.lengths, split["train"], cfg, seed)

    optimizer = make_optimizer(model, cfg)
    metric = selection_metric_name(H, selection_protocol(cfg))
    record = {**{k: v for k, v in asdict(cfg).items() if k != "device"}, "betas": list(cfg.betas),
              "seed": int(seed), "base_sha256": hashlib.sha256(base_file.read_bytes()).hexdigest(),
              "base_epoch": base_meta.get("epoch"), "steps_per_epoch": steps_per_epoch, "total_steps": total_steps,
              "selection_metric": metric}
    fingerprint = {"finetune": record, "rung": rung,
                   "data": [dataset.n_episodes, dataset.n_steps, dataset.n_channels, dataset.n_actions,
                            int(dataset.lengths.sum())]}
    best_meta = {**base_meta, "selection_metric": metric, "finetune": record,
                 "base": {k: base_meta.get(k) for k in ("epoch", "step", "val_loss")}}

    if cfg.arm in ROLLOUT_ARMS:
        protocol = loss_protocol(cfg)
        episodes = Episodes.build(dataset.states, dataset.actions, dataset.refresh, dataset.periods, norm)
        predict = predictor(model, cfg.precision)

        def loss(rows: np.ndarray) -> torch.Tensor:
            preds = rollout(predict, rung, episodes, rows[:, 1], H, protocol, C, episode=rows[:, 0],
                            device=device, one_pass=True)
            return rollout_loss(preds, episodes, rows[:, 1], rows[:, 0])
    else:
        def loss(rows: np.ndarray) -> torch.Tensor:
            return one_step_loss(model, gather(seqs, torch.from_numpy(rows).to(device), C), cfg.precision)

    def validate(epoch: int) -> dict:
        scores = selection_scores(model, rung, norm, dataset, split["val"], cfg)
        val_loss = evaluate_loss(model, seqs, val_windows, C, cfg.precision)
        if not math.isfinite(scores["val_skill"]):
            raise NonFiniteLossError(f"non-finite validation {metric} at epoch {epoch}")
        for name, value in (*scores.items(), ("val_loss", val_loss)):
            log(name, value, epoch)
        return {**scores, "val_loss": val_loss}

    objective = Objective(batches=lambda epoch, step: (stream.rows(step + i) for i in range(steps_per_epoch)),
                          loss=loss, lr_at=lambda step: cfg.lr_at(step, total_steps), validate=validate,
                          select="val_skill", maximize=True, score_start=True, lr_each_step=True,
                          row_tags={"val_metric": metric})
    run = fit(model, optimizer, cfg, objective, cfg.epochs, total_steps, workdir, fingerprint, best_meta,
              log=log, should_stop=should_stop)
    _, kept = load_checkpoint(workdir, "cpu")  # report what the kept file really holds
    return FinetuneOutcome(best_epoch=int(kept["epoch"]), best_val_skill=float(kept["val_skill"]),
                           base_val_skill=float(run.history[0]["val_skill"]), epochs_run=run.epochs_run,
                           steps=run.steps, wall_s=run.wall_s, steps_per_epoch=steps_per_epoch, history=run.history,
                           finished=run.finished, resumed_from_epoch=run.resumed_from_epoch, step_s=run.step_s,
                           steps_wall_s=run.steps_wall_s)
