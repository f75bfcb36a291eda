"""Each planned job's state (done / failed / running / pending) from the store."""

from __future__ import annotations


def job_states(jobs, layout) -> dict[str, str]:
    from store import ledger
    from store.results import committed_keys
    done = committed_keys(layout)
    failed = {f["key"] for f in ledger.failures(layout)}
    running = {r["key"] for r in ledger.running(layout)}
    return {j.key: "done" if j.key in done else "failed" if j.key in failed else "running" if j.key in running
            else "pending" for j in jobs}
