"""Small MLflow helpers shared by :mod:`store.tracking`: names, limits, quoting, retries, and the
empty tracking database a new sqlite DB is copied from.

Every param and tag value is scrubbed of credentials (:func:`store.redact.redact`) before it is logged.

Importing this module sets MLflow's environment defaults (before ``mlflow`` is imported) and
silences the INFO chatter of database creation and migration.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import re
import shutil
import sqlite3
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

# No progress bars and no "View run at" lines (printed, with an extra get_run, on every
# set_terminated against a server) in worker logs. MLflow reads both lazily, at call time.
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
# A tracking server that went away: MLflow's defaults (7 retries, backoff factor 2) hold every call about
# 4 minutes before it fails; 4 retries at factor 1 ride out a restart of some 15 s and then fail, so the
# run stops with one line (`workers.runner`) instead of hanging. Set them in the environment to change that.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "4")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "60")

from mlflow import MlflowClient  # noqa: E402
from mlflow.entities import ViewType  # noqa: E402
from mlflow.exceptions import MlflowException  # noqa: E402
from mlflow.utils.validation import MAX_ENTITY_KEY_LENGTH, MAX_PARAM_VAL_LENGTH, MAX_TAG_VAL_LENGTH  # noqa: E402

from store.redact import redact  # noqa: E402

EXPERIMENT_PREFIX = "asyncwm-"
KEY_TAG = "asyncwm.key"
ROOT_TAG = "asyncwm.root"   # the store a run's job commits to: roots sharing one tracking server keep apart
ERROR_TAG = "asyncwm.error"
ATTEMPT_TAG = "asyncwm.attempt"
SUPERSEDED_TAG = "asyncwm.superseded_by"
RETIRED_TAG = "asyncwm.retired"      # why a FINISHED run no longer stands for a committed result


def of_root(run: Any, root: str | None) -> bool:
    """Whether ``run`` belongs to the store ``root`` (None: any). A run without the tag (written before it
    existed) belongs to every root, as it did then."""
    tagged = run.data.tags.get(ROOT_TAG)
    return root is None or tagged is None or tagged == root


TERMINAL = ("FINISHED", "FAILED", "KILLED")

_T = TypeVar("_T")
_BAD_NAME_CHARS = re.compile(r"[^/\w.\- :]")


def quiet_mlflow_logging() -> None:
    """Silence INFO chatter of DB creation/migration (mlflow.store.db and alembic)."""
    for name in ("mlflow.store.db.utils", "mlflow.store.db", "alembic", "alembic.runtime.migration"):
        logging.getLogger(name).setLevel(logging.WARNING)


quiet_mlflow_logging()


def experiment_name(study: str) -> str:
    """MLflow experiment of a study: ``asyncwm-<study>``."""
    return f"{EXPERIMENT_PREFIX}{study}"


def is_sqlite(uri: str) -> bool:
    return uri.startswith("sqlite:")


def sqlite_path(uri: str) -> Path | None:
    """File behind ``sqlite:///<path>`` (None for in-memory)."""
    path = uri.split("sqlite:///", 1)[1] if uri.startswith("sqlite:///") else ""
    path = path.split("?", 1)[0]
    return Path(path) if path and path != ":memory:" else None


def as_uri(location: str | Path) -> str:
    """A local path becomes an absolute file URI; URIs pass through."""
    text = str(location)
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:", text):
        return text.rstrip("/")
    return Path(text).expanduser().resolve().as_uri()


def retry(fn: Callable[[], _T], attempts: int = 4) -> _T:
    """Retry transient DB errors ("database is locked" beyond sqlite's busy timeout)."""
    for i in range(attempts):
        try:
            return fn()
        except MlflowException as exc:
            if exc.error_code != "TEMPORARILY_UNAVAILABLE" or i == attempts - 1:
                raise
            time.sleep(0.2 * 2**i)
    raise AssertionError("unreachable")  # pragma: no cover


