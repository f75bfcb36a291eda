"""`asyncwm run`: take the root, record the run, run the grid (`orchestrator.driver`), say how it ended.

Called by `orchestrator.cli.main` with the parsed flags and the `orchestrator.selection.Selection`.
"""

from __future__ import annotations

import contextlib
import shlex
import sys

from orchestrator.log import get
from orchestrator.selection import Selection, manifest_profile

_log = get("cli")


def resume_command(args, sel: Selection) -> str:
    """The command that resumes this run: a plain run on the root resumes its last recorded run."""
    words = ["asyncwm", "run", "--root", sel.layout.display]
    for flag, value in (("--address", args.address), ("--tracking-uri", args.tracking_uri)):
        if value:
            words += [flag, value]
    return shlex.join(words)


class StoreUnavailable(RuntimeError):
    """The root cannot be created (one line for the user)."""


def _tracking_for_run(args, layout) -> int | None:
    """Settle `args.tracking_uri` (a root whose last run logged to a server logs there again) and check it
    and the Ray address answer. None when the run may go on, else its exit status (the error is said)."""
    from store import manifest
    from store.endpoints import http_endpoint, ray_endpoint, unreachable
    from store.redact import check_uri, display_uri, redact
    recorded_server = None
    if not args.tracking_uri and (server := manifest.recorded_tracking_uri(layout)):
        recorded_server = server
        # a run that resumes a root whose last run logged to a server logs there too, not to a new sqlite file
        args.tracking_uri = server
        _log.info(f"logging to the MLflow server this root's last run used: {display_uri(server)} (pass "
                  "--tracking-uri to choose another)")
    try:
        if args.tracking_uri:
            check_uri(args.tracking_uri, "--tracking-uri")
    except ValueError as exc:
        _log.error(f"{redact(str(exc))}")
        return 2
    if not layout.holds_database and not args.tracking_uri:
        _log.error("a filesystem URI --root needs --tracking-uri (an MLflow server every node reaches; "
                   "the default sqlite file lives under a local root)")
        return 2
    if args.address and (why := unreachable(ray_endpoint(args.address))):
        _log.error(f"no Ray cluster answers at {args.address} ({why}); start one there (`ray start "
                   "--head`) or leave out --address to run on a local cluster")
        return 1
    if args.tracking_uri and (why := unreachable(http_endpoint(args.tracking_uri))):
        other = (f"pass --tracking-uri {layout.mlflow_uri} to use the root's own database instead" if recorded_server
                 else "leave out --tracking-uri to use the root's own database")
        _log.error(f"no MLflow server answers at {display_uri(args.tracking_uri)} ({why}); start it "
                   f"(`mlflow server --host …`) or {other}")
        return 1
    return None


def _begin_run(args, sel: Selection, lock, started: dict):
    """What runs before the first job (a run with nothing to do writes nothing): take the root, record the run."""
    from orchestrator.driver import code_version
    from store import ledger, manifest
    from store.lock import command_info
    layout = sel.layout

    def begin() -> None:
        try:
            layout.ensure()
        except OSError as exc:
            raise StoreUnavailable(f"cannot create the store at {layout.display}: {exc.strerror or exc}") from None
        lock.acquire(command_info())
        if lock.previous:   # its driver died holding the root (kill -9, a crash): say that it is taken over
            dead = lock.previous
            _log.warning(f"took over {layout.display} from a holder that is gone (pid {dead.get('pid', '?')} on "
                         f"{dead.get('host', '?')}, since {dead.get('since', '?')})")
        for record in ledger.running(layout):   # we hold the root: their drivers are gone
            if layout.lock_covers_root or record.get("alive") is not None:
                ledger.clear_running(layout, record["key"])
        if layout.lock_covers_root:   # (a filesystem-URI root's lock is per host: another host may drive it)
            manifest.close_open_runs(layout)
        started["id"] = manifest.start_run(layout, manifest_profile(sel.profile), sel.sets, sel.study,
                                           sel.cfg.model_dump(mode="json"), code_version(), args.tracking_uri)
    return begin


