"""Sensor-faithful rollout scoring: the step loop against each distinct data window once.

Under sensor_faithful nothing a model predicts is fed back, so the window that predicts s_{t+1}
is the data's, whichever start point's horizon covers t; `jobs.rollout.faithful_predictions`
scores each distinct (episode, t) window once. This script times, side by side in one run
(rounds interleaved): the step loop (`jobs.rollout.rollout`, the start points in chunks of
1024, as `jobs.evaluate` ran it before) and `faithful_predictions` (what `jobs.evaluate` runs now), at
the stride of the `local` profile's evaluation (25), of fine-tuning's selection metric and the
paper's evaluation (10), for the paper model (random weights: timing does not depend on them)
on latched-toy episodes of `--steps` steps, and checks the two give identical predictions.

Usage: python benchmarks/evaluate.py [--threads 1] [--precision bf16,fp32] [--strides 25,10]
       [--episodes 24] [--steps 400] [--horizon 50] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jobs import hardware  # noqa: E402
from jobs.device import predictor  # noqa: E402
from jobs.envs.latched import LatchedConfig, toy_dataset  # noqa: E402
from jobs.evaluate import FAITHFUL_BATCH  # noqa: E402
from jobs.models.gpt import WorldModel, WorldModelConfig  # noqa: E402
from jobs.rollout import Episodes, faithful_predictions, rollout, start_points  # noqa: E402
from jobs.sensing.dataset import Norm  # noqa: E402
from jobs.sensing.rungs import token_dim  # noqa: E402
from orchestrator.config import load_profile  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: one job's share)")
    p.add_argument("--precision", default="bf16,fp32", help="comma-separated: bf16, fp32")
    p.add_argument("--strides", default="25,10", help="comma-separated start-point strides")
    p.add_argument("--episodes", type=int, default=24, help="test episodes")
    p.add_argument("--steps", type=int, default=400, help="steps per episode")
    p.add_argument("--horizon", type=int, default=50)
    p.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (median reported)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    paper = load_profile("paper").model
    ds = toy_dataset("causal", "jitter50", 0, args.episodes, LatchedConfig(m=2, alpha=0.9, dt=0.1, n_steps=args.steps))
    episodes = np.arange(ds.n_episodes)
    norm = Norm.fit(ds, episodes)
    cfg = WorldModelConfig(token_dim("F", ds.n_channels, ds.n_actions), ds.n_channels,
                           **{**paper.model_dump(), "context": paper.context})
    model = WorldModel(cfg, torch.Generator().manual_seed(0)).eval()
    ep = Episodes.build(ds.states, ds.actions, ds.refresh, ds.periods, norm)
    H, C = args.horizon, cfg.context
    print(f"cpu: {hardware.cpu_summary()}")
    print(f"threads={torch.get_num_threads()} episodes={ds.n_episodes} x {args.steps} steps, H={H}, "
          f"paper model (d_model {cfg.d_model}, {cfg.n_layer} layers), rung F")
    for precision in args.precision.split(","):
        predict = predictor(model, precision)
        for stride in (int(s) for s in args.strides.split(",")):
            e, t0 = start_points(ds.lengths, episodes, stride, H, C)

            def loop(e=e, t0=t0, predict=predict) -> torch.Tensor:
                return torch.cat([rollout(predict, "F", ep.take(e[i:i + 1024]), t0[i:i + 1024], H, "sensor_faithful", C)
                                  for i in range(0, len(t0), 1024)])

            def once(e=e, t0=t0, predict=predict) -> torch.Tensor:
                return faithful_predictions(predict, "F", ep, t0, H, C, episode=e, batch=FAITHFUL_BATCH)

            times: dict[str, list[float]] = {"loop": [], "once": []}
            outs = {}
            with torch.no_grad():
                for name, fn in (("loop", loop), ("once", once)):   # warm-up
                    outs[name] = fn()
                for _ in range(args.rounds):
                    for name, fn in (("loop", loop), ("once", once)):
                        t = time.perf_counter()
                        fn()
                        times[name].append(time.perf_counter() - t)
            med = {k: statistics.median(v) for k, v in times.items()}
            windows = len(np.unique(e[:, None] * (args.steps + 1) + t0[:, None] + np.arange(H)))
            print(f"{precision} stride {stride:3d}: {len(t0)} start points, {len(t0) * H} windows in the loop, "
                  f"{windows} distinct | loop {med['loop']:.3f} s, once {med['once']:.3f} s "
                  f"-> {med['loop'] / med['once']:.2f}x | identical: {torch.equal(outs['loop'], outs['once'])}")


if __name__ == "__main__":
    main()
