"""Paths under a profile's ``<root>`` folder, and the file modes of what is created there.

Opening a store (constructing a :class:`Layout`) sets this process's umask to
:func:`store_umask`: owner-only by default (files 0600, folders 0700, ``mlflow.db`` included);
``ASYNCWM_UMASK`` (octal, e.g. ``0027`` for a group-readable store) overrides it for shared use.
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.fs as pafs

from store.fs import SAME_FOLDER, StoreFS, local_path  # noqa: F401  (local_path: re-exported)
from store.redact import check_uri, display_uri
from store.remote import RemoteRoot
from store.roots import open_root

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

    :attr:`fs` (a :class:`store.fs.StoreFS`) is how the store is read and written, whatever the root
    is: :func:`store.roots.open_root` opens it. ``root`` is the local folder this process works in: the
    root itself, or for a pyarrow filesystem URI root (``s3://bucket/prefix?…``) this node's cache
    folder for artifacts and the report, with :attr:`remote` its mirror (see :mod:`store.remote`).
    """

    root: Path
    tracking_uri_override: str | None = None
    fs: StoreFS = field(init=False, repr=False, compare=False)
    remote: RemoteRoot | None = field(init=False, default=None, repr=False, compare=False)
    mirror: object = field(init=False, repr=False, compare=False)   # store.fs.SameFolder or the RemoteRoot
    location: str = field(init=False, compare=False)
    #: the driver lock (``driver.lock`` in :attr:`root`) excludes every other driver of the store: true on a
    #: local folder; a URI root's lock is in this node's cache, so another host may drive the store meanwhile
    lock_covers_root: bool = field(init=False, compare=False)
    #: the root can hold the default tracking database (``mlflow.db``, sqlite on a local folder)
    holds_database: bool = field(init=False, compare=False)

    def __post_init__(self) -> None:
        os.umask(store_umask())   # the store's files and folders (and the node cache) get its modes
        if self.tracking_uri_override:
            check_uri(self.tracking_uri_override, "tracking URI")
        opened = open_root(self.root)
        for name, value in (("fs", opened.fs), ("remote", opened.remote), ("root", opened.workdir),
                            ("location", opened.location), ("mirror", opened.remote or SAME_FOLDER),
                            ("lock_covers_root", opened.on_this_host), ("holds_database", opened.on_this_host)):
            object.__setattr__(self, name, value)

    def with_tracking(self, uri: str | None) -> Layout:
        """This root with another tracking URI."""
        return Layout(self.location, uri)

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
        """``<root>/artifacts/<stage>/<key>/`` as this process sees it, created on demand.

        On a URI root (:attr:`mirror`) ``create=False`` asks for a dependency's committed artifacts,
        downloaded into the cache unless a complete copy is there; ``create=True`` is the job's own
        folder (the cache's copy, holding this node's resume points, or the remote one if none).
        """
        path = self.root / "artifacts" / stage / key
        self.mirror.fetch(self.rel(path), path, own=create)
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path

    def push_artifacts(self, stage: str, key: str) -> int:
        """Upload the job's own artifact folder to a URI root before its result commits (a local root's
        folder is the store's own: 0)."""
        path = self.root / "artifacts" / stage / key
        return self.mirror.push_dir(path, self.rel(path)) if path.is_dir() else 0

    def forget_artifacts(self, stage: str, key: str) -> None:
        """Drop this node's cached copy of a job's artifacts (set aside or removed in the store)."""
        self.mirror.forget(self.root / "artifacts" / stage / key)

    def push_report(self) -> int:
        """Upload ``report/`` to a URI root's ``<uri>/report/``; returns how many files (0 on a local root)."""
        return self.mirror.push_dir(self.report_dir, "report") if self.report_dir.is_dir() else 0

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
        self.fs.make_dirs(["results", "ledger/running", "ledger/failed", "artifacts"])
        for path in (self.mlartifacts, self.report_dir, self.root / "artifacts"):
            path.mkdir(parents=True, exist_ok=True)
        if self.store_id is None:
            self.fs.write_bytes(STORE_ID, (uuid.uuid4().hex + "\n").encode())
        return self

    @property
    def store_id(self) -> str | None:
        """This store's id (``<root>/store-id``, written by the first `ensure`): the MLflow runs of its jobs
        carry it (tag ``asyncwm.root``), so stores sharing one tracking server leave each other's runs alone,
        and a store moved or copied keeps its runs. None for a store older than the id."""
        try:
            raw = self.fs.read_bytes(STORE_ID)
        except OSError:
            return None
        text = raw.decode("utf-8", errors="replace").strip()
        return text or None


