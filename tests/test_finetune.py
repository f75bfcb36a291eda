"""Fine-tuning appendix (jobs.finetune): rollout-aligned loss, gradient paths, matched arms, checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from jobs.device import predictor
from jobs.evaluate import evaluate
from jobs.finetune import (
    BatchStream,
    FinetuneConfig,
    finetune,
    loss_protocol,
    rollout_loss,
    selection_metric_name,
    selection_protocol,
    selection_scores,
)
from jobs.models.checkpoint import load_checkpoint
from jobs.rollout import Episodes, rollout
from jobs.sensing.dataset import Dataset, Norm, split_episodes
from jobs.sensing.schedules import TIER_PERIODS, refresh_mask
from jobs.train import NonFiniteLossError, TrainConfig, train

TINY = {"d_model": 16, "n_layer": 1, "n_head": 2}
C, H = 16, 50
FT = {"epochs": 2, "lr": 1e-3, "weight_decay": 0.01, "grad_clip": 1.0, "batch_size": 8, "rollout_batch": 4,
      "horizon": H, "context": C, "val_stride": 5, "precision": "fp32", "device": "cpu"}


pytestmark = pytest.mark.usefixtures("one_thread")


def linear_dataset(n: int = 30, steps: int = 100, seed: int = 0) -> Dataset:
    """s_{t+1} = A s_t + B a_t: channels (fast, fast, slow, slow), 2 actions, jitter50 schedules."""
    rng = np.random.default_rng(seed)
    A = np.array([[0.8, 0.1, 0.0, 0.0], [0.0, 0.9, 0.1, 0.0], [0.0, 0.05, 0.95, 0.0], [0.0, 0.0, 0.05, 0.97]],
                 np.float32)
    B = np.array([[1.0, 0.0], [0.0, 0.5], [0.3, 0.2], [0.0, 0.1]], np.float32)
    s = np.zeros((n, steps + 1, 4), np.float32)
    s[:, 0] = rng.normal(size=(n, 4))
    a = rng.uniform(-1, 1, size=(n, steps, 2)).astype(np.float32)
    for t in range(steps):
        s[:, t + 1] = s[:, t] @ A.T + a[:, t] @ B.T
    tiers = ("fast", "fast", "slow", "slow")
    periods = np.array([TIER_PERIODS[k] for k in tiers], np.int64)
    return Dataset(s, a, np.full(n, steps, np.int64), periods, tiers, refresh_mask("jitter50", periods, steps, [seed], n))


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Dataset, Path]:
    ds = linear_dataset()
    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("base")
    train(ds, "F", TINY, TrainConfig(batch_size=8, context=C, precision="fp32", lr=3e-3, weight_decay=0.01, grad_clip=1.0, device="cpu",
                                           epochs=2), 0, d)
    return ds, d


@pytest.fixture(scope="module")
def arms(base, tmp_path_factory) -> dict:
    ds, d = base
    torch.set_num_threads(1)
    out = {}
    for arm in ("aligned", "teacher_forced"):
        logs: list[tuple[str, float, int]] = []
        wd = tmp_path_factory.mktemp(arm)
        res = finetune(d, ds, FinetuneConfig(arm=arm, **FT), 3, wd, log=lambda n, v, s, logs=logs: logs.append((n, v, s)))
        out[arm] = (res, logs, wd)
    return out


def episodes_of(ds: Dataset, meta: dict) -> Episodes:
    return Episodes.build(ds.states, ds.actions, ds.refresh, ds.periods, Norm.from_json(meta["norm"]))


def np_predict(model):
    return lambda w: model(w).float()


def eval_rollout(*args) -> np.ndarray:
    """The rollout as evaluation runs it: no gradients, numpy out."""
    with torch.no_grad():
        return rollout(*args).numpy()


def grad_rollout(model, ep, t0, protocol, episode, one_pass=True) -> torch.Tensor:
    """The rollout as the aligned arm runs it: with gradients, fp32."""
    return rollout(predictor(model, "fp32"), "F", ep, t0, H, protocol, C, episode=episode, one_pass=one_pass)


@pytest.mark.parametrize("field,value", [("arm", "both"), ("epochs", 0), ("lr", 0.0), ("lr", float("nan")),
                                         ("lr_schedule", "linear"), ("weight_decay", -1.0), ("grad_clip", 0.0),
                                         ("batch_size", 0), ("rollout_batch", 0), ("steps_per_epoch", 0),
                                         ("horizon", 0), ("context", 0), ("stride", 0), ("val_stride", 0),
                                         ("rollout_protocol", "oracle"), ("precision", "fp16"), ("device", "tpu")])
def test_bad_setting_raises_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"FinetuneConfig.{field}"):
        FinetuneConfig(**{**FT, field: value})


def test_rollout_with_gradients_equals_the_evaluation_rollout(base) -> None:
    ds, d = base
    model, meta = load_checkpoint(d)
    ep = episodes_of(ds, meta)
    e = np.array([0, 3, 3, 7])
    t0 = np.array([15, 15, 33, 50])
    sub = Episodes(ep.states_n[e], ep.actions[e], ep.refresh[e], ep.stale[e], ep.ttr[e], ep.held_n[e])
    for protocol in ("sensor_faithful", "cutoff"):
        ref = eval_rollout(np_predict(model), "F", sub, t0, H, protocol, C)
        for one_pass in (True, False):
            got = grad_rollout(model, ep, t0, protocol, e, one_pass)
            np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-5, atol=1e-5)


def test_aligned_loss_is_the_sensor_faithful_rollout_loss(base, arms) -> None:
    """(a) the loss of the aligned arm's first step = the MSE of jobs.evaluate.rollout's predictions."""
    ds, d = base
    model, meta = load_checkpoint(d)  # the parameters of the first optimizer step
    ep = episodes_of(ds, meta)
    cfg = FinetuneConfig(arm="aligned", **FT)
    rows = BatchStream("aligned", ds.lengths, split_episodes(ds.n_episodes)["train"], cfg, 3).rows(0)
    assert rows.shape == (4, 2)
    sub = Episodes(*(a[rows[:, 0]] for a in (ep.states_n, ep.actions, ep.refresh, ep.stale, ep.ttr, ep.held_n)))
    preds = eval_rollout(np_predict(model), "F", sub, rows[:, 1], H, "sensor_faithful", C)
    truth = sub.states_n[np.arange(4)[:, None], rows[:, 1:2] + np.arange(1, H + 1)]
    expected = float(((preds - truth) ** 2).mean())
    _, logs, _ = arms["aligned"]
    first = [v for n, v, s in logs if n == "train_loss" and s == 1]
    assert first == pytest.approx([expected], rel=1e-5, abs=1e-6)


def test_gradient_reaches_the_first_layer_through_every_rollout_step(base) -> None:
    """(b) embed.weight gets gradient from the loss and from the k=H step alone; feedback under cutoff."""
    ds, d = base
    model, meta = load_checkpoint(d)
    ep = episodes_of(ds, meta)
    e, t0 = np.array([1, 2, 5]), np.array([15, 30, 48])
    preds = grad_rollout(model, ep, t0, "sensor_faithful", e)
    rollout_loss(preds, ep, t0, e).backward()
    assert model.embed.weight.grad is not None and model.embed.weight.grad.abs().sum() > 0
    for protocol in ("sensor_faithful", "cutoff"):
        model.zero_grad(set_to_none=True)
        preds = grad_rollout(model, ep, t0, protocol, e)
        rollout_loss(preds[:, -1:], ep, t0 + H - 1, e).backward()  # the k = H term alone
        assert model.embed.weight.grad.abs().sum() > 0

    # perturb a context token: the action at step t0 (it enters the token only, never the buffer)
    bumped = Episodes(ep.states_n, ep.actions.copy(), ep.refresh, ep.stale, ep.ttr, ep.held_n)
    bumped.actions[e, t0] += 0.5
    with torch.no_grad():
        for protocol in ("cutoff", "sensor_faithful"):
            diff = (grad_rollout(model, bumped, t0, protocol, e)
                    - grad_rollout(model, ep, t0, protocol, e)).abs().amax(dim=(0, 2))
            assert diff[:C].min() > 0  # every step whose window holds the token
            if protocol == "cutoff":  # predictions are fed back: the change reaches the last step
                assert diff[H - 1] > 1e-6
            else:  # the inputs are data: the token leaves the window after `context` steps
                assert diff[C:].max() == 0


def test_arms_are_matched(arms) -> None:
    """(c) same base, epochs, steps per epoch, lr sequence and selection metric; only the objective differs."""
    (ra, la, wa), (rt, lt, wt) = arms["aligned"], arms["teacher_forced"]
    assert ra.steps_per_epoch == rt.steps_per_epoch == int(np.ceil(24 * (100 // C) / 8))
    assert [h["step"] for h in ra.history] == [h["step"] for h in rt.history] == [0, 18, 36]
    assert ra.epochs_run == rt.epochs_run == 2 and ra.steps == rt.steps == 36
    lr_a = [v for n, v, _ in la if n == "lr"]
    lr_t = [v for n, v, _ in lt if n == "lr"]
    assert lr_a == lr_t and len(lr_a) == 36 and lr_a[0] == 1e-3 and lr_a[-1] < lr_a[0]
    assert {h["val_metric"] for h in ra.history + rt.history} == {selection_metric_name(H)}
    assert ra.base_val_skill == rt.base_val_skill == ra.history[0]["val_skill"]
    fa = json.loads((wa / "best.json").read_text())["finetune"]
    ft = json.loads((wt / "best.json").read_text())["finetune"]
    assert fa["arm"] == "aligned" and ft["arm"] == "teacher_forced"
    assert {k: v for k, v in fa.items() if k != "arm"} == {k: v for k, v in ft.items() if k != "arm"}
    # the objectives do differ: the arms end in different models
    assert ra.history[-1]["val_skill"] != rt.history[-1]["val_skill"]


def test_checkpoints_evaluate_like_act1(base, arms) -> None:
    """(d) load_checkpoint + jobs.evaluate.evaluate accept both arms' kept models."""
    ds, _ = base
    for arm, (res, _, wd) in arms.items():
        model, meta = load_checkpoint(wd)
        assert meta["rung"] == "F" and meta["epoch"] == res.best_epoch and meta["finetune"]["arm"] == arm
        split = split_episodes(ds.n_episodes, meta["train"]["split_seed"])
        rows = evaluate(np_predict(model), meta["rung"], Norm.from_json(meta["norm"]), ds, split["test"],
                        stride=10, horizon=H, context=model.cfg.context)
        assert {r["protocol"] for r in rows} == {"cutoff", "sensor_faithful"}
        val = {r["metric"]: r["value"] for r in evaluate(np_predict(model), "F", Norm.from_json(meta["norm"]), ds,
                                                          split["val"], 5, H, C, protocols=("sensor_faithful",))
               if r["tier"] == "slow" and r["horizon"] == H}
        assert val["zoh_skill"] == pytest.approx(meta["val_skill"], abs=1e-6) == pytest.approx(res.best_val_skill)
        assert res.best_val_skill == max(h["val_skill"] for h in res.history)


