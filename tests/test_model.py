"""World model (jobs.models.gpt): size, causality, capacity to fit, configuration checks."""

from __future__ import annotations

import pytest
import torch

from jobs.models.gpt import WorldModel, WorldModelConfig, param_count
from jobs.sensing.rungs import token_dim
from jobs.train import TrainConfig, make_optimizer, train_step

TINY = {"d_model": 32, "n_layer": 2, "n_head": 2}


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny(in_dim: int = 7, out_dim: int = 3, context: int = 16, seed: int = 0, **kw) -> WorldModel:
    return WorldModel(WorldModelConfig(in_dim, out_dim, context=context, **{**TINY, **kw}),
                      torch.Generator().manual_seed(seed))


def test_paper_configuration_has_about_0_8m_parameters() -> None:
    in_dim = token_dim("F", 17, 6)
    assert in_dim == 3 * 17 + 6 == 57
    model = WorldModel(WorldModelConfig(in_dim, 17, d_model=128, n_layer=4, n_head=4, context=32))
    assert abs(param_count(model) - 800_000) <= 0.05 * 800_000


def test_f_blind_and_f_have_the_same_parameter_count() -> None:
    paper = {"d_model": 128, "n_layer": 4, "n_head": 4, "context": 32}
    f = WorldModel(WorldModelConfig(token_dim("F", 17, 6), 17, **paper))
    blind = WorldModel(WorldModelConfig(token_dim("F-blind", 17, 6), 17, **paper))
    assert param_count(f) == param_count(blind)


def test_forward_shapes_and_context_limit() -> None:
    model = tiny()
    assert model(torch.randn(5, 16, 7)).shape == (5, 16, 3)
    assert model(torch.randn(5, 3, 7)).shape == (5, 3, 3)  # shorter than the context is fine
    with pytest.raises(ValueError, match="context"):
        model(torch.randn(1, 17, 7))


@pytest.mark.parametrize("attention", ["manual", "sdpa"])
def test_causal_a_later_token_never_changes_an_earlier_output(attention: str) -> None:
    model = tiny(attention=attention).eval()
    x = torch.randn(3, 16, 7)
    base = model(x)
    for t_changed in (0, 5, 15):
        x2 = x.clone()
        x2[:, t_changed] += 10.0 * torch.randn(3, 7)
        out = model(x2)
        assert torch.equal(out[:, :t_changed], base[:, :t_changed])
        assert not torch.allclose(out[:, t_changed], base[:, t_changed])


def test_manual_and_sdpa_attention_agree() -> None:
    manual, sdpa = tiny(attention="manual"), tiny(attention="sdpa")
    sdpa.load_state_dict(manual.state_dict())
    x = torch.randn(4, 16, 7)
    torch.testing.assert_close(manual(x), sdpa(x), rtol=1e-5, atol=1e-5)


def test_bf16_autocast_forward_is_close_and_returns_fp32() -> None:
    model = tiny().eval()
    x = torch.randn(4, 16, 7)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, model(x), rtol=0.05, atol=0.05)


def test_init_is_a_function_of_the_generator_and_leaves_global_rng_alone() -> None:
    state = torch.random.get_rng_state()
    a, b, c = tiny(seed=1), tiny(seed=1), tiny(seed=2)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert not torch.equal(a.embed.weight, c.embed.weight)


def test_overfits_a_tiny_batch() -> None:
    torch.manual_seed(0)
    model = tiny()
    x, y = torch.randn(4, 16, 7), torch.randn(4, 16, 3)
    mask = torch.ones(4, 16, dtype=torch.bool)
    cfg = TrainConfig(lr=3e-3, weight_decay=0.0, grad_clip=1.0, precision="fp32", batch_size=4, epochs=1, context=16)
    opt = make_optimizer(model, cfg)
    losses = [train_step(model, opt, (x, y, mask), cfg.lr, cfg.grad_clip, "fp32", i + 1) for i in range(300)]
    assert losses[-1] < losses[0] / 10


@pytest.mark.parametrize("field,value", [("d_model", 0), ("n_layer", -1), ("n_head", 3), ("context", 0),
                                         ("attention", "flash")])
def test_bad_config_names_the_field(field: str, value: object) -> None:
    kw = {"in_dim": 7, "out_dim": 3, "d_model": 32, "n_layer": 2, "n_head": 2, "context": 16, field: value}
    with pytest.raises(ValueError, match=field if field != "n_head" else "divisible"):
        WorldModelConfig(**kw)
