"""Paths under a profile's ``<root>`` folder, and the file modes of what is created there.

Opening a store (constructing a :class:`Layout`) sets this process's umask to
:func:`store_umask`: owner-only by default (files 0600, folders 0700, ``mlflow.db`` included);
``ASYNCWM_UMASK`` (octal, e.g. ``0027`` for a group-readable store) overrides it for shared use.
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from pathlib import Path

from store.redact import check_uri, display_uri
from store.remote import COMPLETE, RemoteRoot, is_remote_uri

UMASK_ENV = "ASYNCWM_UMASK"
DEFAULT_UMASK = 0o077   # owner-only: files 0600, folders 0700


def store_umask() -> int:
    """The umask for everything a store holds: ``$ASYNCWM_UMASK`` (octal), default 0077."""
    text = os.environ.get(UMASK_ENV, "").strip()
    if not text:
        return DEFAULT_UMASK
    try:
        value = int(text, 8)
    except ValueError:
        value = -1
    if not 0 <= value <= 0o777:
        raise ValueError(f"{UMASK_ENV}={text[:20]!r}: expected an octal umask such as 0077 (owner-only) or 0027")
    return value


def local_path(root: str | os.PathLike) -> str:
    """A local root as a path: ``file:///x/y`` -> ``/x/y`` (percent-escapes decoded); a path as it is."""
    root = str(root)
    if root.startswith("file://"):
        from urllib.parse import unquote, urlparse
        return unquote(urlparse(root).path)
    return root


@dataclass(frozen=True)
class Layout:
    """Where everything a profile writes lives.

    ``<root>/results/``                 hive-partitioned Parquet dataset (one file per job)
    ``<root>/artifacts/<stage>/<key>/`` checkpoints and datasets of one job
    ``<root>/mlflow.db``                embedded MLflow tracking database (sqlite)
    ``<root>/mlartifacts/``             MLflow artifact root
    ``<root>/report/``                  tables, figures, report.md / report.html
    ``<root>/ledger/``                  JSON records of running and failed jobs

    Properties only compute paths; :meth:`artifacts_dir` and :meth:`ensure` create folders.

    ``root`` may also be a pyarrow filesystem URI (``s3://bucket/prefix?…``): then
    :attr:`remote` holds the filesystem, results and ledger records live there, and ``root``
    is this node's cache folder for artifacts and the report (see :mod:`store.remote`).
    """

    root: Path
    tracking_uri_override: str | None = None
    remote: RemoteRoot | None = None

    def __post_init__(self) -> None:
        os.umask(store_umask())   # the store's files and folders (and the node cache) get its modes
        if self.tracking_uri_override:
            check_uri(self.tracking_uri_override, "tracking URI")
        if self.remote is None and is_remote_uri(self.root):
            object.__setattr__(self, "remote", RemoteRoot(str(self.root)))
        if self.remote is not None:
            object.__setattr__(self, "root", self.remote.cache)
            return
        # Absolute, so that a sqlite URI and file URIs stay valid whatever the worker's cwd.
        object.__setattr__(self, "root", Path(local_path(self.root)).expanduser().resolve())

    @property
    def location(self) -> str:
        """What names this store to other processes and nodes: the URI, or the absolute path."""
        return self.remote.uri if self.remote is not None else str(self.root)

    @property
    def display(self) -> str:
        """`location` for people: a URI without user info and query."""
        return display_uri(self.location)

    def rel(self, path: Path) -> str:
        """`path` (under ``root``) relative to the root, '/'-separated (a remote store's key)."""
        return Path(path).relative_to(self.root).as_posix()

    @property
    def results_dir(self) -> Path:
        """Root of the Parquet result dataset."""
        return self.root / "results"

    def result_path(self, study: str, stage: str, key: str) -> Path:
        """The committed result file of one job."""
        return self.results_dir / f"study={study}" / f"stage={stage}" / f"{key}.parquet"

    def artifacts_dir(self, stage: str, key: str, create: bool = True) -> Path:
        """``<root>/artifacts/<stage>/<key>/``, created on demand.

        Remote root: ``create=False`` asks for a dependency's committed artifacts, downloaded
        into the cache unless a complete copy is there; ``create=True`` is the job's own folder
        (the cache's copy, holding this node's resume points, or the remote one if none).
        """
        path = self.root / "artifacts" / stage / key
        if self.remote is not None:
            rel = self.rel(path)
            if not create and not (path / COMPLETE).exists():
                self.remote.pull_dir(rel, path)
            elif create and not path.exists():
                self.remote.pull_dir(rel, path)
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path

    def push_artifacts(self, stage: str, key: str) -> int:
        """Remote root: upload the job's own artifact folder (before its result commits)."""
        path = self.root / "artifacts" / stage / key
        if self.remote is None or not path.is_dir():
            return 0
        return self.remote.push_dir(path, self.rel(path))

    def push_report(self) -> int:
        """Remote root: upload ``report/`` to ``<uri>/report/``."""
        if self.remote is None or not self.report_dir.is_dir():
            return 0
        return self.remote.push_dir(self.report_dir, "report")

    @property
    def mlflow_db(self) -> Path:
        """The sqlite file behind the default tracking URI."""
        return self.root / "mlflow.db"

    @property
    def mlflow_uri(self) -> str:
        """Tracking URI: an explicit override (e.g. a server) or ``sqlite:///<abs root>/mlflow.db``."""
        if self.tracking_uri_override:
            return self.tracking_uri_override
        return f"sqlite:///{self.mlflow_db}"

    @property
    def mlartifacts(self) -> Path:
        """MLflow artifact root folder."""
        return self.root / "mlartifacts"

    @property
    def mlartifacts_uri(self) -> str:
        """MLflow artifact root as a file URI."""
        return self.mlartifacts.as_uri()

    @property
    def report_dir(self) -> Path:
        """Where ``asyncwm report`` writes."""
        return self.root / "report"

    @property
    def ledger_dir(self) -> Path:
        """JSON records of running and failed jobs."""
        return self.root / "ledger"

    def ensure(self) -> Layout:
        """Create the top-level folders and the store's id (idempotent); returns ``self``."""
        if self.remote is not None:
            self.remote.make_dirs(["results", "ledger/running", "ledger/failed", "artifacts"])
        for path in (self.results_dir, self.mlartifacts, self.report_dir, self.ledger_dir):
            path.mkdir(parents=True, exist_ok=True)
        (self.root / "artifacts").mkdir(parents=True, exist_ok=True)
        if self.store_id is None:
            new = uuid.uuid4().hex
            if self.remote is not None:
                self.remote.write_bytes(STORE_ID, new.encode())
            else:
                from store.atomic import atomic_write_text
                atomic_write_text(self.root / STORE_ID, new + "\n")
        return self

    @property
    def store_id(self) -> str | None:
        """This store's id (``<root>/store-id``, written by the first `ensure`): the MLflow runs of its jobs
        carry it (tag ``asyncwm.root``), so stores sharing one tracking server leave each other's runs alone,
        and a store moved or copied keeps its runs. None for a store older than the id."""
        try:
            raw = self.remote.read_bytes(STORE_ID) if self.remote is not None else (self.root / STORE_ID).read_bytes()
        except OSError:
            return None
        text = raw.decode("utf-8", errors="replace").strip()
        return text or None


