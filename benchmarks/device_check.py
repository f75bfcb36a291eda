"""One check of a node before the paper grid: what it is, how fast it trains and plans, and how long the grid takes.

    python benchmarks/device_check.py [--device auto|cpu|cuda] [--quick] [--smoke all|act3] [--skip-smoke]

Prints, on the device `auto` picks (CUDA when torch can use it, else the CPU):
1. the machine: CPU model and matmul flags, torch and its CUDA build, the driver, the GPUs, and
   the precision `precision: auto` picks there;
2. training throughput (optimizer steps/s, paper model d128/L4/H4, batch 128 x 32) in fp32 and bf16
   for one training, then aggregate steps/s for 1, 2, 4, ... concurrent training processes (one
   thread each) until the aggregate stops growing;
3. one CEM decision at paper settings (256 / 50 / 5, H = 12, 3 members, Ant, sliding window) at
   the auto precision, timed end to end with one sync (none per model call); needs
   benchmarks/planner.py (skipped with a note otherwise);
4. the MuJoCo rates of one core (Ant env.step for collection, bare physics for the simulator planner);
5. a smoke run of every study on the device (`asyncwm run --profile smoke --set device=...`, cut to
   one env and one seed: 91 jobs), into a temporary root, with its per-stage job times. On CUDA every
   stage the paper profile puts on a GPU (Act 1 and Act 3 training, evaluation, fine-tuning,
   control) reserves a GPU share, so each of their code paths runs on the GPU once before the grid
   does; the check fails if such a stage's rows record another device. `--smoke act3` runs only
   the Act 3 smoke grid (84 jobs);
6. the paper grid's estimated wall time on 1 and 8 GPUs (16 cores each; on a CPU: 1 and 8 machines
   like this one) from those measurements and the paper plan's job counts. The formulas, and what
   they leave out, are printed with it: it is an estimate, not a run.
--quick: shorter timings (about 3 minutes on a 2-core CPU with the smoke run). Budget on one H100:
under 8 minutes.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from jobs import hardware  # noqa: E402
from jobs.device import job_device, resolve_precision  # noqa: E402
from jobs.models.gpt import WorldModel, WorldModelConfig, param_count  # noqa: E402
from jobs.train import TrainConfig, make_optimizer, train_step, windows_per_episode  # noqa: E402
from orchestrator.config import load_profile  # noqa: E402

PAPER_MODEL = load_profile("paper").model.model_dump()   # the paper's model (configs/paper.yaml)
IN_DIM, OUT_DIM, BATCH = 57, 17, 128      # the throughput benchmark's token (HalfCheetah at rung F), paper batch
SAC_STEPS_PER_S = 100.0                   # SB3 SAC, one core, an update every env step (not measured here)
OVERHEAD = 1.10                           # validation, data build, checkpoints, MLflow on top of optimizer steps
CORES_PER_GPU = 16


def sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def training_step(device: str, precision: str):
    cfg = WorldModelConfig(IN_DIM, OUT_DIM, **PAPER_MODEL)
    model = WorldModel(cfg, torch.Generator().manual_seed(0)).to(device)
    train = load_profile("paper").train
    tcfg = TrainConfig(lr=train.lr, weight_decay=train.weight_decay, grad_clip=train.grad_clip,
                       batch_size=train.batch_size, epochs=train.epochs, context=PAPER_MODEL["context"],
                       precision=precision, device=device)
    opt = make_optimizer(model, tcfg)
    g = torch.Generator().manual_seed(0)
    batch = (torch.randn(BATCH, cfg.context, IN_DIM, generator=g).to(device),
             torch.randn(BATCH, cfg.context, OUT_DIM, generator=g).to(device),
             torch.ones(BATCH, cfg.context, dtype=torch.bool).to(device))
    return lambda: train_step(model, opt, batch, tcfg.lr, tcfg.grad_clip, precision, 1)


def steps_per_s(step, device: str, seconds: float) -> float:
    for _ in range(3):   # warm-up: allocator, kernels, autocast caches
        step()
    sync(device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()   # each step syncs once itself (the loss read for the NaN guard), as in training
        n += 1
    sync(device)
    return n / (time.perf_counter() - t0)


def _train_worker(device: str, precision: str, seconds: float, barrier, queue) -> None:
    torch.set_num_threads(1)
    step = training_step(device, precision)
    for _ in range(3):
        step()
    sync(device)
    barrier.wait()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    sync(device)
    queue.put(n / (time.perf_counter() - t0))


def concurrent_steps(device: str, precision: str, k: int, seconds: float) -> float:
    """Aggregate steps/s of `k` training processes (one thread each) running at once."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(k), ctx.Queue()
    procs = [ctx.Process(target=_train_worker, args=(device, precision, seconds, barrier, queue)) for _ in range(k)]
    for p in procs:
        p.start()
    rates = [queue.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    return float(sum(rates))


def planner_decision(device: str, precision: str, repeats: int) -> tuple[float | None, str]:
    """Seconds per CEM decision at paper settings, synced once at each end; or None and why."""
    try:
        sys.path.insert(0, str(REPO / "benchmarks"))
        import planner as bench

        from jobs.planning.cem import CEMConfig, cem_plan
        from jobs.planning.ensemble import EnsembleDynamics
    except ImportError as exc:
        return None, f"skipped: benchmarks/planner.py or the planner is not importable ({exc})"
    from functools import partial
    args = bench.parse_args(["--device", device])
    models, policy, ctx = bench.build(args)
    cem = CEMConfig(candidates=args.candidates, elites=args.elites, iterations=args.iterations, horizon=args.horizon,
                    beta=0.3)   # the paper profile's act2.cem.beta
    dyn = EnsembleDynamics("Ant-v4", models, policy, args.horizon, "sliding", precision, device=device)
    times = []
    for rep in range(repeats + 1):
        gen = torch.Generator(device=device).manual_seed(rep)
        sync(device)
        t0 = time.perf_counter()
        cem_plan(partial(dyn.score, dyn.begin(ctx)), torch.zeros(args.horizon, args.act, device=device), cem, gen)
        sync(device)
        if rep:
            times.append(time.perf_counter() - t0)
    return float(np.median(times)), f"{len(times)} timed after a warm-up"


def sim_steps_per_s(seconds: float) -> float:
    """Ant env steps per second of bare MuJoCo physics (mj_step x frame_skip; the simulator planner's cost)."""
    import mujoco

    from jobs.envs.mujoco import make_env
    env = make_env("Ant-v4", 0, terminate_when_unhealthy=False).unwrapped
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        mujoco.mj_step(env.model, env.data, nstep=env.frame_skip)
        n += 1
    return n / (time.perf_counter() - t0)


def env_steps_per_s(seconds: float) -> float:
    from jobs.envs.mujoco import make_env
    env = make_env("Ant-v4", 0, terminate_when_unhealthy=False)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (4096, env.action_space.shape[0])).astype(np.float32)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(actions[n % len(actions)])
        n += 1
        if term or trunc:
            env.reset(seed=n)
    return n / (time.perf_counter() - t0)


