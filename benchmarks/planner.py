"""Time of one CEM decision with the learned ensemble, against a naive per-candidate loop.

Paper settings by default: 256 candidates, 50 elites, 5 iterations, horizon 12, 3 ensemble
members, the paper model (d_model 128, 4 layers, 4 heads, context 32), Ant dims (obs 27, act 8),
rung F, SAC actor [256, 256]. Weights are random (timing does not depend on them); the decision
is taken at a steady-state step (t = 100: a full 32-token real context).

Measured in one run, per context mode (`jobs.planning.ensemble`):
- `begin` (per-decision caches) + `cem_plan` = one decision, synchronized once before and once
  after (no sync per model call); then one more decision with every `StackedGPT.forward` call
  timed (CUDA-synchronized) for the share of the decision spent in model calls;
- the naive loop (`EnsembleDynamics.naive_rollout`: each member and candidate separately, the
  whole window through `WorldModel.forward` every imagined step) on `--naive-candidates`
  candidates for one iteration, EXTRAPOLATED linearly to candidates x iterations;
- analytic FLOPs of the model calls of one decision (the model's matmuls incl. attention, per
  head; the actor and elementwise ops excluded; what the implementation spends on top, e.g. the
  prefix folded into per-head weight columns, is not counted) for the naive full windows,
  "sliding" (exact, prefix reuse) and "growing" (KV cache, approximate context), and the
  achieved rate (those FLOPs / time in model calls);
- the matmul floor of each decision: its FLOPs at this machine's 2048^2 matmul rate in that precision.

Usage: python benchmarks/planner.py [--modes sliding,growing] [--precision auto,fp32]
       [--threads 2] [--horizon 12] [--candidates 256] [--device cpu] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jobs import hardware  # noqa: E402
from jobs.device import resolve_precision  # noqa: E402
from jobs.models.gpt import WorldModel, WorldModelConfig  # noqa: E402
from jobs.models.stacked import StackedGPT  # noqa: E402
from jobs.names import CONTEXT_MODES  # noqa: E402
from jobs.planning.cem import CEMConfig, cem_plan  # noqa: E402
from jobs.planning.dynamics import AsyncContext  # noqa: E402
from jobs.planning.ensemble import EnsembleDynamics  # noqa: E402
from jobs.policy import ActorNet, Policy  # noqa: E402
from jobs.sensing.rungs import token_dim  # noqa: E402


def token_flops(cfg: WorldModelConfig, keys: int, full_layers: int | None = None) -> float:
    """Matmul FLOPs of one token through the model attending to `keys` keys (2 per multiply-add).

    `full_layers` < n_layer: the token only contributes keys/values in the remaining layers (the
    last layer's non-final tokens under `last_only`)."""
    C, L = cfg.d_model, cfg.n_layer
    full = L if full_layers is None else full_layers
    qkv = 2 * C * 3 * C
    rest = 2 * C * C + 2 * 2 * C * cfg.mlp_ratio * C + 2 * 2 * keys * C  # proj, MLP, QK^T and AV
    return 2 * cfg.in_dim * C + L * qkv + full * rest + (2 * C * cfg.out_dim if full == L else 0)


def decision_flops(cfg: WorldModelConfig, mode: str, H: int, N: int, M: int, iters: int) -> float:
    """Model-call FLOPs of one decision in steady state (full real context)."""
    C = cfg.context
    per_iter = 0.0
    for k in range(H):
        if mode == "naive":  # full window, every token to the output
            T = C
            per_iter += sum(token_flops(cfg, j + 1) for j in range(T))
        elif mode in ("sliding", "recompute"):
            P = max(0, C - 1 - k) if mode == "sliding" else 0
            T = min(k + 1, C) if mode == "sliding" else C
            per_iter += sum(token_flops(cfg, P + j + 1, cfg.n_layer - 1) for j in range(T - 1))
            per_iter += token_flops(cfg, P + T)
        else:  # growing: one new token against P + k cached keys
            P = C - H
            per_iter += token_flops(cfg, P + k + 1)
    return per_iter * N * M * iters


def build(args) -> tuple[list, Policy, AsyncContext]:
    D, A = args.obs, args.act
    cfg = WorldModelConfig(in_dim=token_dim(args.rung, D, A), out_dim=D, d_model=128, n_layer=4, n_head=4, context=32)
    models = [(WorldModel(cfg, torch.Generator().manual_seed(i)).eval(),
               {"rung": args.rung, "norm": {"mean": [0.0] * D, "std": [1.0] * D}}) for i in range(args.members)]
    torch.manual_seed(0)
    policy = Policy(ActorNet(D, A, [256, 256]).requires_grad_(False), -np.ones(A, np.float32), np.ones(A, np.float32), {})
    rng = np.random.default_rng(0)
    t, H, T = 100, args.horizon, 100 + args.horizon + 1
    ctx = AsyncContext.from_episode(t, rng.normal(size=(T, D)).astype(np.float32), rng.uniform(-1, 1, (T, A)),
                                    rng.random((T, D)) < 0.3, rng.random((T, D)).astype(np.float32),
                                    rng.random((T, D)).astype(np.float32), cfg.context, H)
    return models, policy, ctx


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class ModelTimer:
    """Wraps `gpt_cls.forward` (StackedGPT's) to accumulate its wall time (synchronizing CUDA)."""

    def __init__(self, device: torch.device, gpt_cls: type = StackedGPT) -> None:
        self.total, self.calls, self.device, self.cls = 0.0, 0, device, gpt_cls
        self._orig = gpt_cls.forward

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def __enter__(self):
        timer = self

        def timed(gpt, *a, **k):
            timer.sync()
            t0 = time.perf_counter()
            out = timer._orig(gpt, *a, **k)
            timer.sync()
            timer.total += time.perf_counter() - t0
            timer.calls += 1
            return out

        self.cls.forward = timed
        return self

    def __exit__(self, *exc) -> None:
        self.cls.forward = self._orig


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--modes", default="sliding,growing", help=f"comma list of {CONTEXT_MODES}")
    p.add_argument("--precision", default="auto,fp32", help="comma list of fp32, bf16, auto (what jobs pick here)")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--horizon", type=int, default=12)
    p.add_argument("--candidates", type=int, default=256)
    p.add_argument("--elites", type=int, default=50)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--members", type=int, default=3)
    p.add_argument("--obs", type=int, default=27, help="state channels (Ant: 27)")
    p.add_argument("--act", type=int, default=8, help="action dims (Ant: 8)")
    p.add_argument("--rung", default="F")
    p.add_argument("--repeats", type=int, default=2, help="timed decisions per setting (after one warm-up)")
    p.add_argument("--naive-candidates", type=int, default=8,
                   help="candidates the naive loop runs (then extrapolated); 0 skips it")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path, help="also write the results here")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> dict:
    """Time the decisions and print one line per (mode, precision)."""
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    models, policy, ctx = build(args)
    cfg_m = models[0][0].cfg
    cem = CEMConfig(candidates=args.candidates, elites=args.elites, iterations=args.iterations, horizon=args.horizon,
                    beta=0.3)   # the paper profile's act2.cem.beta
    N, M, I, H = args.candidates, args.members, args.iterations, args.horizon
    env = "Ant-v4" if args.obs == 27 else "HalfCheetah-v4"
    print(f"cpu: {hardware.cpu_summary()}")
    print(f"device {device} threads {args.threads} | N={N} elites={args.elites} iters={I} H={H} members={M} "
          f"| model d128 L4 ctx32 in={cfg_m.in_dim} out={cfg_m.out_dim} | torch {torch.__version__}")
    results: dict = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, "runs": []}
    flops = {m: decision_flops(cfg_m, m, H, N, M, I) for m in ("naive", "recompute", "sliding", "growing")}
    print("model-call GFLOP per decision: " + ", ".join(f"{k} {v / 1e9:.0f}" for k, v in flops.items()))

    # naive per-candidate loop: one iteration on a subset of candidates, extrapolated
    naive_decision = float("nan")
    if args.naive_candidates:
        dyn = EnsembleDynamics(env, models, policy, H, "sliding", "fp32", device=device)
        decision = dyn.begin(ctx)
        r = torch.zeros(H, N, args.act, device=device)
        n_naive = min(args.naive_candidates, N)
        dyn.naive_rollout(decision, r, list(range(1)))  # warm-up
        t0 = time.perf_counter()
        dyn.naive_rollout(decision, r, list(range(n_naive)))
        per_cand = (time.perf_counter() - t0) / n_naive
        naive_decision = per_cand * N * I
        print(f"naive loop: {per_cand * 1e3:.1f} ms per candidate-iteration ({M} members x {H} steps, "
              f"{n_naive} candidates timed) -> EXTRAPOLATED {naive_decision:.1f} s per decision")
        results["naive"] = {"s_per_candidate_iteration": per_cand, "extrapolated_decision_s": naive_decision}

    for mode in args.modes.split(","):
        for precision in args.precision.split(","):
            asked, precision = precision, resolve_precision(precision, device)
            dyn = EnsembleDynamics(env, models, policy, H, mode, precision, device=device)

            def decide(rep: int, dyn: EnsembleDynamics = dyn) -> float:
                """One decision's wall, synchronized once before and once after (none per call)."""
                gen = torch.Generator(device=device).manual_seed(rep)
                sync(device)
                t0 = time.perf_counter()
                decision = dyn.begin(ctx)
                cem_plan(partial(dyn.score, decision), torch.zeros(H, args.act, device=device), cem, gen)
                sync(device)
                return time.perf_counter() - t0

            decide(0)   # warm-up
            times = [decide(rep) for rep in range(1, args.repeats + 1)]
            # the share in model calls from one more decision with each call timed (and, on CUDA, synchronized:
            # that decision is slower than the untimed ones above, so the share is an upper bound there)
            with ModelTimer(device) as timer:
                timed = decide(args.repeats + 1)
            shares = [timer.total / timed]
            med = statistics.median(times)
            f = flops[mode]
            row = {"mode": mode, "precision": precision, "asked": asked, "decision_s": med, "all_s": times,
                   "model_share": statistics.median(shares), "model_calls": timer.calls,
                   "gflop": f / 1e9, "gflops_per_s": f / 1e9 / (med * statistics.median(shares)),
                   "speedup_vs_naive_extrapolated": naive_decision / med}
            results["runs"].append(row)
            vs_naive = "" if math.isnan(naive_decision) else \
                f"; naive (extrapolated) / this = {row['speedup_vs_naive_extrapolated']:.0f}x"
            label = precision if asked == precision else f"{asked}={precision}"
            print(f"{mode:>9} {label}: {med:.3f} s per decision (runs {', '.join(f'{x:.3f}' for x in times)}), "
                  f"model calls {row['model_share'] * 100:.0f}% ({timer.calls} calls), {row['gflop']:.0f} GFLOP "
                  f"-> {row['gflops_per_s']:.0f} GFLOP/s in model calls{vs_naive}")
    # what no decision can beat: its matmul work at this machine's best matmul rate, per precision run
    for dtype in sorted({row["precision"] for row in results["runs"]}):
        rate = hardware.matmul_ceiling(torch.bfloat16 if dtype == "bf16" else torch.float32, device)
        results.setdefault("ceiling_gflops", {})[dtype] = rate
        for row in (r for r in results["runs"] if r["precision"] == dtype):
            row["floor_s"] = row["gflop"] / rate
            label = dtype if row["asked"] == dtype else f"{row['asked']}={dtype}"
            print(f"{row['mode']:>9} {label}: matmul floor {row['floor_s']:.3f} s ({row['gflop']:.0f} GFLOP at "
                  f"{rate:.0f} GFLOP/s, 2048^2 {dtype} matmul) -> the decision is {row['decision_s'] / row['floor_s']:.2f}x "
                  f"its floor")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return results


def main() -> None:
    run(parse_args())


if __name__ == "__main__":
    main()
