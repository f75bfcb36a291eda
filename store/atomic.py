"""Atomic file writes: a reader sees either the old file, the new file, or nothing.

A file is written to ``.<name>.tmp-<pid>-<random>`` in the same folder (same file system, so
the rename is atomic), fsynced, moved into place with :func:`os.replace`, and the folder is
fsynced so the rename survives a crash. Leftover temp files (a killed writer) start with a
dot, which every reader of the store ignores; :func:`clean_temp_files` removes them.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-(?P<rand>[0-9a-f]+)$")


def temp_path_for(path: Path) -> Path:
    """A unique temp name next to ``path``: ``.<name>.tmp-<pid>-<random>``."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def fsync_dir(directory: Path) -> None:
    """fsync a folder so a rename inside it is durable (no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: Path | str, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temp file for writing; on a clean exit it replaces ``path`` atomically.

    On an exception the temp file is removed and ``path`` is untouched. Parent folders are
    created. ``mode`` is ``"wb"`` (default) or ``"w"`` (UTF-8 text).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path)
    # "x": never clobber another writer's temp file (names are random, but be strict).
    fh: IO[Any] = open(tmp, "xb") if mode == "wb" else open(tmp, "x", encoding="utf-8")  # noqa: SIM115
    try:
        try:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        finally:
            fh.close()
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: Path | str, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def is_temp_name(name: str) -> bool:
    """Whether a file name is one of our temp files."""
    return _TEMP_RE.match(name) is not None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def clean_temp_files(directory: Path | str, older_than_s: float = 3600.0, recursive: bool = True) -> list[Path]:
    """Remove leftover temp files ``.*.tmp-<pid>-*`` under ``directory``.

    A temp file is removed when its writer pid is dead (pids are host-local: on a shared
    file system only the age test is trustworthy) or when it is older than ``older_than_s``.
    Returns the removed paths.
    """
    directory = Path(directory)
    if not directory.exists():
        return []
    candidates = directory.rglob(".*.tmp-*") if recursive else directory.glob(".*.tmp-*")
    now = time.time()
    removed: list[Path] = []
    for path in candidates:
        match = _TEMP_RE.match(path.name)
        if match is None or not path.is_file():
            continue
        try:
            age = now - path.stat().st_mtime
        except FileNotFoundError:
            continue  # renamed into place meanwhile
        pid = int(match["pid"])
        dead = pid != os.getpid() and not _pid_alive(pid)
        if dead or age > older_than_s:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed.append(path)
    return removed
