"""`asyncwm logs KEY-OR-PREFIX [--tail N]`: one job's cell, state, attempts, failure and log.

The key may be any unique prefix of a job key found on the root (planned, committed, failed,
running, or with an artifacts folder). No match exits 1; an ambiguous prefix lists the
matching jobs and exits 2.
"""

from __future__ import annotations

import argparse
import sys

from orchestrator.log import get

_log = get("logs")


def add_parser(subparsers) -> argparse.ArgumentParser:
    from orchestrator.selection import add_format_args, add_selection_args, subcommand
    p = subcommand(subparsers, "logs", "one job's cell, state, attempts, failure reason and traceback, and its log",
                   ["asyncwm logs 3f9a2c", "asyncwm logs 3f9a2c --tail 50", "asyncwm logs 3f9a2c --root asyncwm-runs/smoke",
                    "asyncwm logs 3f9a2c --format json"],
                   "Show one job by its key or a unique key prefix: cell, state, attempts, the failure reason "
                   "and traceback, and its log (artifacts/<stage>/<key>/job.log).")
    p.add_argument("key", metavar="KEY-OR-PREFIX", help="a job key or a unique prefix of one")
    p.add_argument("--tail", type=int, default=None, metavar="N", help="only the last N lines of the log")
    add_selection_args(p)
    add_format_args(p)
    p.set_defaults(func=cmd_logs)
    return p


def cmd_logs(args) -> int:
    from orchestrator.selection import open_selection
    from orchestrator.states import job_states
    from store import ledger
    from store.joblog import LOG_NAME, attempts, read_log
    from store.layout import stages_on_disk
    from store.results import committed_index
    if args.tail is not None and args.tail < 0:
        _log.error("--tail must be a non-negative number of lines")
        return 2
    sel, status = open_selection(args, "logs", must_exist=True)
    if sel is None:
        return status
    layout, prefix = sel.layout, args.key.strip()
    planned = {j.key: j for j in sel.jobs}
    failures = {f["key"]: f for f in ledger.failures(layout)}
    running = {r["key"]: r for r in ledger.running(layout)}
    committed = committed_index(layout)
    on_disk = stages_on_disk(layout.root)
    known = set(planned) | set(failures) | set(running) | set(committed) | set(on_disk)
    matches = sorted(k for k in known if k.startswith(prefix)) if prefix else []
    if not matches:
        _log.error(f"no job on {layout.display} has a key starting with {prefix!r}")
        return 1
    if len(matches) > 1 and prefix not in matches:
        _log.info(f"{len(matches)} jobs match {prefix!r}; give more of the key:")
        for key in matches[:50]:
            job = planned.get(key)
            name = job.name if job else failures.get(key, running.get(key, {})).get("name", "?")
            print(f"  {key[:16]}  {name}", file=sys.stderr)
        if len(matches) > 50:
            print(f"  ... and {len(matches) - 50} more", file=sys.stderr)
        return 2
    key = prefix if prefix in matches else matches[0]
    job, fail, run = planned.get(key), failures.get(key), running.get(key)
    stage = (job.stage if job else None) or (committed.get(key, (None, None))[1]) or \
        (fail or run or {}).get("stage") or on_disk.get(key)
    study = (job.study if job else None) or (committed.get(key, (None, None))[0]) or (fail or run or {}).get("study")
    if job is not None:
        state = job_states([job], layout)[key]
    else:
        state = "done" if key in committed else "failed" if fail else "running" if run else "unplanned"
    log_path = layout.root / "artifacts" / str(stage) / key / LOG_NAME
    text = read_log(log_path, args.tail)
    name = job.name if job else (fail or run or {}).get("name", "?")
    if args.fmt != "table":
        _structured(args.fmt, {"key": key, "name": name, "study": study, "stage": stage,
                               "cell": job.cell if job is not None else None, "state": state,
                               "attempts": attempts(log_path), "failure": fail, "log_path": str(log_path),
                               "log": text})
        return 0
    print(f"key      {key}")
    print(f"job      {name}  ({study}/{stage})")
    if job is not None:
        print("cell     " + " ".join(f"{k}={v}" for k, v in job.cell.items()))
    print(f"state    {state}")
    print(f"attempts {attempts(log_path)}" + (f" ({fail.get('attempts')} failed)" if fail else ""))
    if fail:
        print(f"failed   {fail.get('failed_at', '?')} on {fail.get('host', '?')}: {fail.get('reason', '?')}")
        if fail.get("traceback"):
            print("\ntraceback:\n" + str(fail["traceback"]).rstrip())
    if text is None:
        print(f"\nno log at {log_path}")
    else:
        shown = f"last {args.tail} lines of " if args.tail is not None else ""
        print(f"\n{shown}{log_path}:\n{text.rstrip()}")
    return 0


def _structured(fmt: str, record: dict) -> None:
    """The job as one JSON object, or as CSV with one row (the cell, the failure as JSON text)."""
    import json

    from orchestrator.selection import write_csv
    if fmt == "json":
        json.dump(record, sys.stdout, indent=1, default=str)
        print()
        return
    write_csv([{k: v if k != "failure" or v is None else {f: v.get(f) for f in ("failed_at", "host", "reason",
                                                                                  "attempts")}
                for k, v in record.items()}])
