"""Driver-side repair of MLflow runs left behind by dead attempts.

A killed worker leaves its run RUNNING. Before a sweep resumes, every RUNNING run is resolved
against the committed results (the single truth of "done"): a run whose key is committed (killed
after the commit) becomes FINISHED unless its key already has a FINISHED run; any other becomes
KILLED. Nothing is written when there is nothing to repair.
"""

from __future__ import annotations

from mlflow import MlflowClient

from store._mlflow import KEY_TAG, all_runs, retry


def reconcile_runs(tracking_uri: str, experiment_ids: list[str], committed: set[str],
                   live: set[str] = frozenset(), key: str | None = None) -> dict[str, int]:
    """Resolve RUNNING runs (of one `key` only, if given); `live` keys (jobs running right now
    elsewhere) are left alone."""
    client = MlflowClient(tracking_uri=tracking_uri)
    where = "attributes.status = 'RUNNING'" + (f" and tags.`{KEY_TAG}` = '{key}'" if key else "")
    stale = all_runs(client, experiment_ids, where)
    counts = {"finished": 0, "killed": 0}
    if not stale:
        return counts
    finished = {r.data.tags.get(KEY_TAG) for r in all_runs(client, experiment_ids, "attributes.status = 'FINISHED'")}
    for run in stale:
        key = run.data.tags.get(KEY_TAG)
        if key in live:
            continue
        status = "FINISHED" if key in committed and key not in finished else "KILLED"
        retry(lambda r=run.info.run_id, s=status: client.set_terminated(r, s))
        if status == "FINISHED":
            finished.add(key)
        counts["finished" if status == "FINISHED" else "killed"] += 1
    return counts
