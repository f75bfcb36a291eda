"""Imagined rollouts scored for the CEM planner (SPEC §6): a learned ensemble, and the simulator.

Both are callables `residuals (H, N, A) -> returns (N,)` prepared once per decision by `begin`.
The imagined action is a_k = clip(pi(s_k) + r_k, low, high), pi the deterministic SAC actor run
batched in torch on the dynamics' own state estimate; the score is `rewards.trajectory_return`.

Learned ensemble (`EnsembleDynamics`), at decision step t:
- Real context: tokens of the last L = min(t, C) completed steps t-L..t-1 (held buffer, the
  rung's staleness/ttr, executed action), identical for every candidate.
- State estimate s_t: channels refreshed at t read their real value, the others take the
  ensemble mean of the members' predictions of s_t from the real context (all channels refresh at
  t=0, so s_0 is the observation). It gives the executed action pi(s_t) + r_0 and the first
  imagined action of every member, so imagination starts from exactly what the agent does.
- Imagined step k (k = 0..H-1) feeds the token of step t+k (held buffer, staleness/ttr of the
  known schedule, a_k) and predicts s_{t+k+1}. Staleness and ttr continue the true schedule (it
  is known ahead); a channel the schedule refreshes at t+k takes the member's own prediction
  (the `cutoff` protocol of SPEC §4), the rest hold. Each member rolls out with its own
  predictions (and its own normalization), the same residuals for all.
- Score: minimum over the members of each candidate's return (pessimistic, SPEC §6).

Batching: the members' weights are stacked with `torch.func.stack_module_state` and the forward
pass is written out with batched matmuls over a leading member axis, so every imagined step is
ONE model call for all N candidates x M members (what `vmap(functional_call)` lowers to; written
out because the cached prefix keys/values below need a forward that `WorldModel` does not have).

What is reused across candidates and CEM iterations (computed once per decision), exactly:
- `context_mode="sliding"` (default, exact): the window is the last C tokens, as in Act 1
  evaluation. Positions are learned and absolute, so the window's slide moves every token's
  position each step and a plain KV cache would be wrong. But under the causal mask the keys and
  values of the real tokens at the window's start depend only on those real tokens, so for each
  step k the prefix (P_k = min(L, C-1-k) real tokens at positions 0..P_k-1) is computed once per
  decision for all k (one batched call) and shared by every candidate and iteration; each
  candidate only recomputes its k+1 imagined tokens (positions P_k..), and the last layer only
  the last token's query. Cost per iteration ~H(H+1)/2 token passes instead of H*C.
- `context_mode="growing"` (approximate, a true KV cache): the real prefix is cut to
  P = min(L, C-H) tokens so that prefix + horizon fits the context without sliding; imagined
  tokens then keep their positions and each step runs one new token per candidate against the
  cached keys/values (H token passes per iteration). Exact for the model it runs, but the first
  predictions see C-H real tokens (20 for H=12, 7 for H=25) instead of C-1.
- `context_mode="recompute"` (exact, a baseline): the sliding window recomputed in full every
  step (real tokens included), batched over candidates and members; same numbers as "sliding".
- `precision="bf16"`: matmul inputs and weights in bfloat16 (fp32 accumulation in oneDNN/AMX or
  cuBLAS), residual stream, LayerNorm, softmax and the output head in fp32 (the head as in
  `WorldModel`). The SAC actor always runs in fp32.

Simulator (`SimulatorDynamics`, the reference planner): the full MuJoCo physics state of the
real env is cloned (`mj_getState(mjSTATE_FULLPHYSICS)`) and every candidate is stepped with
`mujoco.rollout` (thread pool), one env step (frame_skip physics steps) per imagined step, since
the policy feedback makes the controls state dependent. The first step also gets the env's solver
warm start; later ones start from a zero warm start (differences ~1e-14, measured).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
import torch.nn.functional as F
from mujoco import rollout as mj_rollout
from torch.func import stack_module_state

from jobs.envs.mujoco import check_env
from jobs.envs.rewards import trajectory_return
from jobs.models.gpt import WorldModel
from jobs.sensing.rungs import check_rung, encode

CONTEXT_MODES: tuple[str, ...] = ("sliding", "growing", "recompute")
PRECISIONS: tuple[str, ...] = ("fp32", "bf16")


class TorchActor:
    """The exported SAC actor (`jobs.policy.Policy`) as a batched torch function, fp32.

    obs (..., D) -> deterministic action low + (tanh(mu(obs)) + 1) / 2 * (high - low), (..., A).
    """

    def __init__(self, policy, device: torch.device | str = "cpu") -> None:
        self.net = policy.net.to(device).eval()
        self.low = torch.as_tensor(policy.low, dtype=torch.float32, device=device)
        self.high = torch.as_tensor(policy.high, dtype=torch.float32, device=device)

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        mu, _ = self.net(obs.float().reshape(-1, obs.shape[-1]))
        a = self.low + 0.5 * (torch.tanh(mu) + 1.0) * (self.high - self.low)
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


class KVCache:
    """Preallocated per-candidate keys/values of the imagined tokens, per layer (M, nh, N, cap, hs)."""

    def __init__(self, n_layer: int, M: int, nh: int, N: int, cap: int, hs: int, dtype: torch.dtype,
                 device: torch.device) -> None:
        self.k = [torch.empty(M, nh, N, cap, hs, dtype=dtype, device=device) for _ in range(n_layer)]
        self.v = [torch.empty_like(t) for t in self.k]
        self.n = 0  # tokens stored

    def write(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Store the new tokens' k, v (M, nh, N, S, hs) after the cached ones; return all of them."""
        S = k.shape[-2]
        self.k[layer][..., self.n:self.n + S, :] = k
        self.v[layer][..., self.n:self.n + S, :] = v
        return self.k[layer][..., :self.n + S, :], self.v[layer][..., :self.n + S, :]


