"""Training (jobs.train): windows, inputs/targets, selection, logging, determinism, resume, NaN."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from jobs.models.gpt import WorldModel
from jobs.sensing.dataset import Dataset, Norm, split_episodes
from jobs.sensing.schedules import TIER_PERIODS, refresh_mask
from jobs.train import (
    NonFiniteLossError,
    TrainConfig,
    build_sequences,
    epoch_windows,
    evaluate_loss,
    load_checkpoint,
    resolve_model_config,
    train,
    windows_per_episode,
)

TINY = {"d_model": 16, "n_layer": 1, "n_head": 2}
FAST = {"batch_size": 8, "context": 16, "precision": "fp32", "lr": 3e-3, "weight_decay": 0.01, "grad_clip": 1.0,
        "device": "cpu"}


pytestmark = pytest.mark.usefixtures("one_thread")


def linear_dataset(n: int = 30, steps: int = 40, seed: int = 0, lengths: np.ndarray | None = None) -> Dataset:
    """s_{t+1} = A s_t + B a_t with 3 channels (fast, slow, slow) and 2 actions, periodic schedules."""
    rng = np.random.default_rng(seed)
    A = np.array([[0.9, 0.1, 0.0], [0.0, 0.95, 0.05], [0.0, 0.0, 0.98]], np.float32)
    B = np.array([[1.0, 0.0], [0.0, 0.5], [0.3, 0.2]], np.float32)
    s = np.zeros((n, steps + 1, 3), np.float32)
    s[:, 0] = rng.normal(size=(n, 3))
    a = rng.uniform(-1, 1, size=(n, steps, 2)).astype(np.float32)
    for t in range(steps):
        s[:, t + 1] = s[:, t] @ A.T + a[:, t] @ B.T
    lengths = np.full(n, steps, np.int64) if lengths is None else lengths.astype(np.int64)
    for e, L in enumerate(lengths):  # padding repeats the last valid state
        s[e, L + 1:] = s[e, L]
    tiers = ("fast", "slow", "slow")
    periods = np.array([TIER_PERIODS[k] for k in tiers], np.int64)
    return Dataset(s, a, lengths, periods, tiers, refresh_mask("periodic", periods, steps, [seed], n))


def cfg(**kw) -> TrainConfig:
    return TrainConfig(**{**FAST, "epochs": 3, **kw})


def metrics(outcome) -> dict:
    """Outcome without wall-clock fields (the only ones allowed to differ between runs)."""
    hist = [{k: v for k, v in h.items() if k != "wall_s"} for h in outcome.history]
    return {"best_val_loss": outcome.best_val_loss, "best_epoch": outcome.best_epoch, "test": outcome.test_loss,
            "epochs": outcome.epochs_run, "steps": outcome.steps, "history": hist}


@pytest.mark.parametrize("field,value", [("epochs", 0), ("batch_size", -1), ("lr", 0.0), ("lr", float("inf")),
                                         ("grad_clip", 0.0), ("context", 0), ("max_steps", 0),
                                         ("weight_decay", -1.0), ("precision", "fp16"), ("device", "tpu")])
def test_bad_budget_or_setting_raises_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"TrainConfig.{field}"):
        cfg(**{field: value})


def test_training_windows_are_non_overlapping_with_a_random_offset() -> None:
    lengths = np.array([100, 100, 20, 0, 64])
    rng = np.random.default_rng([0, 1])
    w = epoch_windows(lengths, np.arange(5), 32, rng)
    assert len(w) == sum(windows_per_episode(int(L), 32) for L in lengths) == 3 + 3 + 1 + 0 + 2
    for e in (0, 1):
        starts = np.sort(w[w[:, 0] == e, 1])
        assert np.all(np.diff(starts) == 32) and 0 <= starts[0] <= 100 % 32 and starts[-1] + 32 <= 100
    assert w[w[:, 0] == 2, 1].tolist() == [0]  # shorter than the context: one padded window
    assert sorted(w[w[:, 0] == 4, 1].tolist()) == [0, 32]
    # the paper-scale example of the brief: 1600 training episodes of 100 steps -> 38 steps/epoch
    assert int(np.ceil(1600 * windows_per_episode(100, 32) / 128)) == 38


def test_scoring_windows_cover_every_transition_once() -> None:
    lengths = np.array([100, 20, 64, 33])
    w = epoch_windows(lengths, np.arange(4), 32, None)
    covered = np.zeros((4, 100 + 32), int)
    for e, start in w:
        covered[e, start:start + 32] += 1
    for e, L in enumerate(lengths):
        assert np.all(covered[e, :L] == 1)


def test_inputs_are_the_rung_tokens_and_targets_the_true_next_state() -> None:
    ds = linear_dataset(lengths=np.r_[np.full(29, 40), [10]])
    norm = Norm.fit(ds, split_episodes(ds.n_episodes)["train"])
    seqs = build_sequences(ds, "F", norm, 16, torch.device("cpu"))
    held, stale, ttr = ds.features()
    np.testing.assert_allclose(seqs.y[:, :40].numpy()[:29], norm.apply(ds.states[:29, 1:]), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(seqs.x[0, :40, :3].numpy(), norm.apply(held[0, :40]), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(seqs.x[0, :40, 3:6].numpy(), stale[0, :40])
    np.testing.assert_array_equal(seqs.x[0, :40, 6:9].numpy(), ttr[0, :40])
    np.testing.assert_array_equal(seqs.x[0, :40, 9:].numpy(), ds.actions[0])
    assert seqs.mask[29].sum() == 10 and not seqs.x[29, 10:].any()  # short episode: zero-padded, masked
    blind = build_sequences(ds, "F-blind", norm, 16, torch.device("cpu"))
    assert not blind.x[..., 6:9].any()


def test_training_reduces_validation_loss_and_writes_checkpoints(tmp_path: Path) -> None:
    ds = linear_dataset()
    logged: list[tuple[str, float, int]] = []
    out = train(ds, "F", TINY, cfg(epochs=6), 0, tmp_path, log=lambda n, v, s: logged.append((n, v, s)))
    # the untrained model with the same initialisation
    mcfg = resolve_model_config(TINY, "F", ds, 16)
    split = split_episodes(ds.n_episodes)
    seqs = build_sequences(ds, "F", Norm.fit(ds, split["train"]), 16, torch.device("cpu"))
    untrained = WorldModel(mcfg, torch.Generator().manual_seed(0))
    before = evaluate_loss(untrained, seqs, epoch_windows(seqs.lengths, split["val"], 16, None), 16, "fp32")
    assert out.best_val_loss < 0.5 * before
    assert out.finished and out.epochs_run == 6 and out.steps == 6 * 6  # 24 episodes x 2 windows / batch 8
    assert out.best_val_loss == min(h["val_loss"] for h in out.history)
    assert np.isfinite(out.test_loss)
    assert {p.name for p in tmp_path.iterdir()} >= {"best.safetensors", "best.json", "epoch.safetensors",
                                                    "epoch.json"}
    assert [s for n, _, s in logged if n == "train_loss"] == list(range(1, 37))
    assert [s for n, _, s in logged if n == "val_loss"] == list(range(1, 7))
    assert [n for n, _, _ in logged].count("lr") == 6
    model, meta = load_checkpoint(tmp_path)
    assert json.loads((tmp_path / "best.json").read_text()) == meta
    assert meta["rung"] == "F" and meta["epoch"] == out.best_epoch and meta["val_loss"] == out.best_val_loss
    assert meta["tiers"] == ["fast", "slow", "slow"] and meta["periods"] == [1, 10, 10]
    assert len(meta["norm"]["mean"]) == 3 and meta["model"]["in_dim"] == 3 * 3 + 2
    assert evaluate_loss(model, seqs, epoch_windows(seqs.lengths, split["test"], 16, None), 16, "fp32") \
        == out.test_loss


def test_same_seed_same_numbers_other_seed_other_numbers(tmp_path: Path) -> None:
    ds = linear_dataset()
    a = train(ds, "A-ZOH", TINY, cfg(epochs=2), 3, tmp_path / "a")
    b = train(ds, "A-ZOH", TINY, cfg(epochs=2), 3, tmp_path / "b")
    c = train(ds, "A-ZOH", TINY, cfg(epochs=2), 4, tmp_path / "c")
    assert metrics(a) == metrics(b)
    assert metrics(a)["history"] != metrics(c)["history"]


def test_resumed_run_is_bit_identical_to_an_uninterrupted_one(tmp_path: Path) -> None:
    ds = linear_dataset(lengths=np.r_[np.full(25, 40), np.arange(5, 30, 5)])
    straight = train(ds, "F", TINY, cfg(epochs=3), 1, tmp_path / "straight")
    first = train(ds, "F", TINY, cfg(epochs=3), 1, tmp_path / "resumed", should_stop=lambda: True)
    assert not first.finished and first.epochs_run == 1 and first.resumed_from_epoch == 0
    assert json.loads((tmp_path / "resumed" / "epoch.json").read_text())["epoch"] == 1
    resumed = train(ds, "F", TINY, cfg(epochs=3), 1, tmp_path / "resumed")
    assert resumed.finished and metrics(resumed) == metrics(straight) and resumed.resumed_from_epoch == 1
    for name in ("best.safetensors", "epoch.safetensors"):
        x, y = load_file(tmp_path / "straight" / name), load_file(tmp_path / "resumed" / name)
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)
    again = train(ds, "F", TINY, cfg(epochs=3), 1, tmp_path / "resumed")  # finished: nothing to redo
    assert metrics(again) == metrics(straight) and again.resumed_from_epoch == 3


def test_a_workdir_of_another_run_is_refused(tmp_path: Path) -> None:
    ds = linear_dataset()
    train(ds, "F", TINY, cfg(epochs=1), 0, tmp_path)
    with pytest.raises(ValueError, match="different run.*seed"):
        train(ds, "F", TINY, cfg(epochs=1), 1, tmp_path)


def test_max_steps_caps_the_run(tmp_path: Path) -> None:
    out = train(linear_dataset(), "F-blind", TINY, cfg(epochs=5, max_steps=8), 0, tmp_path)
    assert out.steps == 8 and out.epochs_run == 2 and out.finished  # 6 steps per epoch


def test_bf16_training_runs_and_learns(tmp_path: Path) -> None:
    out = train(linear_dataset(), "F", TINY, cfg(epochs=4, precision="bf16"), 0, tmp_path)
    assert out.history[-1]["val_loss"] < out.history[0]["val_loss"]


def test_nan_in_the_data_fails_with_the_step(tmp_path: Path) -> None:
    ds = linear_dataset()
    ds.states[split_episodes(ds.n_episodes)["train"][0], 5, 1] = np.nan
    with pytest.raises(NonFiniteLossError, match="non-finite training loss at step 1"):
        train(ds, "F", TINY, cfg(), 0, tmp_path)


def test_diverging_training_fails_with_the_step(tmp_path: Path) -> None:
    with pytest.raises(NonFiniteLossError, match=r"non-finite training loss at step \d+"):
        train(linear_dataset(), "F", TINY, cfg(lr=1e30, epochs=20), 0, tmp_path)


def test_model_fields_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown model field"):
        train(linear_dataset(), "F", {"d_modle": 16}, cfg(), 0, tmp_path)
    with pytest.raises(ValueError, match="in_dim"):
        train(linear_dataset(), "F", {**TINY, "in_dim": 5}, cfg(), 0, tmp_path)
    with pytest.raises(ValueError, match="unknown rung"):
        train(linear_dataset(), "G", TINY, cfg(), 0, tmp_path)