STORE_ID = "store-id"
STORE_MARKS: tuple[str, ...] = ("manifest.json", "results", "ledger", "mlflow.db")   # what a store holds


def _is_store(fs: StoreFS, rel: str = "") -> bool:
    """Whether the folder `rel` of `fs` holds an asyncwm store (any of `STORE_MARKS`)."""
    infos = fs.fs.get_file_info([f"{rel}/{mark}" if rel else mark for mark in STORE_MARKS])
    return any(i.type != pafs.FileType.NotFound for i in infos)


def _stores_under(layout: Layout, limit: int = 8) -> list[str]:
    """The stores among the root's immediate subfolders (e.g. ``asyncwm-runs/`` holds one per profile)."""
    try:
        children = sorted(i.base_name for i in layout.fs.children() if i.type == pafs.FileType.Directory)
    except OSError:
        return []
    return [f"{layout.display}/{name}" for name in children if _is_store(layout.fs, name)][:limit]


def _foreign(layout: Layout) -> list[str]:
    """What in the root's folder is neither a store's nor harmless beside one (dotfiles such as .gitkeep,
    profile files, a driver lock or a quarantine a store left)."""
    keep = ("driver.lock", "quarantine")
    return sorted(i.base_name for i in layout.fs.children() if not i.base_name.startswith(".")
                  and not i.base_name.endswith((".yaml", ".yml")) and i.base_name not in keep)


def root_problem(root: str | os.PathLike | Layout, must_exist: bool, writes: bool = True) -> tuple[int, str] | None:
    """(exit status, message) when ``root`` (a path, a URI or a Layout) cannot be a store root for a command, else None.

    A file is never a root (2). A folder that holds no store: an error for a command that reads one
    (``must_exist``: 1, naming any stores one level down), and for one that ``writes`` there when it
    holds other files (2: a store never mixes with them); an absent folder, or one with nothing but dotfiles,
    profile files, a lock or a quarantine, is a new store. A command that neither needs a store nor
    writes (``plan``) is refused only a file. Asked through the root's filesystem (a URI prefix alike)."""
    layout = root if isinstance(root, Layout) else Layout(root)
    kind, shown = layout.fs.root_kind(), layout.display
    if kind == pafs.FileType.File:
        return 2, f"--root {shown} is a file, not a store folder"
    if kind == pafs.FileType.Directory and _is_store(layout.fs):
        return None
    if must_exist:
        if kind != pafs.FileType.Directory:
            return 1, (f"no store at {shown}: nothing has run there (start one with `asyncwm run --root {shown} "
                       f"--profile …`, or pass --root / set ASYNCWM_ROOT)")
        inner = _stores_under(layout)
        hint = f"; the stores under it: {', '.join(inner)}" if inner else "; nothing has run there"
        return 1, (f"no store at {shown}: the folder holds no asyncwm store (no manifest.json, results/, ledger/ "
                   f"or mlflow.db){hint}")
    if writes and kind == pafs.FileType.Directory and (other := _foreign(layout)):
        inner = _stores_under(layout)
        hint = f"; the stores under it: {', '.join(inner)}" if inner else ""
        listed = ", ".join(other[:5]) + (", …" if len(other) > 5 else "")
        return 2, (f"{shown} holds other files ({listed}) and no asyncwm store{hint}: give a new or empty folder, "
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