# the smoke grid cut to one env and one seed: every stage of every study, 91 jobs
SMOKE_CUT = ["seeds=[0]", "act1.envs=[HalfCheetah-v4]", "act2.envs=[HalfCheetah-v4]"]
GPU_STAGES = ("train", "evaluate", "finetune", "control")   # the stages configs/paper.yaml gives a GPU share


def smoke_sets(device: str, study: str) -> list[str]:
    """The `--set` values of the check's smoke run on `device`."""
    # precision as the local and paper profiles have it (smoke's own is fp32): bf16 on a GPU with it,
    # so the check runs the autocast path the paper grid's jobs will
    sets = [f"device={device}", "precision=auto"] + (SMOKE_CUT if study == "all" else [])
    if torch.device(device).type == "cuda":   # smoke reserves no GPU: its GPU stages do here, as in the paper profile
        sets += [f"resources.{stage}.num_gpus=0.25" for stage in GPU_STAGES]
    return sets


def smoke_command(device: str, study: str, root: str) -> list[str]:
    """`asyncwm run` of the check's smoke run, as argv."""
    return ["asyncwm", "run", "--profile", "smoke", "--study", study, "--root", root,
            *[w for s in smoke_sets(device, study) for w in ("--set", s)]]


def smoke_run(device: str, study: str = "all") -> tuple[float, dict, dict]:
    """Wall of a smoke run of `study` ("all": every study, cut by SMOKE_CUT) on `device`, the
    count and mean job wall per (study, stage), and the device/precision its rows record per (study, stage).

    On CUDA every GPU stage reserves a share and must record a CUDA device (RuntimeError otherwise)."""
    from store.layout import Layout
    from store.results import read_results
    on_gpu = torch.device(device).type == "cuda"
    with tempfile.TemporaryDirectory(prefix="asyncwm-device-check-") as tmp:
        env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "orchestrator.cli", *smoke_command(device, study, tmp)[1:]],
                           capture_output=True, text=True, env=env, cwd=REPO, timeout=1800)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"smoke run ({study}) failed ({p.returncode}):\n{p.stderr[-3000:]}")
        rows = read_results(Layout(tmp)).drop_duplicates("key")
        per_stage = rows.groupby(["study", "stage"])["wall_s"].agg(["count", "mean"]).to_dict("index")
        placement = {k: sorted(set(g["device"] + "/" + g["precision"])) for k, g in rows.groupby(["study", "stage"])}
    if on_gpu and (wrong := off_gpu(placement)):
        raise RuntimeError(f"stages that reserved a GPU share ran elsewhere: {wrong}")
    return wall, per_stage, placement


