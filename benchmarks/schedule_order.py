"""Replay a finished run's jobs on N slots in two submission orders, with each job's measured wall.

    python benchmarks/schedule_order.py ROOT [--profile local] [--study all] [--slots 2]

A replay, not a run: the plan of `--profile` is expanded, each job lasts the wall its committed
result row records in ROOT (`wall_s`), and a job starts when its inputs are done and a slot is free,
the way `orchestrator.driver` submits them. Two orders side by side:
- "priority": the most work downstream first (`orchestrator.schedule.priorities`);
- "quick leaves first": the driver's order (`orchestrator.schedule.submission_order`).
Printed per order: the makespan and, per (study, stage), when its last job ends (minutes).
Every job's CPU count is taken as one slot; Ray's and the jobs' start-up are not modelled.
"""

from __future__ import annotations

import argparse
import heapq
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.config import load_profile  # noqa: E402
from orchestrator.grid import plan  # noqa: E402
from orchestrator.schedule import priorities, submission_order  # noqa: E402
from store.layout import Layout  # noqa: E402
from store.results import read_results  # noqa: E402


def replay(order: list, walls: dict[str, float], slots: int) -> dict[str, float]:
    """{key: end time (s)} of list-scheduling `order` on `slots` identical slots."""
    done: dict[str, float] = {}
    waiting = list(order)
    running: list[tuple[float, str]] = []   # (end, key) heap
    now = 0.0
    while waiting or running:
        for j in list(waiting):
            if len(running) >= slots:
                break
            if all(d in done for d in j.dep_keys()):
                heapq.heappush(running, (now + walls[j.key], j.key))
                waiting.remove(j)
        if not running:
            raise ValueError("a job waits on an input that is not in the plan")
        now, key = heapq.heappop(running)
        done[key] = now
    return done


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path, help="a finished root (its results hold every planned job)")
    ap.add_argument("--profile", default="local")
    ap.add_argument("--study", default="all")
    ap.add_argument("--slots", type=int, default=2)
    args = ap.parse_args(argv)
    jobs = plan(load_profile(args.profile), args.study)
    df = read_results(Layout(args.root), columns=["key", "wall_s"]).drop_duplicates("key")
    walls = dict(zip(df["key"], df["wall_s"].astype(float), strict=True))
    missing = [j.name for j in jobs if j.key not in walls]
    if missing:
        print(f"{len(missing)} planned jobs have no result in {args.root} (first: {missing[0]})", file=sys.stderr)
        return 1
    prio = priorities(jobs)
    orders = {"priority": sorted(jobs, key=lambda j: -prio[j.key]), "quick leaves first": submission_order(jobs, jobs)}
    ends = {name: replay(order, walls, args.slots) for name, order in orders.items()}
    print(f"{len(jobs)} jobs, {sum(walls[j.key] for j in jobs) / 60:.1f} min of job time, {args.slots} slots")
    print(f"{'study/stage':28s}" + "".join(f"{name:>22s}" for name in orders))
    for stage in sorted({(j.study, j.stage) for j in jobs}):
        keys = [j.key for j in jobs if (j.study, j.stage) == stage]
        print(f"{'/'.join(stage):28s}" + "".join(f"{max(e[k] for k in keys) / 60:>18.1f} min" for e in ends.values()))
    print(f"{'makespan':28s}" + "".join(f"{max(e.values()) / 60:>18.1f} min" for e in ends.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
