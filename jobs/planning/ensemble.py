"""Imagined rollouts of a learned ensemble, scored for the CEM planner (pessimistic over members).

`EnsembleDynamics.begin(ctx: AsyncContext) -> EnsembleDecision`, then
`score(decision, residuals (H, N, A)) -> returns (N,)`. At decision step t:
- Real context: tokens of the last L = min(t, C) completed steps t-L..t-1 (held buffer, the
  rung's staleness/ttr, executed action), identical for every candidate.
- State estimate s_t: channels refreshed at t read their real value, the others take the
  ensemble mean of the members' predictions of s_t from the real context (all channels refresh at
  t=0, so s_0 is the observation). It gives the executed action pi(s_t) + r_0 and the first
  imagined action of every member, so imagination starts from exactly what the agent does.
- Imagined step k (k = 0..H-1) feeds the token of step t+k (held buffer, staleness/ttr of the
  known schedule, a_k) and predicts s_{t+k+1}. Staleness and ttr continue the true schedule (it
  is known ahead); a channel the schedule refreshes at t+k takes the member's own prediction
  (the `cutoff` protocol), the rest hold. Each member rolls out with its own predictions (and its
  own normalization), the same residuals for all.
- Score: minimum over the members of each candidate's return (pessimistic).

Every imagined step is ONE batched model call (`jobs.models.stacked.StackedGPT`) for all N
candidates x M members, time-major tensors throughout. Context modes:
- "sliding" (default, exact): the window is the last C tokens, as in Act 1 evaluation. Under the
  causal mask the real tokens at the window's start (P_k = min(L, C-1-k) of them at positions
  0..P_k-1 for step k) depend only on themselves, so each step's prefix is computed once per
  decision and folded into that step's weights (`StackedGPT.make_prefix`), shared by every
  candidate and iteration; each candidate recomputes only its k+1 imagined tokens (embedded once
  each: embeddings are position-free), the last layer only the last token.
- "growing" (approximate, a true KV cache): the real prefix is cut to P = min(L, C-H) tokens so
  that prefix + horizon fits without sliding; each step runs one new token per candidate against
  the folded prefix and the candidate's cached keys and values (`KVCache`, reused by every
  rollout). The first predictions see C-H real tokens instead of C-1.
- "recompute" (exact, a baseline): the sliding window recomputed in full every step; same numbers
  as "sliding".
`precision="bf16"` runs the model's matmuls in bfloat16 (see `StackedGPT`); the actor is fp32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from jobs.envs.mujoco import check_env
from jobs.envs.rewards import trajectory_return
from jobs.models.gpt import WorldModel
from jobs.models.stacked import KVCache, Linear, StackedGPT
from jobs.names import CONTEXT_MODES, check
from jobs.planning.dynamics import AsyncContext, TorchActor, on_device
from jobs.sensing.rungs import check_rung, encode

Prefix = list[tuple[Linear, Linear]]  # per layer (qkv, proj) with a shared prefix folded in (`StackedGPT.make_prefix`)


@dataclass(frozen=True, eq=False)
class EnsembleDecision:
    """What every candidate of one decision shares (`EnsembleDynamics.begin`)."""

    context: AsyncContext                 # the agent's knowledge at step t
    state_estimate: torch.Tensor          # (D,) raw
    base_action: torch.Tensor             # (A,) pi(state_estimate)
    now_held_n: torch.Tensor              # (M, D) held buffer at t, per-member normalized
    stale_ahead: torch.Tensor             # (H, D)
    ttr_ahead: torch.Tensor               # (H, D)
    refresh_ahead: torch.Tensor           # (H, D) bool
    prefix_lengths: tuple[int, ...]       # (H,) real tokens P_k before imagined step k's tokens
    prefixes: tuple[Prefix | None, ...]   # (H,) step k's folded prefix ("sliding", "growing"), None if P_k = 0
    real_tokens: torch.Tensor | None      # (M, L, in) the real context's tokens, None at t = 0


class EnsembleDynamics:
    """Learned-ensemble imagined rollouts (see the module docstring)."""

    def __init__(self, env: str, models: list[tuple[WorldModel, dict]], policy, horizon: int,
                 context_mode: str = "sliding", precision: str = "fp32", velocity: str = "mean",
                 device: torch.device | str = "cpu") -> None:
        check("context_mode", context_mode, CONTEXT_MODES)
        if not models:
            raise ValueError("need at least one ensemble member")
        self.env, self.horizon, self.mode, self.velocity = check_env(env), int(horizon), context_mode, velocity
        rungs = {meta["rung"] for _, meta in models}
        if len(rungs) != 1:
            raise ValueError(f"ensemble members must share one rung, got {sorted(rungs)}")
        self.rung = check_rung(rungs.pop())
        self.device = torch.device(device)
        self.models = [on_device(m, self.device) for m, _ in models]
        self.gpt = StackedGPT(self.models, precision)
        self.context_len = self.gpt.cfg.context
        if context_mode == "growing" and self.horizon > self.context_len:
            raise ValueError(f"growing context needs horizon ({self.horizon}) <= context ({self.context_len})")
        f32 = dict(dtype=torch.float32, device=self.device)
        self.mean = torch.stack([torch.as_tensor(meta["norm"]["mean"], **f32) for _, meta in models])  # (M, D)
        self.std = torch.stack([torch.as_tensor(meta["norm"]["std"], **f32) for _, meta in models])    # (M, D)
        self.actor = TorchActor(policy, self.device)
        self.M, self.D = self.mean.shape
        self._cache: KVCache | None = None  # "growing": preallocated per candidate count, reused by every rollout

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a, np.float32), device=self.device)

    def _norm(self, raw: torch.Tensor) -> torch.Tensor:
        """raw (..., D) -> per-member normalized (M, ..., D)."""
        shape = (self.M,) + (1,) * (raw.ndim - 1) + (self.D,)
        return (raw.unsqueeze(0) - self.mean.view(shape)) / self.std.view(shape)

    def _per_member(self, a: np.ndarray) -> torch.Tensor:
        """(...) -> (M, ...): the same raw values for every member."""
        return self._t(a).expand(self.M, *a.shape)

    def _real_tokens(self, ctx: AsyncContext) -> torch.Tensor:
        """(M, L, in) tokens of the completed real steps."""
        held_n = self._norm(self._t(ctx.held))                                  # (M, L, D)
        return encode(self.rung, held_n, self._per_member(ctx.stale), self._per_member(ctx.ttr),
                      self._per_member(ctx.actions))

    @torch.inference_mode()
    def begin(self, ctx: AsyncContext) -> EnsembleDecision:
        """The state estimate and the prefixes folded into per-step weights, shared by every candidate."""
        H = self.horizon
        if ctx.refresh.shape[0] != H:
            raise ValueError(f"context looks {ctx.refresh.shape[0]} steps ahead, the planner needs {H}")
        L = ctx.held.shape[0]
        real = self._real_tokens(ctx) if L else None                             # (M, L, in)
        now = self._t(ctx.now_held)
        if L:  # members' predictions of s_t from the real context, positions 0..L-1
            pred_n, _ = self.gpt.forward(real.unsqueeze(1), 0, last_only=True)  # (M, 1, 1, D)
            pred = (pred_n[:, 0, 0] * self.std + self.mean).mean(dim=0)         # (D,) ensemble mean
            now = torch.where(self._t(ctx.refresh[0]).bool(), now, pred)
        base_action = self.actor(now)
        # prefixes: P_k real tokens at positions 0..P_k-1, sliding (per k) or growing (one)
        if self.mode == "growing":
            prefix_lengths = (min(L, self.context_len - H),) * H
        else:
            prefix_lengths = tuple(max(0, min(L, self.context_len - 1 - k)) for k in range(H))
        prefixes = (None,) * H if self.mode == "recompute" else self._prefixes(real, prefix_lengths)
        return EnsembleDecision(ctx, now, base_action, self._norm(self._t(ctx.now_held)), self._t(ctx.stale_ahead),
                                self._t(ctx.ttr_ahead), self._t(ctx.refresh).bool(), prefix_lengths, prefixes, real)

    def _prefixes(self, real: torch.Tensor | None, prefix_lengths: tuple[int, ...]) -> tuple[Prefix | None, ...]:
        """Step k's prefix, the last P_k real tokens at positions 0..P_k-1 folded into weights: one
        batched call for all steps ("sliding"), or one prefix for every step ("growing")."""
        H, longest = self.horizon, max(prefix_lengths)
        if longest == 0:
            return (None,) * H
        L = real.shape[1]
        offsets = np.arange(longest)[None, :]
        starts = np.asarray([L - n for n in prefix_lengths])[:, None]
        idx = np.minimum(starts + offsets, L - 1)                                # (H, longest), left-aligned
        rows = H if self.mode == "sliding" else 1
        windows = real[:, torch.as_tensor(idx[:rows], device=self.device)]      # (M, rows, longest, in)
        _, kv = self.gpt.forward(windows, 0, last_only=True)                    # per layer (M, rows, longest, 2C)
        prefixes = []
        for k in range(H):
            if self.mode == "sliding" or k == 0:
                row = k if self.mode == "sliding" else 0
                n = prefix_lengths[k]
                prefix = self.gpt.make_prefix([layer_kv[:, row, :n] for layer_kv in kv]) if n else None
            prefixes.append(prefix)
        return tuple(prefixes)

    @torch.inference_mode()
    def rollout(self, decision: EnsembleDecision,
                residuals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Imagined trajectories: states (H+1, M, N, D) raw, actions (H, M, N, A), returns (M, N)."""
        H, N, _ = residuals.shape
        if H != self.horizon:
            raise ValueError(f"residuals have horizon {H}, the dynamics {self.horizon}")
        r = residuals.to(self.device, torch.float32)
        M, D, prefix_lengths = self.M, self.D, decision.prefix_lengths
        a = self.actor.clip(decision.base_action + r[0]).expand(M, N, -1)       # (M, N, A)
        buf = decision.now_held_n[:, None, :].expand(M, N, D)                   # (M, N, D)
        states, actions, tokens = [decision.state_estimate.expand(M, N, D)], [], []
        cache = None
        if self.mode == "growing":  # preallocated once per candidate count, reused by every rollout
            if self._cache is None or self._cache.k[0].shape[2] != N:
                self._cache = self.gpt.new_cache(N, H)
            cache, cache.n = self._cache, 0
        emb = None
        if self.mode == "sliding":  # embeddings are position-free: each token is embedded once
            emb = torch.empty(M, N, H, self.gpt.d_model, device=self.device)
        std, mean = self.std[:, None], self.mean[:, None]
        for k in range(H):
            stale, ttr = decision.stale_ahead[k].expand(M, N, D), decision.ttr_ahead[k].expand(M, N, D)
            tok = encode(self.rung, buf, stale, ttr, a)                          # (M, N, in)
            if self.mode == "recompute":
                tokens.append(tok)
                S = min(k + 1, self.context_len - prefix_lengths[k])
                window = torch.stack(tokens[-S:], dim=2)                        # (M, N, S, in)
                if prefix_lengths[k]:
                    real = decision.real_tokens
                    past = real[:, None, real.shape[1] - prefix_lengths[k]:].expand(M, N, -1, -1)
                    window = torch.cat([past, window], dim=2)                   # (M, N, P_k + S, in)
                pred_n, _ = self.gpt.forward(window, 0, last_only=True)
            elif self.mode == "sliding":
                emb[:, :, k] = self.gpt.embed_tokens(tok)
                S = min(k + 1, self.context_len - prefix_lengths[k])
                pred_n, _ = self.gpt.forward(emb[:, :, k + 1 - S:k + 1], prefix_lengths[k], decision.prefixes[k],
                                             None, last_only=True, embedded=True)
            else:
                pred_n, _ = self.gpt.forward(tok.unsqueeze(2), prefix_lengths[k] + k, decision.prefixes[k], cache)
            pred_n = pred_n[:, :, -1]                                           # (M, N, D) s_{t+k+1}
            pred = pred_n * std + mean
            states.append(pred)
            actions.append(a)
            if k + 1 < H:  # cutoff: refreshing channels take the member's prediction, the rest hold
                buf = torch.where(decision.refresh_ahead[k + 1], pred_n, buf)
                a = self.actor.clip(self.actor(pred) + r[k + 1])
        state_path, action_path = torch.stack(states), torch.stack(actions)
        return state_path, action_path, trajectory_return(self.env, state_path, action_path, self.velocity)

    def score(self, decision: EnsembleDecision, residuals: torch.Tensor) -> torch.Tensor:
        """Pessimistic score: min over members of each candidate's imagined return. (H, N, A) -> (N,)."""
        return self.rollout(decision, residuals)[2].min(dim=0).values

    @torch.no_grad()
    def naive_rollout(self, decision: EnsembleDecision, residuals: torch.Tensor,
                      candidates: list[int] | None = None) -> torch.Tensor:
        """Reference implementation: every (member, candidate) separately, `WorldModel.forward` on the
        whole window at every step (no caching, no batching). Returns (M, n) imagined returns.

        Same semantics as `rollout`, written the plain way; the tests check that the two agree and
        `benchmarks/planner.py` times it. fp32 only.
        """
        ctx, H = decision.context, self.horizon
        cand = list(range(residuals.shape[1])) if candidates is None else list(candidates)
        real = self._real_tokens(ctx) if ctx.held.shape[0] else None                # (M, L, in)
        n_growing = decision.prefix_lengths[0]
        out = torch.zeros(self.M, len(cand))
        for m, model in enumerate(self.models):
            mean, std = self.mean[m], self.std[m]
            for j, n in enumerate(cand):
                r = residuals[:, n].to(self.device, torch.float32)                  # (H, A)
                s = decision.state_estimate
                a = self.actor.clip(decision.base_action + r[0])
                buf = (self._t(ctx.now_held) - mean) / std
                past = [] if real is None else list(real[m])
                if self.mode == "growing":
                    past = past[len(past) - n_growing:] if n_growing else []
                imagined, states, acts = [], [s], []
                for k in range(H):
                    tok = encode(self.rung, buf, decision.stale_ahead[k], decision.ttr_ahead[k], a)
                    imagined.append(tok)
                    window = torch.stack(past + imagined)[-self.context_len:]          # (<=C, in)
                    pred_n = model(window[None])[0, -1]
                    pred = pred_n * std + mean
                    states.append(pred)
                    acts.append(a)
                    if k + 1 < H:
                        buf = torch.where(decision.refresh_ahead[k + 1], pred_n, buf)
                        a = self.actor.clip(self.actor(pred) + r[k + 1])
                out[m, j] = trajectory_return(self.env, torch.stack(states), torch.stack(acts), self.velocity)
        return out
