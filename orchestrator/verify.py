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
import sys

from jobs.names import STAGES, STUDIES
from store.integrity import Damage, check_job, quarantine
from store.results import committed_index
from workers.job import Job


def _report(layout, damaged: list[Damage], names: dict[str, str], out, moved: bool, by: str = "the next run") -> None:
    for d in damaged:
        label = names.get(d.key) or f"{d.study}/{d.stage}"
        for problem in d.problems:
            print(f"asyncwm: damaged {d.key[:12]} {label}: {problem}", file=out)
    if not damaged:
        return
    if moved:
        target = quarantine(layout, damaged)
        print(f"asyncwm: moved {len(damaged)} damaged job(s) aside to {target}; they count as not done and are "
              f"recomputed by {by}", file=out, flush=True)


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
        print(f"asyncwm: not moved ({why}): the next `asyncwm run` there sets them aside and recomputes them",
              file=out, flush=True)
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
    from orchestrator.selection import subcommand
    p = subcommand(subparsers, "verify", "check every committed job of a root: readable results, artifact checksums",
                   ["asyncwm verify", "asyncwm verify --root asyncwm-runs/smoke --dry-run",
                    "asyncwm verify --root asyncwm-runs/paper --study act3 --stage train",
                    "asyncwm verify --root asyncwm-runs/smoke && asyncwm run --root asyncwm-runs/smoke"],
                   "Read every committed result file in full and compare each job's artifacts with the sha256 "
                   "and size its commit recorded. Damaged jobs are moved to <root>/quarantine/<time>/ (never "
                   "deleted) so that the next `run` recomputes them; exit status 1 when any was found.")
    p.add_argument("--root", default=None, help="store root (default: as for `status`)")
    p.add_argument("--profile", default=None, help=argparse.SUPPRESS)   # names the default root only
    p.add_argument("--study", dest="target_study", default=None, choices=[*STUDIES, "all"],
                   help="only the committed jobs of this study (default all: every study)")
    p.add_argument("--stage", default=None, choices=STAGES, help="only the committed jobs of this stage (default: every stage)")
    p.add_argument("--dry-run", action="store_true", help="report only; move nothing")
    p.set_defaults(func=cmd_verify)
    return p


def cmd_verify(args) -> int:
    from orchestrator.selection import root_arg
    from store.layout import Layout
    from store.redact import redact
    try:
        layout = Layout(root_arg(args))
    except ValueError as exc:
        print(f"asyncwm: error: {redact(str(exc))}", file=sys.stderr)
        return 2
    from store.layout import root_problem
    if (problem := root_problem(layout, must_exist=True)) is not None:
        print(f"asyncwm: error: {problem[1]}", file=sys.stderr)
        return problem[0]
    study = None if args.target_study == "all" else args.target_study
    index = {key: where for key, where in committed_index(layout).items()
             if study in (None, where[0]) and args.stage in (None, where[1])}
    damaged = [d for key, (study, stage) in sorted(index.items())
               if (d := check_job(layout, study, stage, key, full=True)) is not None]
    moved = False if args.dry_run else set_aside_if_free(layout, [], damaged, sys.stdout)
    if args.dry_run:
        _report(layout, damaged, {}, sys.stdout, moved=False)
    scope = " ".join(f"{name} {value}" for name, value in (("study", study), ("stage", args.stage)) if value)
    print(f"verified {len(index)} committed jobs{' of ' + scope if scope else ''} under {layout.display}: "
          + (f"{len(damaged)} damaged" + ("" if moved else " (nothing moved)") if damaged else "all intact"))
    return 1 if damaged else 0
