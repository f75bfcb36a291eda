"""When the store cannot be written: a full disk, a quota, a read-only or unwritable root.

:func:`store_error` finds such an error in an exception's chain (OSError errno, or the text
sqlite, SQLAlchemy, MLflow and Ray wrap it in) and describes it in one line naming the path;
:func:`free_bytes` is the space left where a root lives (or would be created).
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

_ERRNOS = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
           errno.EROFS: "read-only file system", errno.EACCES: "permission denied",
           errno.EPERM: "operation not permitted"}
_TEXTS = {"no space left on device": "no space left on device", "database or disk is full": "no space left on device",
          "disk quota exceeded": "disk quota exceeded", "read-only file system": "read-only file system",
          "readonly database": "read-only file system"}


def _chain(exc: BaseException):
    seen: set[int] = set()
    todo = [exc]
    while todo:
        e = todo.pop(0)
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo += [e.__cause__, e.__context__, getattr(e, "cause", None)]   # Ray's RayTaskError keeps `cause`
        todo += [a for a in getattr(e, "args", ()) if isinstance(a, BaseException)]


def store_error(exc: BaseException, root: str | os.PathLike | None = None) -> str | None:
    """One line ("<what>: <path>") when `exc` comes from a store that cannot be written, else None.

    A permission error counts only when its path lies under `root` (when given): a job that
    cannot read some file of its own is a job failure, not a store that ran out.
    """
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in _ERRNOS:
            path = e.filename or root or "?"
            if e.errno in (errno.EACCES, errno.EPERM) and root is not None and not _under(path, root):
                continue
            return f"{_ERRNOS[e.errno]}: {path}"
    for e in _chain(exc):
        text = str(e).lower()
        for needle, what in _TEXTS.items():
            if needle in text:
                return f"{what}: {root or '?'}"
    return None


def _under(path: str | os.PathLike, root: str | os.PathLike) -> bool:
    try:
        return Path(os.path.abspath(path)).is_relative_to(os.path.abspath(root))
    except (TypeError, ValueError):
        return False


def free_bytes(path: str | os.PathLike) -> int | None:
    """Free bytes on the file system holding `path` (its nearest existing parent); None if unknown."""
    p = Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None