def clean_name(name: str) -> str:
    """A valid MLflow metric/param/tag name: bad characters become '_', at most 250 chars."""
    return _BAD_NAME_CHARS.sub("_", str(name))[:MAX_ENTITY_KEY_LENGTH]


def truncate(text: str, limit: int) -> str:
    """``text`` cut to ``limit`` characters, marking the cut."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def flatten(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested dicts become dotted names; values become (truncated) strings."""
    out: dict[str, str] = {}
    for name, value in params.items():
        full = f"{prefix}{name}"
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, f"{full}."))
        else:
            out[clean_name(full)] = truncate(redact(str(value)), MAX_PARAM_VAL_LENGTH)
    return out


def clean_tags(tags: Mapping[str, Any]) -> dict[str, str]:
    """Valid tag names; values scrubbed of credentials and truncated; None values dropped."""
    return {clean_name(k): truncate(redact(str(v)), MAX_TAG_VAL_LENGTH) for k, v in tags.items() if v is not None}


def quote(value: Any) -> str:
    """A filter-string literal."""
    if isinstance(value, bool):
        value = str(value)
    if isinstance(value, int | float):
        return repr(value)
    text = str(value)
    if "'" not in text:
        return f"'{text}'"
    if '"' not in text:
        return f'"{text}"'
    raise ValueError(f"cannot quote {text!r} in an MLflow filter (both quote kinds)")


def key_filter(key: str) -> str:
    return f"tags.`{KEY_TAG}` = {quote(key)}"


def all_runs(client: MlflowClient, experiment_ids: list[str], filter_string: str) -> list[Any]:
    """Every active run matching ``filter_string`` (follows page tokens)."""
    runs: list[Any] = []
    token: str | None = None
    while True:
        page = retry(
            lambda t=token: client.search_runs(
                experiment_ids, filter_string, ViewType.ACTIVE_ONLY, 10_000, page_token=t
            )
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def template_dir() -> Path:
    """Where this host keeps the empty tracking database: ``$XDG_CACHE_HOME/asyncwm`` (default ``~/.cache``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "asyncwm"


def _empty_db_path() -> Path:
    import mlflow

    return template_dir() / f"mlflow-{mlflow.__version__}-empty.db"


def _empty_db() -> Path:
    """This MLflow version's empty, fully migrated sqlite tracking DB without its "Default"
    experiment, built once per host and version (under a file lock; written to a temporary name
    and renamed, so a reader never sees half of one)."""
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    path = _empty_db_path()
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    if path.is_file():
        return path
    with open(folder / f"{path.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.is_file():
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.unlink(missing_ok=True)
            try:
                store = SqlAlchemyStore(f"sqlite:///{tmp}", str(folder / "unused-artifacts"))
                store.engine.dispose()
                with contextlib.closing(sqlite3.connect(tmp)) as con, con:
                    con.execute("DELETE FROM experiments WHERE experiment_id = 0")  # each DB makes its own
                os.replace(tmp, path)
            finally:
                tmp.unlink(missing_ok=True)
    return path


def drop_empty_db() -> None:
    """Remove this host's empty tracking DB; the next new DB rebuilds it."""
    _empty_db_path().unlink(missing_ok=True)


def seed_sqlite_db(db: Path) -> bool:
    """Start a new sqlite tracking DB as a copy of the empty migrated one (`_empty_db`).

    A fresh DB otherwise runs MLflow's whole chain of schema migrations, about 2 s per new root
    (every smoke run and test root pays it). The copy is what the migrations produce: the same
    tables, indices and schema version; MLflow's store then adds the "Default" experiment for this
    DB's own artifact root, as it does for a new DB. Returns False (and leaves the DB to MLflow)
    when the template cannot be built or copied, e.g. an unwritable cache folder."""
    tmp = db.with_name(f"{db.name}.{os.getpid()}.seed")
    try:
        shutil.copyfile(_empty_db(), tmp)
        os.replace(tmp, db)
        return True
    except Exception:  # noqa: BLE001 - only a shortcut: without it MLflow builds the DB itself
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        return False
