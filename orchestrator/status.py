"""`asyncwm status`: coverage per study/stage, per-stage durations, running and interrupted jobs, failures.

On a root without ``manifest.json`` the selection has said what the root holds (:mod:`orchestrator.holdings`);
``--json`` then also lists it under ``holdings``.

A job whose running record outlived its owner (the worker's pid is gone, or its driver is) is
`interrupted`, never `running`; the output then says which command resumes.
"""

from __future__ import annotations

import json
import sys
from collections import Counter

from orchestrator.progress import fmt_s
from orchestrator.schedule import stage_durations
from orchestrator.states import STATES, job_states, live_running, mark_blocked
from store import ledger


def _holdings(layout) -> list[dict]:
    """A root without a manifest: its committed jobs per study and stage, with their profiles and config hashes."""
    from store.holdings import holdings
    return [{"study": st, "stage": sg, "results": h.results, "profiles": dict(h.profiles),
             "config_hashes": dict(h.config_hashes)} for (st, sg), h in holdings(layout).items()]


def cmd_status(args, sel) -> int:
    from orchestrator.selection import write_csv
    from orchestrator.verify import inspect_done, set_aside_if_free
    from store.lock import holder
    from store.results import committed_keys
    cfg, jobs, layout = sel.cfg, sel.jobs, sel.layout
    _, damaged = inspect_done(layout, jobs, committed_keys(layout) & {j.key for j in jobs}, full_inputs=False)
    set_aside_if_free(layout, jobs, damaged, sys.stderr)
    states = mark_blocked(jobs, job_states(jobs, layout))
    names = {j.key: j.name for j in jobs}
    cov: dict = {}
    for j in jobs:
        cov.setdefault((j.study, j.stage), Counter({state: 0 for state in STATES}))[states[j.key]] += 1
    durations = stage_durations(layout, jobs)
    fails = [f for f in ledger.failures(layout) if f["key"] in names and states[f["key"]] != "done"]
    live, gone = live_running(layout)
    runs = [r for r in live if r["key"] in names]
    interrupted = [r for r in gone if r["key"] in names and states[r["key"]] == "interrupted"]
    driver = holder(layout.root)
    coverage = [{"study": st, "stage": sg, **{k: c[k] for k in STATES}, "total": sum(c.values()),
                 **dict(durations.get((st, sg), {}).items())} for (st, sg), c in sorted(cov.items())]
    if args.fmt == "json":
        json.dump({"profile": cfg.name, "root": layout.display, "driver": driver,
                   "runs": [{"profile": p, "sets": s, "study": st} for p, s, st in sel.runs],
                   "coverage": coverage, "running": runs, "interrupted": interrupted, "failures": fails,
                   **({} if sel.recorded else {"holdings": _holdings(layout)})}, sys.stdout, indent=1,
                  default=str)
        print()
        return 0
    if args.fmt == "csv":   # the coverage table, one row per study and stage
        write_csv(coverage)
        return 0
    _table(sel, cov, durations, driver, runs, interrupted, fails, names)
    return 0


def _table(sel, cov: dict, durations: dict, driver, runs: list, interrupted: list, fails: list,
           names: dict) -> None:
    from orchestrator.invalidate import stale_code_lines
    from orchestrator.selection import describe
    layout, jobs = sel.layout, sel.jobs
    resume = f"asyncwm run --root {layout.display}"
    print(f"root {layout.display}")
    for run in sel.runs:
        print(f"  runs of {describe(*run)}")
    if driver:
        print(f"driver running: host {driver.get('host', '?')} pid {driver.get('pid', '?')} since "
              f"{driver.get('since', '?')}")
    print(f"{'study':<9} {'stage':<18} {'done':>5} {'fail':>5} {'run':>5} {'intr':>5} {'blk':>5} {'pend':>5} "
          f"{'total':>6}  "
          f"{'mean':>8} {'max':>8} {'sum':>8} {'step':>8} {'outside':>7}")
    for (st, sg), c in sorted(cov.items()):
        d = durations.get((st, sg))
        dur = f"{d['mean_s']:>7.1f}s {d['max_s']:>7.1f}s {fmt_s(d['total_s']):>8}" if d else ""
        if d and "step_s" in d:
            dur += f" {d['step_s'] * 1e3:>6.1f}ms {d['outside']:>7.0%}"
        print(f"{st:<9} {sg:<18} {c['done']:>5} {c['failed']:>5} {c['running']:>5} {c['interrupted']:>5} "
              f"{c['blocked']:>5} {c['pending']:>5} "
              f"{sum(c.values()):>6}  {dur}")
    for line in stale_code_lines(layout, jobs):
        print(line)
    if runs:
        print("\nrunning:")
        for r in runs:
            print(f"  {r['key'][:12]} {names[r['key']]} on {r.get('host', '?')} pid {r.get('pid', '?')} since "
                  f"{r.get('started_at', '?')}")
    if interrupted:
        print(f"\ninterrupted (their driver or worker is gone; resume with `{resume}`):")
        for r in interrupted:
            print(f"  {r['key'][:12]} {names[r['key']]} on {r.get('host', '?')} pid {r.get('pid', '?')} since "
                  f"{r.get('started_at', '?')}")
    if fails:
        print(f"\nfailures (re-run with `{resume} --retry-failed`; `asyncwm logs KEY` shows one):")
        from orchestrator.progress import failure_lines
        for line in failure_lines([(f["key"], names[f["key"]], f.get("reason", "?")) for f in fails],
                                  "`asyncwm status --json` lists them all"):
            print(line)
