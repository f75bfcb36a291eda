"""Issue 15's second route, measured: M same-shape world models trained as one stacked model.

Side by side in one run (rounds interleaved): M separate project training steps (`jobs.train`'s
loss and `jobs.fit.optimizer_step`: fused AdamW, global-norm clip) against ONE step of the M
models stacked with `torch.func` (`stack_module_state` + `vmap(grad_and_value(...))`: every
matmul becomes a batched matmul over the members; per-member gradient-norm clip; one fused AdamW
over the stacked parameters). Paper model (d_model 128, 4 layers, 4 heads, context 32), batch
128 x 32, random data. Prints ms per model-step of each and their ratio (> 1: stacking pays).

Usage: python benchmarks/stacked_train.py [--threads 1] [--members 3] [--precision bf16]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.func import functional_call, grad_and_value, stack_module_state, vmap

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jobs import hardware  # noqa: E402
from jobs.device import autocast, resolve_precision  # noqa: E402
from jobs.fit import FitConfig, make_optimizer, optimizer_step  # noqa: E402
from jobs.models.gpt import WorldModel, WorldModelConfig  # noqa: E402
from jobs.train import masked_sse, one_step_loss  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--members", type=int, default=3, help="models in the stack (a cell's seeds: 3)")
    p.add_argument("--precision", default="auto", help="fp32, bf16 or auto (what jobs pick here)")
    p.add_argument("--steps", type=int, default=4, help="timed steps per variant per round")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (median reported)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    M, prec = args.members, resolve_precision(args.precision, torch.device("cpu"))
    cfg = WorldModelConfig(in_dim=57, out_dim=17, d_model=128, n_layer=4, n_head=4, context=32)
    B, T, lr, clip = 128, 32, 3e-4, 1.0
    models = [WorldModel(cfg, torch.Generator().manual_seed(i)) for i in range(M)]
    fit_cfg = FitConfig(lr=lr, weight_decay=0.01, grad_clip=clip, precision=prec)
    optimizers = [make_optimizer(m, fit_cfg) for m in models]
    g = torch.Generator().manual_seed(0)
    X, Y = torch.randn(M, B, T, 57, generator=g), torch.randn(M, B, T, 17, generator=g)
    mask = torch.ones(M, B, T, dtype=torch.bool)

    def separate() -> None:
        for i, m in enumerate(models):
            optimizer_step(m, optimizers[i], one_step_loss(m, (X[i], Y[i], mask[i]), prec), lr, clip, 1)

    base = copy.deepcopy(models[0]).to("meta")
    params, buffers = stack_module_state([copy.deepcopy(m) for m in models])
    names = list(params)
    stacked_params = [params[n].detach() for n in names]
    params = dict(zip(names, stacked_params, strict=True))
    stacked_opt = torch.optim.AdamW([{"params": [p for p in stacked_params if p.dim() >= 3], "weight_decay": 0.01},
                                     {"params": [p for p in stacked_params if p.dim() < 3], "weight_decay": 0.0}],
                                    lr=lr, fused=True)

    def loss_fn(p, b, x, y, k):
        with autocast("cpu", prec):
            pred = functional_call(base, (p, b), (x,))
        sse, n = masked_sse(pred, y, k)
        return sse / n.clamp_min(1)

    grad_loss = vmap(grad_and_value(loss_fn))

    def stacked() -> None:
        grads, loss = grad_loss(params, buffers, X, Y, mask)
        float(loss.sum())                                                # the host sync the project step has
        gl = [grads[n] for n in names]
        norms = torch.stack([gr.reshape(M, -1).pow(2).sum(1) for gr in gl]).sum(0).sqrt()   # per member
        scale = (clip / (norms + 1e-6)).clamp(max=1.0)
        for p, gr in zip(stacked_params, gl, strict=True):
            p.grad = gr * scale.view(-1, *([1] * (gr.dim() - 1)))
        stacked_opt.step()

    print(f"cpu: {hardware.cpu_summary()}")
    print(f"threads {args.threads} | {M} models, paper model, batch {B}x{T} | precision {args.precision} -> {prec} "
          f"| torch {torch.__version__}")
    for f in (separate, stacked):
        f()   # warm-up
    times: dict[str, list[float]] = {"separate": [], "stacked": []}
    for _ in range(args.rounds):
        for name, f in (("separate", separate), ("stacked", stacked)):
            t0 = time.perf_counter()
            for _ in range(args.steps):
                f()
            times[name].append((time.perf_counter() - t0) / args.steps / M * 1e3)
    sep, stk = statistics.median(times["separate"]), statistics.median(times["stacked"])
    print(f"separate steps: {sep:.1f} ms per model-step; stacked (vmap): {stk:.1f} ms per model-step "
          f"-> stacking {sep / stk:.2f}x")
    return {"separate_ms": sep, "stacked_ms": stk}


if __name__ == "__main__":
    main()
