"""Orchestration overhead: what planning, skipping and scheduling cost next to the jobs themselves.

(a) Resume of a finished paper-size grid: plan the paper profile, commit a tiny fake result for
    every job, then time `committed_keys`, `load_profile + plan`, the plan command's state lookup
    (committed keys + failure and running ledgers) and the driver's "nothing to do" path
    (`orchestrator.driver.run_grid`, which returns before starting Ray when every key is
    committed); plus `asyncwm plan` and `asyncwm run` end to end as subprocesses (Python start-up
    and imports included), the latter only after `plan --json` confirms every job is done.
(b) Per-job scheduling overhead on a local Ray (loopback only, `num_cpus` slots): sequential
    round trips of a no-op task, a batch of N no-op tasks, N tasks that sleep X ms, N calls of
    the real worker path `workers.runner.execute` in-process (ledger + MLflow run + atomic
    Parquet commit around a trivial stage), and the same N trivial jobs through the real driver
    loop `run_grid` -> Ray -> `execute`. Overheads are per job, in ms of one slot, and as a
    fraction of a typical job's own time (`--job-seconds`).

Every figure comes from this one run; nothing is asserted. On a loaded machine the numbers are
upper bounds.

Usage: python benchmarks/grid_overhead.py [--jobs 20] [--sleep-ms 50] [--job-seconds 60]
                                          [--repeats 5] [--seeds 3] [--num-cpus 2] [--skip-ray] [--skip-cli]
"""

from __future__ import annotations

import argparse
import io
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

# Loopback-only local cluster, no usage-stats traffic; must be set before ray is imported.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.config import load_profile  # noqa: E402
from orchestrator.grid import plan  # noqa: E402
from store import ledger  # noqa: E402
from store.layout import Layout  # noqa: E402
from store.results import committed_keys, write_result  # noqa: E402
from workers.job import Job, job_key  # noqa: E402

Row = tuple[str, str, str]   # (what, value, note)


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """(median, min) wall seconds of ``fn`` over ``repeats`` calls."""
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls), min(walls)


def ms(s: float) -> str:
    return f"{s * 1e3:.2f} ms"


def frac(overhead_s: float, job_s: float) -> str:
    return f"{overhead_s / job_s:.2e} of a {job_s:g} s job" if job_s > 0 else ""


# -- (a) plan + skip of a finished grid ------------------------------------------------------
def bench_skip(args: argparse.Namespace, work: Path) -> list[Row]:
    from orchestrator.driver import run_grid

    sets = [f"seeds={list(range(args.seeds))}"] if args.seeds != 3 else []
    cfg = load_profile("paper", sets)
    jobs = plan(cfg, args.study)
    counts = Counter((j.study, j.stage) for j in jobs)
    root = work / "paper"
    layout = Layout(root).ensure()
    t0 = time.perf_counter()
    for j in jobs:
        write_result(layout, j.study, j.stage, j.key, [{**j.cell, "metric": "fake", "value": 0.0}],
                     {"profile": "paper"})
    t_write = time.perf_counter() - t0
    assert committed_keys(layout) >= {j.key for j in jobs}
    n = len(jobs)

    def states() -> None:
        done = committed_keys(layout)
        failed = {f["key"] for f in ledger.failures(layout)}
        running = {r["key"] for r in ledger.running(layout)}
        {j.key: "done" if j.key in done else "failed" if j.key in failed else "running" if j.key in running
         else "pending" for j in jobs}

    def nothing_to_do() -> None:
        out = io.StringIO()
        summary = run_grid(cfg, jobs, layout, out=out)
        if summary.skipped != n or "nothing to do" not in out.getvalue():
            raise RuntimeError(f"run_grid did not skip everything: {out.getvalue()}")

    r = args.repeats
    t_keys = timed(lambda: committed_keys(layout), r)
    t_plan = timed(lambda: plan(load_profile("paper", sets), args.study), r)
    t_states = timed(states, r)
    t_skip = timed(nothing_to_do, r)
    grid = ", ".join(f"{st}/{sg} {c}" for (st, sg), c in sorted(counts.items()))
    rows: list[Row] = [
        ("paper grid", f"{n} jobs", grid),
        ("commit fake results (setup)", f"{t_write:.2f} s", f"{ms(t_write / n)} per job"),
        ("committed_keys", ms(t_keys[0]), f"min {ms(t_keys[1])}; {t_keys[0] / n * 1e6:.1f} us per job"),
        ("load_profile + plan", ms(t_plan[0]), f"min {ms(t_plan[1])}"),
        ("plan states (keys + ledgers)", ms(t_states[0]), f"min {ms(t_states[1])}"),
        ("run_grid 'nothing to do'", ms(t_skip[0]), f"min {ms(t_skip[1])}; no Ray started"),
        ("  ... as a share of the grid", f"{t_skip[0] / (n * args.job_seconds):.2e}",
         f"of {n} x {args.job_seconds:g} s of job time"),
    ]
    if not args.skip_cli:
        rows += bench_cli(args, root, sets, n)
    return rows