def test_the_base_model_is_a_candidate(base, tmp_path: Path) -> None:
    ds, d = base
    res = finetune(d, ds, FinetuneConfig(arm="teacher_forced", **{**FT, "epochs": 1, "lr": 1.0, "steps_per_epoch": 3,
                                                                  "lr_schedule": "constant"}), 0, tmp_path)
    assert res.best_epoch == 0 and res.best_val_skill == res.base_val_skill > res.history[1]["val_skill"]
    kept, _ = load_checkpoint(tmp_path)
    orig, _ = load_checkpoint(d)
    for (k, a), (_, b) in zip(kept.state_dict().items(), orig.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_resume_equals_an_uninterrupted_run(base, arms, tmp_path: Path) -> None:
    ds, d = base
    cfg = FinetuneConfig(arm="aligned", **FT)
    first = finetune(d, ds, cfg, 3, tmp_path, should_stop=lambda: True)
    assert not first.finished and first.epochs_run == 1 and first.resumed_from_epoch == 0
    done = finetune(d, ds, cfg, 3, tmp_path)
    assert done.resumed_from_epoch == 1
    ref = arms["aligned"][0]
    strip = lambda h: [{k: v for k, v in r.items() if k != "wall_s"} for r in h]  # noqa: E731
    assert strip(done.history) == strip(ref.history) and done.best_epoch == ref.best_epoch


def test_nan_fails_with_the_step(base, tmp_path: Path) -> None:
    """(e) a non-finite loss raises NonFiniteLossError in both arms."""
    ds, d = base
    bad = Dataset(ds.states.copy(), ds.actions, ds.lengths, ds.periods, ds.tiers, ds.refresh)
    bad.states[split_episodes(ds.n_episodes)["train"]] = np.nan  # validation episodes stay finite
    for arm in ("aligned", "teacher_forced"):
        with pytest.raises(NonFiniteLossError, match="non-finite training loss at step 1"):
            finetune(d, bad, FinetuneConfig(arm=arm, **FT), 0, tmp_path / arm)


def test_selection_scores_match_the_recorded_base_skill(base, arms) -> None:
    ds, d = base
    model, meta = load_checkpoint(d)
    s = selection_scores(model, "F", Norm.from_json(meta["norm"]), ds, split_episodes(ds.n_episodes)["val"],
                         FinetuneConfig(**FT))
    assert s["val_skill"] == arms["aligned"][0].base_val_skill


def test_aligned_cutoff_arm_is_the_cutoff_rollout_loss(base, tmp_path: Path) -> None:
    """The third arm: the aligned loss on the cutoff rollout, on the aligned arm's batches."""
    ds, d = base
    cfg = FinetuneConfig(arm="aligned_cutoff", **{**FT, "epochs": 1, "steps_per_epoch": 2})
    assert loss_protocol(cfg) == "cutoff" and loss_protocol(FinetuneConfig(**FT)) == "sensor_faithful"
    # selected on the protocol it trains for; the paper's arms on sensor_faithful
    assert selection_protocol(cfg) == "cutoff"
    assert {selection_protocol(FinetuneConfig(arm=a, **FT)) for a in ("aligned", "teacher_forced")} == {"sensor_faithful"}
    assert loss_protocol(FinetuneConfig(arm="teacher_forced", **FT)) is None
    train_eps = split_episodes(ds.n_episodes)["train"]
    rows = BatchStream("aligned_cutoff", ds.lengths, train_eps, cfg, 3).rows(0)
    assert np.array_equal(rows, BatchStream("aligned", ds.lengths, train_eps, cfg, 3).rows(0))
    model, meta = load_checkpoint(d)
    ep = episodes_of(ds, meta)
    sub = Episodes(*(a[rows[:, 0]] for a in (ep.states_n, ep.actions, ep.refresh, ep.stale, ep.ttr, ep.held_n)))
    preds = eval_rollout(np_predict(model), "F", sub, rows[:, 1], H, "cutoff", C)
    truth = sub.states_n[np.arange(len(rows))[:, None], rows[:, 1:2] + np.arange(1, H + 1)]
    logs: list[tuple[str, float, int]] = []
    res = finetune(d, ds, cfg, 3, tmp_path, log=lambda n, v, s: logs.append((n, v, s)))
    first = [v for n, v, s in logs if n == "train_loss" and s == 1]
    assert first == pytest.approx([float(((preds - truth) ** 2).mean())], rel=1e-5, abs=1e-6)
    assert res.steps == 2 and json.loads((tmp_path / "best.json").read_text())["finetune"]["arm"] == "aligned_cutoff"
    # selected on cutoff: its base score is the base's cutoff skill, not the sensor-faithful one
    assert json.loads((tmp_path / "best.json").read_text())["selection_metric"] == selection_metric_name(H, "cutoff")
    val = split_episodes(ds.n_episodes)["val"]
    cut = selection_scores(model, "F", Norm.from_json(meta["norm"]), ds, val, cfg)["val_skill"]
    faithful = selection_scores(model, "F", Norm.from_json(meta["norm"]), ds, val, FinetuneConfig(**FT))["val_skill"]
    assert res.base_val_skill == cut and cut != faithful


def test_cutoff_loss_backpropagates_through_the_written_predictions(base) -> None:
    """Under cutoff an earlier prediction gets gradient from the last step's loss; under sensor_faithful none."""
    ds, d = base
    model, meta = load_checkpoint(d)
    ep = episodes_of(ds, meta)
    e, t0 = np.array([1, 2]), np.array([15, 30])
    for protocol in ("cutoff", "sensor_faithful"):
        outs: list[torch.Tensor] = []
        inner = predictor(model, "fp32")

        def predict(window: torch.Tensor, outs=outs, inner=inner) -> torch.Tensor:
            out = inner(window)
            out.retain_grad()
            outs.append(out)
            return out
        preds = rollout(predict, "F", ep, t0, H, protocol, C, episode=e, one_pass=False)
        rollout_loss(preds[:, -1:], ep, t0 + H - 1, e).backward()     # the k = H term alone
        early = outs[H // 2].grad
        if protocol == "cutoff":
            assert early is not None and early[:, -1].abs().sum() > 0
        else:
            assert early is None or early.abs().sum() == 0
