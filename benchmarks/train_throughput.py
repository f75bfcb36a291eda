"""Optimizer steps/s of the world-model training step against a plain PyTorch baseline.

Measures, side by side in one run (rounds interleaved, so background load hits all alike):
- the project's step (`jobs.train.train_step`, the function `train` calls) in bf16 and fp32, and
  in bf16 with `attention="sdpa"` (why the default is the explicit masked softmax);
- a plain fp32 loop: `nn.TransformerEncoder` (norm_first, batch_first, causal mask, GELU,
  dropout 0) with the same d_model/layers/heads/ff, input projection, positional embedding, head,
  AdamW and grad clipping;
- the machine's fp32 and bf16 matmul rates (square matmuls) as a ceiling;
- the CPU model and flags, what `precision: auto` picks here, and a torch.profiler top 10 of the
  project step at that precision, with its self time split into matmuls (`mm`, `addmm`, `bmm`,
  `baddbmm`) and everything else: the matmuls' share of the measured step bounds what any
  fusion of the rest could gain (at most the plain loop / the matmul part);
- with `--compile`, the project step at that precision with its loss under `torch.compile`
  (inductor: the elementwise work between matmuls fused into generated kernels), timed and split
  the same way; it compiles first (tens of seconds), and jobs do not use it; `--max-autotune`
  compiles it with inductor's max-autotune instead, its matmuls then chosen between ATen and
  inductor's own C++ GEMM templates (AMX micro-kernels, elementwise work fused into the GEMM).

Usage: python benchmarks/train_throughput.py [--device cpu] [--steps 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jobs import hardware  # noqa: E402
from jobs.device import resolve_precision  # noqa: E402
from jobs.fit import optimizer_step  # noqa: E402
from jobs.models.gpt import WorldModel, WorldModelConfig, param_count  # noqa: E402
from jobs.train import TrainConfig, make_optimizer, one_step_loss, train_step  # noqa: E402
from orchestrator.config import load_profile  # noqa: E402

PAPER = load_profile("paper")   # the paper's model and optimizer (configs/paper.yaml)
MATMULS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")   # the ops that run the step's matmuls
GOAL = {"bf16": 4.0, "fp32": 2.0}   # issue 15's goal over the plain loop: with bf16 hardware, and without


class PlainModel(nn.Module):
    """The same architecture written with stock `nn.TransformerEncoder`."""

    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.embed = nn.Linear(cfg.in_dim, cfg.d_model)
        self.pos = nn.Embedding(cfg.context, cfg.d_model)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_head, dim_feedforward=cfg.mlp_ratio * cfg.d_model,
                                           dropout=0.0, activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layer, norm=nn.LayerNorm(cfg.d_model),
                                             enable_nested_tensor=False)
        self.head = nn.Linear(cfg.d_model, cfg.out_dim)
        self.register_buffer("mask", nn.Transformer.generate_square_subsequent_mask(cfg.context), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        T = x.shape[1]
        h = self.embed(x) + self.pos(torch.arange(T, device=x.device))  # (B, T, C)
        h = self.encoder(h, mask=self.mask[:T, :T], is_causal=True)  # (B, T, C)
        return self.head(h)  # (B, T, out_dim)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def project_step(cfg: WorldModelConfig, batch: tuple, precision: str, device: torch.device,
                 attention: str = "manual", compile_loss: bool = False) -> Callable[[], None]:
    model = WorldModel(replace(cfg, attention=attention), torch.Generator().manual_seed(0)).to(device)
    train = PAPER.train
    tcfg = TrainConfig(lr=train.lr, weight_decay=train.weight_decay, grad_clip=train.grad_clip,
                       batch_size=train.batch_size, epochs=train.epochs, context=PAPER.model.context, precision=precision)
    opt = make_optimizer(model, tcfg)
    if not compile_loss:
        return lambda: train_step(model, opt, batch, tcfg.lr, tcfg.grad_clip, precision, 1)
    loss = torch.compile(lambda b: one_step_loss(model, b, precision), dynamic=False)   # forward and backward
    return lambda: optimizer_step(model, opt, loss(batch), tcfg.lr, tcfg.grad_clip, 1)


def profile_split(step: Callable[[], None], device: torch.device, steps: int = 5) -> tuple[object, float]:
    """torch.profiler over `steps` calls of `step`: (its key averages, the matmuls' share of the self time)."""
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])) as prof:
        for _ in range(steps):
            step()
        sync(device)
    events = prof.key_averages()
    if device.type == "cuda":   # a CPU op's device time already holds its kernels', which count again: not split
        return events, float("nan")
    total = sum(e.self_cpu_time_total for e in events)
    return events, sum(e.self_cpu_time_total for e in events if e.key in MATMULS) / max(total, 1e-9)


