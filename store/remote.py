"""A store root on a pyarrow filesystem (``s3://bucket/prefix?…``, ``gs://…``, ``hdfs://…``).

With a URI root every node reads and writes the same store without a shared mount:

- results (Parquet), ledger records, the manifest and the quarantine go through the same
  :class:`store.fs.StoreFS` calls as on a local root (a temp name moved into place: on an object
  store a server-side copy, so an object appears whole or not at all); readers use
  ``pyarrow.dataset`` with the same filesystem, and `verify` checks the objects themselves.
- artifacts (datasets, checkpoints) are produced and consumed by the job code as local folders:
  each node keeps a cache, ``$ASYNCWM_CACHE`` (default ``~/.cache/asyncwm``) / ``<hash of the
  URI>/``. A job's own folder is uploaded when the job finishes, *before* its result commits,
  so a committed result implies complete artifacts; a dependency's folder is downloaded into a
  temp folder and renamed into place, then marked complete (:data:`COMPLETE`), so a cached copy
  is never half a download. Keys are content addresses, so a complete copy never goes stale.
- mid-job checkpoints (epoch / SAC / episode resume points) stay in the node's cache: a killed
  job resumes from them when Ray retries it on the same node, and starts over on another node.
- the report is written to the cache and uploaded to ``<uri>/report/``.

Endpoints and options come from the URI's query (``endpoint_override``, ``scheme``, ``region``, …)
as pyarrow documents for ``FileSystem.from_uri``; credentials only from the filesystem's usual
environment (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``) or an
instance role: a URI with user info or a credential query key is refused (:mod:`store.redact`),
and no error message repeats the URI. A downloaded object key must be a relative path without
empty, ``.`` or ``..`` parts that stays under the destination, checked before anything is created.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

import pyarrow.fs as pafs

from store.fs import StoreFS, is_remote_uri  # noqa: F401  (is_remote_uri: re-exported)
from store.redact import MASK, check_uri, display_uri, redact

COMPLETE = ".asyncwm-complete"   # marker: this cached folder is a full copy of the remote one


def _skip(name: str) -> bool:
    """Temp files and markers never travel."""
    return name.startswith(".")


def _scrub(message: str, uri: str) -> str:
    """pyarrow's error text (its "Cannot parse URI '…'" repeats the URI) without the URI or its query."""
    query = uri.partition("?")[2]
    message = message.replace(uri, display_uri(uri))
    return redact(message.replace(query, MASK) if query else message)


def check_key(key: str, local: Path) -> None:
    """ValueError unless object key `key` is a relative path (no empty, '.' or '..' part) under `local`."""
    parts = key.split("/")
    if key.startswith("/") or any(part in ("", ".", "..") for part in parts) or "\0" in key:
        raise ValueError(f"refusing object key {key[:200]!r}: not a plain relative path")
    root = Path(local).resolve()
    if not (root / key).resolve().is_relative_to(root):
        raise ValueError(f"refusing object key {key[:200]!r}: it resolves outside the destination")


class RemoteRoot:
    """A URI root's filesystem (a :class:`store.fs.StoreFS` over it) and this node's cache folder."""

    def __init__(self, uri: str, cache_base: str | os.PathLike | None = None) -> None:
        self.uri = check_uri(uri, "store root")
        try:
            self.fs, self.base = pafs.FileSystem.from_uri(uri)
        except (ValueError, OSError) as exc:  # pyarrow's ArrowInvalid is a ValueError
            raise ValueError(f"cannot open store root {display_uri(uri)}: {_scrub(str(exc), uri)}") from None
        self.base = self.base.rstrip("/")
        self.store = StoreFS(self.fs, self.base)
        base = Path(cache_base or os.environ.get("ASYNCWM_CACHE") or Path.home() / ".cache" / "asyncwm")
        self.cache = (base / hashlib.sha256(uri.encode()).hexdigest()[:16]).expanduser().resolve()

    def read_bytes(self, rel: str) -> bytes:
        return self.store.read_bytes(rel)

    def list_files(self, rel: str, recursive: bool = False) -> list[str]:
        return self.store.list_files(rel, recursive)

    # -- this node's copies of artifact folders ---------------------------------------------------
    def fetch(self, rel: str, local: Path, own: bool) -> None:
        """A dependency's folder (`own` False) unless a complete copy is cached; the job's own folder
        (`own`) only when the cache has none (it may hold this node's resume points)."""
        if (own and not local.exists()) or (not own and not (local / COMPLETE).exists()):
            self.pull_dir(rel, local)

    def forget(self, local: Path) -> None:
        """Drop a cached copy (its store folder was set aside or removed): the next use downloads or starts over."""
        shutil.rmtree(local, ignore_errors=True)

    def push_dir(self, local: Path, rel: str) -> int:
        """Upload every file under `local` (temp files and markers excluded), one PUT each (an object
        appears whole or not at all; the result commit that follows is what makes them count); returns
        the count."""
        n = 0
        for p in sorted(Path(local).rglob("*")):
            if p.is_file() and not any(_skip(part) for part in p.relative_to(local).parts):
                self.store.put(f"{rel}/{p.relative_to(local).as_posix()}", p.read_bytes())
                n += 1
        (Path(local) / COMPLETE).touch()
        return n

    def pull_dir(self, rel: str, local: Path) -> bool:
        """Download `rel` into `local` atomically (temp folder + rename); False when `rel` is empty."""
        local = Path(local)
        files = self.list_files(rel, recursive=True)
        for f in files:     # every key is checked before anything is created
            check_key(f, local)
        files = [f for f in files if not any(_skip(x) for x in f.split("/"))]
        if not files:
            return False
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{local.name}.pull-", dir=local.parent))
        try:
            for f in files:
                dst = tmp / f
                dst.parent.mkdir(parents=True, exist_ok=True)
                dst.write_bytes(self.read_bytes(f"{rel}/{f}"))
            (tmp / COMPLETE).touch()
            if local.exists():
                shutil.rmtree(local)
            os.replace(tmp, local)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return True
