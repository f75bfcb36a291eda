"""`asyncwm verify`, and the check `run` and `status` make before they trust a committed job.

- `run` (:func:`inspect_done`, then :func:`set_aside` once it holds the root): every planned
  committed job gets the cheap check (its result file's footer reads; each recorded artifact
  exists with its recorded size), and every committed input of a job about to run also the full
  one (row groups read, sha256 of its artifacts).
- `status`: the cheap check only.
- `verify`: the full check of every committed job under the root, planned or not.

A damaged job's result file and artifact folder are moved to ``<root>/quarantine/<time>/``
(never deleted) and it counts as not done: the next `run` recomputes it, then what waits on it.
A URI root (``s3://…``) is checked and quarantined in the bucket itself, through the same
:mod:`store.fs` calls as a local root: the checksums are of the stored objects, never of this
node's cached copies (a set-aside job's cached copy is dropped).
Files are moved only by whoever holds the root's driver lock: `run` once it holds it, `verify` and
`status` only while no driver does (else they report the damage and leave the files in place).
"""

from __future__ import annotations

import argparse
import logging
import sys

from jobs.names import STAGES, STUDIES
from orchestrator.log import get, say
from store.integrity import Damage, check_job, quarantine
from store.results import committed_index
from workers.job import Job

_log = get("verify")


def _report(layout, damaged: list[Damage], names: dict[str, str], out, moved: bool, by: str = "the next run") -> None:
    for d in damaged:
        label = names.get(d.key) or f"{d.study}/{d.stage}"
        for problem in d.problems:
            say(out, f"damaged {d.key[:12]} {label}: {problem}", logging.WARNING, tag=None)
    if not damaged:
        return
    if moved:
        target = quarantine(layout, damaged)
        say(out, f"moved {len(damaged)} damaged job(s) aside to {target}; they count as not done and are "
            f"recomputed by {by}", logging.WARNING, tag=None)


def set_aside(layout, jobs: list[Job], damaged: list[Damage], out=sys.stderr, mlflow: bool = False,
              by: str = "the next run") -> None:
    """Report the damaged jobs and move their files to quarantine (the caller holds the root; `by`: which
    run recomputes them, as the message says);
    `mlflow`: also retire their FINISHED MLflow runs (`verify`, `status`; a `run` re-runs them, and
    the new run's finish supersedes the old ones, without the driver importing MLflow)."""
    # found before the lock was taken: a run may have set it aside and recomputed it meanwhile
    damaged = [d for d in damaged if check_job(layout, d.study, d.stage, d.key, full=True) is not None]
    _report(layout, damaged, {j.key: j.name for j in jobs}, out, moved=True, by=by)
    if mlflow and damaged:
        from store.reconcile import retire_in_root
        retire_in_root(layout, damaged, "quarantined", out)


def set_aside_if_free(layout, jobs: list[Job], damaged: list[Damage], out=sys.stderr) -> bool:
    """Move the damaged jobs aside holding the root; while a driver holds it (or the root is read-only
    to us) only report them. True when they were moved."""
    from store.lock import DriverLock, LockHeld, command_info
    if not damaged:
        return True
    try:
        lock = DriverLock(layout.root).acquire(command_info())
    except (LockHeld, OSError) as exc:
        _report(layout, damaged, {j.key: j.name for j in jobs}, out, moved=False)
        why = "a driver holds the root" if isinstance(exc, LockHeld) else f"the root's lock: {exc}"
        say(out, f"not moved ({why}): the next `asyncwm run` there sets them aside and recomputes them", logging.WARNING, tag=None)
        return False
    try:
        set_aside(layout, jobs, damaged, out, mlflow=True)
    finally:
        lock.release()
    return True


def inspect_done(layout, jobs: list[Job], done: set[str], full_inputs: bool = True) -> tuple[set[str], list[Damage]]:
    """(`done` without the damaged jobs, the damage found); reads only: nothing is moved."""
    by_key = {j.key: j for j in jobs}
    damaged: dict[str, Damage] = {}

    def check(key: str, full: bool) -> None:
        job = by_key[key]
        found = check_job(layout, job.study, job.stage, key, full=full)
        if found is not None:
            damaged[key] = found

    for key in sorted(done):
        check(key, full=False)
    trusted = set(done) - set(damaged)
    checked: set[str] = set()
    while full_inputs:   # inputs of the jobs to run; a damaged input is to run too, so look again
        inputs = {d for j in jobs if j.key not in trusted for d in j.dep_keys() if d in trusted} - checked
        if not inputs:
            break
        for key in sorted(inputs):
            check(key, full=True)
        checked |= inputs
        trusted -= set(damaged)
    return trusted, list(damaged.values())


