"""One driver per root: an exclusive ``fcntl.flock`` on ``<root>/driver.lock``.

The OS releases the lock when its process dies (however it dies), so a dead holder's lock is
simply taken over by the next driver. The file's JSON body names the holder (host, pid, since)
for the error message a second driver prints and for ``status`` (a running record older than
the live driver's ``since``, or any running record while no driver holds the lock, belongs to
a driver that is gone). The body is rewritten in place (never renamed: the lock is on the
inode). On a filesystem-URI root the lock lives in this node's cache folder (one per host).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shlex
import socket
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

LOCK_NAME = "driver.lock"


class LockHeld(RuntimeError):
    """Another live driver holds the root; ``holder`` is its JSON body (may be empty)."""

    def __init__(self, path: Path, holder: dict[str, Any]) -> None:
        self.path, self.holder = path, holder
        who = f"host {holder.get('host', '?')} pid {holder.get('pid', '?')} since {holder.get('since', '?')}"
        from store.redact import redact
        what = f": {redact(str(holder['command']))}" if holder.get("command") else ""   # e.g. a brief `asyncwm status`
        super().__init__(f"another driver is running on this root ({who}{what}; lock {path})")


def lock_path(root: Path) -> Path:
    return Path(root) / LOCK_NAME


def _read_body(fd: int) -> dict[str, Any]:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = os.read(fd, 65536)
        body = json.loads(data.decode("utf-8")) if data.strip() else {}
    except (OSError, ValueError):
        return {}
    return body if isinstance(body, dict) else {}


class DriverLock:
    """Held from :meth:`acquire` until :meth:`release` or the process's death."""

    def __init__(self, root: Path) -> None:
        self.path = lock_path(root)
        self.fd: int | None = None
        self.body: dict[str, Any] = {}
        self.previous: dict[str, Any] = {}   # what a holder that died without releasing left (taken over)

    def acquire(self, info: dict[str, Any] | None = None) -> DriverLock:
        """Take the lock at once or raise :class:`LockHeld` naming the holder."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_body(fd)
            os.close(fd)
            raise LockHeld(self.path, holder) from None
        self.previous = _read_body(fd)   # a released lock is empty; a killed holder's body stays
        self.body = {"host": socket.gethostname(), "pid": os.getpid(),
                     "since": datetime.now(UTC).isoformat(timespec="seconds"), **(info or {})}
        data = (json.dumps(self.body, sort_keys=True) + "\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(self.fd, 0)      # no live holder: nothing to name
        with contextlib.suppress(OSError):
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> DriverLock:
        return self.acquire() if self.fd is None else self

    def __exit__(self, *exc: object) -> None:
        self.release()


def command_info() -> dict[str, str]:
    """The lock body's ``command``: this process's asyncwm command line (shown to whoever is refused)."""
    return {"command": shlex.join(["asyncwm", *sys.argv[1:]])[:500]}


def holder(root: Path) -> dict[str, Any] | None:
    """The live driver's body (host, pid, since), or None when no driver holds the root."""
    path = lock_path(root)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_body(fd) or {"host": "?", "pid": "?", "since": ""}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
