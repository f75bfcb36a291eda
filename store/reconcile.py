"""Driver-side repair of MLflow runs left behind by dead attempts.

A killed worker leaves its run RUNNING. Before a sweep resumes, every RUNNING run is resolved
against the committed results (the single truth of "done"): a run whose key is committed (killed
after the commit) becomes FINISHED unless its key already has a FINISHED run; any other becomes
KILLED. Nothing is written when there is nothing to repair.

When results are removed (`invalidate`) or set aside (quarantine), :func:`retire_runs` marks the
FINISHED runs of those keys KILLED with tag ``asyncwm.retired``, so MLflow never shows a job as
done whose result is gone.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from store._mlflow import KEY_TAG, RETIRED_TAG, all_runs, experiment_name, of_root, retry


def reconcile_runs(tracking_uri: str, experiment_ids: list[str], committed: set[str],
                   live: set[str] = frozenset(), key: str | None = None, root: str | None = None) -> dict[str, int]:
    """Resolve RUNNING runs (of one `key` only, if given) of the store `root` (its tag ``asyncwm.root``;
    None: every run): another root's runs on a shared tracking server are not this root's to judge.
    `live` keys (jobs running right now elsewhere) are left alone."""
    client = MlflowClient(tracking_uri=tracking_uri)
    where = "attributes.status = 'RUNNING'" + (f" and tags.`{KEY_TAG}` = '{key}'" if key else "")
    stale = [r for r in all_runs(client, experiment_ids, where) if of_root(r, root)]
    counts = {"finished": 0, "killed": 0}
    if not stale:
        return counts
    finished = {r.data.tags.get(KEY_TAG) for r in all_runs(client, experiment_ids, "attributes.status = 'FINISHED'")
                if of_root(r, root)}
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


def retire_runs(tracking_uri: str, keys_by_study: Mapping[str, set[str]], why: str, root: str | None = None) -> int:
    """Mark KILLED, tagged ``asyncwm.retired = why``, the FINISHED runs of these jobs, whose results
    were just removed (invalidated) or set aside (quarantined): the committed result file is what
    "done" means, and MLflow mirrors it. Returns how many runs changed (0 when there is no such
    experiment). A re-run then finishes a new run for the key, as after any re-run."""
    client = MlflowClient(tracking_uri=tracking_uri)
    n = 0
    for study, keys in keys_by_study.items():
        exp = retry(lambda s=study: client.get_experiment_by_name(experiment_name(s)))
        if exp is None or not keys:
            continue
        for run in all_runs(client, [exp.experiment_id], "attributes.status = 'FINISHED'"):
            if run.data.tags.get(KEY_TAG) in keys and of_root(run, root):
                rid = run.info.run_id
                retry(lambda r=rid: client.set_tag(r, RETIRED_TAG, why))
                retry(lambda r=rid: client.set_terminated(r, "KILLED"))
                n += 1
    return n


def retire_in_root(layout, jobs: Iterable, why: str, out) -> None:
    """:func:`retire_runs` of ``jobs`` (anything with ``study`` and ``key``: jobs, damage records) on the
    tracking server the root's runs logged to (``run --tracking-uri``, recorded in its manifest) or
    else on the root's own MLflow database, when it has one; what could not be done is said on ``out``."""
    keys_by_study: dict[str, set[str]] = {}
    for job in jobs:
        keys_by_study.setdefault(job.study, set()).add(job.key)
    if not keys_by_study:
        return
    db = layout.mlflow_db
    if layout.tracking_uri_override:
        from store.endpoints import tracking_server_down
        from store.redact import display_uri
        if why_down := tracking_server_down(layout.mlflow_uri):   # a dead server: minutes of retries
            print(f"asyncwm: warning: no MLflow server answers at {display_uri(layout.mlflow_uri)} ({why_down}); "
                  f"the MLflow runs of these jobs still say FINISHED until they are re-run", file=out)
            return
    elif db is None or not db.is_file():
        print(f"asyncwm: note: no MLflow database under {layout.display}; the MLflow runs of these jobs (on a "
              f"tracking server?) still say FINISHED until they are re-run", file=out)
        return
    try:
        n = retire_runs(layout.mlflow_uri, keys_by_study, why, root=layout.store_id)
    except (MlflowException, OSError, ValueError) as exc:   # e.g. a database of another MLflow version
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        print(f"asyncwm: warning: the MLflow runs of these jobs were not updated ({first}); they still say "
              f"FINISHED until the jobs are re-run", file=out)
        return
    print(f"asyncwm: MLflow: {n} FINISHED runs of these jobs marked KILLED (tag {RETIRED_TAG}={why})", file=out)
