"""Training curves as the report draws them: the step metrics of each job's MLflow runs, one curve per job
(a resumed job's attempts joined, `step_metrics`)."""

from __future__ import annotations

from collections.abc import Collection, Iterable

import pandas as pd
from mlflow import MlflowClient

from jobs.names import CELL_FIELDS
from store._mlflow import (  # also sets MLflow's environment defaults (read lazily by MLflow)
    KEY_TAG,
    RETIRED_TAG,
    SUPERSEDED_TAG,
    all_runs,
    experiment_name,
    is_sqlite,
    of_root,
    quote,
    retry,
    sqlite_path,
)
from store.redact import check_uri


def no_curves() -> pd.DataFrame:
    """What `step_metrics` gives when there is nothing to read: no rows, its columns."""
    return pd.DataFrame(columns=["key", *CELL_FIELDS, "metric", "step", "value"])


def step_metrics(tracking_uri: str, study: str, stage: str, metrics: Iterable[str],
                 keys: Collection[str] | None = None, root: str | None = None) -> pd.DataFrame:
    """Histories of ``metrics`` of the jobs of one (study, stage) with a FINISHED run (only ``keys`` when
    given; only the store ``root``'s runs), long: ``key``, the cell fields (tag text, None when absent),
    ``metric``, ``step``, ``value``.

    A job resumed after a killed or failed attempt finished a run that holds only the steps after its
    resume point; the earlier attempts' points (runs of the key that are neither retired nor superseded,
    started before the FINISHED one) fill in the steps it lacks, so a curve is whole, not cut at the resume."""
    columns = list(no_curves().columns)
    db = sqlite_path(tracking_uri) if is_sqlite(tracking_uri) else None
    if db is not None and not db.is_file():   # nothing ran yet: never create the database here
        return no_curves()
    client = MlflowClient(tracking_uri=check_uri(tracking_uri, "tracking URI"))
    exp = client.get_experiment_by_name(experiment_name(study))
    if exp is None:
        return pd.DataFrame(columns=columns)
    runs = [r for r in all_runs(client, [exp.experiment_id], f"tags.stage = {quote(stage)}") if of_root(r, root)]
    by_key: dict[str, list] = {}
    for run in runs:
        key = run.data.tags.get(KEY_TAG)
        if key is not None and (keys is None or key in keys):
            by_key.setdefault(key, []).append(run)
    rows = []
    for key, key_runs in by_key.items():
        finished = [r for r in key_runs if r.info.status == "FINISHED"]
        if not finished:
            continue
        final = max(finished, key=lambda r: r.info.start_time)
        earlier = sorted((r for r in key_runs if r.info.status in ("KILLED", "FAILED")
                          and r.info.start_time < final.info.start_time
                          and RETIRED_TAG not in r.data.tags and SUPERSEDED_TAG not in r.data.tags),
                         key=lambda r: r.info.start_time, reverse=True)
        cell = {f: final.data.tags.get(f) for f in CELL_FIELDS}
        for metric in metrics:
            points: dict[int, float] = {}
            for run in [final, *earlier]:   # the latest attempt's value of a step wins
                if metric not in run.data.metrics:
                    continue
                history = retry(lambda r=run.info.run_id, m=metric: client.get_metric_history(r, m))
                for p in history:
                    points.setdefault(int(p.step), float(p.value))
            rows += [{"key": key, **cell, "metric": metric, "step": step, "value": value}
                     for step, value in sorted(points.items())]
    return pd.DataFrame(rows, columns=columns)