class StackedGPT:
    """The forward pass of M same-shape `WorldModel`s with stacked weights (leading member axis).

    `forward(x, pos0, prefix, cache)`: new tokens x (M, N, S, in) at positions pos0..pos0+S-1
    attend causally to themselves, to the shared per-member `prefix` keys/values (per layer,
    (M, nh, P, hs) each, positions 0..P-1) and to the imagined tokens already in `cache` (a
    `KVCache`, which then also stores the new ones); returns next-state predictions
    (M, N, S or 1, D) and the new tokens' keys/values per layer (M, nh, N, S, hs).
    """

    def __init__(self, models: list[WorldModel], precision: str = "fp32") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; allowed: {', '.join(PRECISIONS)}")
        cfg = models[0].cfg
        if any(m.cfg != cfg for m in models):
            raise ValueError("ensemble members must share one WorldModelConfig")
        self.cfg, self.M = cfg, len(models)
        self.nh, self.hs = cfg.n_head, cfg.d_model // cfg.n_head
        self.cdt = torch.bfloat16 if precision == "bf16" else torch.float32
        params, _ = stack_module_state(models)
        p = {k: v.detach() for k, v in params.items()}
        # matmul weights pre-transposed (M, in, out) in the compute dtype; biases and norms fp32
        self.w = {k[:-len(".weight")]: v.transpose(1, 2).contiguous().to(self.cdt)
                  for k, v in p.items() if k.endswith(".weight") and v.ndim == 3 and "ln" not in k}
        self.w["head"] = p["head.weight"].transpose(1, 2).contiguous()  # fp32 head, as in WorldModel
        self.b = {k[:-len(".bias")]: v for k, v in p.items() if k.endswith(".bias")}
        self.ln = {k[:-len(".weight")]: (v, p[k[:-len(".weight")] + ".bias"]) for k, v in p.items()
                   if k.endswith(".weight") and ("ln" in k)}
        self.pos = p["pos.weight"]  # (M, C, d_model)
        self._masks: dict = {}

    def new_cache(self, N: int, cap: int) -> KVCache:
        return KVCache(self.cfg.n_layer, self.M, self.nh, N, cap, self.hs, self.cdt, self.pos.device)

    def _linear(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """(M, ..., i) -> (M, ..., o), one batched matmul over members."""
        w = self.w[name]
        y = torch.baddbmm(self.b[name].to(w.dtype).unsqueeze(1), x.reshape(self.M, -1, x.shape[-1]).to(w.dtype), w)
        return y.view(*x.shape[:-1], w.shape[-1])

    def _layer_norm(self, x: torch.Tensor, name: str) -> torch.Tensor:
        w, b = self.ln[name]
        shape = (self.M,) + (1,) * (x.ndim - 2) + (x.shape[-1],)
        return F.layer_norm(x.float(), x.shape[-1:]) * w.view(shape) + b.view(shape)

    def _causal(self, Sq: int, Sk: int, device: torch.device) -> torch.Tensor:
        """(Sq, Sk) bool: the last Sq of Sk tokens each see the keys up to themselves."""
        key = (Sq, Sk, str(device))
        if key not in self._masks:
            self._masks[key] = torch.ones(Sk, Sk, dtype=torch.bool, device=device).tril()[Sk - Sq:]
        return self._masks[key]

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, prefix) -> torch.Tensor:
        """q (M, nh, N, Sq, hs) of the last Sq of the Sk tokens k, v (M, nh, N, Sk, hs) -> (M, N, Sq, C).

        One softmax over the shared prefix's keys and the candidate's own (causal), computed in two
        parts (shared max and normalizer) so that nothing is concatenated; the shared prefix folds
        N into the matmul rows.
        """
        M, nh, N, Sq, hs = q.shape
        Sk = k.shape[-2]
        scale = 1.0 / math.sqrt(hs)
        own = (q @ k.transpose(-2, -1)).float() * scale  # (M, nh, N, Sq, Sk)
        if Sq > 1:
            own = own.masked_fill(~self._causal(Sq, Sk, q.device), float("-inf"))
        if prefix is None or prefix[0].shape[-2] == 0:
            return (torch.softmax(own, dim=-1).to(v.dtype) @ v).permute(0, 2, 3, 1, 4).reshape(M, N, Sq, nh * hs)
        kp, vp = prefix  # (M, nh, P, hs)
        pre = (q.reshape(M, nh, N * Sq, hs) @ kp.transpose(-2, -1)).float() * scale  # (M, nh, N*Sq, P)
        mx = torch.maximum(own.amax(dim=-1), pre.amax(dim=-1).view(M, nh, N, Sq))  # (M, nh, N, Sq)
        e_own = torch.exp(own - mx[..., None])
        e_pre = torch.exp(pre - mx.view(M, nh, N * Sq, 1))
        z = e_own.sum(dim=-1) + e_pre.sum(dim=-1).view(M, nh, N, Sq)  # softmax normalizer
        y = (e_own.to(v.dtype) @ v).float() + (e_pre.to(vp.dtype) @ vp).float().view(M, nh, N, Sq, hs)
        y = y / z[..., None]
        return y.permute(0, 2, 3, 1, 4).reshape(M, N, Sq, nh * hs)  # (M, N, Sq, C)

    @torch.no_grad()
    def forward(self, x: torch.Tensor, pos0: int, prefix: list | None = None, cache: KVCache | None = None,
                last_only: bool = False) -> tuple[torch.Tensor, list]:
        M, N, S, _ = x.shape
        if pos0 + S > self.cfg.context:
            raise ValueError(f"positions {pos0}..{pos0 + S - 1} exceed the model context {self.cfg.context}")
        h = self._linear(x, "embed").float() + self.pos[:, pos0:pos0 + S].unsqueeze(1)  # (M, N, S, C)
        new_kv = []
        L = self.cfg.n_layer
        for i in range(L):
            name = f"blocks.{i}"
            a = self._layer_norm(h, f"{name}.ln_1")
            qkv = self._linear(a, f"{name}.attn.qkv").view(M, N, S, 3, self.nh, self.hs)
            q, k, v = qkv.permute(3, 0, 4, 1, 2, 5).contiguous().unbind(0)  # 3 x (M, nh, N, S, hs), one copy
            new_kv.append((k, v))
            if cache is not None:  # attend to the cached imagined tokens too
                k, v = cache.write(i, k, v)
            if last_only and i == L - 1:  # only the last token's output is needed from here on
                q, h = q[..., -1:, :], h[:, :, -1:]
            y = self._attend(q, k, v, None if prefix is None else prefix[i])
            h = h + self._linear(y, f"{name}.attn.proj").float()
            m = F.gelu(self._linear(self._layer_norm(h, f"{name}.ln_2"), f"{name}.mlp.fc"))
            h = h + self._linear(m, f"{name}.mlp.proj").float()
        if cache is not None:
            cache.n += S
        h = self._layer_norm(h, "ln_f")
        out = torch.baddbmm(self.b["head"].unsqueeze(1), h.reshape(M, -1, h.shape[-1]), self.w["head"])
        return out.view(M, N, h.shape[2], -1), new_kv


