"""M same-shape `WorldModel`s as one batched forward pass, with a shared prefix and a KV cache.

`StackedGPT(models, precision).forward(x, pos0, prefix, cache)`: new tokens x (M, N, S, in) at
positions pos0..pos0+S-1 attend causally to themselves, to a shared per-member `prefix`
(`make_prefix`: P tokens at positions 0..P-1, the same for all N) and to the tokens already in
`cache` (a `KVCache`, which then also stores the new ones); returns next-state predictions
(M, N, S or 1, D) and the new tokens' k | v per layer (M, N, S, 2 d_model). The function is
`WorldModel`'s (fp32: to rounding; bf16: matmul inputs in bfloat16, residual stream, LayerNorm,
token embedding and head in fp32).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch.func import stack_module_state

from jobs.models.gpt import WorldModel
from jobs.names import PRECISIONS, check

Linear = tuple[torch.Tensor, torch.Tensor | None]  # weights (M, in, out), bias (M, 1, out) or None (in the weights)


class KVCache:
    """Preallocated keys and values of the cached tokens per layer, time-major (cap, M, N, d_model)."""

    def __init__(self, n_layer: int, M: int, N: int, cap: int, d_model: int, dtype: torch.dtype,
                 device: torch.device) -> None:
        self.k = [torch.empty(cap, M, N, d_model, dtype=dtype, device=device) for _ in range(n_layer)]
        self.v = [torch.empty_like(keys) for keys in self.k]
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

    The same function as `WorldModel`, arranged for small batches on a CPU:
    - the LayerNorm affines are folded into the matmul after each norm (qkv, MLP fc, head), and
      the attention scale 1/sqrt(head size) into the query weights;
    - a shared prefix becomes weights: its scores q.k_j = a @ (W_q k_j) + b_q.k_j are extra
      output columns of the qkv matmul (one per head and prefix key), and its values enter the
      output projection as (sum_j p_j v_j) @ W_proj = p @ (V W_proj), extra input rows of it.
      So the prefix costs no extra op, for all N x S query rows at once;
    - a candidate's own keys (at most H): one query (the KV-cache step) by a batched fp32
      dot product (`einsum`) and a multiply-add per key (on a GPU one batched contraction
      instead, `batched_single_query`), several (the sliding window) by
      batched matmuls over (M, N, heads); either way the per-head softmax runs over
      [prefix scores, own scores] together, as one softmax over the whole window would;
    - bf16: the matmuls after a LayerNorm (qkv, fc) take their bias as an extra input row, the
      normed input being written as [a, 1, 0, ...] into a buffer kept per shape, which spares
      `baddbmm`'s separate bias pass; the token embedding and the head stay fp32.
    """

    BIAS_PAD = 32  # bf16: extra input columns of the after-norm matmuls, [1, 0, ...] (an AMX tile's depth)

    def __init__(self, models: list[WorldModel], precision: str = "fp32") -> None:
        check("precision", precision, PRECISIONS)
        cfg = models[0].cfg
        if any(m.cfg != cfg for m in models):
            raise ValueError("ensemble members must share one WorldModelConfig")
        self.cfg, self.M = cfg, len(models)
        self.d_model, self.n_head, self.head_size = cfg.d_model, cfg.n_head, cfg.d_model // cfg.n_head
        self.compute_dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        stacked, _ = stack_module_state(models)
        params = {name: value.detach().float() for name, value in stacked.items()}

        def fold(ln: str | None, name: str, scale: torch.Tensor | None = None) -> Linear:
            """Weights (M, in, out) and bias (M, 1, out) of `name` with LayerNorm `ln`'s affine folded in."""
            w, b = params[name + ".weight"].transpose(1, 2), params[name + ".bias"]
            if ln is not None:  # (xhat * g + beta) @ w + b = xhat @ (g[:, None] * w) + (beta @ w + b)
                g, beta = params[ln + ".weight"], params[ln + ".bias"]
                b = b + torch.einsum("mi,mio->mo", beta, w)
                w = g[:, :, None] * w
            if scale is not None:
                w, b = w * scale, b * scale
            return w.contiguous(), b[:, None, :].contiguous()

        C = self.d_model
        q_scale = torch.ones(3 * C, device=params["pos.weight"].device)
        q_scale[:C] = 1.0 / math.sqrt(self.head_size)
        self.master: list[list[Linear]] = []  # fp32, per layer: qkv, attn proj, fc, mlp proj
        for i in range(cfg.n_layer):
            n = f"blocks.{i}"
            self.master.append([fold(f"{n}.ln_1", f"{n}.attn.qkv", q_scale), fold(None, f"{n}.attn.proj"),
                                fold(f"{n}.ln_2", f"{n}.mlp.fc"), fold(None, f"{n}.mlp.proj")])
        self.layers = [[self._after_norm(*mats[0]), self._cast(*mats[1]), self._after_norm(*mats[2]),
                        self._cast(*mats[3])] for mats in self.master]
        self.embed = fold(None, "embed")  # fp32, like the head: the fed-back states stay exact
        self.head = fold("ln_f", "head")
        self.pos = params["pos.weight"]  # (M, context, d_model)
        self._ones = torch.ones(C, device=self.pos.device)
        self._zeros = torch.zeros(C, device=self.pos.device)
        self._masks: dict[tuple, torch.Tensor] = {}
        self._bufs: dict[tuple, torch.Tensor] = {}
        # one query against its own cached keys: a per-key multiply-add loop on the CPU, one batched
        # contraction on a GPU (where each loop step would be a kernel launch)
        self.batched_single_query = self.pos.device.type != "cpu"

    def _cast(self, w: torch.Tensor, b: torch.Tensor) -> Linear:
        return w.to(self.compute_dtype), b.to(self.compute_dtype)

    def _after_norm(self, w: torch.Tensor, b: torch.Tensor) -> Linear:
        """bf16: (M, C, o), (M, 1, o) -> (M, C + BIAS_PAD, o) with the bias as row C: the normed
        input, written as `[a, 1, 0, ...]` (`_normed`), then needs no bias pass (baddbmm's costs ~1/3)."""
        if self.compute_dtype == torch.float32:
            return w, b
        pad = torch.zeros(w.shape[0], self.BIAS_PAD - 1, w.shape[2], dtype=w.dtype, device=w.device)
        return torch.cat([w, b, pad], dim=1).to(self.compute_dtype), None

    def _normed(self, h: torch.Tensor) -> torch.Tensor:
        """LayerNorm(h) as the input of an `_after_norm` matmul: fp32 as is; bf16 as
        [LayerNorm(h), 1, 0, ...] (M, ..., C + BIAS_PAD), written into a buffer kept per shape."""
        if self.compute_dtype == torch.float32:
            return self._norm(h)
        key = tuple(h.shape)
        buf = self._bufs.get(key)
        if buf is None:
            if len(self._bufs) > 64:  # a handful of shapes recur (one per window length); bound the rest
                self._bufs.clear()
            buf = torch.zeros(*h.shape[:-1], self.d_model + self.BIAS_PAD, dtype=self.compute_dtype, device=h.device)
            buf[..., self.d_model] = 1.0
            self._bufs[key] = buf
        buf[..., :self.d_model] = self._norm(h)
        return buf

    def _norm(self, h: torch.Tensor) -> torch.Tensor:
        """LayerNorm without affine (folded into the next matmul); identity weights are passed
        because that path of `F.layer_norm` is the faster one on CPU."""
        return F.layer_norm(h, (self.d_model,), self._ones, self._zeros)

    def new_cache(self, N: int, cap: int) -> KVCache:
        return KVCache(self.cfg.n_layer, self.M, N, cap, self.d_model, torch.float32, self.pos.device)

    @staticmethod
    def _mm(x: torch.Tensor, linear: Linear) -> torch.Tensor:
        """(M, ..., i) -> (M, ..., o): x @ w + b, one batched matmul over members (b None: in w)."""
        w, b = linear
        x2 = x.reshape(x.shape[0], -1, x.shape[-1])
        y = torch.bmm(x2, w) if b is None else torch.baddbmm(b, x2, w)
        return y.view(*x.shape[:-1], w.shape[-1])

    def embed_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Token embedding (M, ..., in) -> (M, ..., d_model), fp32 (position-free, so reusable)."""
        return self._mm(x.float(), self.embed)

    @torch.inference_mode()
    def make_prefix(self, kv: list[torch.Tensor]) -> list[tuple[Linear, Linear]]:
        """Shared tokens' k | v per layer (M, P, 2 d_model) -> per layer (qkv, proj) weights for
        `forward(..., prefix=...)`: the qkv matmul with nh*P score columns appended (column
        3C + h*P + j gives head h's scaled score of prefix key j), and the output projection with
        nh*P input rows appended (row C + h*P + j: v_j's head-h part times W_proj's head-h rows)."""
        M, nh, hs, C = self.M, self.n_head, self.head_size, self.d_model
        out = []
        for layer_kv, ((w_qkv, b_qkv), (w_proj, _), _, _), (qkv, proj, _, _) in zip(kv, self.master, self.layers,
                                                                                   strict=True):
            n_prefix = layer_kv.shape[1]
            k = layer_kv[..., :C].float().reshape(M, n_prefix, nh, hs)
            v = layer_kv[..., C:].float().reshape(M, n_prefix, nh, hs)
            w_s = torch.einsum("mchd,mjhd->mchj", w_qkv[:, :, :C].reshape(M, C, nh, hs), k).reshape(M, C, nh * n_prefix)
            b_s = torch.einsum("mhd,mjhd->mhj", b_qkv[:, 0, :C].reshape(M, nh, hs), k).reshape(M, 1, nh * n_prefix)
            w_v = torch.einsum("mjhd,mhdo->mhjo", v, w_proj.reshape(M, nh, hs, C)).reshape(M, nh * n_prefix, C)
            w_s, b_s = self._after_norm(w_s, b_s)
            out.append(((torch.cat([qkv[0], w_s], 2), None if b_s is None else torch.cat([qkv[1], b_s], 2)),
                        (torch.cat([proj[0], w_v.to(self.compute_dtype)], 1), proj[1])))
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
        T, nh, hs = k.shape[2], self.n_head, self.head_size

        def heads(x: torch.Tensor) -> torch.Tensor:  # (M, N, S, C) -> (M, N, nh, S, hs)
            return x.reshape(M, N, x.shape[2], nh, hs).transpose(2, 3)

        if Sq == 1:  # one query against a few own keys (the KV-cache step): fp32, MKL's small batched gemm
            s_own = torch.einsum("mnhd,mnthd->mnht", q.float().reshape(M, N, nh, hs), k.float().reshape(M, N, T, nh, hs))
            s_own = s_own.unsqueeze(3)                                                   # (M, N, nh, 1, T)
        else:  # a causal block per candidate: batched matmuls over (M, N, nh), head-major copies
            s_own = torch.matmul(heads(q).contiguous(), heads(k.to(q.dtype)).contiguous().transpose(-1, -2))
            s_own.masked_fill_(self._causal(Sq, T, q.device), float("-inf"))            # (M, N, nh, Sq, T)
        n_prefix = 0 if s_pre is None else s_pre.shape[-1] // nh
        s = s_own if not n_prefix else torch.cat([s_pre.reshape(M, N, Sq, nh, n_prefix).transpose(2, 3), s_own], dim=-1)
        p = torch.softmax(s, dim=-1)  # (M, N, nh, Sq, P + T); fp32 inside, bf16 out for bf16 scores
        p_own = p[..., n_prefix:]                                                        # (M, N, nh, Sq, T)
        out = torch.empty(M, N, Sq, C + nh * n_prefix, dtype=self.compute_dtype, device=q.device)
        if Sq == 1 and self.batched_single_query:  # y = sum_t p_t v_t as one batched contraction (GPU)
            y = torch.einsum("mnht,mnthd->mnhd", p_own.float().reshape(M, N, nh, T), v.float().reshape(M, N, T, nh, hs))
            out[..., :C] = y.reshape(M, N, 1, C)
        elif Sq == 1:  # y = sum_t p_t v_t, one fused multiply-add per own token (CPU: the faster way here)
            p_own = p_own.float().reshape(M, N, nh, T, 1)
            v_heads = v.reshape(M, N, T, nh, hs)
            y = p_own[:, :, :, 0] * v_heads[:, :, 0]
            for t in range(1, T):
                y.addcmul_(p_own[:, :, :, t], v_heads[:, :, t])
            out[..., :C] = y.view(M, N, 1, C)
        else:
            y = torch.matmul(p_own.to(v.dtype), heads(v).contiguous())                  # (M, N, nh, Sq, hs)
            out[..., :C].view(M, N, Sq, nh, hs).copy_(y.transpose(2, 3))
        if n_prefix:
            out[..., C:].view(M, N, Sq, nh, n_prefix).copy_(p[..., :n_prefix].transpose(2, 3))
        return out

    @torch.inference_mode()
    def forward(self, x: torch.Tensor, pos0: int, prefix: list | None = None, cache: KVCache | None = None,
                last_only: bool = False, embedded: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x: tokens (M, N, S, in), or their `embed_tokens` (M, N, S, d_model) when `embedded`."""
        M, N, S, _ = x.shape
        if pos0 + S > self.cfg.context:
            raise ValueError(f"positions {pos0}..{pos0 + S - 1} exceed the model context {self.cfg.context}")
        C, n_layer = self.d_model, self.cfg.n_layer
        h = (x.float() if embedded else self.embed_tokens(x)) + self.pos[:, pos0:pos0 + S].unsqueeze(1)
        new_kv = []
        for i, (w_qkv, w_proj, w_fc, w_mp) in enumerate(self.layers):
            if prefix is not None:  # the prefix's scores and values folded into these two matmuls
                w_qkv, w_proj = prefix[i]
            qkv = self._mm(self._normed(h), w_qkv)                                      # (M, N, S, 3C [+ nh*P])
            kv = qkv[..., C:3 * C]
            new_kv.append(kv)
            k, v = kv[..., :C], kv[..., C:]
            if cache is not None:  # attend to the cached tokens too
                k, v = cache.write(i, k, v)
            q, s_pre = qkv[..., :C], (qkv[..., 3 * C:] if prefix is not None else None)
            if last_only and i == n_layer - 1:  # only the last token's output is needed from here on
                q, h = q[:, :, -1:], h[:, :, -1:]
                s_pre = None if s_pre is None else s_pre[:, :, -1:]
            h = h + self._mm(self._attend(q, k, v, s_pre), w_proj)
            h += self._mm(torch.ops.aten.gelu_(self._mm(self._normed(h), w_fc)), w_mp)  # GELU in place: one buffer less
        if cache is not None:
            cache.n += S
        out = self._mm(self._norm(h), self.head)
        return out, new_kv
