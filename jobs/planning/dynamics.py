"""What the planner's two dynamics share: the agent's context and the actor.

A dynamics (`jobs.planning.ensemble.EnsembleDynamics`, `jobs.planning.simulator.SimulatorDynamics`)
prepares a decision once per step, `decision = dynamics.begin(...)` (a frozen value holding the
state estimate, the base action pi(state estimate) and whatever its rollouts reuse), and then
scores candidates with `dynamics.score(decision, residuals (H, N, A)) -> returns (N,)`. The
imagined action is a_k = clip(pi(s_k) + r_k, low, high), pi the deterministic SAC actor
(`TorchActor`) run batched in torch on the dynamics' own state estimate; the score is
`jobs.envs.rewards.trajectory_return`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


def on_device(module: nn.Module, device: torch.device | str) -> nn.Module:
    """`module` itself when it is already on `device` in eval mode, else an eval-mode copy moved
    there (the caller's module is never changed)."""
    device = torch.device(device)
    tensors = [*module.parameters(), *module.buffers()]
    if any(m.training for m in module.modules()) or any(t.device != device for t in tensors):
        module = copy.deepcopy(module).to(device).eval()
    return module


class TorchActor:
    """The exported SAC actor (`jobs.policy.Policy`) as a batched torch function, fp32.

    obs (..., D) -> deterministic action low + (tanh(mu(obs)) + 1) / 2 * (high - low), (..., A).
    """

    def __init__(self, policy, device: torch.device | str = "cpu") -> None:
        self.net = on_device(policy.net, device)
        self.low = torch.as_tensor(policy.low, dtype=torch.float32, device=device)
        self.high = torch.as_tensor(policy.high, dtype=torch.float32, device=device)

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        z = obs.float().reshape(-1, obs.shape[-1])
        for layer in self.net.latent_pi:  # `ActorNet.forward` without the (unused) log-std head
            z = layer(z)
        a = self.low + 0.5 * (torch.tanh(self.net.mu(z)) + 1.0) * (self.high - self.low)
        return a.reshape(*obs.shape[:-1], -1)

    def clip(self, a: torch.Tensor) -> torch.Tensor:
        return torch.minimum(torch.maximum(a, self.low), self.high)


@dataclass(frozen=True)
class AsyncContext:
    """What the agent knows at decision step t, in raw units (rows are time)."""

    held: np.ndarray        # (L, D) held buffer of the completed steps t-L..t-1, L = min(t, context)
    stale: np.ndarray       # (L, D) staleness / P of those steps
    ttr: np.ndarray         # (L, D) ttr / P of those steps
    actions: np.ndarray     # (L, A) actions executed at those steps
    now_held: np.ndarray    # (D,) held buffer at step t
    refresh: np.ndarray     # (H, D) bool: the schedule refreshes the channel at step t+k (row 0 = t)
    stale_ahead: np.ndarray  # (H, D) staleness / P at steps t..t+H-1 (known schedule)
    ttr_ahead: np.ndarray   # (H, D) ttr / P at steps t..t+H-1

    @staticmethod
    def from_episode(t: int, held: np.ndarray, actions: np.ndarray, refresh: np.ndarray, stale: np.ndarray,
                     ttr: np.ndarray, context: int, horizon: int) -> AsyncContext:
        """Slice whole-episode arrays: held (>= t+1, D), actions (>= t, A), refresh/stale/ttr (>= t+H, D)."""
        lo = max(0, t - context)
        return AsyncContext(held[lo:t], stale[lo:t], ttr[lo:t], actions[lo:t], held[t],
                            refresh[t:t + horizon], stale[t:t + horizon], ttr[t:t + horizon])
