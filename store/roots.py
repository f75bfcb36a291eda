"""Opening a root: its :class:`store.fs.StoreFS`, the local folder this process works in, and a URI root's mirror.

Kept apart from :mod:`store.fs` so that :mod:`store.remote` (a URI root's mirror, built on StoreFS) and
the filesystem layer do not import each other.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow.fs as pafs

from store.fs import LocalSync, StoreFS, root_location
from store.remote import RemoteRoot


@dataclass(frozen=True)
class Opened:
    """What :func:`open_root` found: the store's filesystem, the local folder this process works in
    (artifacts as the job code sees them, the report, the driver lock), and a URI root's mirror."""

    fs: StoreFS
    workdir: Path
    remote: object | None   # a store.remote.RemoteRoot
    location: str           # what names the root to other processes and nodes: the URI, or the absolute path
    on_this_host: bool      # the root is a folder of this host's filesystem (flock, sqlite work there)


def open_root(root: str | os.PathLike) -> Opened:
    """The root's :class:`StoreFS`, the local folder this process works in, and a URI root's mirror."""
    where = root_location(root)
    if isinstance(where, Path):
        return Opened(StoreFS(pafs.LocalFileSystem(), str(where), sync=LocalSync(where)), where, None, str(where), True)
    remote = RemoteRoot(where)
    return Opened(remote.store, remote.cache, remote, remote.uri, False)
