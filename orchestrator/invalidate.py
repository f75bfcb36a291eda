"""`asyncwm invalidate`: forget the committed jobs of one stage (and what was computed from them).

The targets are the planned jobs of ``--study``/``--stage`` whose cell matches every ``--filter
field=value``; their dependents follow the plan's dependencies transitively (any study of the
root's recorded runs). Listed first, then, after confirmation (``--yes``; with no terminal and
no ``--yes`` nothing is removed), each job's artifact folder (checkpoints, resume points) and
then its result file are deleted, so the next ``run`` recomputes them from scratch. It holds the
root's driver lock meanwhile: while a run works there it refuses, naming that driver, and removes
nothing.
:func:`stale_code` tells `status` which stages hold rows of another code version.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

from jobs.names import CELL_FIELDS, CELL_VALUES, INT_CELL_FIELDS, STAGES, STUDIES
from orchestrator.log import get
from orchestrator.schedule import dependents
from store.integrity import has_artifacts, remove_job
from store.lock import DriverLock, LockHeld, command_info, holder, lock_path
from store.results import committed_keys, read_results
from workers.job import Job

_log = get("invalidate")


def add_parser(subparsers) -> argparse.ArgumentParser:
    from orchestrator.selection import subcommand
    p = subcommand(subparsers, "invalidate",
                   "remove the committed results of a stage (and their dependents) so `run` recomputes them",
                   ["asyncwm invalidate --study act3 --stage train",
                    "asyncwm invalidate --study act3 --stage probe --filter world=causal --filter seed=0 --yes",
                    "asyncwm invalidate --root asyncwm-runs/smoke --study act1 --stage collect --yes && asyncwm run"],
                   "List the committed jobs of --study/--stage matching every --filter, and their committed "
                   "dependents, then delete their results, checkpoints and resume points after confirmation.")
    p.add_argument("--study", dest="target_study", required=True, choices=STUDIES, help="the study of the jobs")
    p.add_argument("--stage", required=True, choices=STAGES, help="the stage of the jobs")
    p.add_argument("--filter", dest="filters", action="extend", nargs="+", default=[], metavar="FIELD=VALUE",
                   help=f"only cells with this value (repeatable, or several after one --filter, as in `query`); "
                        f"fields: {', '.join(CELL_FIELDS)}")
    p.add_argument("--yes", action="store_true", help="remove without asking")
    p.add_argument("--profile", default=None, help="plan with this profile (default: the root's recorded runs)")
    p.add_argument("--root", default=None, help="store root (default: as for `status`)")
    p.add_argument("--set", dest="sets", action="append", default=None, metavar="KEY=VALUE",
                   help="plan with this override (default: the root's recorded runs)")
    p.set_defaults(func=cmd_invalidate, study=None)
    return p


def parse_filters(items: list[str]) -> dict[str, str]:
    """``["rung=F", "seed=01"]`` -> ``{"rung": "F", "seed": "1"}``; a field or value no cell can have is a ValueError
    (a typo would otherwise match nothing, and `invalidate ... && asyncwm run` recompute nothing)."""
    out = {}
    for item in items:
        field, sep, value = item.partition("=")
        if not sep or field not in CELL_FIELDS:
            raise ValueError(f"--filter {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(CELL_FIELDS)}")
        if field in CELL_VALUES and value not in CELL_VALUES[field]:
            raise ValueError(f"--filter {item!r}: unknown {field} {value!r}; allowed: {', '.join(CELL_VALUES[field])}")
        if field in INT_CELL_FIELDS:
            if not value.isdigit():
                raise ValueError(f"--filter {item!r}: {field} must be a non-negative integer")
            value = str(int(value))
        out[field] = value
    return out


def _confirm(n: int) -> bool | None:
    """True/False from the terminal, None when there is none to ask."""
    if not sys.stdin.isatty():
        return None
    answer = input(f"remove these {n} jobs' results and artifacts? [y/N] ")
    return answer.strip().lower() in ("y", "yes")


def cmd_invalidate(args) -> int:
    from orchestrator.selection import open_selection
    try:
        filters = parse_filters(args.filters)
    except ValueError as exc:
        _log.error(str(exc))
        return 2
    sel, status = open_selection(args, "invalidate", must_exist=True)
    if sel is None:
        return status
    layout, jobs = sel.layout, sel.jobs
    targets = [j for j in jobs if j.study == args.target_study and j.stage == args.stage
               and all(str(j.cell.get(f)) == v for f, v in filters.items())]
    downstream = dependents(jobs, {j.key for j in targets})
    committed = committed_keys(layout)
    chosen = [j for j in targets + downstream
              if j.key in committed or has_artifacts(layout, j.stage, j.key)]
    if not targets:   # a filter or stage no planned job has: a typo, not "nothing to do" (`… && asyncwm run`)
        planned = sum(1 for j in jobs if j.study == args.target_study and j.stage == args.stage)
        what = (f"of the {planned} planned {args.target_study}/{args.stage} jobs none matches "
                f"{' '.join(args.filters)}" if planned else
                f"the plan of {layout.display} has no {args.target_study}/{args.stage} jobs")
        _log.error(f"nothing to invalidate: {what}")
        return 2
    if not chosen:
        print(f"nothing to invalidate: no committed {args.target_study}/{args.stage} job matches "
              f"({len(targets)} planned match) under {layout.display}")
        return 0
    # a driver at work there would commit into folders removed under it, from inputs removed: refuse
    # at once, then hold the root from the confirmation to the last removal (not while asking)
    if (driver := holder(layout.root)) is not None:
        return _refuse(LockHeld(lock_path(layout.root), driver))
    return _remove(args, layout, targets, chosen, committed)


def _refuse(exc: LockHeld) -> int:
    _log.error(f"{exc}; nothing removed (invalidate once that run has finished, or stop it first)")
    return 1


def _remove(args, layout, targets: list[Job], chosen: list[Job], committed: set[str]) -> int:
    """List `chosen`, ask (unless --yes), then remove them holding the root."""
    target_keys = {j.key for j in targets}
    n_results = sum(j.key in committed for j in chosen)
    print(f"{'removing' if args.yes else 'would remove'} {n_results} committed results ({sum(j.key in committed for j in targets)} of "
          f"{args.target_study}/{args.stage}, the rest depending on them) and the artifacts of {len(chosen)} jobs "
          f"under {layout.display}:")
    for j in chosen:
        what = "" if j.key in target_keys else "  (dependent)"
        state = "committed" if j.key in committed else "resume point"
        print(f"  {j.key[:12]} {state:<12} {j.name}{what}")
    if not args.yes:
        ok = _confirm(len(chosen))
        if ok is None:
            _log.error("not removing anything without confirmation: no terminal to ask (pass --yes)")
            return 1
        if not ok:
            print("nothing removed")
            return 1
    try:
        lock = DriverLock(layout.root).acquire(command_info())
    except LockHeld as exc:   # a run started while we asked
        return _refuse(exc)
    try:
        for j in chosen:
            remove_job(layout, j.study, j.stage, j.key)
    finally:
        lock.release()
    print(f"removed {len(chosen)} jobs; `asyncwm run --root {layout.display}` recomputes them")
    from store.reconcile import retire_in_root  # MLflow mirrors the store: their runs stop saying FINISHED
    retire_in_root(layout, [j for j in chosen if j.key in committed], "invalidated", sys.stdout)
    return 0


def stale_code(layout, jobs: list[Job], current: str) -> dict[tuple[str, str], Counter]:
    """{(study, stage): Counter(code_version -> committed jobs)} of planned jobs committed by other code."""
    keys = {j.key for j in jobs}
    df = read_results(layout, columns=["key", "study", "stage", "code_version"])
    if df.empty:
        return {}
    df = df[df["key"].isin(keys)].drop_duplicates("key")
    df = df[df["code_version"].fillna("?") != current]
    out: dict[tuple[str, str], Counter] = {}
    for (study, stage), group in df.groupby(["study", "stage"]):
        out[(study, stage)] = Counter(group["code_version"].fillna("?"))
    return out


#: what computes a job's numbers: its code, the profiles (the plan's specs and keys come from configs/
#: too), and the dependency pins and torch build the set-up installs
JOB_CODE = ("jobs", "workers", "configs", "pyproject.toml", "setup.sh")


def job_code_changes(old: str, repo: Path | None = None) -> list[str] | str:
    """Files of `JOB_CODE` that differ between commit `old` and the checkout as it is now (uncommitted
    edits included), or why that cannot be told (a str): `old` had uncommitted edits (`-dirty`), is
    no commit of this checkout, or git is not there."""
    import subprocess
    repo = Path(__file__).resolve().parents[1] if repo is None else repo
    if old.endswith("-dirty"):
        return "it had uncommitted edits"
    if not old or any(c not in "0123456789abcdef" for c in old):
        return "not a commit"
    try:
        p = subprocess.run(["git", "-C", str(repo), "diff", "--name-only", old, "--", *JOB_CODE],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "no git here"
    return p.stdout.split() if p.returncode == 0 else "not a commit of this checkout"


def stale_code_lines(layout, jobs: list[Job], repo: Path | None = None) -> list[str]:
    """Lines for `status`: stages with committed rows of another code version than this one, and per
    such version whether any file that computes results differs from the code now (`job_code_changes`)."""
    from orchestrator.driver import code_version
    current = code_version()
    stale = stale_code(layout, jobs, current)
    if not stale:
        return []
    lines = [f"\ncommitted by other code (current code {current}):"]
    for (study, stage), versions in sorted(stale.items()):
        shown = ", ".join(f"{n} by {v}" for v, n in versions.most_common())
        lines.append(f"  {study:<9} {stage:<18} {shown}")
    folders = ", ".join(f if "." in f else f"{f}/" for f in JOB_CODE)
    for version in sorted({v for versions in stale.values() for v in versions}):
        changed = job_code_changes(version, repo)
        if isinstance(changed, str):
            lines.append(f"  {version}: cannot tell what changed since ({changed}); "
                         "recompute a stage with `asyncwm invalidate --study S --stage T` if its code did")
        elif not changed:
            lines.append(f"  {version}: no file of {folders} differs from it, so its results stand")
        else:
            names = ", ".join(changed[:5]) + (f" and {len(changed) - 5} more" if len(changed) > 5 else "")
            lines.append(f"  {version}: {len(changed)} file(s) of {folders} differ ({names}); recompute a "
                         "stage they touch with `asyncwm invalidate --study S --stage T`")
    return lines
