"""MLflow adapter: one experiment per study, one run per job (DESIGN.md sections 3-4).

Driver side, once, before any worker starts: :func:`init_tracking` creates the database
(forcing the schema migration once; parallel first-time migrations of a fresh sqlite DB fail)
and every experiment (racing ``set_experiment`` calls send runs silently to "Default").

Worker side: :class:`JobRun` talks to MLflow through an explicit :class:`MlflowClient` and an
explicit ``experiment_id`` only: no ``set_experiment``, no global active run, so concurrent
worker processes cannot interfere. A killed attempt leaves its run RUNNING; the next
:meth:`JobRun.start` for the same key marks it KILLED before creating a fresh run, and a
successful :meth:`JobRun.finish` leaves exactly one FINISHED run per key.

The committed result file (:mod:`store.results`) stays the truth of "done"; MLflow mirrors it.
A tracking URI carrying credentials is refused (:func:`store.redact.check_uri`): a server's
credentials come from ``MLFLOW_TRACKING_USERNAME`` / ``MLFLOW_TRACKING_PASSWORD``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import mlflow
import pandas as pd
from mlflow import MlflowClient
from mlflow.entities import Metric, Param, RunTag
from mlflow.exceptions import MlflowException
from mlflow.utils.validation import MAX_METRICS_PER_BATCH, MAX_PARAMS_TAGS_PER_BATCH

from store._mlflow import (  # also sets MLflow's environment defaults (read lazily by MLflow)
    ATTEMPT_TAG,
    ERROR_TAG,
    EXPERIMENT_PREFIX,
    KEY_TAG,
    ROOT_TAG,
    SUPERSEDED_TAG,
    TERMINAL,
    all_runs,
    as_uri,
    clean_name,
    clean_tags,
    drop_empty_db,
    experiment_name,
    flatten,
    is_sqlite,
    key_filter,
    of_root,
    quiet_mlflow_logging,
    quote,
    retry,
    seed_sqlite_db,
    sqlite_path,
)
from store.redact import check_uri, display_uri


def init_tracking(tracking_uri: str, artifact_root: str | Path | None, studies: Iterable[str],
                  own_db: bool = False) -> dict[str, str]:
    """Create the tracking DB (sqlite: migrated once, under a file lock) and the experiments.

    Each study gets experiment ``asyncwm-<study>`` with artifact location
    ``<artifact_root>/<study>`` (a file URI when ``artifact_root`` is a path); with a server
    URI pass ``artifact_root=None`` to let the server choose. Idempotent: existing experiments
    are reused (deleted ones restored). ``own_db``: the sqlite DB is the root's own (``<root>/mlflow.db``), so
    its experiments follow the root when it was copied or moved (`_follow_moved_root`); never for a DB that
    other roots may share. Returns ``study -> experiment_id``.
    """
    quiet_mlflow_logging()
    check_uri(tracking_uri, "tracking URI")
    if tracking_uri.startswith("file:") or "://" not in tracking_uri and ":" not in tracking_uri:
        raise ValueError(f"tracking URI {display_uri(tracking_uri)}: the file store is deprecated in MLflow 3; "
                         "use sqlite:///")
    root_uri = as_uri(artifact_root) if artifact_root is not None else None
    with _init_lock(tracking_uri):  # two drivers must not migrate (or create experiments) at once
        if not tracking_uri.startswith(("http://", "https://", "databricks")):
            _create_db(tracking_uri, root_uri)  # sqlite or another SQLAlchemy database
        client = MlflowClient(tracking_uri=tracking_uri)
        ids: dict[str, str] = {}
        for study in studies:
            location = f"{root_uri}/{study}" if root_uri else None
            ids[study] = _get_or_create_experiment(client, experiment_name(study), location, study)
            if own_db and location and is_sqlite(tracking_uri):
                _follow_moved_root(tracking_uri, ids[study], location)
    return ids


def _follow_moved_root(tracking_uri: str, experiment_id: str, location: str) -> None:
    """A root copied or moved with its sqlite DB: its experiment still names the old root's artifact folder, where
    new runs would write. Point the experiment, and its runs' artifact URIs, at this root's folder (MLflow has no
    call that changes an experiment's artifact location; the DB is the root's own)."""
    import sqlite3

    db = sqlite_path(tracking_uri)
    with contextlib.closing(sqlite3.connect(db)) as con, con:
        row = con.execute("SELECT artifact_location FROM experiments WHERE experiment_id = ?",
                          (int(experiment_id),)).fetchone()
        old = row[0] if row else None
        if not old or old == location or not old.startswith("file:"):
            return
        con.execute("UPDATE experiments SET artifact_location = ? WHERE experiment_id = ?", (location, int(experiment_id)))
        # the old folder itself or a path under it (".../act1" must not match ".../act10/...")
        con.execute("UPDATE runs SET artifact_uri = ? || substr(artifact_uri, ?) WHERE experiment_id = ? AND "
                    "(artifact_uri = ? OR substr(artifact_uri, 1, ?) = ?)",
                    (location, len(old) + 1, int(experiment_id), old, len(old) + 1, old + "/"))


@contextlib.contextmanager
def _init_lock(tracking_uri: str) -> Iterator[None]:
    """An exclusive lock file next to a sqlite DB (no-op for other backends)."""
    db = sqlite_path(tracking_uri) if is_sqlite(tracking_uri) else None
    if db is None:
        yield
        return
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + ".init-lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _create_db(tracking_uri: str, artifact_root_uri: str | None) -> None:
    """Constructing the store runs the migrations and creates "Default" (artifacts under root);
    a new sqlite DB starts as a copy of the empty migrated one (`seed_sqlite_db`)."""
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    db = sqlite_path(tracking_uri) if is_sqlite(tracking_uri) else None
    seeded = db is not None and not db.exists() and seed_sqlite_db(db)
    try:
        SqlAlchemyStore(tracking_uri, artifact_root_uri or "./mlruns")
    except Exception:
        if not seeded:
            raise
        # a damaged template (say, edited by hand): drop it and the copy, and let MLflow build the DB
        engine = SqlAlchemyStore._engine_map.pop(tracking_uri, None)
        if engine is not None:
            engine.dispose()
        db.unlink()
        drop_empty_db()
        SqlAlchemyStore(tracking_uri, artifact_root_uri or "./mlruns")


def _get_or_create_experiment(client: MlflowClient, name: str, location: str | None, study: str) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is None:
        try:
            return client.create_experiment(name, artifact_location=location, tags={"asyncwm.study": study})
        except MlflowException as exc:
            if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
            exp = client.get_experiment_by_name(name)  # another driver won the race
            if exp is None:
                raise
    if exp.lifecycle_stage == "deleted":
        client.restore_experiment(exp.experiment_id)
    return exp.experiment_id


class JobRun:
    """The MLflow run of one job attempt (worker side; process-safe, no global state)."""

    def __init__(self, client: MlflowClient, run_id: str, experiment_id: str, key: str,
                 root: str | None = None) -> None:
        self.client = client
        self.run_id = run_id
        self.experiment_id = experiment_id
        self.key = key
        self.root = root   # the store this run's job commits to (tag asyncwm.root), None: not known
        self.status: str = "RUNNING"

    @classmethod
    def start(
        cls,
        tracking_uri: str,
        experiment_id: str,
        key: str,
        run_name: str,
        tags: Mapping[str, Any] | None = None,
        params: Mapping[str, Any] | None = None,
    ) -> JobRun:
        """Kill stale RUNNING runs of ``key``, then create and return a fresh run.

        ``tags`` should hold ``study``, ``stage`` and the cell fields (None values are
        dropped); ``asyncwm.key`` and ``asyncwm.attempt`` are added. ``params`` may be nested
        (flattened to dotted names). A sqlite DB must already exist (see :func:`init_tracking`).
        """
        check_uri(tracking_uri, "tracking URI")
        if is_sqlite(tracking_uri):
            db = sqlite_path(tracking_uri)
            if db is not None and not db.is_file():
                raise RuntimeError(
                    f"tracking database {db} does not exist: init_tracking() must run on the "
                    "driver before workers start (parallel first-time migrations fail)"
                )
        client = MlflowClient(tracking_uri=tracking_uri)
        root = (tags or {}).get(ROOT_TAG)   # another root's runs of the same key (one server, two roots) stay
        previous = [r for r in all_runs(client, [experiment_id], key_filter(key)) if of_root(r, root)]
        for run in previous:
            if run.info.status in ("RUNNING", "SCHEDULED"):
                retry(lambda r=run: client.set_terminated(r.info.run_id, "KILLED"))
        all_tags = clean_tags(tags or {})
        all_tags.update({KEY_TAG: key, ATTEMPT_TAG: str(len(previous) + 1)})
        run = retry(lambda: client.create_run(experiment_id, run_name=run_name, tags=all_tags))
        job_run = cls(client, run.info.run_id, experiment_id, key, root)
        if params:
            job_run.log_params(params)
        return job_run

    # -- logging -------------------------------------------------------------------------
    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log (nested) params in batches of MLflow's limit."""
        items = [Param(k, v) for k, v in flatten(params).items()]
        for i in range(0, len(items), MAX_PARAMS_TAGS_PER_BATCH):
            chunk = items[i : i + MAX_PARAMS_TAGS_PER_BATCH]
            retry(lambda c=chunk: self.client.log_batch(self.run_id, params=c))

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set (truncated) tags; None values are skipped."""
        items = [RunTag(k, v) for k, v in clean_tags(tags).items()]
        for i in range(0, len(items), MAX_PARAMS_TAGS_PER_BATCH):
            chunk = items[i : i + MAX_PARAMS_TAGS_PER_BATCH]
            retry(lambda c=chunk: self.client.log_batch(self.run_id, tags=c))

    def _log_metric_list(self, metrics: list[Metric]) -> None:
        for i in range(0, len(metrics), MAX_METRICS_PER_BATCH):
            chunk = metrics[i : i + MAX_METRICS_PER_BATCH]
            retry(lambda c=chunk: self.client.log_batch(self.run_id, metrics=c))

    def log_metrics(self, metrics: Mapping[str, float | None], step: int | None = None) -> None:
        """Log scalar metrics (None values skipped; NaN is kept, MLflow stores it)."""
        now = int(time.time() * 1000)
        self._log_metric_list(
            [Metric(clean_name(k), float(v), now, int(step or 0)) for k, v in metrics.items() if v is not None]
        )

    def log_curve(self, name: str, values: Iterable[tuple[int, float]]) -> None:
        """Log one metric's history ``[(step, value), ...]`` in batches."""
        now = int(time.time() * 1000)
        key = clean_name(name)
        self._log_metric_list([Metric(key, float(v), now, int(s)) for s, v in values])

    def log_artifact_dir(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Copy a local folder into the run's artifacts (optional: checkpoints live in the store)."""
        retry(lambda: self.client.log_artifacts(self.run_id, str(path), artifact_path))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Copy one local file (e.g. the job's ``job.log``) into the run's artifacts."""
        retry(lambda: self.client.log_artifact(self.run_id, str(path), artifact_path))

    # -- end -----------------------------------------------------------------------------
    def finish(self, status: str = "FINISHED", error: str | None = None) -> None:
        """End the run with ``status`` (FINISHED, FAILED or KILLED); ``error`` -> tag.

        On FINISHED, older FINISHED runs of the same key (a re-run after the result file was
        removed) are marked KILLED with tag ``asyncwm.superseded_by``, so exactly one run
        per key is FINISHED.
        """
        if status not in TERMINAL:
            raise ValueError(f"status must be one of {TERMINAL}, got {status!r}")
        if error:
            self.set_tags({ERROR_TAG: error})
        retry(lambda: self.client.set_terminated(self.run_id, status))
        self.status = status
        if status == "FINISHED":
            others = all_runs(
                self.client,
                [self.experiment_id],
                f"{key_filter(self.key)} and attributes.status = 'FINISHED'",
            )
            for run in others:
                if run.info.run_id != self.run_id and of_root(run, self.root):
                    rid = run.info.run_id
                    retry(lambda r=rid: self.client.set_tag(r, SUPERSEDED_TAG, self.run_id))
                    retry(lambda r=rid: self.client.set_terminated(r, "KILLED"))

    def __enter__(self) -> JobRun:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if self.status != "RUNNING":
            return
        if exc is None:
            self.finish("FINISHED")
        else:
            self.finish("FAILED", error=f"{type(exc).__name__}: {exc}")


TRACKING_ERRORS = (MlflowException,)   # what a tracking call raises besides OSError / ValueError


def warm_imports() -> None:
    """Import what a worker's first MLflow call would (the SQL store: about a second)."""
    import mlflow.store.tracking.sqlalchemy_store  # noqa: F401


# -- queries (driver / CLI side) -------------------------------------------------------------
def finished_keys(tracking_uri: str, experiment_id: str) -> set[str]:
    """Keys with a FINISHED run in one experiment."""
    client = MlflowClient(tracking_uri=tracking_uri)
    runs = all_runs(client, [experiment_id], "attributes.status = 'FINISHED'")
    return {r.data.tags[KEY_TAG] for r in runs if KEY_TAG in r.data.tags}


def _filter_string(filters: Mapping[str, Any] | None, status: str | None) -> str:
    terms: list[str] = []
    for name, value in (filters or {}).items():
        if name.startswith(("params.", "metrics.", "attributes.", "tags.")):
            kind, _, rest = name.partition(".")
            field = f"{kind}.`{rest}`" if kind != "attributes" else name
            if kind == "metrics":
                value = float(value)  # metric comparisons need a number, the CLI passes text
        else:
            field = f"tags.`{name}`"  # cell fields are tags
        terms.append(f"{field} = {quote(value)}")
    if status is not None:
        if status not in (*TERMINAL, "RUNNING", "SCHEDULED"):
            raise ValueError(f"unknown run status {status!r}")
        terms.append(f"attributes.status = {quote(status)}")
    return " and ".join(terms)


def search(
    tracking_uri: str,
    study: str | None = None,
    filters: Mapping[str, Any] | None = None,
    metrics: list[str] | None = None,
    status: str | None = None,
    params: bool = False,
    max_results: int = 100_000,
) -> pd.DataFrame:
    """Runs of one study (or every ``asyncwm-*`` experiment) as a DataFrame.

    Built on :func:`mlflow.search_runs`. ``filters`` maps a tag name (cell fields, ``stage``,
    ``asyncwm.key``) or a prefixed name (``params.x``, ``metrics.x``) to a value. Columns:
    ``run_id, run_name, experiment_id, status, start_time, end_time``, the tags without the
    ``tags.`` prefix (``mlflow.*`` dropped), ``metrics.<m>`` for ``metrics`` (all when None)
    and ``params.*`` when ``params``. Not thread-safe: it swaps the global tracking URI.
    """
    client = MlflowClient(tracking_uri=check_uri(tracking_uri, "tracking URI"))
    if study is not None:
        names = [experiment_name(study)]
    else:
        exps = client.search_experiments(filter_string=f"name LIKE '{EXPERIMENT_PREFIX}%'")
        names = [e.name for e in exps]
    filter_string = _filter_string(filters, status)
    saved = os.environ.get("MLFLOW_TRACKING_URI")
    mlflow.set_tracking_uri(tracking_uri)
    try:
        existing = [n for n in names if client.get_experiment_by_name(n) is not None]
        df = (
            mlflow.search_runs(experiment_names=existing, filter_string=filter_string, max_results=max_results)
            if existing
            else pd.DataFrame()
        )
    finally:
        mlflow.set_tracking_uri(saved)
    return _tidy(df, metrics, params)


def _tidy(df: pd.DataFrame, metrics: list[str] | None, params: bool) -> pd.DataFrame:
    base = ["run_id", "run_name", "experiment_id", "status", "start_time", "end_time"]
    if df.empty and not len(df.columns):
        cols = base + [f"metrics.{clean_name(m)}" for m in metrics or []]
        return pd.DataFrame(columns=cols)
    df = df.rename(columns={"tags.mlflow.runName": "run_name"})
    tag_cols = [c for c in df.columns if c.startswith("tags.") and not c.startswith("tags.mlflow.")]
    out = df[[c for c in base if c in df.columns]].copy()
    for col in tag_cols:
        out[col[len("tags.") :]] = df[col]
    if metrics is None:
        metric_cols = [c for c in df.columns if c.startswith("metrics.")]
    else:
        metric_cols = [f"metrics.{clean_name(m)}" for m in metrics]
    for col in metric_cols:
        out[col] = df[col] if col in df.columns else float("nan")
    if params:
        for col in (c for c in df.columns if c.startswith("params.")):
            out[col] = df[col]
    return out.reset_index(drop=True)


__all__ = [
    "EXPERIMENT_PREFIX",
    "ERROR_TAG",
    "KEY_TAG",
    "JobRun",
    "experiment_name",
    "finished_keys",
    "flatten",
    "init_tracking",
    "search",
]
