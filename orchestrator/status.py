"""`asyncwm status`: coverage per study/stage, per-stage durations, running jobs and failures."""

from __future__ import annotations

import json
import sys
from collections import Counter

from orchestrator.progress import fmt_s
from orchestrator.states import job_states
from store import ledger
from store.results import read_results


def stage_durations(layout, jobs) -> dict[tuple[str, str], dict]:
    """{(study, stage): {n, total_s, mean_s, max_s}} from the committed results' provenance."""
    keys = {j.key for j in jobs}
    try:
        df = read_results(layout)
    except FileNotFoundError:
        return {}
    if df.empty:
        return {}
    df = df[df["key"].isin(keys)].drop_duplicates("key")
    out = {}
    for (st, sg), g in df.groupby(["study", "stage"]):
        w = g["wall_s"].astype(float)
        out[(st, sg)] = {"n": int(len(g)), "total_s": float(w.sum()), "mean_s": float(w.mean()), "max_s": float(w.max())}
    return out


def cmd_status(args, cfg, jobs, layout) -> int:
    states = job_states(jobs, layout)
    names = {j.key: j.name for j in jobs}
    cov: dict = {}
    for j in jobs:
        cov.setdefault((j.study, j.stage), Counter())[states[j.key]] += 1
    durations = stage_durations(layout, jobs)
    fails = [f for f in ledger.failures(layout) if f["key"] in names]
    runs = [r for r in ledger.running(layout) if r["key"] in names]
    if args.json:
        json.dump({"profile": cfg.name, "root": layout.display,
                   "coverage": [{"study": st, "stage": sg, **c, "total": sum(c.values()),
                                 **{f"{k}": v for k, v in durations.get((st, sg), {}).items()}}
                                for (st, sg), c in sorted(cov.items())],
                   "running": runs, "failures": fails}, sys.stdout, indent=1, default=str)
        print()
        return 0
    print(f"profile {cfg.name}  root {layout.display}")
    print(f"{'study':<9} {'stage':<18} {'done':>5} {'fail':>5} {'run':>5} {'pend':>5} {'total':>6}  "
          f"{'mean':>8} {'max':>8} {'sum':>8}")
    for (st, sg), c in sorted(cov.items()):
        d = durations.get((st, sg))
        dur = f"{d['mean_s']:>7.1f}s {d['max_s']:>7.1f}s {fmt_s(d['total_s']):>8}" if d else ""
        print(f"{st:<9} {sg:<18} {c['done']:>5} {c['failed']:>5} {c['running']:>5} {c['pending']:>5} "
              f"{sum(c.values()):>6}  {dur}")
    if runs:
        print("\nrunning:")
        for r in runs:
            print(f"  {r['key'][:12]} {names[r['key']]} on {r.get('host', '?')} pid {r.get('pid', '?')} since "
                  f"{r.get('started_at', '?')}")
    if fails:
        print("\nfailures (re-run with `asyncwm run --retry-failed`):")
        for f in fails:
            print(f"  {f['key'][:12]} {names[f['key']]}: {f.get('reason', '?')}")
    return 0