def off_gpu(placement: dict) -> dict:
    """The GPU stages of `placement` ((study, stage) -> ["device/precision", ...]) with a row not on CUDA."""
    return {k: v for k, v in placement.items() if k[1] in GPU_STAGES and any(not d.startswith("cuda") for d in v)}


def paper_estimate(m: dict, units: int, on_gpu: bool) -> dict:
    """Estimated wall seconds of the paper grid on `units` GPUs (16 cores each) or CPU machines like this one."""
    from orchestrator.config import load_profile
    from orchestrator.grid import plan
    cfg = load_profile("paper")
    counts = Counter((j.study, j.stage) for j in plan(cfg, "all"))
    t_step = 1.0 / m["train_steps_per_s"]
    epochs = cfg.train.epochs

    def steps(episodes: int, length: int, n_epochs: int) -> int:
        n_train = int(0.8 * episodes) * windows_per_episode(length, cfg.model.context)
        return n_epochs * math.ceil(n_train / cfg.train.batch_size)

    act3_steps = steps(cfg.act3.toy.episodes, cfg.act3.toy.steps, epochs)
    act1_steps = steps(cfg.act1.collect.episodes, cfg.act1.collect.max_steps, cfg.act1.train.epochs)
    ft_steps = steps(cfg.act1.collect.episodes, cfg.act1.collect.max_steps, cfg.finetune.epochs)
    test_eps = cfg.act1.collect.episodes - int(0.8 * cfg.act1.collect.episodes) - int(0.1 * cfg.act1.collect.episodes)
    starts = test_eps * len(range(cfg.model.context - 1, cfg.act1.collect.max_steps - cfg.eval.horizon + 1,
                                  cfg.eval.stride))
    eval_steps = cfg.eval.horizon * 2 * starts / cfg.train.batch_size / 3   # forward-only ~ 1/3 of a training step
    decisions = cfg.act2.episodes * cfg.act2.max_steps
    cem = cfg.act2.cem
    stage_s = {  # (study, stage) -> (seconds per job alone on the device or one core, "device" or "cpu" work)
        ("act3", "train"): (act3_steps * t_step * OVERHEAD, "device"),
        ("act1", "train"): (act1_steps * t_step * OVERHEAD, "device"),
        ("finetune", "finetune"): (ft_steps * t_step * OVERHEAD, "device"),
        ("act1", "evaluate"): (eval_steps * t_step, "device"),
        ("finetune", "evaluate"): (eval_steps * t_step, "device"),
        ("act2", "control"): (decisions * m["decision_s"], "device"),
        ("act1", "train_policy"): (cfg.act1.policy.steps / SAC_STEPS_PER_S, "cpu"),
        ("act1", "collect"): (cfg.act1.collect.episodes * cfg.act1.collect.max_steps / (m["env_steps_per_s"] / 2), "cpu"),
        ("act2", "reference_control"): (decisions * cem.candidates * cem.iterations * max(cfg.act2.horizon.values())
                                        / (m["sim_steps_per_s"] * cfg.resources.reference_control.num_cpus), "cpu"),
        ("act3", "toy_data"): (m.get("toy_data_s", 10.0) * cfg.act3.toy.episodes / 40, "cpu"),
        ("act3", "probe"): (m.get("probe_s", 5.0) * cfg.act3.probe.pairs / 2, "cpu"),
    }
    work = {"device": 0.0, "cpu": 0.0}
    for key, n in counts.items():
        seconds, kind = stage_s[key]
        work[kind] += n * seconds
    per_job = {f"{s}/{g}": stage_s[(s, g)][0] for s, g in counts}
    chain = (stage_s[("act1", "train_policy")][0] + stage_s[("act1", "collect")][0] + stage_s[("act1", "train")][0]
             + max(stage_s[("act2", "control")][0], stage_s[("finetune", "finetune")][0]
                   + stage_s[("finetune", "evaluate")][0]))
    cores = units * (CORES_PER_GPU if on_gpu else os.cpu_count())
    speedup = m["concurrency_speedup"]   # aggregate / single-job throughput of one device
    if on_gpu:
        wall = max(chain, work["device"] / (units * speedup), work["cpu"] / cores)
    else:                                # device work and CPU stages share the cores
        wall = max(chain, work["device"] / (units * speedup) + work["cpu"] / cores)
    return {"wall_s": wall, "critical_path_s": chain, "device_work_s": work["device"], "cpu_core_s": work["cpu"],
            "per_job_s": per_job, "counts": {f"{s}/{g}": n for (s, g), n in counts.items()},
            "steps": {"act3 train": act3_steps, "act1 train": act1_steps, "finetune": ft_steps}}