def bench_cli(args: argparse.Namespace, root: Path, sets: list[str], n: int) -> list[Row]:
    exe = [sys.executable, "-m", "orchestrator.cli"]
    common = ["--profile", "paper", "--study", args.study, "--root", str(root), *(x for s in sets for x in ("--set", s))]
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    t0 = time.perf_counter()
    p = subprocess.run([*exe, "plan", *common, "--json"], capture_output=True, text=True, timeout=300, env=env,
                       cwd=REPO)
    t_plan = time.perf_counter() - t0
    if p.returncode != 0:
        return [("asyncwm plan (subprocess)", "failed", p.stderr.strip().splitlines()[-1:][0] if p.stderr else "")]
    import json

    states = json.loads(p.stdout)["states"]
    rows: list[Row] = [("asyncwm plan --json (subprocess)", f"{t_plan:.2f} s", f"states {states}")]
    if states != {"done": n}:   # never let the CLI start real paper jobs
        return rows + [("asyncwm run (subprocess)", "skipped", "not every planned job is committed")]
    t0 = time.perf_counter()
    p = subprocess.run([*exe, "run", *common], capture_output=True, text=True, timeout=300, env=env, cwd=REPO)
    t_run = time.perf_counter() - t0
    note = (p.stderr.strip().splitlines() or [""])[-1]
    return rows + [("asyncwm run, all done (subprocess)", f"{t_run:.2f} s", f"rc {p.returncode}: {note}")]


# -- (b) per-job scheduling overhead ---------------------------------------------------------
def _noop_stage(job: Any, layout: Any, ctx: Any) -> Any:
    from workers.stages import StageOutput

    return StageOutput([{"metric": "noop", "value": 0.0}], {"noop": 0.0})


def _register_noop_stage() -> None:
    """Ray worker setup hook (and the in-process path): a trivial stage in the dispatch table."""
    from workers import stages

    stages.STAGES.setdefault("noop", _noop_stage)


def noop_jobs(n: int, tag: str) -> list[Job]:
    jobs = []
    for i in range(n):
        cell, spec = {"seed": i}, {"bench": tag, "i": i, "cell": {"seed": i}}
        jobs.append(Job(job_key("noop", spec, {}), "bench", "noop", cell, spec, {}, {"num_cpus": 1, "num_gpus": 0}))
    return jobs


