"""On a CUDA GPU: bf16 training, a control episode, resume equality, the job's placement.

Marked `gpu` (deselected by default; `pytest -m gpu tests/test_gpu.py`) and skipped where CUDA is
unusable. Run once on a GPU node before launching the paper grid there.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from jobs.control import ControlConfig, control_episode
from jobs.device import job_device, resolve_precision
from jobs.envs.mujoco import periods
from jobs.models.checkpoint import load_tensors
from jobs.models.gpt import WorldModel, WorldModelConfig
from jobs.planning.cem import CEMConfig
from jobs.policy import ActorNet, Policy
from jobs.sensing.rungs import token_dim
from jobs.train import TrainConfig, train

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (torch sees none)")]

TINY = {"d_model": 32, "n_layer": 2, "n_head": 2}
ON_GPU = {"batch_size": 16, "context": 16, "lr": 3e-3, "weight_decay": 0.01, "grad_clip": 1.0, "device": "cuda"}


def dataset():
    from tests.test_train import linear_dataset
    return linear_dataset()


def history(outcome) -> list[dict]:
    return [{k: v for k, v in h.items() if k != "wall_s"} for h in outcome.history]


def test_a_gpu_job_is_placed_on_cuda_with_bf16():
    assert job_device("auto", 0.125) == "cuda" and job_device("auto", 0) == "cpu"
    assert resolve_precision("auto", "cuda") == ("bf16" if torch.cuda.is_bf16_supported(including_emulation=False)
                                                 else "fp32")


def test_two_epochs_of_bf16_training_on_cuda(tmp_path):
    out = train(dataset(), "F", TINY, TrainConfig(**ON_GPU, precision="bf16", epochs=2), 0, tmp_path)
    assert out.finished and out.epochs_run == 2 and math.isfinite(out.best_val_loss) and math.isfinite(out.test_loss)
    assert out.history[-1]["train_loss"] < out.history[0]["train_loss"] * 1.5
    _, meta = load_tensors(tmp_path / "epoch.safetensors")
    assert meta["written_on"] == {"device": "cuda", "precision": "bf16"}


def test_resume_on_the_device_equals_an_uninterrupted_run(tmp_path):
    cfg = TrainConfig(**ON_GPU, precision="fp32", epochs=3)
    ds = dataset()
    straight = train(ds, "F", TINY, cfg, 1, tmp_path / "straight")
    first = train(ds, "F", TINY, cfg, 1, tmp_path / "resumed", should_stop=lambda: True)
    assert first.epochs_run == 1
    resumed = train(ds, "F", TINY, cfg, 1, tmp_path / "resumed")
    assert resumed.resumed_from_epoch == 1 and resumed.finished
    a, b = history(straight), history(resumed)
    assert [h["epoch"] for h in a] == [h["epoch"] for h in b]
    for x, y in zip(a, b, strict=True):   # CUDA reductions may reorder: equal within fp32 rounding
        assert x["train_loss"] == pytest.approx(y["train_loss"], rel=1e-5)
        assert x["val_loss"] == pytest.approx(y["val_loss"], rel=1e-5)


def test_a_twenty_step_control_episode_on_cuda():
    env, D, A = "HalfCheetah-v4", 17, 6
    cfg = WorldModelConfig(in_dim=token_dim("F", D, A), out_dim=D, d_model=16, n_layer=1, n_head=2, context=8)
    models = [(WorldModel(cfg, torch.Generator().manual_seed(i)).to("cuda").eval(),
               {"rung": "F", "norm": {"mean": [0.0] * D, "std": [1.0] * D}, "periods": periods(env).tolist()})
              for i in range(3)]
    torch.manual_seed(0)
    policy = Policy(ActorNet(D, A, [16]).requires_grad_(False), -np.ones(A, np.float32), np.ones(A, np.float32),
                    {"env": env})
    control = ControlConfig(cem=CEMConfig(candidates=64, elites=8, iterations=2, horizon=4, beta=0.3), max_steps=20, episodes=1,
                            device="cuda")
    out = control_episode(env, "F", models, policy, "jitter50", 0, 0, control)
    assert out["length"] == 20 and np.isfinite(out["return"])
