"""Cross-entropy-method planner over bounded residual sequences, TD-MPC2 style.

A candidate is a residual sequence r in [-beta, beta]^{H x A}; candidates are time-major tensors
(H, N, A). `rollout_fn(residuals (H, N, A)) -> returns (N,)` scores all N at once (the dynamics
decide what a residual means: around the SAC policy for the learned and the simulator dynamics).
Each iteration samples N sequences from a diagonal Gaussian clipped to the box, keeps the top
`elites` by return and refits mean and std on them (unweighted, classic CEM). The plan is the
final mean; receding horizon executes its first step and warm-starts the next decision with the
mean shifted by one step (a zero residual appended).

Choices where the paper is silent (ours):
- `beta = 0.3`: SAC's actions are tanh-squashed in [-1, 1]; +-0.3 lets the planner correct the
  policy by up to 15% of the action range per joint while staying near the state-action
  distribution that the world models were trained on (data from that policy), where their
  predictions deserve trust.
- The std restarts at `init_std * beta` every decision (only the mean is warm-started, as in
  TD-MPC2); it is floored at `min_std * beta` so that late iterations keep exploring a little.
- `keep_mean`: candidate 0 is the current mean itself (un-noised), so an iteration can never lose
  the incumbent; with warm start that is last decision's shifted plan.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

RolloutFn = Callable[[torch.Tensor], torch.Tensor]  # residuals (H, N, A) -> returns (N,)


@dataclass(frozen=True)
class CEMConfig:
    candidates: int  # sequences per iteration
    elites: int
    iterations: int  # refinement iterations
    horizon: int  # imagined steps (per env in a profile's act2.horizon)
    beta: float  # residual bound around the policy's action
    warm_start: bool = True  # shift last decision's mean by one step
    init_std: float = 1.0  # initial std, in units of beta
    min_std: float = 0.05  # std floor, in units of beta
    keep_mean: bool = True  # candidate 0 is the un-noised mean

    def __post_init__(self) -> None:
        for name in ("candidates", "elites", "iterations", "horizon"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CEMConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.elites > self.candidates:
            raise ValueError(f"CEMConfig.elites ({self.elites}) must be <= candidates ({self.candidates})")
        for name in ("beta", "init_std"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"CEMConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.min_std <= self.init_std:
            raise ValueError(f"CEMConfig.min_std must be in [0, init_std], got {self.min_std}")


@dataclass(frozen=True)
class CEMResult:
    plan: torch.Tensor  # (H, A) final mean residual sequence
    std: torch.Tensor  # (H, A) final std
    best_return: float  # best candidate return seen in the last iteration
    elite_return: float  # mean return of the last iteration's elites


def sample_residuals(mean: torch.Tensor, std: torch.Tensor, n: int, beta: float, generator: torch.Generator,
                     keep_mean: bool) -> torch.Tensor:
    """(H, A) mean and std -> residuals (H, n, A) in [-beta, beta]; column 0 = mean if keep_mean."""
    H, A = mean.shape
    eps = torch.randn((H, n, A), generator=generator, dtype=mean.dtype, device=mean.device)
    r = (mean[:, None] + std[:, None] * eps).clamp(-beta, beta)  # (H, n, A)
    if keep_mean:
        r[:, 0] = mean.clamp(-beta, beta)
    return r


def cem_optimize(rollout_fn: RolloutFn, mean: torch.Tensor, cfg: CEMConfig, generator: torch.Generator) -> CEMResult:
    """Run `cfg.iterations` CEM iterations from `mean` (H, A); the generator's device must match mean's."""
    if mean.ndim != 2 or mean.shape[0] != cfg.horizon:
        raise ValueError(f"mean must be (horizon={cfg.horizon}, A), got {tuple(mean.shape)}")
    mean = mean.clone()
    std = torch.full_like(mean, cfg.init_std * cfg.beta)
    returns = top = None
    for _ in range(cfg.iterations):   # no host sync inside: the scores are read once, after the loop
        r = sample_residuals(mean, std, cfg.candidates, cfg.beta, generator, cfg.keep_mean)  # (H, N, A)
        returns = rollout_fn(r).float()  # (N,)
        if returns.shape != (cfg.candidates,):
            raise ValueError(f"rollout_fn must return ({cfg.candidates},), got {tuple(returns.shape)}")
        returns = torch.nan_to_num(returns, nan=-torch.inf)  # a diverged candidate is never an elite
        top = torch.topk(returns, cfg.elites).indices  # (E,)
        elites = r[:, top]  # (H, E, A)
        mean = elites.mean(dim=1)  # (H, A)
        std = elites.std(dim=1, unbiased=False).clamp_min(cfg.min_std * cfg.beta)  # (H, A)
    best, elite_mean = float(returns[top[0]]), float(returns[top].mean())   # the last iteration's
    return CEMResult(mean, std, best, elite_mean)


def shift(plan: torch.Tensor) -> torch.Tensor:
    """Warm start: drop the executed first step, append a zero residual. (H, A) -> (H, A)."""
    return torch.cat([plan[1:], torch.zeros_like(plan[:1])], dim=0)


def cem_plan(rollout_fn: RolloutFn, mean: torch.Tensor, cfg: CEMConfig,
             generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """One receding-horizon decision: (first residual (A,), mean for the next decision (H, A)).

    The next mean is the plan shifted by one step when `cfg.warm_start`, else zeros.
    """
    plan = cem_optimize(rollout_fn, mean, cfg, generator).plan
    nxt = shift(plan) if cfg.warm_start else torch.zeros_like(plan)
    return plan[0].clone(), nxt