def add_parser(subparsers) -> argparse.ArgumentParser:
    from orchestrator.selection import add_format_args, subcommand
    p = subcommand(subparsers, "verify", "check every committed job of a root: readable results, artifact checksums",
                   ["asyncwm verify", "asyncwm verify --root asyncwm-runs/smoke --dry-run",
                    "asyncwm verify --root asyncwm-runs/paper --study act3 --stage train",
                    "asyncwm verify --root asyncwm-runs/smoke && asyncwm run --root asyncwm-runs/smoke",
                    "asyncwm verify --format json | jq '.damaged[].key'"],
                   "Read every committed result file in full and compare each job's artifacts with the sha256 "
                   "and size its commit recorded. Damaged jobs are moved to <root>/quarantine/<time>/ (never "
                   "deleted) so that the next `run` recomputes them; exit status 1 when any was found.")
    p.add_argument("--root", default=None, help="store root (default: as for `status`)")
    p.add_argument("--profile", default=None, help=argparse.SUPPRESS)   # names the default root only
    p.add_argument("--study", dest="target_study", default=None, choices=[*STUDIES, "all"],
                   help="only the committed jobs of this study (default all: every study)")
    p.add_argument("--stage", default=None, choices=STAGES, help="only the committed jobs of this stage (default: every stage)")
    p.add_argument("--dry-run", action="store_true", help="report only; move nothing")
    add_format_args(p)
    p.set_defaults(func=cmd_verify)
    return p


def cmd_verify(args) -> int:
    from orchestrator.selection import root_arg
    from store.layout import Layout
    from store.redact import redact
    try:
        layout = Layout(root_arg(args))
    except ValueError as exc:
        _log.error(redact(str(exc)))
        return 2
    from store.layout import root_problem
    if (problem := root_problem(layout, must_exist=True)) is not None:
        _log.error(problem[1])
        return problem[0]
    study = None if args.target_study == "all" else args.target_study
    index = {key: where for key, where in committed_index(layout).items()
             if study in (None, where[0]) and args.stage in (None, where[1])}
    damaged = [d for key, (study, stage) in sorted(index.items())
               if (d := check_job(layout, study, stage, key, full=True)) is not None]
    # the table lists the damage on stdout (it is the result); json and csv carry it, and the messages go to stderr
    said = sys.stdout if args.fmt == "table" else sys.stderr
    moved = False if args.dry_run else set_aside_if_free(layout, [], damaged, said)
    if args.dry_run:
        _report(layout, damaged, {}, said, moved=False)
    return _verified(args, layout, index, damaged, moved, study)


def _verified(args, layout, index: dict, damaged: list[Damage], moved: bool, study: str | None) -> int:
    """The result in --format's form; the exit status (1 when any job is damaged)."""
    import json

    from orchestrator.selection import write_csv
    problems = {d.key: d.problems for d in damaged}
    rows = [{"key": key, "study": st, "stage": sg, "state": "damaged" if key in problems else "intact",
             "problems": "; ".join(problems.get(key, []))} for key, (st, sg) in sorted(index.items())]
    if args.fmt == "json":
        json.dump({"root": layout.display, "study": study, "stage": args.stage, "verified": len(index),
                   "damaged": [{**row, "problems": problems[row["key"]]} for row in rows if row["key"] in problems],
                   "moved": bool(damaged) and moved}, sys.stdout, indent=1)
        print()
    elif args.fmt == "csv":
        write_csv(rows, fields=["key", "study", "stage", "state", "problems"])
    else:
        scope = " ".join(f"{name} {value}" for name, value in (("study", study), ("stage", args.stage)) if value)
        print(f"verified {len(index)} committed jobs{' of ' + scope if scope else ''} under {layout.display}: "
              + (f"{len(damaged)} damaged" + ("" if moved else " (nothing moved)") if damaged else "all intact"))
    return 1 if damaged else 0