STORE_ID = "store-id"
STORE_MARKS: tuple[str, ...] = ("manifest.json", "results", "ledger", "mlflow.db")   # what a store holds


def is_store(root: Path) -> bool:
    """Whether the local folder ``root`` holds an asyncwm store (any of `STORE_MARKS`)."""
    return any((Path(root) / mark).exists() for mark in STORE_MARKS)


def stores_under(base: Path, limit: int = 8) -> list[Path]:
    """The stores among ``base``'s immediate subfolders (e.g. ``asyncwm-runs/`` holds one per profile)."""
    try:
        children = sorted(p for p in Path(base).iterdir() if p.is_dir())
    except OSError:
        return []
    return [p for p in children if is_store(p)][:limit]


def _foreign(root: Path) -> list[str]:
    """What in the folder ``root`` is neither a store's nor harmless beside one (dotfiles such as .gitkeep,
    profile files, a driver lock or a quarantine a store left)."""
    keep = ("driver.lock", "quarantine")
    return sorted(p.name for p in root.iterdir()
                  if not p.name.startswith(".") and not p.name.endswith((".yaml", ".yml")) and p.name not in keep)


def root_problem(root: Path, must_exist: bool, writes: bool = True) -> tuple[int, str] | None:
    """(exit status, message) when the local path ``root`` cannot be a store root for a command, else None.

    A file is never a root (2). A folder that holds no store: an error for a command that reads one
    (``must_exist``: 1, naming any stores one level down), and for one that ``writes`` there when it
    holds other files (2: a store never mixes with them); an absent folder, or one with nothing but dotfiles,
    profile files, a lock or a quarantine, is a new store. A command that neither needs a store nor
    writes (``plan``) is refused only a file."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        return 2, f"--root {root} is a file, not a store folder"
    if root.is_dir() and is_store(root):
        return None
    if must_exist:
        if not root.is_dir():
            return 1, (f"no store at {root}: nothing has run there (start one with `asyncwm run --root {root} "
                       f"--profile …`, or pass --root / set ASYNCWM_ROOT)")
        inner = stores_under(root)
        hint = (f"; the stores under it: {', '.join(str(p) for p in inner)}" if inner else
                "; nothing has run there")
        return 1, (f"no store at {root}: the folder holds no asyncwm store (no manifest.json, results/, ledger/ "
                   f"or mlflow.db){hint}")
    if writes and root.is_dir() and (other := _foreign(root)):
        inner = stores_under(root)
        hint = f"; the stores under it: {', '.join(str(p) for p in inner)}" if inner else ""
        shown = ", ".join(other[:5]) + (", …" if len(other) > 5 else "")
        return 2, (f"{root} holds other files ({shown}) and no asyncwm store{hint}: give a new or empty folder, "
                   "or an existing store, as the root (--root or $ASYNCWM_ROOT)")
    return None


def stages_on_disk(root: Path) -> dict[str, str]:
    """key -> stage of every artifacts/<stage>/<key>/ folder."""
    out: dict[str, str] = {}
    base = root / "artifacts"
    try:
        stages = [d for d in base.iterdir() if d.is_dir()]
    except OSError:
        return out
    for stage_dir in stages:
        for key_dir in stage_dir.iterdir():
            if key_dir.is_dir():
                out.setdefault(key_dir.name, stage_dir.name)
    return out
