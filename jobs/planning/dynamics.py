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
pass is written out (`StackedGPT`) with batched matmuls over a leading member axis, so every
imagined step is ONE model call for all N candidates x M members (what `vmap(functional_call)`
lowers to; written out because the cached prefix below needs a forward that `WorldModel` does not
have). `StackedGPT` computes the same function with its arithmetic arranged for a CPU (LayerNorm
affines and the attention scale folded into the weights, the prefix folded into per-decision
weights, a candidate's own keys by batched dot products); see its docstring.

What is reused across candidates and CEM iterations (computed once per decision), exactly:
- `context_mode="sliding"` (default, exact): the window is the last C tokens, as in Act 1
  evaluation. Positions are learned and absolute, so the window's slide moves every token's
  position each step and a plain KV cache would be wrong. But under the causal mask the keys and
  values of the real tokens at the window's start depend only on those real tokens, so for each
  step k the prefix (P_k = min(L, C-1-k) real tokens at positions 0..P_k-1) is computed once per
  decision for all k (one batched call) and folded into that step's weights
  (`StackedGPT.make_prefix`: its keys become extra score columns of each layer's qkv matmul, its
  values extra input rows of the attention output projection), shared by every candidate and
  iteration; each candidate only recomputes its k+1 imagined tokens (positions P_k..; their
  embeddings do not depend on the position and are computed once per token), and the last layer
  only the last token's query and MLP. Cost per iteration ~H(H+1)/2 token passes instead of H*C.
- `context_mode="growing"` (approximate, a true KV cache): the real prefix is cut to
  P = min(L, C-H) tokens so that prefix + horizon fits the context without sliding; imagined
  tokens then keep their positions and each step runs one new token per candidate against the
  prefix (folded into weights as above, once per decision) and the candidate's cached keys and
  values (`KVCache`, preallocated, time-major, fp32, reused by every rollout): H token passes per
  iteration. Exact for the model it runs, but the first predictions see C-H real tokens (20 for
  H=12, 7 for H=25) instead of C-1.
- `context_mode="recompute"` (exact, a baseline): the sliding window recomputed in full every
  step (real tokens included), batched over candidates and members; same numbers as "sliding".
- `precision="bf16"`: matmul inputs and weights in bfloat16 (fp32 accumulation in oneDNN/AMX or
  cuBLAS; a matmul after a LayerNorm carries its bias as an extra input row), attention scores
  and probabilities in bf16 where they come out of or go into such matmuls (the softmax itself
  computes in fp32); in fp32: the residual stream, LayerNorm, the attention over a candidate's
  cached keys in the KV-cache step, the token embedding and the output head (as in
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


class KVCache:
    """Preallocated keys and values of the imagined tokens per layer, time-major (cap, M, N, d_model)."""

    def __init__(self, n_layer: int, M: int, N: int, cap: int, d_model: int, dtype: torch.dtype,
                 device: torch.device) -> None:
        self.k = [torch.empty(cap, M, N, d_model, dtype=dtype, device=device) for _ in range(n_layer)]
        self.v = [torch.empty_like(t) for t in self.k]
        self.n = 0  # tokens stored

    def write(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Store the new tokens' k, v (M, N, S, d_model) after the cached ones; return all of them
        as (M, N, n + S, d_model) views."""
        S = k.shape[2]
        self.k[layer][self.n:self.n + S] = k.permute(2, 0, 1, 3)
        self.v[layer][self.n:self.n + S] = v.permute(2, 0, 1, 3)
        return (self.k[layer][:self.n + S].permute(1, 2, 0, 3), self.v[layer][:self.n + S].permute(1, 2, 0, 3))


class StackedGPT:
    """The forward pass of M same-shape `WorldModel`s with stacked weights (leading member axis).

    `forward(x, pos0, prefix, cache)`: new tokens x (M, N, S, in) at positions pos0..pos0+S-1
    attend causally to themselves, to a shared per-member `prefix` (`make_prefix`: P tokens at
    positions 0..P-1, the same for all N) and to the imagined tokens already in `cache` (a
    `KVCache`, which then also stores the new ones); returns next-state predictions
    (M, N, S or 1, D) and the new tokens' k | v per layer (M, N, S, 2 d_model).

    The same function as `WorldModel`, arranged for small batches on a CPU:
    - the LayerNorm affines are folded into the matmul after each norm (qkv, MLP fc, head), and
      the attention scale 1/sqrt(head size) into the query weights;
    - a shared prefix becomes weights: its scores q.k_j = a @ (W_q k_j) + b_q.k_j are extra
      output columns of the qkv matmul (one per head and prefix key), and its values enter the
      output projection as (sum_j p_j v_j) @ W_proj = p @ (V W_proj), extra input rows of it.
      So the prefix costs no extra op, for all N x S query rows at once;
    - a candidate's own keys (at most H): one query (the KV-cache step) by a batched fp32
      dot product (`einsum`) and a multiply-add per key, several (the sliding window) by
      batched matmuls over (M, N, heads); either way the per-head softmax runs over
      [prefix scores, own scores] together, as one softmax over the whole window would;
    - bf16: the matmuls after a LayerNorm (qkv, fc) take their bias as an extra input row, the
      normed input being written as [a, 1, 0, ...] into a buffer kept per shape, which spares
      `baddbmm`'s separate bias pass; the token embedding and the head stay fp32.
    """

    def __init__(self, models: list[WorldModel], precision: str = "fp32") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; allowed: {', '.join(PRECISIONS)}")
        cfg = models[0].cfg
        if any(m.cfg != cfg for m in models):
            raise ValueError("ensemble members must share one WorldModelConfig")
        self.cfg, self.M = cfg, len(models)
        self.C, self.nh, self.hs = cfg.d_model, cfg.n_head, cfg.d_model // cfg.n_head
        self.cdt = torch.bfloat16 if precision == "bf16" else torch.float32
        params, _ = stack_module_state(models)
        p = {k: v.detach().float() for k, v in params.items()}
        wt = lambda name: p[name + ".weight"].transpose(1, 2)  # noqa: E731  (M, in, out)

        def fold(ln: str | None, name: str, scale: torch.Tensor | None = None):
            """Weights (M, in, out) and bias (M, 1, out) of `name` with LayerNorm `ln`'s affine folded in."""
            w, b = wt(name), p[name + ".bias"]
            if ln is not None:  # (xhat * g + beta) @ w + b = xhat @ (g[:, None] * w) + (beta @ w + b)
                g, beta = p[ln + ".weight"], p[ln + ".bias"]
                b = b + torch.einsum("mi,mio->mo", beta, w)
                w = g[:, :, None] * w
            if scale is not None:
                w, b = w * scale, b * scale
            return w.contiguous(), b[:, None, :].contiguous()

        q_scale = torch.ones(3 * self.C, device=p["pos.weight"].device)
        q_scale[:self.C] = 1.0 / math.sqrt(self.hs)
        self.master = []  # fp32, per layer: qkv, attn proj, fc, mlp proj
        for i in range(cfg.n_layer):
            n = f"blocks.{i}"
            self.master.append([fold(f"{n}.ln_1", f"{n}.attn.qkv", q_scale), fold(None, f"{n}.attn.proj"),
                                fold(f"{n}.ln_2", f"{n}.mlp.fc"), fold(None, f"{n}.mlp.proj")])
        self.layers = [[self._after_norm(*mats[0]), self._cast(*mats[1]), self._after_norm(*mats[2]),
                        self._cast(*mats[3])] for mats in self.master]
        self.embed = fold(None, "embed")  # fp32, like the head: the fed-back states stay exact
        self.head = fold("ln_f", "head")
        self.pos = p["pos.weight"]  # (M, C, d_model)
        self._ones = torch.ones(self.C, device=self.pos.device)
        self._zeros = torch.zeros(self.C, device=self.pos.device)
        self._masks: dict = {}
        self._bufs: dict = {}

    AUG = 32  # bf16: extra input columns of the after-norm matmuls, [1, 0, ...] (an AMX tile's depth)

    def _cast(self, w: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return w.to(self.cdt), b.to(self.cdt)

    def _after_norm(self, w: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """bf16: (M, C, o), (M, 1, o) -> (M, C + AUG, o) with the bias as row C: the normed input,
        written as `[a, 1, 0, ...]` (`_normed`), then needs no bias pass (baddbmm's costs ~1/3)."""
        if self.cdt == torch.float32:
            return w, b
        pad = torch.zeros(w.shape[0], self.AUG - 1, w.shape[2], dtype=w.dtype, device=w.device)
        return torch.cat([w, b, pad], dim=1).to(self.cdt), None

    def _normed(self, h: torch.Tensor) -> torch.Tensor:
        """LayerNorm(h) as the input of an `_after_norm` matmul: fp32 as is; bf16 as
        [LayerNorm(h), 1, 0, ...] (M, ..., C + AUG), written into a buffer kept per shape."""
        if self.cdt == torch.float32:
            return self._norm(h)
        key = tuple(h.shape)
        buf = self._bufs.get(key)
        if buf is None:
            if len(self._bufs) > 64:  # a handful of shapes recur (one per window length); bound the rest
                self._bufs.clear()
            buf = torch.zeros(*h.shape[:-1], self.C + self.AUG, dtype=self.cdt, device=h.device)
            buf[..., self.C] = 1.0
            self._bufs[key] = buf
        buf[..., :self.C] = self._norm(h)
        return buf

    def _norm(self, h: torch.Tensor) -> torch.Tensor:
        """LayerNorm without affine (folded into the next matmul); identity weights are passed
        because that path of `F.layer_norm` is the faster one on CPU."""
        return F.layer_norm(h, (self.C,), self._ones, self._zeros)

    def new_cache(self, N: int, cap: int) -> KVCache:
        return KVCache(self.cfg.n_layer, self.M, N, cap, self.C, torch.float32, self.pos.device)

    @staticmethod
    def _mm(x: torch.Tensor, wb: tuple[torch.Tensor, torch.Tensor | None]) -> torch.Tensor:
        """(M, ..., i) -> (M, ..., o): x @ w + b, one batched matmul over members (b None: in w)."""
        w, b = wb
        x2 = x.reshape(x.shape[0], -1, x.shape[-1])
        y = torch.bmm(x2, w) if b is None else torch.baddbmm(b, x2, w)
        return y.view(*x.shape[:-1], w.shape[-1])

    def embed_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Token embedding (M, ..., in) -> (M, ..., d_model), fp32 (position-free, so reusable)."""
        return self._mm(x.float(), self.embed)

    @torch.inference_mode()
    def make_prefix(self, kv: list[torch.Tensor]) -> list:
        """Shared tokens' k | v per layer (M, P, 2 d_model) -> per layer (qkv, proj) weights for
        `forward(..., prefix=...)`: the qkv matmul with nh*P score columns appended (column
        3C + h*P + j gives head h's scaled score of prefix key j), and the output projection with
        nh*P input rows appended (row C + h*P + j: v_j's head-h part times W_proj's head-h rows)."""
        M, nh, hs, C = self.M, self.nh, self.hs, self.C
        out = []
        for t, ((w_qkv, b_qkv), (w_proj, _), _, _), (qkv, proj, _, _) in zip(kv, self.master, self.layers, strict=True):
            P = t.shape[1]
            k = t[..., :C].float().reshape(M, P, nh, hs)
            v = t[..., C:].float().reshape(M, P, nh, hs)
            w_s = torch.einsum("mchd,mjhd->mchj", w_qkv[:, :, :C].reshape(M, C, nh, hs), k).reshape(M, C, nh * P)
            b_s = torch.einsum("mhd,mjhd->mhj", b_qkv[:, 0, :C].reshape(M, nh, hs), k).reshape(M, 1, nh * P)
            w_v = torch.einsum("mjhd,mhdo->mhjo", v, w_proj.reshape(M, nh, hs, C)).reshape(M, nh * P, C)
            w_s, b_s = self._after_norm(w_s, b_s)
            out.append(((torch.cat([qkv[0], w_s], 2), None if b_s is None else torch.cat([qkv[1], b_s], 2)),
                        (torch.cat([proj[0], w_v.to(self.cdt)], 1), proj[1])))
        return out

    def _causal(self, Sq: int, T: int, device: torch.device) -> torch.Tensor:
        """(Sq, T) bool, True where masked: the last Sq of T tokens each see the keys up to themselves."""
        key = (Sq, T, str(device))
        if key not in self._masks:
            self._masks[key] = ~torch.ones(T, T, dtype=torch.bool, device=device).tril()[T - Sq:]
        return self._masks[key]

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, s_pre: torch.Tensor | None) -> torch.Tensor:
        """Queries q (M, N, Sq, C) of the last Sq of the T own tokens k, v (M, N, T, C) (any strides),
        and their prefix scores s_pre (M, N, Sq, nh*P) or None -> the input of the output
        projection (M, N, Sq, C [+ nh*P]): [sum_t p_t v_t over own keys (heads side by side), p_prefix].

        One softmax per head over [prefix keys, own keys] (the scores are concatenated: small)."""
        M, N, Sq, C = q.shape
        T, nh, hs = k.shape[2], self.nh, self.hs
        heads = lambda t: t.reshape(M, N, t.shape[2], nh, hs).transpose(2, 3)  # noqa: E731  (M, N, nh, S, hs)
        if Sq == 1:  # one query against a few own keys (the KV-cache step): fp32, MKL's small batched gemm
            s_own = torch.einsum("mnhd,mnthd->mnht", q.float().reshape(M, N, nh, hs), k.float().reshape(M, N, T, nh, hs))
            s_own = s_own.unsqueeze(3)                                                   # (M, N, nh, 1, T)
        else:  # a causal block per candidate: batched matmuls over (M, N, nh), head-major copies
            s_own = torch.matmul(heads(q).contiguous(), heads(k.to(q.dtype)).contiguous().transpose(-1, -2))
            s_own.masked_fill_(self._causal(Sq, T, q.device), float("-inf"))            # (M, N, nh, Sq, T)
        P = 0 if s_pre is None else s_pre.shape[-1] // nh
        s = s_own if not P else torch.cat([s_pre.reshape(M, N, Sq, nh, P).transpose(2, 3), s_own], dim=-1)
        p = torch.softmax(s, dim=-1)  # (M, N, nh, Sq, P + T); fp32 inside, bf16 out for bf16 scores
        p_own = p[..., P:]                                                               # (M, N, nh, Sq, T)
        out = torch.empty(M, N, Sq, C + nh * P, dtype=self.cdt, device=q.device)
        if Sq == 1:  # y = sum_t p_t v_t, one fused multiply-add per own token
            p_own = p_own.float().reshape(M, N, nh, T, 1)
            vv = v.reshape(M, N, T, nh, hs)
            y = p_own[:, :, :, 0] * vv[:, :, 0]
            for t in range(1, T):
                y.addcmul_(p_own[:, :, :, t], vv[:, :, t])
            out[..., :C] = y.view(M, N, 1, C)
        else:
            y = torch.matmul(p_own.to(v.dtype), heads(v).contiguous())                  # (M, N, nh, Sq, hs)
            out[..., :C].view(M, N, Sq, nh, hs).copy_(y.transpose(2, 3))
        if P:
            out[..., C:].view(M, N, Sq, nh, P).copy_(p[..., :P].transpose(2, 3))
        return out

    @torch.inference_mode()
    def forward(self, x: torch.Tensor, pos0: int, prefix: list | None = None, cache: KVCache | None = None,
                last_only: bool = False, embedded: bool = False) -> tuple[torch.Tensor, list]:
        """x: tokens (M, N, S, in), or their `embed_tokens` (M, N, S, d_model) when `embedded`."""
        M, N, S, _ = x.shape
        if pos0 + S > self.cfg.context:
            raise ValueError(f"positions {pos0}..{pos0 + S - 1} exceed the model context {self.cfg.context}")
        C, L = self.C, self.cfg.n_layer
        h = (x.float() if embedded else self.embed_tokens(x)) + self.pos[:, pos0:pos0 + S].unsqueeze(1)
        new_kv = []
        for i, (w_qkv, w_proj, w_fc, w_mp) in enumerate(self.layers):
            if prefix is not None:  # the prefix's scores and values folded into these two matmuls
                w_qkv, w_proj = prefix[i]
            qkv = self._mm(self._normed(h), w_qkv)                                      # (M, N, S, 3C [+ nh*P])
            kv = qkv[..., C:3 * C]
            new_kv.append(kv)
            k, v = kv[..., :C], kv[..., C:]
            if cache is not None:  # attend to the cached imagined tokens too
                k, v = cache.write(i, k, v)
            q, s_pre = qkv[..., :C], (qkv[..., 3 * C:] if prefix is not None else None)
            if last_only and i == L - 1:  # only the last token's output is needed from here on
                q, h = q[:, :, -1:], h[:, :, -1:]
                s_pre = None if s_pre is None else s_pre[:, :, -1:]
            h = h + self._mm(self._attend(q, k, v, s_pre), w_proj)
            h += self._mm(F.gelu(self._mm(self._normed(h), w_fc)), w_mp)
        if cache is not None:
            cache.n += S
        out = self._mm(self._norm(h), self.head)
        return out, new_kv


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
        self._cache: KVCache | None = None               # growing: reused by every rollout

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

    @torch.inference_mode()
    def begin(self, ctx: AsyncContext) -> None:
        """Cache what every candidate shares at this decision: the state estimate and the prefix
        folded into per-step weights (`StackedGPT.make_prefix`)."""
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
        self.stale_ahead, self.ttr_ahead = self._t(ctx.stale_ahead), self._t(ctx.ttr_ahead)
        self.refresh_ahead = self._t(ctx.refresh).bool()
        # prefixes: P_k real tokens at positions 0..P_k-1, sliding (per k) or growing (one)
        if self.mode == "growing":
            self.P = [min(L, self.C - self.H)] * self.H
        else:
            self.P = [max(0, min(L, self.C - 1 - k)) for k in range(self.H)]
        if self.mode == "recompute":
            self.real_n = real  # (M, L, in) or None: re-fed whole every step
            return
        self.prefixes = [None] * self.H  # per step, reused by every candidate and iteration
        if max(self.P) > 0:
            Pmax = max(self.P)
            j = np.arange(Pmax)[None, :]
            starts = np.asarray([L - p for p in self.P])[:, None]
            idx = np.minimum(starts + j, L - 1)                                 # (H, Pmax), left-aligned
            rows = self.H if self.mode == "sliding" else 1
            windows = real[:, torch.as_tensor(idx[:rows], device=self.device)]  # (M, rows, Pmax, in)
            _, kv = self.gpt.forward(windows, 0, last_only=True)                # per layer (M, rows, Pmax, 2C)
            for k in range(self.H):
                if self.mode == "sliding" or k == 0:
                    row = k if self.mode == "sliding" else 0
                    pre = self.gpt.make_prefix([t[:, row, :self.P[k]] for t in kv]) if self.P[k] else None
                self.prefixes[k] = pre

    @torch.inference_mode()
    def rollout(self, residuals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Imagined trajectories: states (H+1, M, N, D) raw, actions (H, M, N, A), returns (M, N)."""
        H, N, _ = residuals.shape
        if H != self.H:
            raise ValueError(f"residuals have horizon {H}, the dynamics {self.H}")
        r = residuals.to(self.device, torch.float32)
        M, D = self.M, self.D
        a = self.actor.clip(self.base_action + r[0]).expand(M, N, -1)           # (M, N, A)
        buf = self.now_held_n[:, None, :].expand(M, N, D)                       # (M, N, D)
        states, actions, tokens = [self.state_estimate.expand(M, N, D)], [], []
        cache = None
        if self.mode == "growing":  # preallocated once per candidate count, reused by every rollout
            if self._cache is None or self._cache.k[0].shape[2] != N:
                self._cache = self.gpt.new_cache(N, H)
            cache, cache.n = self._cache, 0
        emb = None
        if self.mode == "sliding":  # embeddings are position-free: each token is embedded once
            emb = torch.empty(M, N, H, self.gpt.C, device=self.device)
        std, mean = self.std[:, None], self.mean[:, None]
        for k in range(H):
            ex = lambda x: x.expand(M, N, D)  # noqa: E731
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
                emb[:, :, k] = self.gpt.embed_tokens(tok)
                S = min(k + 1, self.C - self.P[k])
                pred_n, _ = self.gpt.forward(emb[:, :, k + 1 - S:k + 1], self.P[k], self.prefixes[k], None,
                                             last_only=True, embedded=True)
            else:
                pred_n, _ = self.gpt.forward(tok.unsqueeze(2), self.P[k] + k, self.prefixes[k], cache)
            pred_n = pred_n[:, :, -1]                                           # (M, N, D) s_{t+k+1}
            pred = pred_n * std + mean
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
