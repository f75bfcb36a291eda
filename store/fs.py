"""The store's one filesystem: every read and write under a root goes through a :class:`StoreFS`.

A root is a local folder or a pyarrow filesystem URI (``s3://bucket/prefix?…``, see
:mod:`store.remote`). :func:`root_location` is the one place in the store that tells them apart;
:func:`store.roots.open_root` then builds a ``pyarrow.fs.SubTreeFileSystem`` over ``LocalFileSystem`` or over
the URI's filesystem, and says which local folder this process works in (the root itself, or the
node's cache of a URI root) and what the backend offers: an exclusive ``flock`` and a sqlite
database in the root on a folder of this host, neither on an object store.
Results, ledger records, the manifest, the store id, checksums, `verify`, the quarantine and
`invalidate` then use the same calls on either backend:

- :meth:`StoreFS.write_bytes` writes a temp name (``.<name>.tmp-<pid>-<hex>``, hidden from
  readers) and moves it into place. On a local folder the move is a rename (atomic; the file
  and its folder are fsynced first, the durability a local backend has); on an object store
  the move is a server-side copy (CopyObject, then DeleteObject of the temp name), and an object
  appears whole or not at all.
- :meth:`StoreFS.move_tree` moves a file or every file under a folder, one move per file (an
  object store has no folder rename), so a quarantine is the same walk on both backends.
- a missing file raises ``FileNotFoundError`` from every method that reads one.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

import pyarrow.fs as pafs

from jobs.atomic import fsync_dir


def _parent(rel: str) -> str:
    return rel.rpartition("/")[0]


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _no_sync(rel: str) -> None:
    """An object store has nothing to flush: a completed PUT or copy is durable."""


class LocalSync:
    """fsync under a local folder: a temp file before its rename, and the folder after it."""

    def __init__(self, base: Path) -> None:
        self.base = base

    def __call__(self, rel: str) -> None:
        path = self.base / rel
        if path.is_file():
            _fsync_file(path)
        else:
            fsync_dir(path)


class StoreFS:
    """A root as a pyarrow filesystem: paths are '/'-separated and relative to the root ('' is the root).

    `sync(rel)` makes a written file (or a folder's renames) durable: :class:`LocalSync` on a local folder.
    """

    def __init__(self, fs: pafs.FileSystem, base: str, sync=_no_sync) -> None:
        self.fs = pafs.SubTreeFileSystem(base, fs)
        self._sync = sync

    # -- reading -----------------------------------------------------------------------------
    def info(self, rel: str) -> pafs.FileInfo:
        return self.fs.get_file_info(rel)

    def root_kind(self) -> pafs.FileType:
        """What the root's own path is (File, Directory, NotFound): asked of the base filesystem, since the
        subtree sees its base only as a folder (a file there reads as NotFound)."""
        return self.fs.base_fs.get_file_info(self.fs.base_path.rstrip("/") or "/").type

    def is_file(self, rel: str) -> bool:
        return self.info(rel).type == pafs.FileType.File

    def is_dir(self, rel: str) -> bool:
        return self.info(rel).type == pafs.FileType.Directory

    def _open(self, rel: str, opener):
        """``opener(rel)``; FileNotFoundError when there is no file (some backends raise a plain OSError)."""
        try:
            return opener(rel)
        except FileNotFoundError:
            raise
        except OSError:
            if not self.is_file(rel):
                raise FileNotFoundError(rel) from None
            raise

    def read_bytes(self, rel: str) -> bytes:
        """The file's bytes; FileNotFoundError when there is none."""
        with self._open(rel, self.fs.open_input_stream) as f:
            return f.read()

    def open_input_file(self, rel: str):
        """A random-access file (a Parquet footer read is a ranged read); FileNotFoundError when absent."""
        return self._open(rel, self.fs.open_input_file)

    def sizes(self, rel: str) -> dict[str, int]:
        """``{path relative to rel: size}`` of every file under the folder `rel` (one listing; {} when absent)."""
        prefix = f"{rel.rstrip('/')}/" if rel else ""
        infos = self.fs.get_file_info(pafs.FileSelector(rel, allow_not_found=True, recursive=True))
        return {i.path[len(prefix):]: i.size for i in infos if i.type == pafs.FileType.File and i.path.startswith(prefix)}

    def list_files(self, rel: str, recursive: bool = False) -> list[str]:
        """Paths (relative to `rel`) of the files under the folder `rel`, sorted; [] when it does not exist."""
        if recursive:
            return sorted(self.sizes(rel))
        prefix = f"{rel.rstrip('/')}/" if rel else ""
        infos = self.fs.get_file_info(pafs.FileSelector(rel, allow_not_found=True))
        return sorted(i.path[len(prefix):] for i in infos if i.type == pafs.FileType.File)

    def children(self, rel: str = "") -> list[pafs.FileInfo]:
        """The entries directly under the folder `rel` ([] when it does not exist)."""
        return self.fs.get_file_info(pafs.FileSelector(rel, allow_not_found=True))

    # -- writing -----------------------------------------------------------------------------
    def make_dirs(self, rels: list[str]) -> None:
        for rel in rels:
            self.fs.create_dir(rel, recursive=True)

    def put(self, rel: str, data: bytes) -> None:
        """Write the file in one stream, no temp name (an artifact upload; never a commit)."""
        try:
            stream = self.fs.open_output_stream(rel)
        except FileNotFoundError:   # a local folder not there yet (an object store has none to make)
            if _parent(rel):
                self.fs.create_dir(_parent(rel), recursive=True)
            else:                     # the root's own folder ('' cannot be made through the subtree)
                self.fs.base_fs.create_dir(self.fs.base_path.rstrip("/"), recursive=True)
            stream = self.fs.open_output_stream(rel)
        with stream:
            stream.write(data)

    def write_bytes(self, rel: str, data: bytes) -> None:
        """Write the file atomically: a hidden temp name, then a move into place (see the module docstring)."""
        parent, _, name = rel.rpartition("/")
        tmp = f"{parent + '/' if parent else ''}.{name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
        self.put(tmp, data)
        try:
            self._sync(tmp)
            self.fs.move(tmp, rel)
        except BaseException:
            self.delete_file(tmp, missing_ok=True)
            raise
        self._sync(parent)

    def delete_file(self, rel: str, missing_ok: bool = False) -> None:
        """Delete a file; FileNotFoundError when there is none (unless `missing_ok`)."""
        try:
            self.fs.delete_file(rel)
        except FileNotFoundError:
            if not missing_ok:
                raise
        except OSError:
            if self.is_file(rel):
                raise
            if not missing_ok:
                raise FileNotFoundError(rel) from None

    def move_tree(self, src: str, dst: str) -> list[str]:
        """Move the file `src`, or every file under the folder `src`, to the same relative paths under `dst`,
        then drop the emptied folder. Returns the moved files' new paths ([] when there is nothing)."""
        info = self.info(src)
        if info.type == pafs.FileType.File:
            if _parent(dst):
                self.fs.create_dir(_parent(dst), recursive=True)
            self.fs.move(src, dst)
            return [dst]
        moved = []
        for rel in self.list_files(src, recursive=True):
            target = f"{dst}/{rel}"
            self.fs.create_dir(_parent(target), recursive=True)
            self.fs.move(f"{src}/{rel}", target)
            moved.append(target)
        self.remove_tree(src)
        return moved

    def remove_tree(self, rel: str) -> None:
        """Delete the folder `rel` and everything under it (nothing when it is not there)."""
        if self.info(rel).type != pafs.FileType.NotFound:
            self.fs.delete_dir(rel)


class SameFolder:
    """A local root's work folder is the store's own folder: nothing to fetch, upload or forget."""

    def fetch(self, rel: str, local: Path, own: bool) -> None:
        return None

    def push_dir(self, local: Path, rel: str) -> int:
        return 0

    def forget(self, local: Path) -> None:
        return None


SAME_FOLDER = SameFolder()


def local_path(root: str | os.PathLike) -> str:
    """A local root as a path: ``file:///x/y`` -> ``/x/y`` (percent-escapes decoded); a path as it is."""
    root = str(root)
    if root.startswith("file://"):
        from urllib.parse import unquote, urlparse
        return unquote(urlparse(root).path)
    return root


def is_remote_uri(root: str | os.PathLike) -> bool:
    """True for a filesystem URI other than a plain path or ``file://``."""
    s = str(root)
    return "://" in s and not s.startswith("file://")


def root_location(root: str | os.PathLike) -> str | Path:
    """The one place that asks whether a root is a filesystem URI: a URI is kept as given (credentials
    refused), a path or ``file://`` URI becomes an absolute Path (sqlite and file URIs hold from any cwd)."""
    from store.redact import check_uri
    if is_remote_uri(root):
        return check_uri(str(root), "--root")
    return Path(local_path(root)).expanduser().resolve()