def split_line(name: str, step_s: float, share: float, plain_s: float, goal: float) -> str:
    """The measured step split by the profiled matmul share, and what that leaves for the rest."""
    if not share > 0:   # NaN (CUDA) or no matmul op seen
        return f"{name}: no matmul/rest split (measured on CPU only)"
    mm, rest = share * step_s, (1 - share) * step_s
    budget = plain_s / goal - mm
    return (f"{name}: matmuls {mm * 1e3:.1f} ms ({share:.0%}) + the rest {rest * 1e3:.1f} ms; with the rest free it "
            f"would be at most {plain_s / mm:.2f}x the plain loop; {goal:g}x needs the rest <= {budget * 1e3:.1f} ms"
            + ("" if budget > 0 else " (impossible: the matmuls alone exceed it)"))


def plain_step(cfg: WorldModelConfig, batch: tuple, device: torch.device) -> Callable[[], None]:
    model = PlainModel(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=1e-2)
    x, y, mask = batch
    m = mask.float()

    def step() -> None:
        pred = model(x)
        loss = (((pred - y) ** 2).mean(-1) * m).sum() / m.sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        float(loss.detach())

    return step


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--steps", type=int, default=20, help="timed optimizer steps per variant per round")
    p.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (median reported)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--context", type=int, default=32)
    p.add_argument("--in-dim", type=int, default=57, help="token width (57 = F rung, 17 channels, 6 actions)")
    p.add_argument("--out-dim", type=int, default=17)
    p.add_argument("--no-profile", dest="profile", action="store_false", help="skip the torch.profiler top 10")
    p.add_argument("--compile", action="store_true",
                   help="also time the step at the auto precision with its loss under torch.compile (compiles first)")
    p.add_argument("--max-autotune", action="store_true",
                   help="with --compile: inductor's max-autotune, matmuls from ATen or its C++ GEMM templates")
    args = p.parse_args(argv)
    if args.max_autotune and not args.compile:
        p.error("--max-autotune needs --compile")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = WorldModelConfig(args.in_dim, args.out_dim, **{**PAPER.model.model_dump(), "context": args.context})
    g = torch.Generator().manual_seed(0)
    batch = (torch.randn(args.batch, args.context, args.in_dim, generator=g).to(device),
             torch.randn(args.batch, args.context, args.out_dim, generator=g).to(device),
             torch.ones(args.batch, args.context, dtype=torch.bool).to(device))
    auto = resolve_precision("auto", device)
    variants = {"project bf16": project_step(cfg, batch, "bf16", device),
                "project fp32": project_step(cfg, batch, "fp32", device),
                "project bf16, attention=sdpa": project_step(cfg, batch, "bf16", device, "sdpa"),
                "plain fp32 (nn.TransformerEncoder)": plain_step(cfg, batch, device)}
    compiled = f"project {auto}, torch.compile" + (" (max-autotune)" if args.max_autotune else "")
    if args.max_autotune:
        import torch._inductor.config as inductor_config
        inductor_config.max_autotune = True
        inductor_config.max_autotune_gemm_backends = "CPP,ATEN"
    if args.compile:
        variants[compiled] = project_step(cfg, batch, auto, device, compile_loss=True)
    print(f"cpu: {hardware.cpu_summary()}")
    print(f"precision auto -> {auto}" + ("" if device.type == "cuda" else f" ({hardware.cpu_bf16_decision()['by']})"))
    print(f"device={device} threads={torch.get_num_threads()} batch={args.batch}x{args.context} "
          f"d_model={cfg.d_model} layers={cfg.n_layer} heads={cfg.n_head} "
          f"params={param_count(WorldModel(cfg, torch.Generator()))}")
    for name, fn in variants.items():  # warm-up: allocator, oneDNN kernels, autocast caches (and compilation)
        t = time.perf_counter()
        for _ in range(3):
            fn()
        if name == compiled:
            print(f"{compiled}: compiled and warmed up in {time.perf_counter() - t:.1f} s")
    sync(device)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.rounds):
        for name, fn in variants.items():
            t = time.perf_counter()
            for _ in range(args.steps):
                fn()
            sync(device)
            times[name].append((time.perf_counter() - t) / args.steps)
    med = {k: statistics.median(v) for k, v in times.items()}
    for name, v in med.items():
        print(f"{name:36s} {1 / v:7.2f} steps/s  {v * 1e3:7.1f} ms/step  (best round {min(times[name]) * 1e3:.1f} ms)")
    plain = med["plain fp32 (nn.TransformerEncoder)"]
    print(f"ratio project bf16 / plain fp32: {plain / med['project bf16']:.2f}x")
    print(f"ratio project fp32 / plain fp32: {plain / med['project fp32']:.2f}x")
    print(f"ratio project at auto ({auto}) / plain fp32: {plain / med[f'project {auto}']:.2f}x  "
          f"(optimizer steps/s: {1 / med[f'project {auto}']:.2f} vs {1 / plain:.2f})")
    if args.compile:
        print(f"ratio {compiled} / plain fp32: {plain / med[compiled]:.2f}x")
    ceiling = {}
    for dtype in (torch.float32, torch.bfloat16):
        ceiling[dtype] = hardware.matmul_ceiling(dtype, device)
        print(f"matmul 2048^2 {str(dtype).removeprefix('torch.'):9s} {ceiling[dtype]:8.0f} GFLOP/s")
    # what no step at this precision can beat: its matmul work at the ceiling rate
    rate = ceiling[torch.bfloat16 if auto == "bf16" else torch.float32]
    # 6 x params x tokens (forward, and backward twice that) plus attention's two batched products per layer
    tokens = args.batch * args.context
    flops = 6 * param_count(WorldModel(cfg, torch.Generator())) * tokens \
        + 3 * cfg.n_layer * 4 * tokens * args.context * cfg.d_model
    floor_ms = flops / rate / 1e6
    print(f"matmul floor of one step at auto ({auto}, {rate:.0f} GFLOP/s): {floor_ms:.1f} ms -> at most "
          f"{plain * 1e3 / floor_ms:.2f}x the plain loop; the project step is {med[f'project {auto}'] * 1e3 / floor_ms:.2f}x "
          f"its floor")
    if args.profile:
        events, share = profile_split(variants[f"project {auto}"], device)
        print(f"torch.profiler, project step at {auto}, 5 steps, top 10 by self time:")
        print(events.table(sort_by="self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total",
                           row_limit=10, max_name_column_width=40))
        goal = GOAL[auto]
        print(split_line(f"project {auto}", med[f"project {auto}"], share, plain, goal))
        if args.compile:
            print(split_line(compiled, med[compiled], profile_split(variants[compiled], device)[1], plain, goal))
    print(f"model matmul work ~{flops / 1e9:.1f} GFLOP/step (6 x params x tokens, attention included): "
          f"project {auto} sustains {flops / med[f'project {auto}'] / 1e9:.0f} GFLOP/s")


if __name__ == "__main__":
    main()