def cmd_run(args, sel: Selection) -> int:
    from orchestrator.driver import run_grid
    from orchestrator.executor import make_executor
    from store import manifest
    from store.lock import DriverLock, LockHeld
    from workers.runner import TrackingUnavailable
    layout = sel.layout
    try:
        executor = make_executor(args.executor, sel.cfg, args.address)
    except ValueError as exc:
        _log.error(str(exc))
        return 2
    if (status := _tracking_for_run(args, layout)) is not None:
        return status
    lock, started = DriverLock(layout.root), {}
    outcome, summary = "crashed", None
    try:
        summary = run_grid(sel.cfg, sel.jobs, layout, address=args.address, tracking_uri=args.tracking_uri,
                           retry_failed=args.retry_failed, before_work=_begin_run(args, sel, lock, started),
                           executor=executor)
        outcome = ("cancelled" if summary.cancelled else "stopped" if summary.stopped else
                   "finished" if summary.ok else "failed")
    except (LockHeld, manifest.ManifestUnreadable) as exc:
        _log.error(str(exc))
        return 1
    except StoreUnavailable as exc:     # a root that cannot be created: bad input, like a bad flag
        _log.error(str(exc))
        return 2
    except TrackingUnavailable as exc:  # raised by the run's first task (workers.runner.open_tracking)
        outcome = "stopped"
        _log.error(str(exc))
        return 1
    except SystemExit as exc:           # orchestrator.resources.StoreUnwritable: a full or unwritable store
        outcome = "stopped" if type(exc).__name__ == "StoreUnwritable" else outcome
        raise
    except KeyboardInterrupt:
        outcome = "cancelled"
        raise
    finally:
        _end_run(layout, lock, started, outcome, summary)
    return _say_summary(args, sel, summary)


def _end_run(layout, lock, started: dict, outcome: str, summary) -> None:
    """The run's manifest entry closed with its outcome and counts; the root given back."""
    from store import manifest
    if "id" in started:
        counts = None if summary is None else {
            "planned": summary.planned, "done": summary.skipped + len(summary.done), "ran": len(summary.done),
            "failed": len(summary.failed), "blocked": len(summary.blocked)}
        with contextlib.suppress(OSError):      # a full disk must not turn a clean stop into a traceback
            manifest.end_run(layout, started["id"], outcome, counts)
    lock.release()


def _say_summary(args, sel: Selection, summary) -> int:
    """The closing lines after the progress summary; the exit status (0 all done, 1 failed/blocked/stopped,
    130 cancelled)."""
    from store.redact import redact
    done = f"{summary.skipped + len(summary.done)} of {summary.planned} jobs done ({len(summary.done)} this run)"
    if summary.cancelled:
        print(f"cancelled by {summary.cancelled}: {done}; resume with: {resume_command(args, sel)}", file=sys.stderr)
        return 130
    if summary.stopped:   # the cluster's fault: no job is recorded failed, so a plain run finishes the grid
        _log.warning(f"stopped: {summary.stopped}, not a failure of any job; {done}, committed results are intact; "
                     f"resume with: {resume_command(args, sel)}", extra={"tag": None})
    if summary.failed:
        print("failed jobs (re-run them with --retry-failed; a job refused for its resources runs once the "
              "`--set` its reason names is given):", file=sys.stderr)
        from orchestrator.progress import failure_lines
        names = {j.key: j.name for j in sel.jobs}
        for line in failure_lines([(key, names.get(key, "?"), redact(reason)) for key, reason in summary.failed.items()],
                                  "`asyncwm status --json` lists every failure"):
            print(line, file=sys.stderr)
    if summary.blocked:
        print(f"{len(summary.blocked)} jobs blocked by failed dependencies", file=sys.stderr)
    return 0 if summary.ok else 1
