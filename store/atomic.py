"""Atomic writes for the store (re-exported from `jobs.atomic`) and the sweep of leftover temp files."""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

from jobs.atomic import (  # noqa: F401  (the store's public writer API)
    _TEMP_RE,
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    fsync_dir,
    is_temp_name,
    temp_path_for,
)


def pid_alive(pid: int) -> bool:
    """Whether process `pid` of this host still runs. A zombie (exited, not yet reaped by its
    parent) answers `kill(pid, 0)` but runs nothing: dead here (read from /proc where there is one)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        pass
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]   # the field after "(comm)": R, S, D, Z, X, ...
    except FileNotFoundError:  # with a /proc the process ended just now; without one (macOS) kill(0) has said it runs
        return not Path("/proc/self").exists()
    except (OSError, IndexError):  # unreadable: kill(0) has said it exists
        return True
    return state not in ("Z", "X")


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
        dead = pid != os.getpid() and not pid_alive(pid)
        if dead or age > older_than_s:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed.append(path)
    return removed


def read_json(path: Path | str, default=None):
    """The JSON document at ``path``, or ``default`` when there is no such file."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return default