def hours(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--quick", action="store_true", help="shorter timings (a CPU check in a few minutes)")
    ap.add_argument("--smoke", default="all", choices=["all", "act3"],
                    help="the smoke run: every study cut to one env and one seed (default), or Act 3 only")
    ap.add_argument("--skip-smoke", action="store_true", help="leave out the smoke run")
    args = ap.parse_args(argv)
    if args.device == "cuda":
        device = job_device("cuda", 1)          # CudaUnavailableError with the reason where CUDA is unusable
    else:
        device = "cuda" if args.device == "auto" and torch.cuda.is_available() else "cpu"
    seconds = 2.0 if args.quick else 8.0
    cores = os.cpu_count() or 1
    print("== machine")
    print(f"cpu: {hardware.cpu_summary()}")
    facts = hardware.cuda_facts()
    print(f"torch {facts['torch']} (CUDA build {facts['torch_cuda'] or 'none'}); driver {facts['driver'] or 'none'}; "
          f"torch sees {facts['device_count']} GPU(s) {facts['gpus']}")
    precision = resolve_precision("auto", device)
    where = hardware.hardware_label(device)
    print(f"device: {device} ({where}); precision auto -> {precision}"
          + ("" if device == "cuda" else f" ({hardware.cpu_bf16_decision()['by']})"))

    print("== training throughput (paper model, batch 128 x 32)")
    torch.set_num_threads(1)   # one thread per job throughout: comparable with the concurrent runs
    n_params = param_count(WorldModel(WorldModelConfig(IN_DIM, OUT_DIM, **PAPER_MODEL), torch.Generator()))
    single = {}
    for prec in ("fp32", "bf16"):
        single[prec] = steps_per_s(training_step(device, prec), device, seconds)
        print(f"one training, {prec}, {torch.get_num_threads()} threads: {single[prec]:7.2f} steps/s "
              f"({1e3 / single[prec]:.1f} ms/step, {n_params} params)")
    ks = [1, 2, 4, 8, 16] if device == "cuda" else sorted({1, cores})
    ks = [k for k in ks if k <= cores] or [1]
    aggregate = {}
    for k in ks:
        aggregate[k] = concurrent_steps(device, precision, k, seconds)
        print(f"{k:2d} concurrent trainings ({precision}, 1 thread each): {aggregate[k]:7.2f} steps/s in all, "
              f"{aggregate[k] / k:6.2f} each")
        if k > 1 and aggregate[k] < 1.05 * aggregate[max(j for j in aggregate if j < k)]:
            break
    best_k = max(aggregate, key=aggregate.get)
    speedup = aggregate[best_k] / aggregate[1]

    print("== planner decision (paper settings, sliding, no per-call syncs)")
    torch.set_num_threads(1)   # a control job has num_cpus 1
    decision_s, note = planner_decision(device, precision, 1 if args.quick else 3)
    print(f"one decision, {precision}, 1 thread: " + (f"{decision_s:.3f} s ({note})" if decision_s else note))
    env_rate = env_steps_per_s(seconds)
    sim_rate = sim_steps_per_s(seconds)
    print(f"== MuJoCo on one core: Ant env.step {env_rate:.0f} steps/s; bare physics {sim_rate:.0f} env steps/s")

    measured = {"train_steps_per_s": aggregate[1], "concurrency_speedup": speedup, "env_steps_per_s": env_rate, "sim_steps_per_s": sim_rate,
                "decision_s": decision_s if decision_s else 1.0}
    if not args.skip_smoke:
        what = "every study (one env, one seed)" if args.smoke == "all" else "Act 3"
        print(f"== smoke run of {what} on {device}")
        wall, per_stage, placement = smoke_run(device, args.smoke)
        print(f"{shlex.join(smoke_command(device, args.smoke, 'TMPDIR'))}: {wall:.0f} s wall")
        for (study, stage), v in per_stage.items():
            print(f"  {study:8s} {stage:17s} {int(v['count']):3d} jobs, mean {v['mean']:.2f} s per job, "
                  f"{', '.join(placement[(study, stage)])}")
        measured["toy_data_s"] = per_stage.get(("act3", "toy_data"), {}).get("mean", 10.0)
        measured["probe_s"] = per_stage.get(("act3", "probe"), {}).get("mean", 5.0)

    print("== paper grid estimate")
    unit = "GPU (16 cores each)" if device == "cuda" else f"machine(s) like this one ({cores} cores)"
    for units in (1, 8):
        est = paper_estimate(measured, units, device == "cuda")
        print(f"{units} {unit}: ~{hours(est['wall_s'])} (critical path {hours(est['critical_path_s'])}, "
              f"device work {hours(est['device_work_s'])} at one job's speed, CPU stages {hours(est['cpu_core_s'])} "
              f"core time)")
    print("per job: " + ", ".join(f"{k} x{est['counts'][k]} {hours(v)}" for k, v in est["per_job_s"].items()))
    print(f"optimizer steps per training: {est['steps']}")
    print(f"how: trainings = steps x the measured {precision} step (one thread) x {OVERHEAD} (validation, checkpoints); evaluate = "
          f"forward passes as 1/3 training step; fine-tuning steps costed as training steps (its rollout arm costs "
          f"more: a lower bound); control = 2500 decisions x the measured decision; concurrent device jobs scale by "
          f"the training concurrency measured here ({speedup:.2f}x at {best_k}); SAC {SAC_STEPS_PER_S:.0f} env "
          f"steps/s per core (not measured); collection at half the measured env.step rate (policy inference), "
          f"the simulator planner at the bare physics rate; wall = max(critical path SAC -> collect -> train -> "
          f"control | fine-tune, device work / capacity, CPU work / cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
