"""`asyncwm` command line: plan | run | status | report | query."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from pathlib import Path

from configs import PROFILES
from orchestrator.config import ConfigError, load_profile, profile_label
from orchestrator.grid import STUDY_CHOICES, plan
from orchestrator.states import job_states

DEFAULT_PROFILE = "local"


def _common(p: argparse.ArgumentParser, study: bool = True) -> None:
    p.add_argument("--profile", default=DEFAULT_PROFILE,
                   help=f"one of {', '.join(PROFILES)}, or a FILE.yaml naming `base: <profile>` and the fields it "
                        f"changes (default {DEFAULT_PROFILE})")
    if study:
        p.add_argument("--study", default="all", help=f"one of {', '.join(STUDY_CHOICES)} (default all)")
    p.add_argument("--root", default=None, help="store root (default ./asyncwm-runs/<profile>)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a profile field, e.g. --set train.epochs=3 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="asyncwm", description="Sweep service for 'World Models Under Asynchronous "
                                 "Sensor Observations': plan, run, inspect and report the study grids.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("plan", help="expand the grid: jobs, keys, dependencies, state; runs nothing")
    _common(p)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p = sub.add_parser("run", help="run every job that is not committed yet (re-running resumes)")
    _common(p)
    p.add_argument("--address", default=None, help="address of an existing Ray cluster (default: start a local one)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default sqlite:///<root>/mlflow.db)")
    p.add_argument("--retry-failed", action="store_true", help="re-run jobs recorded as failed")
    p = sub.add_parser("status", help="coverage per study/stage, durations, failures with reasons")
    _common(p)
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("report", help="write tables, figures and report.md from the store")
    _common(p)
    from orchestrator.query import add_query_parser
    add_query_parser(sub)
    return ap


def root_of(args) -> Path | str:
    """--root as an absolute path, or a filesystem URI (s3://…) kept as given."""
    from store.remote import is_remote_uri
    if args.root and is_remote_uri(args.root):
        return args.root
    return Path(args.root or os.path.join("asyncwm-runs", profile_label(args.profile))).resolve()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "query":
        from orchestrator.query import cmd_query
        return cmd_query(args)
    try:
        cfg = load_profile(args.profile, args.sets)
        jobs = plan(cfg, args.study)
    except ConfigError as exc:
        print(f"asyncwm: error: {exc}", file=sys.stderr)
        return 2
    from store.layout import Layout
    try:
        layout = Layout(root_of(args))
    except ValueError as exc:   # an unreadable filesystem URI
        print(f"asyncwm: error: {exc}", file=sys.stderr)
        return 2
    if args.cmd == "run" and layout.remote is not None and not args.tracking_uri:
        print("asyncwm: error: a filesystem URI --root needs --tracking-uri (an MLflow server every node reaches; "
              "the default sqlite file lives under a local root)", file=sys.stderr)
        return 2
    if args.cmd == "plan":
        return cmd_plan(args, cfg, jobs, layout)
    if args.cmd == "run":
        return cmd_run(args, cfg, jobs, layout)
    if args.cmd == "status":
        from orchestrator.status import cmd_status
        return cmd_status(args, cfg, jobs, layout)
    if args.cmd == "report":
        from orchestrator.reports import write_reports
        out = write_reports(layout, jobs, cfg)
        for name, (table, missing) in ((k, v) for k, v in out.items() if k != "paths"):
            print(f"{name}: {len(table)} rows, {len(missing)} missing cells")
        print(f"report: {out['paths']['md']}")
        if layout.remote is not None:
            print(f"uploaded to {layout.display}/report/")
        return 0
    return 2


def cmd_plan(args, cfg, jobs, layout) -> int:
    states = job_states(jobs, layout)
    counts = Counter((j.study, j.stage) for j in jobs)
    if args.json:
        by_study: dict = {}
        for (st, sg), n in counts.items():
            by_study.setdefault(st, {})[sg] = n
        json.dump({"profile": cfg.name, "study": args.study, "root": layout.display, "counts": by_study,
                   "states": dict(Counter(states.values())),
                   "jobs": [{**{k: v for k, v in j.to_json().items() if k != "spec"}, "state": states[j.key]}
                            for j in jobs]}, sys.stdout, indent=1)
        print()
        return 0
    for j in jobs:
        deps = ",".join(f"{r}={d.key[:8]}" for r, d in j.deps.items())
        print(f"{j.key[:12]}  {states[j.key]:<8} {j.name}" + (f"  <- {deps}" if deps else ""))
    print()
    for (st, sg), n in sorted(counts.items()):
        nd = sum(1 for j in jobs if j.study == st and j.stage == sg and states[j.key] == "done")
        print(f"{st:<9} {sg:<18} {n:>4} jobs  {nd:>4} done")
    print(f"total {len(jobs)} jobs; " + ", ".join(f"{k} {v}" for k, v in sorted(Counter(states.values()).items())))
    return 0


def cmd_run(args, cfg, jobs, layout) -> int:
    from orchestrator.driver import run_grid
    layout.ensure()
    summary = run_grid(cfg, jobs, layout, address=args.address, tracking_uri=args.tracking_uri,
                       retry_failed=args.retry_failed)
    if summary.failed:
        print("failed jobs (re-run them with --retry-failed):", file=sys.stderr)
        names = {j.key: j.name for j in jobs}
        for key, reason in summary.failed.items():
            print(f"  {key[:12]} {names.get(key, '?')}: {reason}", file=sys.stderr)
    if summary.blocked:
        print(f"{len(summary.blocked)} jobs blocked by failed dependencies", file=sys.stderr)
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())