class EnsembleDynamics:
    """Learned-ensemble imagined rollouts (see the module docstring). Call `begin(ctx)` every decision."""

    def __init__(self, env: str, models: list[tuple[WorldModel, dict]], policy, horizon: int,
                 context_mode: str = "sliding", precision: str = "fp32", velocity: str = "mean",
                 device: torch.device | str = "cpu") -> None:
        if context_mode not in CONTEXT_MODES:
            raise ValueError(f"unknown context_mode {context_mode!r}; allowed: {', '.join(CONTEXT_MODES)}")
        if not models:
            raise ValueError("need at least one ensemble member")
        self.env, self.H, self.mode, self.velocity = check_env(env), int(horizon), context_mode, velocity
        rungs = {meta["rung"] for _, meta in models}
        if len(rungs) != 1:
            raise ValueError(f"ensemble members must share one rung, got {sorted(rungs)}")
        self.rung = check_rung(rungs.pop())
        self.device = torch.device(device)
        self.models = [m.to(self.device).eval() for m, _ in models]
        self.gpt = StackedGPT(self.models, precision)
        self.C = self.gpt.cfg.context
        if context_mode == "growing" and self.H > self.C:
            raise ValueError(f"growing context needs horizon ({self.H}) <= context ({self.C})")
        f32 = dict(dtype=torch.float32, device=self.device)
        self.mean = torch.stack([torch.as_tensor(meta["norm"]["mean"], **f32) for _, meta in models])  # (M, D)
        self.std = torch.stack([torch.as_tensor(meta["norm"]["std"], **f32) for _, meta in models])    # (M, D)
        self.actor = TorchActor(policy, self.device)
        self.M, self.D = self.mean.shape
        self.state_estimate: torch.Tensor | None = None  # (D,) raw, set by `begin`
        self.base_action: torch.Tensor | None = None     # (A,) pi(state estimate)

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a, np.float32), device=self.device)

    def _norm(self, raw: torch.Tensor) -> torch.Tensor:
        """raw (..., D) -> per-member normalized (M, ..., D)."""
        shape = (self.M,) + (1,) * (raw.ndim - 1) + (self.D,)
        return (raw.unsqueeze(0) - self.mean.view(shape)) / self.std.view(shape)

    def _real_tokens(self, ctx: AsyncContext) -> torch.Tensor:
        """(M, L, in) tokens of the completed real steps."""
        held_n = self._norm(self._t(ctx.held))                                  # (M, L, D)
        ex = lambda a: self._t(a).expand(self.M, *a.shape)  # noqa: E731
        return encode(self.rung, held_n, ex(ctx.stale), ex(ctx.ttr), ex(ctx.actions))

    @torch.no_grad()
    def begin(self, ctx: AsyncContext) -> None:
        """Cache what every candidate shares at this decision: prefix keys/values, state estimate."""
        if ctx.refresh.shape[0] != self.H:
            raise ValueError(f"context looks {ctx.refresh.shape[0]} steps ahead, the planner needs {self.H}")
        self.ctx = ctx
        L = ctx.held.shape[0]
        real = self._real_tokens(ctx) if L else None                             # (M, L, in)
        now = self._t(ctx.now_held)
        if L:  # members' predictions of s_t from the real context, positions 0..L-1
            pred_n, _ = self.gpt.forward(real.unsqueeze(1), 0, last_only=True)  # (M, 1, 1, D)
            pred = (pred_n[:, 0, 0] * self.std + self.mean).mean(dim=0)         # (D,) ensemble mean
            now = torch.where(self._t(ctx.refresh[0]).bool(), now, pred)
        self.state_estimate = now
        self.base_action = self.actor(now)
        self.now_held_n = self._norm(self._t(ctx.now_held))                     # (M, D) buffer at t
        # prefixes: P_k real tokens at positions 0..P_k-1, sliding (per k) or growing (one)
        if self.mode == "recompute":
            self.P = [max(0, min(L, self.C - 1 - k)) for k in range(self.H)]
            self.real_n = real  # (M, L, in) or None: re-fed whole every step
            self.prefix_kv = None
            self.stale_ahead, self.ttr_ahead = self._t(ctx.stale_ahead), self._t(ctx.ttr_ahead)
            self.refresh_ahead = self._t(ctx.refresh).bool()
            return
        if self.mode == "sliding":
            self.P = [max(0, min(L, self.C - 1 - k)) for k in range(self.H)]
        else:
            self.P = [min(L, self.C - self.H)] * self.H
        self.prefix_kv = None
        if max(self.P) > 0:
            Pmax = max(self.P)
            j = np.arange(Pmax)[None, :]
            starts = np.asarray([L - p for p in self.P])[:, None]
            idx = np.minimum(starts + j, L - 1)                                 # (H, Pmax), left-aligned
            rows = self.H if self.mode == "sliding" else 1
            windows = real[:, torch.as_tensor(idx[:rows], device=self.device)]  # (M, rows, Pmax, in)
            _, kv = self.gpt.forward(windows, 0, last_only=True)
            self.prefix_kv = [(k.transpose(1, 2), v.transpose(1, 2)) for k, v in kv]  # (M, rows, nh, Pmax, hs)
        self.stale_ahead, self.ttr_ahead = self._t(ctx.stale_ahead), self._t(ctx.ttr_ahead)
        self.refresh_ahead = self._t(ctx.refresh).bool()
        self.prefixes = [self._prefix(k) for k in range(self.H)]  # per step, reused by every iteration

    def _prefix(self, k: int) -> list | None:
        P = self.P[k]
        if self.prefix_kv is None or P == 0:
            return None
        row = k if self.mode == "sliding" else 0
        return [(kk[:, row, :, :P].contiguous(), vv[:, row, :, :P].contiguous()) for kk, vv in self.prefix_kv]

    @torch.no_grad()
    def rollout(self, residuals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Imagined trajectories: states (H+1, M, N, D) raw, actions (H, M, N, A), returns (M, N)."""
        H, N, _ = residuals.shape
        if H != self.H:
            raise ValueError(f"residuals have horizon {H}, the dynamics {self.H}")
        r = residuals.to(self.device, torch.float32)
        M = self.M
        a = self.actor.clip(self.base_action + r[0]).expand(M, N, -1)           # (M, N, A)
        buf = self.now_held_n[:, None, :].expand(M, N, self.D)                  # (M, N, D)
        states, actions, tokens = [self.state_estimate.expand(M, N, self.D)], [], []
        cache = self.gpt.new_cache(N, H) if self.mode == "growing" else None
        for k in range(H):
            ex = lambda x: x.expand(M, N, self.D)  # noqa: E731
            tok = encode(self.rung, buf, ex(self.stale_ahead[k]), ex(self.ttr_ahead[k]), a)  # (M, N, in)
            if self.mode == "recompute":
                tokens.append(tok)
                S = min(k + 1, self.C - self.P[k])
                window = torch.stack(tokens[-S:], dim=2)                        # (M, N, S, in)
                if self.P[k]:
                    past = self.real_n[:, None, self.real_n.shape[1] - self.P[k]:].expand(M, N, -1, -1)
                    window = torch.cat([past, window], dim=2)                   # (M, N, P_k + S, in)
                pred_n, _ = self.gpt.forward(window, 0, last_only=True)
            elif self.mode == "sliding":
                tokens.append(tok)
                S = min(k + 1, self.C - self.P[k])
                pred_n, _ = self.gpt.forward(torch.stack(tokens[-S:], dim=2), self.P[k], self.prefixes[k], None,
                                             last_only=True)
            else:
                pred_n, _ = self.gpt.forward(tok.unsqueeze(2), self.P[k] + k, self.prefixes[k], cache)
            pred_n = pred_n[:, :, -1]                                           # (M, N, D) s_{t+k+1}
            pred = pred_n * self.std[:, None] + self.mean[:, None]
            states.append(pred)
            actions.append(a)
            if k + 1 < H:  # cutoff: refreshing channels take the member's prediction, the rest hold
                buf = torch.where(self.refresh_ahead[k + 1], pred_n, buf)
                a = self.actor.clip(self.actor(pred) + r[k + 1])
        S_, A_ = torch.stack(states), torch.stack(actions)
        return S_, A_, trajectory_return(self.env, S_, A_, self.velocity)

    def __call__(self, residuals: torch.Tensor) -> torch.Tensor:
        """Pessimistic score: min over members of each candidate's imagined return. (H, N, A) -> (N,)."""
        return self.rollout(residuals)[2].min(dim=0).values

    @torch.no_grad()
    def naive_rollout(self, residuals: torch.Tensor, candidates: list[int] | None = None) -> torch.Tensor:
        """Reference implementation: every (member, candidate) separately, `WorldModel.forward` on the
        whole window at every step (no caching, no batching). Returns (M, n) imagined returns.

        Same semantics as `rollout` (after `begin`), written the plain way; the tests check that
        the two agree and `benchmarks/planner.py` times it. fp32 only.
        """
        ctx = self.ctx
        cand = list(range(residuals.shape[1])) if candidates is None else list(candidates)
        real = self._real_tokens(ctx) if ctx.held.shape[0] else None                # (M, L, in)
        out = torch.zeros(self.M, len(cand))
        for m, model in enumerate(self.models):
            mean, std = self.mean[m], self.std[m]
            for j, n in enumerate(cand):
                r = residuals[:, n].to(self.device, torch.float32)                  # (H, A)
                s = self.state_estimate
                a = self.actor.clip(self.base_action + r[0])
                buf = (self._t(ctx.now_held) - mean) / std
                past = [] if real is None else list(real[m])
                if self.mode == "growing":
                    past = past[len(past) - self.P[0]:] if self.P[0] else []
                imagined, states, acts = [], [s], []
                for k in range(self.H):
                    tok = encode(self.rung, buf, self.stale_ahead[k], self.ttr_ahead[k], a)
                    imagined.append(tok)
                    window = torch.stack(past + imagined)[-self.C:]                    # (<=C, in)
                    pred_n = model(window[None])[0, -1]
                    pred = pred_n * std + mean
                    states.append(pred)
                    acts.append(a)
                    if k + 1 < self.H:
                        buf = torch.where(self.refresh_ahead[k + 1], pred_n, buf)
                        a = self.actor.clip(self.actor(pred) + r[k + 1])
                out[m, j] = trajectory_return(self.env, torch.stack(states), torch.stack(acts), self.velocity)
        return out


def obs_from_state(env: str, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """gymnasium v4 `_get_obs` (default flags) from batched qpos (N, nq) and qvel (N, nv)."""
    check_env(env)
    if env == "Ant-v4":
        return np.concatenate([qpos[:, 2:], qvel], axis=1)
    if env == "Walker2d-v4":
        return np.concatenate([qpos[:, 1:], np.clip(qvel, -10, 10)], axis=1)
    return np.concatenate([qpos[:, 1:], qvel], axis=1)


class SimulatorDynamics:
    """Oracle imagined rollouts on cloned MuJoCo state (the reference planner); see module docstring."""

    SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS

    def __init__(self, env_name: str, env, policy, nthread: int = 0, velocity: str = "mean") -> None:
        self.env_name, self.velocity = check_env(env_name), velocity
        u = env.unwrapped
        self.model, self.frame_skip = u.model, int(u.frame_skip)
        self.nq, self.nv = self.model.nq, self.model.nv
        self.pool = mj_rollout.Rollout(nthread=int(nthread))
        self.datas = [mujoco.MjData(self.model) for _ in range(max(1, int(nthread)))]
        self.actor = TorchActor(policy)
        self.env = env

    def close(self) -> None:
        self.pool.close()

    def begin(self, env=None) -> None:
        """Clone the env's full physics state (and solver warm start) for this decision."""
        d = (env or self.env).unwrapped.data
        self.state0 = np.empty(mujoco.mj_stateSize(self.model, self.SPEC))
        mujoco.mj_getState(self.model, d, self.state0, self.SPEC)
        self.warm0 = d.qacc_warmstart.copy()
        self.obs0 = obs_from_state(self.env_name, d.qpos[None].copy(), d.qvel[None].copy())[0]
        self.state_estimate = torch.as_tensor(self.obs0, dtype=torch.float32)
        self.base_action = self.actor(self.state_estimate)

    def rollout(self, residuals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """states (H+1, N, D), actions (H, N, A), returns (N,)."""
        H, N, _ = residuals.shape
        r = residuals.float()
        state = np.tile(self.state0, (N, 1))
        warm = self.warm0[None]
        obs = torch.as_tensor(self.obs0, dtype=torch.float32).expand(N, -1)
        states, actions = [obs], []
        for k in range(H):
            a = self.actor.clip(self.actor(obs) + r[k])                         # (N, A)
            ctrl = np.repeat(a.double().numpy()[:, None, :], self.frame_skip, axis=1)
            out, _ = self.pool.rollout(self.model, self.datas, state, ctrl, nstep=self.frame_skip,
                                       initial_warmstart=warm)
            warm = None
            state = out[:, -1]
            qpos, qvel = state[:, 1:1 + self.nq], state[:, 1 + self.nq:1 + self.nq + self.nv]
            obs = torch.as_tensor(obs_from_state(self.env_name, qpos, qvel), dtype=torch.float32)
            states.append(obs)
            actions.append(a)
        S_, A_ = torch.stack(states), torch.stack(actions)
        return S_, A_, trajectory_return(self.env_name, S_, A_, self.velocity)

    def __call__(self, residuals: torch.Tensor) -> torch.Tensor:
        return self.rollout(residuals)[2]
