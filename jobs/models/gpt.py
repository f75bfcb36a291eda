"""nanoGPT-style causal world model.

One linear projection of each step's token into d_model, a learned positional embedding,
pre-LayerNorm blocks (causal self-attention + GELU MLP), a final LayerNorm and a linear head to
the next state of every channel. No dropout: the paper reports none, and a dropout-free forward
pass keeps training a pure function of (seed, data), which the resume test relies on.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

ATTENTION_KINDS: tuple[str, ...] = ("manual", "sdpa")


@dataclass(frozen=True)
class WorldModelConfig:
    in_dim: int  # token width: rungs.token_dim(rung, D, A), e.g. 3*17+6 = 57 for F on HalfCheetah
    out_dim: int  # number of state channels D: the head predicts the true s_{t+1} of every channel
    d_model: int  # embedding width (the paper's 128 with 4 layers is the ~0.8M-parameter model)
    n_layer: int  # transformer blocks
    n_head: int  # attention heads
    context: int  # steps; size of the positional table and causal mask
    mlp_ratio: int = 4  # GPT-2's 4x hidden width in the MLP
    # "manual": explicit masked softmax; under CPU bf16 autocast it is much faster than the stock
    # SDPA backward at T=32. "sdpa": F.scaled_dot_product_attention (flash kernels on CUDA).
    attention: str = "manual"

    def __post_init__(self) -> None:
        for name in ("in_dim", "out_dim", "d_model", "n_layer", "n_head", "context", "mlp_ratio"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"WorldModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.n_head:
            raise ValueError(f"WorldModelConfig.d_model ({self.d_model}) must be divisible by n_head ({self.n_head})")
        if self.attention not in ATTENTION_KINDS:
            raise ValueError(f"WorldModelConfig.attention must be one of {ATTENTION_KINDS}, got {self.attention!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention where step t only attends to steps <= t."""

    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.n_head = cfg.n_head
        self.attention = cfg.attention
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)  # q, k, v for all heads in one matmul
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        # True above the diagonal: the future a step must not see
        hidden = ~torch.tril(torch.ones(cfg.context, cfg.context, dtype=torch.bool))
        self.register_buffer("hidden", hidden.view(1, 1, cfg.context, cfg.context), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        hs = C // self.n_head
        # q, k, v of every head laid out (3, B, nh, T, hs) by one copy (the matmuls then need none)
        q, k, v = self.qkv(x).view(B, T, 3, self.n_head, hs).permute(2, 0, 3, 1, 4).contiguous().unbind(0)
        if self.attention == "sdpa":
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True)  # (B, nh, T, hs)
        else:
            att = q @ k.transpose(-2, -1)  # (B, nh, T, T)
            # in place (the same arithmetic as out-of-place; autograd keeps only the scale and the mask)
            att.mul_(1.0 / math.sqrt(hs)).masked_fill_(self.hidden[:, :, :T, :T], float("-inf"))
            att = F.softmax(att, dim=-1)
            y = att @ v  # (B, nh, T, hs)
        y = y.transpose(1, 2).reshape(B, T, C)  # (B, T, C) heads side by side
        return self.proj(y)  # (B, T, C)


class MLP(nn.Module):
    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.fc = nn.Linear(cfg.d_model, cfg.mlp_ratio * cfg.d_model)
        self.proj = nn.Linear(cfg.mlp_ratio * cfg.d_model, cfg.d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(F.gelu(self.fc(x)))  # (B, T, C) via (B, T, 4C)


class Block(nn.Module):
    """Pre-LayerNorm transformer block: x + attn(ln(x)), then x + mlp(ln(x))."""

    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.d_model)
        self.mlp = MLP(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))  # (B, T, C)
        return x + self.mlp(self.ln_2(x))  # (B, T, C)


class WorldModel(nn.Module):
    """Causal transformer mapping tokens (B, T, in_dim) to next-state predictions (B, T, out_dim)."""

    def __init__(self, cfg: WorldModelConfig, generator: torch.Generator | None = None) -> None:
        """Build the model; weights are drawn from `generator` (GPT-2 init) when one is given.

        With a generator the global torch RNG is left untouched, so initialisation is a function
        of the generator's seed alone.
        """
        super().__init__()
        self.cfg = cfg
        with torch.random.fork_rng(devices=[], enabled=generator is not None):
            self.embed = nn.Linear(cfg.in_dim, cfg.d_model)  # token -> d_model
            self.pos = nn.Embedding(cfg.context, cfg.d_model)  # learned positional embedding
            self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
            self.ln_f = nn.LayerNorm(cfg.d_model)
            self.head = nn.Linear(cfg.d_model, cfg.out_dim)
        self.init_weights(generator)

    @torch.no_grad()
    def init_weights(self, generator: torch.Generator | None = None) -> None:
        """GPT-2 init: N(0, 0.02) weights, zero biases, residual projections scaled by 1/sqrt(2L)."""
        residual_std = 0.02 / math.sqrt(2 * self.cfg.n_layer)
        for name, module in self.named_modules():
            if isinstance(module, nn.Linear):
                std = residual_std if name.endswith(".proj") else 0.02
                module.weight.normal_(0.0, std, generator=generator)
                module.bias.zero_()
            elif isinstance(module, nn.Embedding):
                module.weight.normal_(0.0, 0.02, generator=generator)
            elif isinstance(module, nn.LayerNorm):
                module.weight.fill_(1.0)
                module.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, _ = x.shape
        if T > self.cfg.context:
            raise ValueError(f"sequence length {T} exceeds the model context {self.cfg.context}")
        pos = torch.arange(T, device=x.device)
        h = self.embed(x) + self.pos(pos)  # (B, T, C)
        for block in self.blocks:
            h = block(h)  # (B, T, C)
        h = self.ln_f(h)  # (B, T, C)
        # The head runs in fp32 even under bf16 autocast: its outputs are the state predictions a
        # rollout feeds back, and bf16 would round them to ~3 significant digits. Costs ~nothing.
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self.head(h.float())  # (B, T, out_dim)


def param_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
