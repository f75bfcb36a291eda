"""CEM planner (jobs.planning.cem) and imagined rollouts (jobs.planning.ensemble, jobs.planning.simulator)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from jobs.envs.mujoco import make_env
from jobs.envs.rewards import trajectory_return
from jobs.models.gpt import WorldModel, WorldModelConfig
from jobs.models.stacked import StackedGPT
from jobs.planning.cem import CEMConfig, cem_optimize, cem_plan, sample_residuals, shift
from jobs.planning.dynamics import AsyncContext, TorchActor
from jobs.planning.ensemble import EnsembleDynamics
from jobs.planning.simulator import SimulatorDynamics
from jobs.policy import ActorNet, Policy
from jobs.sensing.rungs import token_dim

pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------------------------------------
# CEM on a known system: two decoupled 1-D double integrators, quadratic cost.

DT, RHO, H = 0.1, 0.01, 8
S0 = np.array([[0.05, -0.2], [-0.04, 0.15]])  # (A, 2): (x0, v0) of each integrator


def di_returns(r: torch.Tensor) -> torch.Tensor:
    """residuals = controls (H, N, A) -> returns (N,): -sum_k x_{k+1}^2 + 0.1 v_{k+1}^2 + rho u_k^2."""
    x = torch.as_tensor(S0[:, 0], dtype=torch.float64).expand(r.shape[1], -1)
    v = torch.as_tensor(S0[:, 1], dtype=torch.float64).expand(r.shape[1], -1)
    ret = torch.zeros(r.shape[1], dtype=torch.float64)
    for u in r.double():  # (N, A) per step: the exact discretization of a constant control
        x, v = x + DT * v + 0.5 * DT * DT * u, v + DT * u
        ret = ret - (x**2 + 0.1 * v**2 + RHO * u**2).sum(-1)
    return ret


def di_optimum(beta: float) -> np.ndarray:
    """The optimal bounded open-loop sequence (H, A): a convex QP, solved to 1e-12 by L-BFGS-B."""
    f = lambda u: -float(di_returns(torch.as_tensor(u.reshape(H, 1, 2))))  # noqa: E731
    res = minimize(f, np.zeros(2 * H), method="L-BFGS-B", bounds=[(-beta, beta)] * (2 * H),
                   options={"ftol": 1e-15, "gtol": 1e-12})
    return res.x.reshape(H, 2)


def test_cem_finds_the_unconstrained_optimum():
    u_star = di_optimum(1.0)  # |u*| <= 0.53: the bound is inactive, this is the closed-form LQ optimum
    assert np.abs(u_star).max() < 0.6
    cfg = CEMConfig(candidates=256, elites=50, horizon=H, beta=1.0, iterations=30, min_std=0.0)
    res = cem_optimize(di_returns, torch.zeros(H, 2), cfg, torch.Generator().manual_seed(0))
    assert np.abs(res.plan.numpy() - u_star).max() < 5e-3
    j_star = float(di_returns(torch.as_tensor(u_star)[:, None]))
    assert float(di_returns(res.plan[:, None])) == pytest.approx(j_star, abs=1e-6)


def test_cem_respects_the_residual_bound_and_finds_the_bounded_optimum():
    beta = 0.3  # the first controls of integrator 0 (0.52, 0.41) are clipped at the optimum
    u_star = di_optimum(beta)
    assert np.isclose(np.abs(u_star).max(), beta)
    seen = []

    def scored(r):
        seen.append(float(r.abs().max()))
        return di_returns(r)

    cfg = CEMConfig(candidates=256, elites=50, horizon=H, beta=beta, iterations=30, min_std=0.0)
    res = cem_optimize(scored, torch.zeros(H, 2), cfg, torch.Generator().manual_seed(1))
    assert max(seen) <= np.float32(beta)
    assert np.abs(res.plan.numpy() - u_star).max() < 5e-3


def test_cem_paper_budget_gets_most_of_the_improvement():
    u_star = di_optimum(1.0)
    j0, j_star = float(di_returns(torch.zeros(H, 1, 2))), float(di_returns(torch.as_tensor(u_star)[:, None]))
    res = cem_optimize(di_returns, torch.zeros(H, 2), CEMConfig(candidates=256, elites=50, iterations=5, horizon=H, beta=1.0), torch.Generator().manual_seed(0))
    gain = (float(di_returns(res.plan[:, None])) - j0) / (j_star - j0)
    assert gain > 0.95


def test_cem_plan_warm_start_shift_and_determinism():
    cfg = CEMConfig(candidates=32, elites=8, iterations=3, horizon=H, beta=1.0)
    first, nxt = cem_plan(di_returns, torch.zeros(H, 2), cfg, torch.Generator().manual_seed(3))
    plan = cem_optimize(di_returns, torch.zeros(H, 2), cfg, torch.Generator().manual_seed(3)).plan
    assert torch.equal(first, plan[0]) and torch.equal(nxt, shift(plan))
    assert torch.equal(nxt[-1], torch.zeros(2)) and torch.equal(nxt[:-1], plan[1:])
    _, cold = cem_plan(di_returns, torch.zeros(H, 2), replace(cfg, warm_start=False), torch.Generator().manual_seed(3))
    assert torch.equal(cold, torch.zeros(H, 2))


def test_sample_residuals_time_major_clipped_and_keeps_mean():
    mean = torch.full((5, 3), 0.5)
    r = sample_residuals(mean, torch.ones(5, 3), 64, 0.3, torch.Generator().manual_seed(0), keep_mean=True)
    assert r.shape == (5, 64, 3) and float(r.abs().max()) <= np.float32(0.3)
    assert torch.equal(r[:, 0], torch.full((5, 3), 0.3))


def test_cem_config_rejects_bad_values():
    with pytest.raises(ValueError, match="elites"):
        CEMConfig(candidates=10, elites=20, iterations=5, horizon=12, beta=0.3)
    with pytest.raises(ValueError, match="beta"):
        CEMConfig(candidates=256, elites=50, iterations=5, horizon=12, beta=0.0)


# ---------------------------------------------------------------------------------------------
# Learned-ensemble dynamics: batched and cached == the plain per-candidate loop.

D, A = 17, 6
ENV = "HalfCheetah-v4"


def tiny_models(rung: str, context: int = 8, n: int = 3, seed: int = 0) -> list:
    cfg = WorldModelConfig(in_dim=token_dim(rung, D, A), out_dim=D, d_model=32, n_layer=2, n_head=4, context=context)
    out = []
    for i in range(n):
        g = torch.Generator().manual_seed(seed + i)
        m = WorldModel(cfg, g).eval()
        with torch.no_grad():  # GPT-2 init is nearly linear; perturb so members and positions matter
            for p in m.parameters():
                p.add_(0.2 * torch.randn(p.shape, generator=g))
        rng = np.random.default_rng(seed + i)
        norm = {"mean": rng.normal(size=D).tolist(), "std": (1 + rng.random(D)).tolist()}
        out.append((m, {"rung": rung, "norm": norm}))
    return out


def tiny_policy(seed: int = 0) -> Policy:
    torch.manual_seed(seed)
    return Policy(ActorNet(D, A, [16, 16]).requires_grad_(False), -np.ones(A, np.float32), np.ones(A, np.float32),
                  {"env": ENV})


def random_context(t: int, horizon: int, context: int, seed: int = 0) -> AsyncContext:
    rng = np.random.default_rng(seed)
    T = t + horizon + 1
    held = rng.normal(size=(T, D)).astype(np.float32)
    refresh = rng.random((T, D)) < 0.4
    stale, ttr = rng.random((T, D)).astype(np.float32), rng.random((T, D)).astype(np.float32)
    actions = rng.uniform(-1, 1, (T, A)).astype(np.float32)
    return AsyncContext.from_episode(t, held, actions, refresh, stale, ttr, context, horizon)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_stacked_forward_matches_each_model_with_and_without_prefix_cache(precision):
    models = [m for m, _ in tiny_models("F")]
    gpt = StackedGPT(models, precision)
    tol = dict(atol=1e-5, rtol=0) if precision == "fp32" else dict(atol=0.1, rtol=0.05)  # bf16: ~3 digits
    x = torch.randn(3, 4, 8, token_dim("F", D, A))
    ref = torch.stack([m(x[i]) for i, m in enumerate(models)])  # (M, N, T, D)
    out, _ = gpt.forward(x, 0)
    assert torch.allclose(out, ref, **tol)
    x[:, :, :5] = x[:, :1, :5]  # a shared 5-token prefix
    ref = torch.stack([m(x[i]) for i, m in enumerate(models)])
    _, kv = gpt.forward(x[:, :1, :5], 0)
    prefix = gpt.make_prefix([t[:, 0] for t in kv])
    out, _ = gpt.forward(x[:, :, 5:], 5, prefix, None, last_only=True)
    assert torch.allclose(out[:, :, 0], ref[:, :, -1], **tol)
    out, _ = gpt.forward(gpt.embed_tokens(x[:, :, 5:]), 5, prefix, None, last_only=True, embedded=True)
    assert torch.allclose(out[:, :, 0], ref[:, :, -1], **tol)
    cache = gpt.new_cache(4, 3)
    for j in range(5, 8):  # growing window, one token at a time against the cache
        out, _ = gpt.forward(x[:, :, j:j + 1], j, prefix, cache)
        assert torch.allclose(out[:, :, 0], ref[:, :, j], **tol)
    cache = gpt.new_cache(4, 3)  # two tokens then one: causal within the new tokens, cache after
    out, _ = gpt.forward(x[:, :, 5:7], 5, prefix, cache)
    assert torch.allclose(out, ref[:, :, 5:7], **tol)
    out, _ = gpt.forward(x[:, :, 7:8], 7, prefix, cache)
    assert torch.allclose(out[:, :, 0], ref[:, :, 7], **tol) and cache.n == 3
    _, kv = gpt.forward(x[:, :1, :7], 0)  # candidate 0's 7 tokens as the prefix: the last fills the context
    out, _ = gpt.forward(x[:, :1, 7:8], 7, gpt.make_prefix([t[:, 0] for t in kv]), None)
    assert torch.allclose(out[:, 0, 0], ref[:, 0, 7], **tol)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_batched_single_query_path_equals_the_multiply_add_loop(precision):
    """The GPU's one-contraction path for a KV-cache step gives the CPU loop's numbers (run here on the CPU)."""
    torch.manual_seed(1)
    models = [m for m, _ in tiny_models("F")]
    loop, batched = StackedGPT(models, precision), StackedGPT(models, precision)
    assert not loop.batched_single_query
    batched.batched_single_query = True
    x = torch.randn(3, 4, 8, token_dim("F", D, A))
    _, kv = loop.forward(x[:, :1, :5], 0)
    caches = [g.new_cache(4, 3) for g in (loop, batched)]
    prefixes = [g.make_prefix([t[:, 0] for t in kv]) for g in (loop, batched)]
    for j in range(5, 8):
        a, _ = loop.forward(x[:, :, j:j + 1], j, prefixes[0], caches[0])
        b, _ = batched.forward(x[:, :, j:j + 1], j, prefixes[1], caches[1])
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-6)   # the same sums, another order


@pytest.mark.parametrize("rung", ["F", "A-ZOH", "F-blind"])
@pytest.mark.parametrize("mode", ["sliding", "growing", "recompute"])
@pytest.mark.parametrize("t", [0, 3, 20])  # no context, a short one, a full window that slides
def test_batched_rollout_equals_naive_per_candidate_loop(rung, mode, t):
    horizon, context = 5, 8
    dyn = EnsembleDynamics(ENV, tiny_models(rung, context), tiny_policy(), horizon, context_mode=mode)
    decision = dyn.begin(random_context(t, horizon, context, seed=t))
    r = 0.3 * (2 * torch.rand(horizon, 6, A, generator=torch.Generator().manual_seed(t)) - 1)
    states, actions, returns = dyn.rollout(decision, r)
    assert states.shape == (horizon + 1, 3, 6, D) and actions.shape == (horizon, 3, 6, A)
    assert torch.allclose(returns, dyn.naive_rollout(decision, r), atol=1e-4, rtol=1e-5)
    assert torch.equal(dyn.score(decision, r), returns.min(dim=0).values)  # pessimistic aggregation
    assert torch.equal(returns, trajectory_return(ENV, states, actions))
    # reused buffers (KV cache, normed inputs) leave nothing behind: fewer candidates, then the same again
    # (fewer rows may pick another GEMM blocking, e.g. on AMD EPYC: a leftover would differ by O(1), not 1e-5)
    # (other candidates than the first: a stale buffer along the batch axis would hold the first ones)
    assert torch.allclose(dyn.rollout(decision, r[:, [4, 1]])[2], returns[:, [4, 1]], atol=1e-4, rtol=1e-5)
    assert torch.equal(dyn.rollout(decision, r)[2], returns)


@pytest.mark.parametrize("mode", ["sliding", "growing", "recompute"])
def test_bf16_rollout_is_close_to_the_naive_fp32_loop(mode):
    horizon, context = 5, 8
    dyn = EnsembleDynamics(ENV, tiny_models("F", context), tiny_policy(), horizon, context_mode=mode, precision="bf16")
    decision = dyn.begin(random_context(20, horizon, context, seed=20))  # a full window that slides
    r = 0.3 * (2 * torch.rand(horizon, 6, A, generator=torch.Generator().manual_seed(20)) - 1)
    returns, ref = dyn.rollout(decision, r)[2], dyn.naive_rollout(decision, r)
    assert float((returns - ref).abs().max()) < 0.05 * float(ref.abs().mean()) + 0.05


def test_sliding_and_growing_agree_while_the_window_has_room():
    horizon, context = 4, 16  # t + horizon <= context - ... : neither mode truncates or slides
    ctx = random_context(6, horizon, context)
    r = 0.3 * torch.randn(horizon, 5, A, generator=torch.Generator().manual_seed(0)).clamp(-1, 1)
    out = []
    for mode in ("sliding", "growing"):
        dyn = EnsembleDynamics(ENV, tiny_models("F", context), tiny_policy(), horizon, context_mode=mode)
        out.append(dyn.score(dyn.begin(ctx), r))
    assert torch.allclose(out[0], out[1], atol=1e-5)


@torch.no_grad()
def test_state_estimate_uses_fresh_readings_and_ensemble_mean_elsewhere():
    horizon, context = 3, 8
    models = tiny_models("F", context)
    dyn = EnsembleDynamics(ENV, models, tiny_policy(), horizon)
    ctx = random_context(10, horizon, context)
    decision = dyn.begin(ctx)
    fresh = ctx.refresh[0]
    assert fresh.any() and (~fresh).any()
    preds = []
    for m, meta in models:  # each member's prediction of s_t from the 8 real tokens before t
        real = dyn._real_tokens(ctx)[len(preds)]
        pred_n = m(real[None])[0, -1]
        preds.append(pred_n * torch.tensor(meta["norm"]["std"]) + torch.tensor(meta["norm"]["mean"]))
    expected = torch.where(torch.as_tensor(fresh), torch.as_tensor(ctx.now_held), torch.stack(preds).mean(0))
    assert torch.allclose(decision.state_estimate, expected, atol=1e-5)
    assert torch.allclose(decision.base_action, torch.as_tensor(tiny_policy()(expected[None].numpy())[0]), atol=1e-6)
    decision = dyn.begin(random_context(0, horizon, context))  # t=0: the first observation is complete
    assert torch.equal(decision.state_estimate, torch.as_tensor(random_context(0, horizon, context).now_held))


@pytest.mark.parametrize("mode", ["sliding", "growing", "recompute"])
def test_bf16_is_close_to_fp32(mode):
    horizon, context = 4, 8
    ctx = random_context(12, horizon, context)
    r = 0.3 * (2 * torch.rand(horizon, 4, A, generator=torch.Generator().manual_seed(1)) - 1)
    out = []
    for precision in ("fp32", "bf16"):
        dyn = EnsembleDynamics(ENV, tiny_models("F", context), tiny_policy(), horizon, context_mode=mode,
                               precision=precision)
        out.append(dyn.rollout(dyn.begin(ctx), r)[0])
    scale = float(out[0].abs().mean())
    assert float((out[0] - out[1]).abs().mean()) < 0.05 * scale
    assert float((out[0][1] - out[1][1]).abs().max()) < 0.1 * scale  # the first prediction: rounding only


def test_torch_actor_matches_the_numpy_policy():
    policy = tiny_policy()
    obs = np.random.default_rng(0).normal(size=(7, D)).astype(np.float32)
    assert np.allclose(TorchActor(policy)(torch.as_tensor(obs)).numpy(), policy(obs), atol=1e-6)


def test_torch_actor_leaves_the_callers_policy_alone():
    policy = tiny_policy()
    assert TorchActor(policy).net is policy.net  # already on the device, in eval mode: used as is
    policy.net.train()
    actor = TorchActor(policy)  # a move (or a mode change) works on a copy
    assert actor.net is not policy.net and policy.net.training and not actor.net.training
    obs = torch.randn(3, D)
    assert torch.equal(actor(obs), TorchActor(tiny_policy())(obs))


def test_simulator_dynamics_reproduce_the_real_env():
    policy = tiny_policy()
    env = make_env(ENV, 0)
    for a in np.random.default_rng(0).uniform(-1, 1, (5, A)):
        env.step(a)
    sim = SimulatorDynamics(ENV, env, policy, nthread=0)
    decision = sim.begin()
    r = 0.3 * (2 * torch.rand(6, 3, A, generator=torch.Generator().manual_seed(0)) - 1)
    states, actions, returns = sim.rollout(decision, r)
    for k in range(6):  # the real env, driven by the same feedback law on candidate 1
        obs = env.unwrapped._get_obs()
        assert np.allclose(states[k, 1].numpy(), obs, atol=1e-5)
        a = np.clip(policy(obs[None].astype(np.float32))[0] + r[k, 1].numpy(), -1, 1)
        assert np.allclose(actions[k, 1].numpy(), a, atol=1e-6)
        env.step(a)
    assert np.allclose(states[6, 1].numpy(), env.unwrapped._get_obs(), atol=1e-5)
    assert torch.allclose(returns, trajectory_return(ENV, states, actions))
    sim.close()
    env.close()
