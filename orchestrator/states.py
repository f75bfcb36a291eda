"""Each planned job's state (done / failed / running / interrupted / pending) from the store.

A ledger running record is only `running` while its owner can still be alive: a record whose
pid is dead on this host, any record while no driver holds the root's lock, or a record older
than the live driver's lock (left by an earlier driver) is `interrupted`.
"""

from __future__ import annotations

STATES: tuple[str, ...] = ("done", "failed", "running", "interrupted", "pending")


def is_interrupted(record: dict, driver: dict | None) -> bool:
    """Whether the owner of a running `record` is gone; `driver` is the lock holder (or None)."""
    if record.get("alive") is False or driver is None:
        return True
    since = str(driver.get("since") or "")
    return bool(since) and str(record.get("started_at", "")) < since


def live_running(layout) -> tuple[list[dict], list[dict]]:
    """(running records whose owner is alive, records whose owner is gone)."""
    from store import ledger
    from store.lock import holder
    driver = holder(layout.root)
    live, gone = [], []
    for record in ledger.running(layout):
        (gone if is_interrupted(record, driver) else live).append(record)
    return live, gone


def job_states(jobs, layout) -> dict[str, str]:
    from store import ledger
    from store.results import committed_keys
    done = committed_keys(layout)
    failed = {f["key"] for f in ledger.failures(layout)}
    live, gone = live_running(layout)
    running, interrupted = {r["key"] for r in live}, {r["key"] for r in gone}
    return {j.key: "done" if j.key in done else "failed" if j.key in failed else "running" if j.key in running
            else "interrupted" if j.key in interrupted else "pending" for j in jobs}


STATES: tuple[str, ...] = ("done", "failed", "running", "interrupted", "blocked", "pending")


def mark_blocked(jobs, states: dict[str, str]) -> dict[str, str]:
    """``states`` with every pending job that depends on a failed one (directly or through others) as
    ``blocked``: `run` skips those until the failure is retried, so they are not simply to do."""
    from orchestrator.schedule import dependents
    failed = {k for k, v in states.items() if v == "failed"}
    blocked = {j.key for j in dependents(list(jobs), failed)} if failed else set()
    return {k: "blocked" if v == "pending" and k in blocked else v for k, v in states.items()}