def bench_ray(args: argparse.Namespace, work: Path) -> list[Row]:
    import ray

    from orchestrator.driver import run_grid
    from store.tracking import init_tracking
    from workers.runner import execute

    n, c, x = args.jobs, args.num_cpus, args.sleep_ms / 1e3
    job_s = args.job_seconds
    rows: list[Row] = []

    # In-process worker path first (no Ray): ledger + MLflow run + commit around a no-op stage.
    layout = Layout(work / "sched").ensure()
    t0 = time.perf_counter()
    exp_ids = init_tracking(layout.mlflow_uri, layout.mlartifacts_uri, ["bench"])
    rows.append(("fresh sqlite DB + experiment (once)", f"{time.perf_counter() - t0:.2f} s", "driver side, per sweep"))
    _register_noop_stage()
    prov = {"profile": "bench", "config_hash": "0", "code_version": "bench", "device": "cpu"}
    warm = noop_jobs(2, "warm-inproc")
    for j in warm:
        execute(j.to_json(), str(layout.root), layout.mlflow_uri, exp_ids["bench"], prov)
    inproc = noop_jobs(n, "inproc")
    t0 = time.perf_counter()
    for j in inproc:
        res = execute(j.to_json(), str(layout.root), layout.mlflow_uri, exp_ids["bench"], prov)
        if res["status"] != "done":
            raise RuntimeError(f"execute failed: {res}")
    t_exec = (time.perf_counter() - t0) / n
    rows.append(("execute() in-process, per job", ms(t_exec), "ledger + MLflow run + Parquet commit; " + frac(t_exec, job_s)))

    t0 = time.perf_counter()
    ray.init(num_cpus=c, include_dashboard=False, logging_level="WARNING", log_to_driver=True,
             runtime_env={"worker_process_setup_hook": _register_noop_stage})
    rows.append(("ray.init (local, loopback)", f"{time.perf_counter() - t0:.2f} s", f"{c} CPU slots; once per sweep"))
    try:
        @ray.remote(num_cpus=1)
        def noop() -> None:
            return None

        @ray.remote(num_cpus=1)
        def sleep(seconds: float) -> None:
            time.sleep(seconds)

        ray.get([noop.remote() for _ in range(4 * c)])          # start and warm the worker processes
        ray.get([sleep.remote(0.0) for _ in range(4 * c)])

        lat = []
        for _ in range(n):
            t0 = time.perf_counter()
            ray.get(noop.remote())
            lat.append(time.perf_counter() - t0)
        rows.append(("no-op task round trip (sequential)", ms(statistics.median(lat)),
                     f"min {ms(min(lat))}; " + frac(statistics.median(lat), job_s)))

        t0 = time.perf_counter()
        ray.get([noop.remote() for _ in range(n)])
        t_batch = time.perf_counter() - t0
        rows.append((f"{n} no-op tasks in one batch", ms(t_batch),
                     f"{ms(t_batch * c / n)} slot time per task; " + frac(t_batch * c / n, job_s)))

        t0 = time.perf_counter()
        ray.get([sleep.remote(x) for _ in range(n)])
        t_sleep = time.perf_counter() - t0
        ideal = math.ceil(n / c) * x
        over = max(0.0, t_sleep - ideal) * c / n
        rows.append((f"{n} tasks sleeping {args.sleep_ms:g} ms", ms(t_sleep),
                     f"ideal {ms(ideal)} on {c} slots; overhead {ms(over)} per task; " + frac(over, job_s)))

        # The real driver loop: run_grid -> ray.remote(execute) -> ray.wait, trivial stage.
        cfg = load_profile("paper", ["device=cpu"])
        jobs = noop_jobs(n, "driver")
        out = io.StringIO()
        warm_jobs = noop_jobs(c, "warm-driver")
        run_grid(cfg, warm_jobs, layout, tracking_uri=layout.mlflow_uri, out=io.StringIO())
        t0 = time.perf_counter()
        summary = run_grid(cfg, jobs, layout, tracking_uri=layout.mlflow_uri, out=out)
        t_drv = time.perf_counter() - t0
        if len(summary.done) != n:
            raise RuntimeError(f"run_grid ran {len(summary.done)}/{n}: {summary.failed}\n{out.getvalue()}")
        per_slot = t_drv * c / n
        rows.append((f"run_grid: {n} trivial jobs via Ray", ms(t_drv),
                     f"{ms(per_slot)} slot time per job; " + frac(per_slot, job_s)))
        rows.append(("  ... of which Ray (vs in-process)", ms(max(0.0, per_slot - t_exec)),
                     "per job, slot time; " + frac(max(0.0, per_slot - t_exec), job_s)))
    finally:
        ray.shutdown()
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="No assertions; prints one table.")
    ap.add_argument("--jobs", type=int, default=20, help="N: tasks / trivial jobs per Ray measurement (default 20)")
    ap.add_argument("--sleep-ms", type=float, default=50.0, help="X: sleep of the sleeping tasks (default 50)")
    ap.add_argument("--job-seconds", type=float, default=60.0,
                    help="a typical job's own time for the ratios (default 60: a local-profile training)")
    ap.add_argument("--repeats", type=int, default=5, help="repeats of each in-process skip timing (median)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds in the paper grid (default 3 = the paper's)")
    ap.add_argument("--study", default="all", help="study to plan (default all)")
    ap.add_argument("--num-cpus", type=int, default=2, help="CPU slots of the local Ray (default 2)")
    ap.add_argument("--skip-ray", action="store_true", help="only part (a)")
    ap.add_argument("--skip-cli", action="store_true", help="no asyncwm subprocesses in part (a)")
    args = ap.parse_args(argv)
    if args.jobs < 1 or args.repeats < 1 or args.seeds < 1 or args.num_cpus < 1:
        ap.error("--jobs, --repeats, --seeds and --num-cpus must be positive")
    work = Path(tempfile.mkdtemp(prefix="asyncwm-overhead-"))
    try:
        rows = bench_skip(args, work)
        if not args.skip_ray:
            rows += bench_ray(args, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"\n{'measurement':<{w0}}  {'value':>{w1}}  note")
    print(f"{'-' * w0}  {'-' * w1}  ----")
    for what, value, note in rows:
        print(f"{what:<{w0}}  {value:>{w1}}  {note}")
    from jobs import hardware
    print(f"\ncpu: {hardware.cpu_summary()}")
    print(f"host: {os.cpu_count()} CPUs, load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
